"""Whole traverses through the EventGeM stages, the layer that both offline evaluation
(:mod:`eventgem_jax.evaluation`) and deployment (:mod:`eventgem_jax.deploy`) build on.

- :mod:`~eventgem_jax.pipeline.runners`: each stage over a traverse's windows, batched under jit
  (global descriptors, keypoints, depth, EventVLAD), EventGeM's re-ranks over a similarity,
  the converted weights' folders, stage timing.
- :mod:`~eventgem_jax.pipeline.e2vid_apgem`: E2VID reconstructions and AP-GeM descriptors of a traverse.
- :mod:`~eventgem_jax.pipeline.streaming`: the chunked, resumable, shardable loop every stage runs in.
- :mod:`~eventgem_jax.pipeline.feature_cache`: the on-disk per-traverse feature cache, with resume.
"""
