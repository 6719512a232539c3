"""Recall@K for place recognition, with the semantics of VPR_Tutorial's ``recallAtK``.

Conventions (stated once):

* ``similarity`` and ``gt`` are refs x queries, shape (R, Q). Higher similarity = more similar
  (a distance matrix ``D`` is passed as ``-D``).
* A query with no true reference in its column of ``gt`` is dropped (neither hit nor miss).
* A query is a hit at K if any of its K most similar references is true.
* Ties are deterministic: among equal similarities the **lower reference index ranks first**
  (a stable descending sort). The reference implementation uses an unstable ``argsort``, so its
  result on ties is arbitrary; we therefore also report, per K, how many evaluated queries had a
  tie that crosses the K-th position (more references share the K-th value than fit in the top K),
  i.e. the queries whose hit/miss could flip under another tie rule.
* K larger than R is clipped to R.

Computed in numpy in query chunks (memory O(R x chunk)), never a full argsort of the matrix.
"""

from __future__ import annotations

import numpy as np

from eventgem_jax.errors import EventGemError

DEFAULT_KS = (1, 5, 10)


def _check(similarity, gt):
    sim = np.asarray(similarity)
    g = np.asarray(gt)
    if sim.ndim != 2:
        raise EventGemError(f"similarity must be refs x queries (2-D), got shape {sim.shape}")
    if g.shape != sim.shape:
        raise EventGemError(f"ground truth shape {g.shape} does not match similarity shape {sim.shape} "
                            f"(both must be refs x queries)")
    if sim.size == 0:
        raise EventGemError(f"empty similarity matrix {sim.shape}")
    if not np.isfinite(sim).all():
        raise EventGemError("similarity matrix has NaN or infinite entries")
    return sim, g.astype(bool)


def recall_at_k(similarity, gt, *, ks=DEFAULT_KS, chunk: int = 1024) -> dict:
    """Recall@K over all queries that have at least one true reference.

    Args:
      similarity: (R, Q) refs x queries, higher = more similar.
      gt: (R, Q) boolean (or 0/1) ground truth, True = the reference matches the query.
      ks: the K values (positive ints).
      chunk: queries processed at once (memory is about R x chunk x 10 bytes).

    Returns:
      dict with ``recall_at`` {K: float in [0, 1]}, ``hits`` {K: int}, ``ties_at_k`` {K: int}
      (evaluated queries whose K-th position is inside a tie that crosses the cut-off),
      ``num_queries`` (Q), ``num_evaluated`` and ``num_dropped`` (queries without a true
      reference), and ``tie_rule``.
    """
    sim, g = _check(similarity, gt)
    ks = tuple(int(k) for k in ks)
    if not ks or min(ks) < 1:
        raise EventGemError(f"K values must be positive integers, got {ks}")
    R, Q = sim.shape
    has_true = g.any(axis=0)
    n_eval = int(has_true.sum())
    if n_eval == 0:
        raise EventGemError("no query has a true reference in the ground truth (the traverses do not overlap?)")
    hits = {k: 0 for k in ks}
    ties = {k: 0 for k in ks}
    for j0 in range(0, Q, chunk):
        keep = has_true[j0:j0 + chunk]
        if not keep.any():
            continue
        s = sim[:, j0:j0 + chunk][:, keep]
        t = g[:, j0:j0 + chunk][:, keep]
        for k in ks:
            kk = min(k, R)
            hit, tie = _hits_one_k(s, t, kk)
            hits[k] += int(hit.sum())
            ties[k] += int(tie.sum())
    return {
        "recall_at": {k: hits[k] / n_eval for k in ks},
        "hits": hits,
        "ties_at_k": ties,
        "num_queries": Q,
        "num_evaluated": n_eval,
        "num_dropped": Q - n_eval,
        "tie_rule": "stable descending sort: among equal similarities the lower reference index ranks first",
    }


def _hits_one_k(s, t, k):
    """Hit / crossing-tie flags for a (R, c) block at one K (1 <= k <= R)."""
    # The K-th largest value per column.
    kth = -np.partition(-s, k - 1, axis=0)[k - 1]
    greater = s > kth
    equal = s == kth
    n_greater = greater.sum(axis=0)
    n_equal = equal.sum(axis=0)
    slots = k - n_greater                      # how many of the tied refs fit in the top K (>= 1)
    eq_rank = np.cumsum(equal, axis=0)         # 1-based rank among ties, in reference-index order
    included = greater | (equal & (eq_rank <= slots))
    hit = (included & t).any(axis=0)
    tie = n_equal > slots
    return hit, tie


def top_k_indices(similarity, k: int) -> np.ndarray:
    """(k, Q) indices of the k most similar references per query, best first, ties by lower index."""
    sim = np.asarray(similarity)
    k = min(int(k), sim.shape[0])
    order = np.argsort(-sim, axis=0, kind="stable")
    return order[:k]
