"""AUC-PR, recall at 100 % precision and extended precision (evaluation.metrics) against hand
computations on small matrices, an independent exact-fraction loop and scikit-learn."""

from fractions import Fraction

import numpy as np
import pytest
from sklearn.metrics import average_precision_score, precision_recall_curve

from eventgem_jax.errors import EventGemError
from eventgem_jax.metrics import (
    SUMMARY_METRICS,
    best_predictions,
    pr_from_predictions,
    precision_recall,
    recall_at_k,
    summary_value,
)


def _matrix(columns, n_ref):
    """(R, Q) similarity and ground truth from per-query {ref: similarity} and true-ref sets."""
    sim = np.zeros((n_ref, len(columns)), np.float32)
    gt = np.zeros((n_ref, len(columns)), bool)
    for q, (vals, true) in enumerate(columns):
        for r, v in vals.items():
            sim[r, q] = v
        gt[list(true), q] = True
    return sim, gt


def test_hand_computed_case_with_ties_and_a_dropped_query():
    # 3 references, 6 queries (other entries 0):
    #   q0: best ref 0 (0.9), true                          -> (0.9, correct)
    #   q1: best ref 1 (0.8), true ref 2                    -> (0.8, wrong)
    #   q2: refs 0 and 2 tie at 0.7, true ref 2; ref 0 wins -> (0.7, wrong)   (Recall@K's tie rule)
    #   q3: no true reference (its 0.95 would lead)         -> left out
    #   q4: best ref 2 (0.7), true                          -> (0.7, correct) (admitted with q2)
    #   q5: best ref 1 (0.5), true                          -> (0.5, correct)
    sim, gt = _matrix([({0: 0.9}, {0}), ({1: 0.8}, {2}), ({0: 0.7, 2: 0.7}, {2}), ({1: 0.95}, ()),
                       ({2: 0.7}, {2}), ({1: 0.5}, {1})], 3)
    r = precision_recall(sim, gt)
    assert r["num_evaluated"] == 5 and r["num_dropped"] == 1 and r["num_correct"] == 3
    np.testing.assert_array_equal(r["predictions"]["reference"], [0, 1, 0, 2, 1])
    # Thresholds 0.9 / 0.8 / 0.7 / 0.5: (correct, predicted) = (1, 1), (1, 2), (2, 4), (3, 5); 5 evaluated.
    np.testing.assert_allclose(r["thresholds"], np.float32([0.9, 0.8, 0.7, 0.5]))
    np.testing.assert_allclose(r["precision"], [1, 0.5, 0.5, 0.6], atol=1e-15)
    np.testing.assert_allclose(r["recall"], [0.2, 0.2, 0.4, 0.6], atol=1e-15)
    # AUC = 0.2 * 1 + 0 * 0.5 + 0.2 * 0.5 + 0.2 * 0.6 = 0.42
    assert r["auc_pr"] == pytest.approx(0.42, abs=1e-15)
    assert r["recall_at_100_precision"] == pytest.approx(0.2, abs=1e-15)
    assert r["extended_precision"] == pytest.approx((1 + 0.2) / 2, abs=1e-15)
    # At the lowest threshold recall is Recall@1.
    assert r["recall"][-1] == pytest.approx(recall_at_k(sim, gt, ks=(1,))["recall_at"][1], abs=1e-15)


def test_most_confident_prediction_wrong():
    # (0.9 wrong), (0.8 correct), (0.7 correct): P = 0, 1/2, 2/3; R = 0, 1/3, 2/3.
    sim, gt = _matrix([({0: 0.9}, {1}), ({1: 0.8}, {1}), ({0: 0.7}, {0})], 2)
    r = precision_recall(sim, gt)
    assert r["recall_at_100_precision"] == 0.0 and r["extended_precision"] == 0.0
    assert r["precision_at_lowest_recall"] == 0.0
    assert r["auc_pr"] == pytest.approx(1 / 3 * 1 / 2 + 1 / 3 * 2 / 3, abs=1e-15)  # 7/18


def test_a_wrong_prediction_tied_with_the_most_confident():
    # (0.9 correct) and (0.9 wrong) are admitted together: precision 1/2 at the top, never 1.
    r = pr_from_predictions(np.float32([0.9, 0.9, 0.5]), [True, False, True])
    assert r["recall_at_100_precision"] == 0.0
    assert r["precision_at_lowest_recall"] == 0.5 and r["extended_precision"] == 0.25
    assert r["auc_pr"] == pytest.approx(1 / 3 * 1 / 2 + 1 / 3 * 2 / 3, abs=1e-15)
    # All correct: one point (1, 1) per threshold up to R@1 = 1; AUC = 1, EP = 1.
    r = pr_from_predictions(np.float32([0.3, 0.9, 0.5]), [True, True, True])
    assert (r["auc_pr"], r["recall_at_100_precision"], r["extended_precision"]) == (1.0, 1.0, 1.0)
    # Fewer predictions than evaluated queries (recall's denominator given).
    r = pr_from_predictions(np.float32([0.9, 0.5]), [True, True], num_evaluated=4)
    assert r["auc_pr"] == 0.5 and r["recall_at_100_precision"] == 0.5


