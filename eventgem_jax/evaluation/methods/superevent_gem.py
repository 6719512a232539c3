"""``superevent-gem``: the global stage of EventGeM as its authors run it today (HEAD 0611d85).

GeM (p = 5, clamp 1e-6) over SuperEvent's FPN map, from the keypoint stage's own forward (the
``keypoints`` entry of the feature cache holds both), PCA-whitened by a transform fitted on the
reference's descriptors only (``--no-whiten``: none), L2-normalised, cosine similarity. Its
compute follows from its deploy chain (:data:`eventgem_jax.deploy.common.CHAINS`,
:mod:`eventgem_jax.evaluation.methods.network`); its ``superevent-gem+rerank`` row is derived as
every method's (ratio test by default), and its batch-1 path hands that row the keypoints of the
same SuperEvent forward (:attr:`~eventgem_jax.evaluation.latency_path.LatencyPath.keypoints`).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from eventgem_jax.deploy.common import CHAINS
from eventgem_jax.evaluation.context import EvalContext, MethodResult
from eventgem_jax.evaluation.latency_path import LatencyPath, event_inputs, ranked, superevent_fn
from eventgem_jax.evaluation.methods.network import (
    chain_compute,
    chain_options,
    superevent_features,
    superevent_whitening,
)
from eventgem_jax.evaluation.methods.registry import Method
from eventgem_jax.models.gem import l2_normalize
from eventgem_jax.rerank.pairs import KeypointSet
from eventgem_jax.rerank.whitening import whiten

NAME = "superevent-gem"


def _describe(w):
    """(n, 128) GeM -> whitened (or, ``w`` None, plainly) L2-normalised descriptors, as offline."""
    return (lambda g: whiten(g, w)) if w is not None else (lambda g: l2_normalize(jnp.asarray(g, jnp.float32)))


def latency(ctx: EvalContext, res: MethodResult) -> LatencyPath:
    """The window's MCTS -> one SuperEvent forward (GeM and keypoints), the GeM whitened by the
    reference's transform, cosine against the whitened reference bank (on the device once)."""
    w = superevent_whitening(ctx)
    describe = _describe(w)
    bank = jax.device_put(describe(superevent_features(ctx, "reference")[0]["gem"]))
    forward = superevent_fn(ctx, gem=True)
    last = [None, None]  # (inputs, forward output): the +rerank row reads this window's keypoints from it

    def run(inputs):
        if last[0] is not inputs:
            last[:] = [inputs, forward(inputs)]
        return last[1]

    def scores(inputs):
        q = describe(run(inputs)["gem"])
        return np.asarray(jnp.matmul(bank, q[0], precision=jax.lax.Precision.HIGHEST))

    def keypoints(inputs):
        out = run(inputs)
        return KeypointSet(out["keypoints"], out["descriptors"], out["valid"])

    return ranked(event_inputs, scores, hot_pixels=False, keypoints=keypoints)


METHOD = Method(name=NAME, label="SuperEvent+GeM (EventGeM HEAD 0611d85)",
                help="EventGeM HEAD 0611d85's global stage: GeM (p 5) of SuperEvent's FPN map from the keypoint "
                     "stage's forward, PCA whitening fitted on the reference (--no-whiten: none), cosine",
                compute=chain_compute(NAME), models=CHAINS[NAME].models, options=chain_options(NAME),
                latency=latency)
