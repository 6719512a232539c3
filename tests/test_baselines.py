"""SAD and sparse-event-vpr baselines against numpy / OpenCV references, and the real LENS pair."""

import pathlib

import cv2
import numpy as np
import pytest
from conftest import shared_path

from eventgem_jax.errors import EventGemError
from eventgem_jax.evaluation.baselines import saliency_probabilities, select_sparse_pixels
from eventgem_jax.evaluation.context import EvalContext, RunContext, TraverseData
from eventgem_jax.evaluation.datasets import Traverse
from eventgem_jax.evaluation.methods import METHODS, make_config
from eventgem_jax.frames.resize import area_weights
from eventgem_jax.metrics import recall_at_k


@pytest.mark.parametrize("hw,out", [((80, 80), (32, 32)), ((260, 346), (30, 40)), ((7, 9), (7, 9))])
def test_area_downsampling_equals_opencv_inter_area(hw, out):
    img = np.random.default_rng(1).random(hw).astype(np.float32) * 10
    ours = area_weights(hw[0], out[0]) @ img @ area_weights(hw[1], out[1]).T
    ref = cv2.resize(img, (out[1], out[0]), interpolation=cv2.INTER_AREA)
    np.testing.assert_allclose(ours, ref, atol=2e-4)


def _numpy_sad(ref, qry, size):
    def feat(f):
        out = []
        for im in f.astype(np.float32):
            s = cv2.resize(im, (size[1], size[0]), interpolation=cv2.INTER_AREA).astype(np.float64).ravel()
            out.append((s - s.mean()) / (s.std() + 1e-8))
        return np.asarray(out)
    a, b = feat(ref), feat(qry)
    return -np.abs(a[:, None, :] - b[None, :, :]).mean(-1)


def _run(method, ref, qry, *, batch_size=64, **options):
    """``method``'s production compute (the registry's) on two frames traverses of count frames."""
    sides = [TraverseData(traverse=Traverse(dataset="frames", name=n, frames=np.asarray(f, np.float32)),
                          window_us=50_000, max_windows=None, hot_pixels=None, batch_size=batch_size)
             for n, f in (("r", ref), ("q", qry))]
    cfg = make_config(dataset="frames", reference="r", query="q", method=(method,), out="unused", **options)
    return METHODS[method].compute(EvalContext(*sides, config=cfg, run=RunContext(), method=method))


def test_sad_matches_numpy_and_is_batch_independent():
    rng = np.random.default_rng(2)
    ref = rng.poisson(2.0, (9, 40, 48)).astype(np.float32)
    qry = rng.poisson(2.0, (7, 40, 48)).astype(np.float32)
    want = _numpy_sad(ref, qry, (10, 12))
    got = _run("sad", ref, qry, sad_size="12x10").similarity
    np.testing.assert_allclose(got, want, atol=1e-4)
    small = _run("sad", ref, qry, batch_size=2, sad_size="12x10").similarity  # count frames two at a time
    np.testing.assert_allclose(small, got, atol=1e-6)


def test_sparse_event_vpr_matches_numpy():
    rng = np.random.default_rng(3)
    ref = rng.poisson(3.0, (12, 60, 80)).astype(np.float32)
    ref[:, 5, 5] = 50  # a hot pixel: above mean + 2 std -> weight 0.01, and clipped at 10
    qry = rng.poisson(3.0, (8, 60, 80)).astype(np.float32)
    res = _run("sparse-event-vpr", ref, qry, sparse_pixels=20, sparse_seq_len=1, seed=4)
    sim, pix = res.similarity, np.asarray(res.info["pixels_yx"])
    assert pix.shape == (20, 2) and len({tuple(p) for p in pix}) == 20
    d = np.hypot(*(pix[:, None, :] - pix[None, :, :]).transpose(2, 0, 1))
    assert (d[~np.eye(20, dtype=bool)] > 7).all()
    rc, qc = np.minimum(ref, 10), np.minimum(qry, 10)
    rv, qv = rc[:, pix[:, 0], pix[:, 1]], qc[:, pix[:, 0], pix[:, 1]]
    want = -np.abs(rv[:, None, :] - qv[None, :, :]).sum(-1)
    np.testing.assert_allclose(sim, want, atol=1e-4)
    p = saliency_probabilities(rc)
    m = rc.mean(0).astype(np.float64)
    adj = np.where(m > m.mean() + 2 * m.std(), 0.01, m)
    np.testing.assert_allclose(p, adj / adj.sum(), rtol=1e-6)  # float32 frames, float64 sums
    assert adj[5, 5] == 0.01
    # Same seed -> same pixels (deterministic).
    again = _run("sparse-event-vpr", ref, qry, sparse_pixels=20, sparse_seq_len=1, seed=4)
    np.testing.assert_array_equal(np.asarray(again.info["pixels_yx"]), pix)


def test_bad_input():
    with pytest.raises(EventGemError, match="no windows"):
        _run("sad", np.zeros((0, 8, 8)), np.zeros((2, 8, 8)), sad_size="4x4")
    with pytest.raises(EventGemError, match="larger than the frames"):
        _run("sad", np.zeros((2, 8, 8)), np.zeros((2, 8, 8)), sad_size="16x16")
    with pytest.raises(EventGemError, match="NaN"):
        _run("sad", np.full((2, 8, 8), np.nan), np.zeros((2, 8, 8)), sad_size="4x4")
    with pytest.raises(EventGemError, match="no events"):
        _run("sparse-event-vpr", np.zeros((3, 20, 20)), np.zeros((3, 20, 20)), sparse_seq_len=1)
    with pytest.raises(EventGemError, match="could not place"):
        select_sparse_pixels(None, shape=(10, 10), num_pixels=50, radius=7)
    with pytest.raises(EventGemError, match="query frames"):
        _run("sparse-event-vpr", np.ones((3, 20, 20)), np.ones((3, 21, 20)), sparse_seq_len=1)


def _read_pngs(folder):
    files = sorted(pathlib.Path(folder).glob("*.png"))
    return np.stack([cv2.imread(str(f), cv2.IMREAD_UNCHANGED) for f in files]).astype(np.float32)


def test_lens_speck_sad_recall_matches_independent_numpy():
    root = shared_path("data", "lens_speck_example")
    ref = _read_pngs(root / "example-reference")
    qry = _read_pngs(root / "example-query")
    gt = np.load(root / "GT.npy")
    assert ref.shape == qry.shape == (100, 80, 80) and gt.shape == (100, 100)
    from eventgem_jax.evaluation.datasets import load_frames_traverse_pair
    pair = load_frames_traverse_pair(root, reference="example-reference", query="example-query")
    sim = _run("sad", pair.reference.frames, pair.query.frames, sad_size="32x32").similarity
    got = recall_at_k(sim, pair.gt)
    # Independent: OpenCV area resize + numpy standardisation + numpy L1 + a python stable ranking.
    want_sim = _numpy_sad(ref, qry, (32, 32))
    np.testing.assert_allclose(sim, want_sim, atol=1e-4)
    for k in (1, 5, 10):
        hits = n = 0
        for q in range(100):
            if not gt[:, q].any():
                continue
            n += 1
            order = np.argsort(-want_sim[:, q], kind="stable")[:k]
            hits += bool(gt[order, q].any())
        assert got["recall_at"][k] == pytest.approx(hits / n, abs=0), k
    assert got["ties_at_k"] == {1: 0, 5: 0, 10: 0}
    # The figure both computations give (32x32, identity GT), pinned so a change is noticed.
    assert [got["recall_at"][k] for k in (1, 5, 10)] == pytest.approx([0.09, 0.62, 0.70], abs=1e-12)
