"""Evaluate's figures (eventgem_jax/plots.py) and what feeds them: the example pairs' keypoint
evidence (pipeline.keypoint_pair), the frames of chosen windows (build.frames_at)."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from eventgem_jax.errors import EventGemError
from eventgem_jax.evaluation import plots as P
from eventgem_jax.events.readers import open_events
from eventgem_jax.events.synthetic import write_uniform_events
from eventgem_jax.frames import representations as R
from eventgem_jax.frames.build import KEYPOINT_SPEC, RepresentationSpec, build_frames, frames_at
from eventgem_jax.metrics import precision_recall
from eventgem_jax.pipeline.runners import RankConfig, eventgem_rank, keypoint_pair
from eventgem_jax.rerank.pairs import KeypointMatches, KeypointSet


def check_png(path, min_hw=(150, 200)):
    """A real, non-blank PNG of at least min_hw pixels."""
    import matplotlib.image as mpimg

    assert path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    img = mpimg.imread(path)
    assert img.shape[0] >= min_hw[0] and img.shape[1] >= min_hw[1], img.shape
    assert img[..., :3].std() > 0.01  # something is drawn
    return img


# --------------------------------------------------------------------------- frames_at


@pytest.fixture(scope="module")
def events_file(tmp_path_factory):
    d = tmp_path_factory.mktemp("ev")
    write_uniform_events(d / "e.npz", 30_000, duration_us=600_000, sensor_hw=(90, 128), seed=3)
    return d / "e.npz"


SUPEREVENT_HISTORY = RepresentationSpec(kind="mcts", mcts=R.MCTS_PRESETS["superevent"], history=True)


@pytest.mark.parametrize("spec", [KEYPOINT_SPEC, SUPEREVENT_HISTORY], ids=["eventgem-mcts", "superevent-history"])
def test_frames_at_equals_iter_frames(events_file, spec):
    kw = dict(window_us=50_000, offset_us=20_000)
    full = build_frames(open_events(events_file), spec, batch_size=4, **kw)
    assert len(full.frames) == 11  # (600 - 20) ms // 50 ms, the partial last window dropped
    idx = [7, 0, 3, 7, 10]  # out of order, a repeat, the last window; batches straddled
    got = frames_at(open_events(events_file), spec, idx, batch_size=3, **kw)  # the batch size does not matter
    np.testing.assert_array_equal(got.frames, full.frames[idx])  # bit-exact: the same windows, same code
    np.testing.assert_array_equal(got.t_start_us, full.t_start_us[idx])
    np.testing.assert_array_equal(got.t_end_us, full.t_end_us[idx])


def test_frames_at_bad_indices(events_file):
    src = open_events(events_file)
    with pytest.raises(EventGemError, match="gives 11 windows"):
        frames_at(src, KEYPOINT_SPEC, [2, 11], window_us=50_000, offset_us=20_000)
    with pytest.raises(EventGemError, match="non-negative"):
        frames_at(src, KEYPOINT_SPEC, [-1], window_us=50_000)
    with pytest.raises(EventGemError, match="max_windows"):
        frames_at(src, KEYPOINT_SPEC, [5], window_us=50_000, max_windows=5)
    assert frames_at(src, KEYPOINT_SPEC, [], window_us=50_000).frames.shape == (0, 80, 120, 2 * len(KEYPOINT_SPEC.mcts.taus_ms))


# --------------------------------------------------------------------------- keypoint evidence


def _keypoint_db(seed=0, n_ref=9, n_q=6, n=48, d=16):
    """References and queries where query q sees reference q through a homography plus noise,
    with half the correspondences wrong (so RANSAC's result depends on its key)."""
    rng = np.random.default_rng(seed)
    kr = rng.uniform(0, 300, (n_ref, n, 2)).astype(np.float32)
    dr = rng.normal(size=(n_ref, n, d)).astype(np.float32)
    kq = rng.uniform(0, 300, (n_q, n, 2)).astype(np.float32)
    dq = rng.normal(size=(n_q, n, d)).astype(np.float32)
    h = np.array([[1.05, 0.03, 4.0], [-0.02, 0.97, -6.0], [1e-4, 0.0, 1.0]])
    for q in range(n_q):
        src = np.c_[kr[q], np.ones(n)] @ np.linalg.inv(h).T
        kq[q] = (src[:, :2] / src[:, 2:]).astype(np.float32) + rng.normal(0, 2.5, (n, 2)).astype(np.float32)
        wrong = rng.random(n) < 0.5
        kq[q, wrong] = rng.uniform(0, 300, (wrong.sum(), 2))
        dq[q] = dr[q] + rng.normal(0, 0.3, (n, d)).astype(np.float32)
    valid_r = np.ones((n_ref, n), bool)
    valid_r[:, -5:] = False
    return (KeypointSet(kr, dr, valid_r), KeypointSet(kq, dq, np.ones((n_q, n), bool)),
            rng.uniform(-1, 1, (n_ref, n_q)).astype(np.float32))


@pytest.mark.slow
def test_keypoint_pair_count_equals_the_score():
    kr, kq, sim = _keypoint_db()
    cfg = RankConfig(top_k=4, hypotheses=24, query_batch=3, seed=5)  # 2 query batches: keys differ per batch
    fused = eventgem_rank(sim, kr, kq, config=cfg)["keypoints"]
    # The inliers the re-rank fused: shortlist entries moved from sim to sim + alpha * inliers.
    scored = np.rint((fused - sim) / cfg.alpha).astype(int)
    shortlist = np.argsort(-sim, axis=0, kind="stable")[:cfg.top_k]
    counts, counts_other_seed = [], []
    for q in range(sim.shape[1]):
        for r in range(sim.shape[0]):
            m = keypoint_pair(sim, kr, kq, q, r, config=cfg)
            if r not in shortlist[:, q]:
                assert m is None and scored[r, q] == 0
                continue
            assert int(m.count) == scored[r, q], (q, r)
            assert int(m.inliers.sum()) == int(m.count) and not (m.inliers & ~m.good).any()
            counts.append(int(m.count))
            counts_other_seed.append(int(keypoint_pair(sim, kr, kq, q, r, config=dataclasses.replace(cfg, seed=6)).count))
    assert max(counts) >= 10  # the planted pairs are found
    # The key matters here, so the equality above pins the key derivation, not just the data.
    assert counts != counts_other_seed
    with pytest.raises(EventGemError, match="outside"):
        keypoint_pair(sim, kr, kq, 6, 0, config=cfg)


# --------------------------------------------------------------------------- figures


def _doc(hz_missing=("sad",), latency=("eventgem",)):
    queries, summary = {}, {}
    for qi, q in enumerate(("q1", "q2")):
        methods = {}
        for i, name in enumerate(("sad", "global", "eventgem")):
            curve = {str(k): min(1.0, 0.2 + 0.1 * i + 0.01 * k + 0.2 * qi) for k in (1, 2, 5, 10, 20, 50)}
            methods[name] = {"recall_at": {k: curve[k] for k in ("1", "5", "10")}, "recall_curve": curve}
        queries[q] = {"methods": methods}
    for i, name in enumerate(("sad", "global", "eventgem")):
        r1 = [queries[q]["methods"][name]["recall_at"]["1"] for q in queries]
        summary[name] = {"recall_at_mean": {"1": float(np.mean(r1))},
                         "hz_batched_mean": None if name in hz_missing else 10.0 ** (2 - i),
                         "hz_latency": 5.0 if name in latency and name not in hz_missing else None}
    return {"queries": queries, "summary": summary}


def test_runtime_points_mean_recall_and_latency_first():
    placed, missing = P.runtime_points(_doc())
    assert missing == ["sad"]
    # global: batched Hz (no latency), eventgem: latency Hz; R@1 the mean over the two queries.
    assert placed == [("global", 10.0, pytest.approx(0.41), False), ("eventgem", 5.0, pytest.approx(0.51), True)]


def test_runtime_points_summary_metric():
    doc = _doc()
    for i, name in enumerate(doc["summary"]):
        doc["summary"][name]["auc_pr_mean"] = 0.1 * (i + 1)
    doc["config"] = {"summary_metric": "auc_pr"}
    placed, _ = P.runtime_points(doc)
    assert [(p[0], p[2]) for p in placed] == [("global", pytest.approx(0.2)), ("eventgem", pytest.approx(0.3))]


@pytest.mark.slow
def test_pr_curves_figure(tmp_path):

    rng = np.random.default_rng(0)
    curves = {}
    for q in ("q1", "q2"):
        gt = rng.random((20, 50)) < 0.2
        curves[q] = {m: precision_recall(rng.random((20, 50)) + 2.0 * gt * (i + 1), gt) for i, m in
                     enumerate(("sad", "global"))}
    P.plot_pr_curves(tmp_path / "pr.png", curves)
    img = check_png(tmp_path / "pr.png", min_hw=(300, 700))  # two panels side by side
    one = {"q1": curves["q1"]}
    P.plot_pr_curves(tmp_path / "one.png", one)
    assert check_png(tmp_path / "one.png").shape[1] < img.shape[1]


@pytest.mark.slow
def test_runtime_vs_recall_skips_methods_without_hz(tmp_path):
    assert P.plot_runtime_vs_recall(tmp_path / "a.png", _doc()) == ["sad"]
    assert P.plot_runtime_vs_recall(tmp_path / "b.png", _doc(hz_missing=())) == []
    assert P.plot_runtime_vs_recall(tmp_path / "c.png", _doc(hz_missing=("sad", "global", "eventgem"))) == [
        "sad", "global", "eventgem"]
    a, b = check_png(tmp_path / "a.png"), check_png(tmp_path / "b.png")
    assert a.shape == b.shape and not np.array_equal(a, b)  # the note and one point fewer
    check_png(tmp_path / "c.png")
    P.plot_recall_curves(tmp_path / "r.png", _doc())
    check_png(tmp_path / "r.png")


def test_example_queries_rule():
    gt = np.zeros((5, 8), bool)
    gt[np.arange(5), np.arange(5)] = True  # queries 5-7 have no match: not evaluated
    sim = np.zeros((5, 8), np.float32)
    sim[[0, 1, 2, 3, 4, 4, 0, 1], np.arange(8)] = 1.0  # queries 0-3 correct, 4 correct, 5-7 ignored
    sim[2, 1] = 2.0  # query 1 wrong
    sim[0, 3] = 3.0  # query 3 wrong
    assert P.example_queries(sim, gt) == [(0, 0, True), (1, 2, False), (2, 2, True), (3, 0, False)]
    assert P.example_queries(sim, gt, per_kind=1) == [(0, 0, True), (1, 2, False)]
    with pytest.raises(EventGemError, match="same"):
        P.example_queries(sim, gt[:, :3])


def test_match_and_depth_figures(tmp_path):
    rng = np.random.default_rng(0)
    img = rng.random((80, 120)).astype(np.float32)
    kp = rng.uniform(0, [120, 80], (30, 2)).astype(np.float32) + np.array([4, 10], np.float32)  # inside the image
    good = np.arange(30) < 20
    m = KeypointMatches(nn=np.arange(30), good=good, inliers=good & (np.arange(30) < 12), count=np.int32(12),
                        homography=np.eye(3))
    ex = dict(query=3, ref=5, correct=True, image_q=img, image_r=img[::-1], offset=(10, 4), kp_q=kp, kp_r=kp,
              valid_q=np.ones(30, bool), valid_r=np.ones(30, bool), matches=m)
    P.plot_keypoint_matches(tmp_path / "m.png", [ex, dict(ex, correct=False, matches=None)], "eventgem")
    check_png(tmp_path / "m.png", min_hw=(500, 600))
    depth = rng.uniform(1, 30, (60, 90)).astype(np.float32)
    depth[:10] = 0.0  # invalid rows
    dex = dict(query=3, ref=5, correct=False, depth_q=depth, depth_r=depth[::-1], thumb_q=depth[:28, :28],
               thumb_r=depth[:28, :28], ssim=0.41, err=0.59)
    P.plot_depth_examples(tmp_path / "d.png", [dex], "eventgem-d")
    check_png(tmp_path / "d.png", min_hw=(250, 800))
    with pytest.raises(EventGemError, match="at least one"):
        P.plot_keypoint_matches(tmp_path / "x.png", [], "eventgem")
