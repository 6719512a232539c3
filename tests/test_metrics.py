"""Recall@K against a hand-computed case and a brute-force numpy reference."""

import numpy as np
import pytest

from eventgem_jax.errors import EventGemError
from eventgem_jax.metrics import recall_at_k, top_k_indices


def test_hand_computed_case():
    # refs x queries = 4 x 4. Query 0: best ref 0 (true) -> hit@1.
    # Query 1: ranking 2, 1(true) -> miss@1, hit@2.  Query 2: no true ref -> dropped.
    # Query 3: refs 1 and 3 tie at the top (0.9); ref 3 is true; lower index (1) wins -> miss@1,
    # hit@2, and the tie crosses the K=1 cut-off.
    sim = np.array([[0.9, 0.1, 0.0, 0.2],
                    [0.1, 0.5, 0.0, 0.9],
                    [0.0, 0.8, 0.0, 0.1],
                    [0.2, 0.0, 0.0, 0.9]], np.float32)
    gt = np.zeros((4, 4), bool)
    gt[0, 0] = gt[1, 1] = gt[3, 3] = True
    r = recall_at_k(sim, gt, ks=(1, 2, 5))
    assert r["num_evaluated"] == 3 and r["num_dropped"] == 1
    assert r["hits"] == {1: 1, 2: 3, 5: 3}
    assert r["recall_at"][1] == pytest.approx(1 / 3)
    assert r["recall_at"][2] == 1.0 and r["recall_at"][5] == 1.0  # K=5 > R clips to 4
    assert r["ties_at_k"] == {1: 1, 2: 0, 5: 0}
    np.testing.assert_array_equal(top_k_indices(sim, 2)[:, 3], [1, 3])


def _brute(sim, gt, k):
    hits, n = 0, 0
    for q in range(sim.shape[1]):
        if not gt[:, q].any():
            continue
        n += 1
        order = sorted(range(sim.shape[0]), key=lambda r: (-sim[r, q], r))
        hits += bool(gt[order[:k], q].any())
    return hits / n


def test_matches_bruteforce_with_many_ties():
    rng = np.random.default_rng(0)
    sim = rng.integers(0, 4, size=(30, 50)).astype(np.float32)  # heavy ties
    gt = rng.random((30, 50)) < 0.08
    r = recall_at_k(sim, gt, ks=(1, 5, 10), chunk=7)
    for k in (1, 5, 10):
        assert r["recall_at"][k] == pytest.approx(_brute(sim, gt, k), abs=0)


def test_bad_input():
    with pytest.raises(EventGemError, match="does not match"):
        recall_at_k(np.zeros((3, 4)), np.zeros((4, 3), bool))
    with pytest.raises(EventGemError, match="no query has a true reference"):
        recall_at_k(np.zeros((3, 4)), np.zeros((3, 4), bool))
    with pytest.raises(EventGemError, match="NaN"):
        recall_at_k(np.full((2, 2), np.nan), np.eye(2, dtype=bool))
    with pytest.raises(EventGemError, match="positive"):
        recall_at_k(np.zeros((2, 2)), np.eye(2, dtype=bool), ks=(0,))