def _brute(sim, gt):
    """An exact-fraction restatement: best reference by (-similarity, index), then a loop over
    the distinct confidences."""
    preds = []
    for q in range(sim.shape[1]):
        if not gt[:, q].any():
            continue
        best = min(range(sim.shape[0]), key=lambda r: (-float(sim[r, q]), r))
        preds.append((float(sim[best, q]), bool(gt[best, q])))
    n = len(preds)
    auc, r_prev, r100, p_first = Fraction(0), Fraction(0), Fraction(0), None
    for t in sorted({c for c, _ in preds}, reverse=True):
        admitted = [ok for c, ok in preds if c >= t]
        p, rec = Fraction(sum(admitted), len(admitted)), Fraction(sum(admitted), n)
        p_first = p if p_first is None else p_first
        auc += (rec - r_prev) * p
        r_prev = rec
        if p == 1:
            r100 = max(r100, rec)
    return float(auc), float(r100), float((p_first + r100) / 2)


@pytest.mark.parametrize("seed", range(4))
def test_matches_exact_fraction_loop_with_many_ties(seed):
    rng = np.random.default_rng(seed)
    sim = rng.integers(0, 5, size=(12, 40)).astype(np.float32)  # heavy ties, within and across queries
    gt = rng.random((12, 40)) < 0.25
    r = precision_recall(sim, gt, chunk=7)
    want = _brute(sim, gt)
    assert (r["auc_pr"], r["recall_at_100_precision"], r["extended_precision"]) == pytest.approx(want, abs=1e-12)
    # The best reference is Recall@K's top-1: correct predictions are its hits at K = 1.
    assert r["num_correct"] == recall_at_k(sim, gt, ks=(1,))["hits"][1]


@pytest.mark.parametrize("ties", [False, True])
def test_against_scikit_learn(ties):
    # scikit-learn's precision is ours; its recall divides by the correct predictions, ours by the
    # evaluated queries, so its recall, average precision and R@100%P scale by correct / evaluated.
    rng = np.random.default_rng(7)
    sim = rng.random((30, 200)).astype(np.float32)
    if ties:  # integer similarities plus a per-query offset: the best similarities repeat across queries
        sim = (rng.integers(0, 6, (30, 200)) + rng.integers(0, 8, 200)[None]).astype(np.float32)
    gt = rng.random((30, 200)) < 0.1
    gt[np.argmax(sim, axis=0)[:60], np.arange(60)] = True  # enough correct top-1s
    r = precision_recall(sim, gt)
    pred = best_predictions(sim, gt)
    p, rc, t = precision_recall_curve(pred["correct"], pred["confidence"])
    scale = r["num_correct"] / r["num_evaluated"]
    np.testing.assert_array_equal(r["thresholds"], t[::-1])
    np.testing.assert_allclose(r["precision"], p[:-1][::-1], rtol=0, atol=1e-15)
    np.testing.assert_allclose(r["recall"], rc[:-1][::-1] * scale, rtol=0, atol=1e-15)
    ap = average_precision_score(pred["correct"], pred["confidence"])
    assert r["auc_pr"] == pytest.approx(ap * scale, abs=1e-12)
    assert r["recall_at_100_precision"] == pytest.approx(rc[p == 1].max() * scale, abs=1e-15)
    assert r["precision_at_lowest_recall"] == p[-2]
    # With ties, equal confidences share a threshold; without, one threshold per evaluated query.
    assert len(t) == len(np.unique(pred["confidence"]))
    assert (len(t) < r["num_evaluated"] / 10) if ties else (len(t) == r["num_evaluated"])


def test_summary_value_and_bad_input():
    s = {"recall_at_mean": {"1": 0.25, "5": 0.5, "10": 0.75}, "auc_pr_mean": 0.1,
         "recall_at_100_precision_mean": 0.05, "extended_precision_mean": 0.5}
    assert [summary_value(s, m) for m in SUMMARY_METRICS] == [0.25, 0.5, 0.75, 0.1, 0.05, 0.5]
    with pytest.raises(EventGemError, match="unknown summary metric"):
        summary_value(s, "r@2")
    with pytest.raises(EventGemError, match="no query has a true reference"):
        precision_recall(np.zeros((3, 4)), np.zeros((3, 4), bool))
    with pytest.raises(EventGemError, match="does not match"):
        precision_recall(np.zeros((3, 4)), np.zeros((4, 3), bool))
    with pytest.raises(EventGemError, match="NaN"):
        precision_recall(np.full((2, 2), np.nan), np.eye(2, dtype=bool))
    with pytest.raises(EventGemError, match="same non-empty"):
        pr_from_predictions(np.zeros(3), np.zeros(2, bool))
    with pytest.raises(EventGemError, match="only 1 evaluated"):
        pr_from_predictions(np.zeros(2), np.ones(2, bool), num_evaluated=1)
