"""Recall@K for place recognition, with the semantics of VPR_Tutorial's ``recallAtK``, and the
precision-recall metrics the field reports beside it (AUC-PR, recall at 100 % precision, extended
precision; :data:`PR_DEFINITIONS`).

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


# --------------------------------------------------------------------------- precision-recall

# The definitions, written once: the README and results.json's notes quote them.
PR_DEFINITIONS = {
    "prediction": "each query with at least one true reference contributes one prediction: its best reference "
                  "(highest similarity; among equals the lower reference index, as Recall@K breaks ties), with "
                  "that similarity as its confidence; correct when that reference is a true one. Queries without "
                  "a true reference are left out, as in Recall@K",
    "curve": "a threshold swept over the distinct confidences, high to low, equal confidences admitted together: "
             "precision = correct / predicted, recall = correct / (queries with a true reference); at the lowest "
             "threshold recall = Recall@1",
    "auc_pr": "sum over the distinct thresholds of (R_n - R_(n-1)) * P_n, from R_0 = 0 (scikit-learn's average "
              "precision, whose recall divides by the correct predictions instead, times correct / evaluated)",
    "recall_at_100_precision": "the largest recall at a threshold where precision is 1 (0 if the most confident "
                               "prediction is wrong)",
    "extended_precision": "(P_R0 + R_P100) / 2 (Ferrarini et al. 2020, as VPR-Bench defines it): P_R0 the precision "
                          "at the lowest recall (the highest threshold), R_P100 the recall at 100 % precision",
    "summary": "summary.METHOD.*_mean: the mean over the queries, as for Recall@K",
}


def best_predictions(similarity, gt, *, chunk: int = 4096) -> dict:
    """Each evaluated query's best reference, its similarity and whether it is a true one.

    The best reference is the first maximum of the query's column (``np.argmax``): among equal
    similarities the lower reference index, the tie rule of :func:`recall_at_k`, so ``correct``
    is exactly the queries counted as hits at K = 1.

    Returns:
      dict with ``query`` (n,) indices of the queries with a true reference, ``reference`` (n,)
      their best references, ``confidence`` (n,) float the best similarities, ``correct`` (n,)
      bool, ``num_queries`` (Q).
    """
    sim, g = _check(similarity, gt)
    cols = np.flatnonzero(g.any(axis=0))
    if not len(cols):
        raise EventGemError("no query has a true reference in the ground truth (the traverses do not overlap?)")
    best = np.empty(len(cols), np.int64)
    for i in range(0, len(cols), chunk):
        best[i:i + chunk] = np.argmax(sim[:, cols[i:i + chunk]], axis=0)
    return {"query": cols, "reference": best, "confidence": sim[best, cols], "correct": g[best, cols],
            "num_queries": sim.shape[1]}


def pr_from_predictions(confidence, correct, num_evaluated: int | None = None) -> dict:
    """The precision-recall sweep of :data:`PR_DEFINITIONS` over given predictions.

    Args:
      confidence: (n,) one confidence per prediction (higher = more confident).
      correct: (n,) bool, the prediction is a true one.
      num_evaluated: the recall's denominator (default n: every query with a true reference
        made one prediction).

    Returns:
      dict with ``auc_pr``, ``recall_at_100_precision``, ``extended_precision``,
      ``precision_at_lowest_recall`` (floats) and the curve: ``thresholds`` (m,) distinct
      confidences, high to low, with ``precision`` (m,) and ``recall`` (m,) at each.
    """
    conf = np.asarray(confidence)
    ok = np.asarray(correct, bool)
    if conf.ndim != 1 or ok.shape != conf.shape or not len(conf):
        raise EventGemError(f"confidence {conf.shape} and correct {ok.shape} must be the same non-empty (n,) shape")
    if not np.isfinite(conf).all():
        raise EventGemError("confidences have NaN or infinite entries")
    n = len(conf) if num_evaluated is None else int(num_evaluated)
    if n < len(conf):
        raise EventGemError(f"{len(conf)} predictions but only {n} evaluated queries")
    order = np.argsort(-conf, kind="stable")
    c, k = conf[order], ok[order]
    last = np.flatnonzero(np.r_[c[1:] != c[:-1], True])  # the last prediction of each group of equal confidence
    tp = np.cumsum(k)[last]
    predicted = last + 1
    precision = tp / predicted
    recall = tp / n
    auc = float(np.sum(np.diff(np.r_[0.0, recall]) * precision))
    perfect = tp == predicted  # a prefix of the sweep: exact integer test, no float comparison
    r100 = float(recall[perfect].max()) if perfect.any() else 0.0
    p0 = float(precision[0])
    return {"auc_pr": auc, "recall_at_100_precision": r100, "extended_precision": (p0 + r100) / 2,
            "precision_at_lowest_recall": p0, "thresholds": c[last], "precision": precision, "recall": recall}


def precision_recall(similarity, gt, *, chunk: int = 4096) -> dict:
    """AUC-PR, recall at 100 % precision and extended precision of a (R, Q) similarity
    (:data:`PR_DEFINITIONS`), with the curve and the predictions they were computed from.

    Returns:
      :func:`pr_from_predictions`'s dict plus ``predictions`` (:func:`best_predictions`),
      ``num_queries``, ``num_evaluated``, ``num_dropped`` and ``num_correct``.
    """
    pred = best_predictions(similarity, gt, chunk=chunk)
    out = pr_from_predictions(pred["confidence"], pred["correct"])
    n = len(pred["query"])
    return {**out, "predictions": pred, "num_queries": pred["num_queries"], "num_evaluated": n,
            "num_dropped": pred["num_queries"] - n, "num_correct": int(pred["correct"].sum())}


# The figures --summary-metric may put on runtime_vs_recall.png and results.md's mean column:
# name -> (label, key path into results.json's summary.METHOD).
SUMMARY_METRICS = {
    "recall@1": ("Recall@1", ("recall_at_mean", "1")),
    "recall@5": ("Recall@5", ("recall_at_mean", "5")),
    "recall@10": ("Recall@10", ("recall_at_mean", "10")),
    "auc_pr": ("AUC-PR", ("auc_pr_mean",)),
    "recall_at_100_precision": ("R@100%P", ("recall_at_100_precision_mean",)),
    "extended_precision": ("EP", ("extended_precision_mean",)),
}


def summary_value(summary: dict, metric: str) -> float:
    """One method's ``summary`` entry (results.json) read at :data:`SUMMARY_METRICS` ``metric``."""
    if metric not in SUMMARY_METRICS:
        raise EventGemError(f"unknown summary metric {metric!r}; expected one of {', '.join(SUMMARY_METRICS)}")
    v = summary
    for k in SUMMARY_METRICS[metric][1]:
        v = v[k]
    return float(v)
