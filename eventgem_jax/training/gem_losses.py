"""GeM training's losses (triplet, contrastive, AP) and its hard-negative mining
(:func:`epoch_plan`: each epoch's query order, positives and negatives), pure functions that
:func:`eventgem_jax.training.gem.train` calls; split from it to keep each module readable."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from eventgem_jax.errors import EventGemError

# --------------------------------------------------------------------------- losses (pure)


def triplet_loss(s_pos: jax.Array, s_neg: jax.Array, *, margin: float) -> jax.Array:
    """Mean hinge ``max(0, margin - s_pos + s_neg)`` over (B,) positives and (B, k) negatives."""
    return jnp.mean(jax.nn.relu(margin - s_pos[:, None] + s_neg))


def contrastive_loss(s_pos: jax.Array, s_neg: jax.Array, *, margin: float) -> jax.Array:
    """Contrastive loss on cosine similarity: ``(1 - s_pos)^2/2 + relu(s_neg - margin)^2/2``."""
    return 0.5 * jnp.mean((1.0 - s_pos) ** 2) + 0.5 * jnp.mean(jax.nn.relu(s_neg - margin) ** 2)


def ap_loss(sims: jax.Array, labels: jax.Array, valid: jax.Array, *, bins: int) -> jax.Array:
    """``1 - mean AP`` with AP quantised by triangular histogram binning (Revaud et al. 2019, eq. 5-7).

    Args:
      sims: (B, L) similarities of each query to its list, in [-1, 1].
      labels: (B, L) 1 for a positive, 0 for a negative.
      valid: (B, L) 1 for list entries that exist (padding 0).
      bins: number of bin centres spread over [-1, 1], highest first.
    """
    centres = jnp.linspace(1.0, -1.0, bins)
    delta = 2.0 / (bins - 1)
    w = jax.nn.relu(1.0 - jnp.abs(sims[..., None] - centres) / delta) * valid[..., None]  # (B, L, M)
    pos = jnp.sum(w * labels[..., None], axis=1)  # (B, M)
    allb = jnp.sum(w, axis=1)
    prec = jnp.cumsum(pos, axis=1) / jnp.maximum(jnp.cumsum(allb, axis=1), 1e-9)
    rec = pos / jnp.maximum(jnp.sum(labels * valid, axis=1, keepdims=True), 1e-9)
    return 1.0 - jnp.mean(jnp.sum(prec * rec, axis=1))


# --------------------------------------------------------------------------- pairs and mining


def check_ground_truth(positives, near) -> tuple[np.ndarray, np.ndarray]:
    pos = np.asarray(positives, bool)
    nr = np.asarray(near, bool)
    if pos.ndim != 2 or pos.shape != nr.shape:
        raise EventGemError(f"positives {pos.shape} and near {nr.shape} must be refs x queries of one shape")
    if (pos & ~nr).any():
        raise EventGemError("every positive must lie inside the negative margin (near must contain positives)")
    return pos, nr


def _top(scores: np.ndarray, k: int) -> np.ndarray:
    """Indices of the k largest entries of each row, largest first (ties: lower index first)."""
    k = min(k, scores.shape[1])
    part = np.argpartition(-scores, k - 1, axis=1)[:, :k] if k < scores.shape[1] else np.tile(
        np.arange(scores.shape[1]), (len(scores), 1))
    vals = np.take_along_axis(scores, part, axis=1)
    order = np.lexsort((part, -vals), axis=1)
    return np.take_along_axis(part, order, axis=1)


def mine(sim: np.ndarray, positives: np.ndarray, near: np.ndarray, *, n_neg: int, n_pos: int,
         chunk: int = 1024):
    """Per query: best positives and hardest negatives from a refs x queries similarity.

    Processed ``chunk`` queries at a time (memory O(R x chunk)). Returns (queries (m,),
    pos (m, n_pos), pos_valid (m, n_pos), neg (m, n_neg)) for the m queries that have a
    positive and at least ``n_neg`` negatives; indices are references.
    """
    keep = positives.any(axis=0) & ((~near).sum(axis=0) >= n_neg)
    q = np.flatnonzero(keep)
    if len(q) == 0:
        raise EventGemError(f"no query has both a positive and {n_neg} negatives outside the margin")
    kp = min(n_pos, sim.shape[0])
    pos = np.zeros((len(q), kp), np.int32)
    pos_valid = np.zeros((len(q), kp), bool)
    neg = np.zeros((len(q), n_neg), np.int32)
    for a in range(0, len(q), chunk):
        qq = q[a:a + chunk]
        s = np.asarray(sim[:, qq], np.float32).T  # (m, R)
        sp = np.where(positives[:, qq].T, s, -np.inf)
        top = _top(sp, kp)
        pos[a:a + chunk] = top
        pos_valid[a:a + chunk] = np.isfinite(np.take_along_axis(sp, top, axis=1))
        neg[a:a + chunk] = _top(np.where(~near[:, qq].T, s, -np.inf), n_neg)
    return q, pos, pos_valid, neg


def epoch_plan(sim, positives, near, *, cfg, epoch: int) -> dict:
    """The epoch's batches (``cfg``: a :class:`~eventgem_jax.training.gem.TrainConfig`): a seeded
    permutation of the mined queries, padded to whole batches."""
    # the list losses use several positives; the pair losses only the most similar one
    q, pos, pos_valid, neg = mine(sim, positives, near, n_neg=cfg.n_neg, n_pos=cfg.n_pos if cfg.loss == "ap" else 1)
    rng = np.random.default_rng([cfg.seed, epoch])
    order = rng.permutation(len(q))
    n_steps = -(-len(q) // cfg.batch_size)
    pad = n_steps * cfg.batch_size - len(q)
    order = np.concatenate([order, rng.choice(len(q), pad, replace=True)]) if pad else order
    return {"query": q[order].astype(np.int32), "pos": pos[order], "pos_valid": pos_valid[order],
            "neg": neg[order], "epoch": np.int32(epoch)}


# --------------------------------------------------------------------------- jit pieces
