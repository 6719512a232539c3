"""SuperEvent global descriptors and keypoints from one forward: EventGeM as its authors run it today.

EventGeM HEAD 0611d85 (``eventgem/feature_extraction.py`` ``extract_superevent_features``;
golden fixture ``shared/golden/eventgem_se``) drops ECDPT: per MCTS window one SuperEvent
trunk forward, ``features = fpn(backbone(x))`` ((B, 30, 40, 128) on the 240x320 crop), feeds

* the global descriptor: GeM over the whole map, p = 5, clamp 1e-6 (``avg_pool2d`` of
  ``clamp(min=1e-6) ** 5`` over (30, 40), then the 1/5 power) -> (B, 128), before whitening
  (:mod:`eventgem_jax.rerank.whitening` fits that on the reference bank), and
* the detector and descriptor heads, whose keypoints are EventGeM 0.1.0's
  (:mod:`eventgem_jax.stages.keypoints`: 5x5 NMS, threshold 1e-6, top max(H, W) // 2).

:class:`SuperEventGlobal` is the keypoint extractor whose one compiled graph also returns
``gem``: nothing is computed twice. GeM is :func:`eventgem_jax.models.gem.gem`, the package's one
GeM (the same function as the authors' naive form, every power taken of a number in (0, 1]).
"""

from __future__ import annotations

from eventgem_jax.stages.keypoints import KeypointExtractor

__all__ = ["GEM_P", "SuperEventGlobal"]

GEM_P = 5.0  # the authors' --gem-p default


class SuperEventGlobal(KeypointExtractor):
    """:class:`~eventgem_jax.stages.keypoints.KeypointExtractor` that also returns ``gem`` (B, 128)
    float32, GeM (``p``, clamp 1e-6) over the FPN map, from the same compiled forward.

    Args: as :class:`~eventgem_jax.stages.keypoints.KeypointExtractor`, plus ``p`` (default 5).
    """

    def __init__(self, model, *, p: float = GEM_P, **kw):
        super().__init__(model, gem_p=p, **kw)
