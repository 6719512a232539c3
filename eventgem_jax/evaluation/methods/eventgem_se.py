"""``eventgem-se``: EventGeM as its authors run it today (HEAD 0611d85, SuperEvent only).

No ECDPT: one SuperEvent forward per MCTS window gives the global descriptor
(``superevent-gem``: GeM of the FPN map, whitened on the reference) and the keypoints, whose
mutual nearest neighbours (``--match-filter``'s default here) + homography RANSAC inliers
re-rank the top ``--top-k``: distance - ``--rerank-alpha`` x inliers. Its models, compute and
batch-1 path (the deploy query chain against the run's bank, whitening a bank input) follow
from its deploy chain (:data:`eventgem_jax.deploy.common.CHAINS`,
:mod:`eventgem_jax.evaluation.methods.network`). The whitening goes into results.json
(``info.whitening``) and, as arrays, into ``QUERY/arrays_eventgem-se.npz``.
"""

from eventgem_jax.deploy.common import CHAINS
from eventgem_jax.evaluation.methods.network import chain_compute, chain_latency, chain_options
from eventgem_jax.evaluation.methods.registry import Method

NAME = "eventgem-se"

METHOD = Method(name=NAME, label="EventGeM-SE (authors' later pipeline, HEAD 0611d85)",
                help="EventGeM as its authors run it today (HEAD 0611d85, SuperEvent only): superevent-gem + "
                     "mutual-NN keypoint re-rank of the top-k (--match-filter), one SuperEvent pass per window",
                compute=chain_compute(NAME), models=CHAINS[NAME].models, options=chain_options(NAME),
                latency=chain_latency(NAME), rerank=False)
