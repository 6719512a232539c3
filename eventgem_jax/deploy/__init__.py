"""Deployment: a reference traverse in, a bank out; a live or recorded stream in, places out.

* ``bank``: :func:`build_bank` (a reference traverse's descriptors, keypoints, depth, window
  times and positions), its directory format, :func:`bank_inputs` (the bank as the query
  takes it), :func:`check_compatible`.
* ``query``: the per-window query as a chain of stage functions (:func:`query_spec`), its
  inputs and outputs; :func:`live_query` jit-compiles it from the model code (``--weights``).
* ``export``: :func:`export_query` / :func:`save_artefact`, the ``jax.export`` artefact for a
  ladder of event capacities (:func:`capacity_ladder`), the weights stored once.
* ``artefact``: the artefact's format, :class:`Artefact` (loading and running one) and
  :class:`QueryChain` (any chain of stage calls, timed stage by stage); jax and numpy only.
* ``localize``: the online localiser over a recording or a live stream (each window at the
  smallest capacity that holds it), and its latency summary.
* ``common``: methods, output folders and manifests, shared by the others.

Nothing is re-exported here: importing ``eventgem_jax.deploy.artefact`` must not pull in flax or
the model code, which the bank and query modules need.
"""
