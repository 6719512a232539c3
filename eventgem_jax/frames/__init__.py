"""Windows and representations: :class:`~eventgem_jax.events.Events` in, NHWC float32 frames out.

``windows`` cuts a stream into fixed-duration (or fixed-count) windows and pads each to a
fixed event capacity with a validity mask; ``representations`` holds the pure jit functions
on one padded window (histogram, ECDPT input, MCTS, Tencode; ``jax.vmap`` over windows);
``resize`` the torch-exact resizes; ``build`` runs a whole recording through them in compiled
batches (:class:`~eventgem_jax.frames.build.RepresentationSpec`, frames files) and holds the
stage specs; ``superevent_ts`` reads SuperEvent's own time-surface files; ``lens_frames`` makes
LENS's 8-bit event-count images of a region of interest, as the LENS repository's tools do.
"""
