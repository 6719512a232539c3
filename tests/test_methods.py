"""The method registry's derived rows (``NAME+rerank``) and the paper's method definitions.

References: the +rerank row against ``eventgem`` (the same re-rank applied to ``global``) and
against the inlier count a traverse matched with itself must give (every valid keypoint
matches itself, the homography is the identity, so inliers = valid keypoints).
"""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest
from conftest import shared_path

from eventgem_jax.cli import main
from eventgem_jax.errors import EventGemError
from eventgem_jax.evaluation.context import MethodResult
from eventgem_jax.evaluation.latency_path import ranked
from eventgem_jax.evaluation.methods import METHODS, RERANK_SUFFIX, Method, register, unregister
from eventgem_jax.evaluation.methods.options import Options, option
from eventgem_jax.events.readers import open_events
from eventgem_jax.metrics import recall_at_k
from eventgem_jax.models.registry import write_random_weights
from eventgem_jax.pipeline.runners import Timed, keypoint_sets


@pytest.fixture(scope="module")
def weights(tmp_path_factory):
    root = tmp_path_factory.mktemp("weights")
    write_random_weights(root, small=True, models=("ecdpt", "superevent"))
    return root


# EventGeM's re-rank settings (--top-k 3, --rerank-alpha 0.05, USAC_FAST, 1000 samples) for the
# derived +rerank rows, whose own defaults are the authors' baseline script's.
SAME_AS_EVENTGEM = ("--baseline-rerank-top-k", "3", "--baseline-rerank-alpha", "0.05", "--baseline-rerank-ransac",
                    "usac-fast", "--baseline-rerank-hypotheses", "1000")


def _generic(uniform_traverse, weights, *methods, extra=()):
    args = ["evaluate", "--dataset", "generic", "--reference", str(uniform_traverse / "a.npz"), "--query",
            str(uniform_traverse / "a.npz"), "--reference-pose", str(uniform_traverse / "a.csv"), "--query-pose",
            str(uniform_traverse / "a.csv"), "--tolerance-m", "5", "--weights", str(weights), "--quiet",
            "--latency-windows", "0", *extra]
    for m in methods:
        args += ["--method", m]
    return args


def test_registering_a_method_adds_its_rerank_row():
    assert METHODS["sad+rerank"].models == ("superevent",) and METHODS["sad+rerank"].base == "sad"
    assert METHODS["sparse-event-vpr+rerank"].models == ("superevent",)
    assert not any(f"{m}{RERANK_SUFFIX}" in METHODS for m in ("global", "eventgem", "eventgem-d", "superevent"))
    toy = Method(name="toy-test", label="toy", help="test only", compute=lambda ctx: None, models=("ecdpt",))
    register(toy)
    try:
        assert METHODS["toy-test+rerank"].models == ("ecdpt", "superevent")
        assert METHODS["toy-test+rerank"].label == "toy + Re-rank"
        register(dataclasses.replace(toy, rerank=False))  # replacing it drops the row
        assert "toy-test+rerank" not in METHODS
    finally:
        unregister("toy-test")
    assert "toy-test" not in METHODS
    with pytest.raises(EventGemError, match="may not end in"):
        register(dataclasses.replace(toy, name="x+rerank"))


def test_rerank_row_needs_events(tmp_path, capsys):
    # The weights folder holds the model the row needs (an empty folder passes weights_dirs), so
    # the only refusal left is the needs-events check: remove it and this test fails.
    root = shared_path("data", "lens_speck_example")
    (tmp_path / "w" / "superevent").mkdir(parents=True)
    rc = main(["evaluate", "--dataset", "frames", "--data-root", str(root), "--reference", "example-reference",
               "--query", "example-query", "--method", "sad+rerank", "--weights", str(tmp_path / "w"), "--out",
               str(tmp_path / "o"), "--quiet", "--no-cache"])
    err = capsys.readouterr().err
    assert rc == 2 and "--method sad+rerank needs event traverses" in err and not (tmp_path / "o").exists()


@pytest.mark.slow
def test_rerank_rows_are_eventgems_rerank(tmp_path, weights, uniform_traverse):
    # A copy of `global` gets a +rerank row: with EventGeM's settings given to the +rerank rows
    # (--baseline-rerank-*), it must be `eventgem`, bit for bit.
    register(dataclasses.replace(METHODS["global"], name="global-copy-test", rerank=True))
    try:
        out = tmp_path / "o"
        assert main(_generic(uniform_traverse, weights, "sad", "sad+rerank", "eventgem", "global-copy-test+rerank", "superevent",
                             extra=("--top-k", "3", *SAME_AS_EVENTGEM, "--latency-windows", "2", "--out", str(out)))) == 0
    finally:
        unregister("global-copy-test")
    doc = json.loads((out / "results.json").read_text())
    np.testing.assert_array_equal(np.load(out / "a" / "similarity_global-copy-test+rerank.npy"),
                                  np.load(out / "a" / "similarity_eventgem.npy"))
    sad = np.load(out / "a" / "similarity_sad.npy")
    np.testing.assert_array_equal(np.load(out / "a" / "similarity_sad+rerank_before_rerank.npy"), sad)
    diff = np.load(out / "a" / "similarity_sad+rerank.npy").astype(np.float64) - sad
    top = np.argsort(-sad, axis=0, kind="stable")[:3]
    inside = np.zeros(sad.shape, bool)
    inside[top, np.arange(sad.shape[1])] = True
    assert not diff[~inside].any()  # outside each query's top-3 nothing moves
    # Inside: + alpha * inliers. A window matched with itself: every valid keypoint is its own
    # nearest neighbour at distance 0 (ratio test passes) and the identity homography fits all.
    kps, _ = keypoint_sets(lambda: open_events(uniform_traverse / "a.npz"), str(weights / "superevent"), height=260,
                           width=346, window_kw={"window_us": 50_000}, timer=Timed())
    n_valid = kps.valid.sum(1)
    assert (n_valid > 4).all()
    for q in range(sad.shape[1]):
        assert inside[q, q]  # identical windows: SAD's best reference is the query itself
        assert diff[q, q] == pytest.approx(0.05 * n_valid[q], abs=1e-4)
    # superevent (SuperEvent alone): -(mean L2 of OpenCV's cross-checked matches), every pair.
    import cv2

    bf = cv2.BFMatcher(cv2.NORM_L2, crossCheck=True)
    se = np.load(out / "a" / "similarity_superevent.npy")
    for r in range(se.shape[0]):
        for q in range(se.shape[1]):
            dq, dr = kps.descriptors[q][kps.valid[q]], kps.descriptors[r][kps.valid[r]]
            want = np.mean([m.distance for m in bf.match(dq.astype(np.float32), dr.astype(np.float32))])
            assert -se[r, q] == pytest.approx(want, abs=1e-5)
    rec = doc["queries"]["a"]["methods"]["sad+rerank"]
    assert rec["info"]["base"] == "sad" and rec["hz_batched"] > 0
    # batch-1 latency paths: each ranks its 2 sampled windows as the evaluated similarity does
    for m in ("sad", "sad+rerank", "superevent"):
        lat = doc["latency"][m]
        assert lat["windows"] == 2 and lat["hz"] > 0 and lat["top1_as_offline"] == "2 of 2", (m, lat)
    # global's batch-1 path is the deploy chain, which ranks without a similarity column to re-rank
    lat = doc["latency"]["global-copy-test+rerank"]
    assert lat["hz"] is None and "ranks without a similarity column" in lat["reason"]
    assert set(rec["stages"]) >= {"representations", "features", "matching", "keypoints", "rerank"}
    assert rec["stages"]["features"]["total_s"] == doc["queries"]["a"]["methods"]["sad"]["stages"]["features"]["total_s"]
    # --baseline-rerank-alpha scales the bonus (features from the cache).
    assert main(_generic(uniform_traverse, weights, "sad+rerank", extra=(*SAME_AS_EVENTGEM, "--baseline-rerank-alpha",
                                                                         "0.5", "--out", str(tmp_path / "a")))) == 0
    d2 = np.load(tmp_path / "a" / "a" / "similarity_sad+rerank.npy").astype(np.float64) - sad
    np.testing.assert_allclose(np.diag(d2), 0.5 * n_valid, atol=1e-3)


@pytest.mark.slow
def test_rerank_rows_take_the_baseline_protocol_in_the_same_run(tmp_path, weights, uniform_traverse):
    # One run, each row its own protocol: sad+rerank and sparse-event-vpr+rerank with the authors'
    # baseline script's defaults (top-k 100, weight 0.5, plain RANSAC, 2000 samples, ground truth
    # resized, not dilated), eventgem with its own (--top-k 2, 0.05, USAC_FAST). Reference for the
    # bonus: a window matched with itself has every valid keypoint as an inlier (identity).
    from skimage.transform import resize

    out = tmp_path / "o"
    assert main(_generic(uniform_traverse, weights, "sad", "sad+rerank", "sparse-event-vpr", "sparse-event-vpr+rerank",
                         "eventgem", extra=("--top-k", "2", "--sparse-seq-len", "2", "--sparse-pixels", "20",
                                            "--out", str(out)))) == 0
    doc = json.loads((out / "results.json").read_text())["queries"]["a"]["methods"]
    want = {"top_k": 100, "alpha": 0.5, "ransac": "ransac", "hypotheses": 2000, "gt": "resized", "match_filter": "ratio"}
    for m in ("sad+rerank", "sparse-event-vpr+rerank"):
        assert doc[m]["settings"]["baseline_rerank"] == want, m
        assert "rerank" not in doc[m]["settings"], m
        assert doc[m]["info"]["top_k"] == 100 and doc[m]["info"]["alpha"] == 0.5, m
        assert doc[m]["info"]["match_filter"] == "ratio", m
    assert doc["eventgem"]["settings"]["rerank"]["top_k"] == 2 and doc["eventgem"]["info"]["top_k"] == 2
    assert doc["eventgem"]["settings"]["rerank"]["ransac"] == "usac-fast" and doc["eventgem"]["info"]["alpha"] == 0.05
    kps, _ = keypoint_sets(lambda: open_events(uniform_traverse / "a.npz"), str(weights / "superevent"), height=260,
                           width=346, window_kw={"window_us": 50_000}, timer=Timed())
    n_valid = kps.valid.sum(1)
    sad = np.load(out / "a" / "similarity_sad.npy")
    diff = np.load(out / "a" / "similarity_sad+rerank.npy").astype(np.float64) - sad
    np.testing.assert_allclose(np.diag(diff), 0.5 * n_valid, atol=1e-3)  # shortlist 100 >= 5: every pair
    # sparse-event-vpr scores on the row-dilated metric-step ground truth, its +rerank row on the
    # ground truth resized (skimage, nearest) to the sequence matrix, not dilated.
    gt = np.load(out / "a" / "gt.npy")
    r, q = gt.shape
    scored = np.zeros(gt.shape, bool)
    scored[:r - 1, :q - 1] = resize(gt.astype(float), (r - 1, q - 1), order=0, preserve_range=True,
                                    anti_aliasing=False) > 0.5
    sim = np.load(out / "a" / "similarity_sparse-event-vpr+rerank.npy")
    expect = recall_at_k(sim, scored)["recall_at"]
    got = doc["sparse-event-vpr+rerank"]["recall_at"]
    assert {int(k): v for k, v in got.items()} == {k: expect[k] for k in expect}
    assert doc["sparse-event-vpr+rerank"]["ground_truth"]["scored_shape"] == [r - 1, q - 1]


def _lens_traverse(d, n_windows=5):
    """An event traverse LENS spikes on: per 50 ms window, 250 events at each of 1,920 pixels (30 %)
    drawn anew in the central 80 x 80 region (LENS's frame; its 8-bit counts wrap at 256), over
    12,000 uniform background events. LENS needs such bright inputs to spike at all."""
    rng = np.random.default_rng(3)
    xs, ys, ts = [], [], []
    for w in range(n_windows):
        x = rng.integers(0, 346, 12_000)
        y = rng.integers(0, 260, 12_000)
        pix = rng.choice(80 * 80, 1920, replace=False)
        x = np.concatenate([x, np.repeat(133 + pix % 80, 250)])
        y = np.concatenate([y, np.repeat(90 + pix // 80, 250)])
        xs.append(x), ys.append(y), ts.append(w * 50_000 + rng.integers(0, 50_000, len(x)))
    t = np.concatenate(ts)
    order = np.argsort(t, kind="stable")
    np.savez(d / "l.npz", x=np.concatenate(xs)[order].astype(np.uint16), y=np.concatenate(ys)[order].astype(np.uint16),
             t=t[order].astype(np.int64), p=rng.integers(0, 2, len(t)).astype(np.uint8), sensor_hw=np.array([260, 346]))
    (d / "l.csv").write_text(f"t,x,y\n0,0,0\n{n_windows * 0.05},{n_windows * 20},0\n")  # 20 m a window


@pytest.mark.slow
def test_lens_rerank_row_end_to_end(tmp_path, weights):
    # lens+rerank on an event traverse: LENS trained on the reference, its spike counts re-ranked.
    # Reference for the bonus: sad+rerank in the same run (its bonus is checked against the
    # inlier count above); a shortlist of every reference makes the bonus of every pair visible,
    # and it depends on the pair only, not on the base method.
    _lens_traverse(tmp_path)
    out = tmp_path / "o"
    args = ["evaluate", "--dataset", "generic", "--reference", str(tmp_path / "l.npz"), "--query",
            str(tmp_path / "l.npz"), "--reference-pose", str(tmp_path / "l.csv"), "--query-pose",
            str(tmp_path / "l.csv"), "--tolerance-m", "5", "--weights", str(weights), "--quiet", "--latency-windows",
            "4", "--baseline-rerank-top-k", "5", "--baseline-rerank-alpha", "0.05", "--lens-epochs", "2",
            "--out", str(out)]
    for m in ("lens", "lens+rerank", "sad", "sad+rerank"):
        args += ["--method", m]
    assert main(args) == 0
    full = json.loads((out / "results.json").read_text())
    doc = full["queries"]["l"]["methods"]
    # The batch-1 paths on all 4 windows, in order: LENS's membranes then carry from window to
    # window from zeros exactly as the evaluation's query pass, so every window ranks as offline.
    for m in ("lens", "lens+rerank", "sad+rerank"):
        lat = full["latency"][m]
        assert lat["windows"] == 4 and lat["hz"] > 0 and lat["top1_as_offline"] == "4 of 4", (m, lat)
    lens = np.load(out / "l" / "similarity_lens.npy")
    assert lens.shape == (4, 4) and lens.max() > 0  # the last, partial window is dropped; LENS spiked
    np.testing.assert_array_equal(np.load(out / "l" / "similarity_lens+rerank_before_rerank.npy"), lens)
    bonus_lens = np.load(out / "l" / "similarity_lens+rerank.npy").astype(np.float64) - lens
    sad = np.load(out / "l" / "similarity_sad.npy")
    bonus_sad = np.load(out / "l" / "similarity_sad+rerank.npy").astype(np.float64) - sad
    assert (np.diag(bonus_sad) > 0.2).all()  # every window matches itself by more than 4 inliers
    # float32 sums: the rounding of base + bonus at the base's magnitude (spike counts up to max)
    np.testing.assert_allclose(bonus_lens, bonus_sad, rtol=0, atol=4 * np.finfo(np.float32).eps * lens.max())
    rec = doc["lens+rerank"]
    assert rec["info"]["base"] == "lens" and rec["info"]["top_k"] == 5
    assert set(rec["stages"]) >= {"training", "features", "keypoints", "rerank"}
    # scored on the window ground truth (gt.npy), not on LENS's sequence-matched, dilated one
    gt = np.load(out / "l" / "gt.npy")
    want = recall_at_k(np.load(out / "l" / "similarity_lens+rerank.npy"), gt)["recall_at"]
    assert {int(k): v for k, v in rec["recall_at"].items()} == {k: want[k] for k in want}


def test_method_results_are_shared_within_a_run(tmp_path):
    root = shared_path("data", "lens_speck_example")
    calls = []

    def counted(ctx):
        calls.append(1)
        n = sum(len(b) for b in ctx.reference.count_batches())
        m = sum(len(b) for b in ctx.query.count_batches())
        return MethodResult(np.eye(n, m, dtype=np.float32), {"matching": 0.01})

    register(Method(name="counted-test", label="counted", help="test only", compute=counted, inputs="any"))
    register(dataclasses.replace(METHODS["counted-test"], name="counted-copy-test"))
    try:
        assert main(["evaluate", "--dataset", "frames", "--data-root", str(root), "--reference", "example-reference",
                     "--query", "example-query", "--method", "counted-test", "--method", "counted-copy-test",
                     "--out", str(tmp_path / "o"), "--quiet"]) == 0
    finally:
        unregister("counted-test")
        unregister("counted-copy-test")
    assert len(calls) == 1
    doc = json.loads((tmp_path / "o" / "results.json").read_text())
    assert doc["queries"]["example-query"]["methods"]["counted-copy-test"]["recall_at"]["1"] == 1.0


# --------------------------------------------------------------------------- Sparse-Event-VPR as Event-LAB runs it


def _eventlab_sparse_recall(ref, qry, pix, seq_len, gt, rows, ks=(1, 5, 10)):
    """Event-LAB's sparse-event-vpr on given pixels, restated in numpy/torch/skimage: clipped counts at
    the pixels, cityblock (torch.cdist p=1), torch conv2d with eye(L) / L, run_metrics' GT (skimage
    resize order 0, > 0.5, create_GTtol by loops) and VPR_Tutorial's recallAtK on max - dist."""
    torch = pytest.importorskip("torch")
    from skimage.transform import resize

    a = np.minimum(ref, 10)[:, pix[:, 0], pix[:, 1]].astype(np.float32)
    b = np.minimum(qry, 10)[:, pix[:, 0], pix[:, 1]].astype(np.float32)
    d = torch.cdist(torch.from_numpy(a)[None], torch.from_numpy(b)[None], 1)[0]
    seq = (torch.nn.functional.conv2d(d[None, None], torch.eye(seq_len)[None, None]).squeeze() / seq_len).numpy()
    g = gt
    if g.shape != seq.shape:
        g = (resize(g.astype(float), seq.shape, order=0, preserve_range=True, anti_aliasing=False) > 0.5).astype(int)
    tol = np.zeros_like(g)
    for col in range(g.shape[1]):
        for row in np.where(g[:, col] == 1)[0]:
            tol[max(row - rows, 0):min(row + rows + 1, g.shape[0]), col] = 1
    s = seq.max() - seq
    keep = tol.sum(0) > 0
    s, t = s[:, keep], tol[:, keep].astype(bool)
    out = {}
    for k in ks:
        top = s.argsort(0)[-k:, :]
        out[k] = float(np.sum(t[top, np.arange(t.shape[1])].sum(0) > 0) / t.shape[1])
    return out, seq


@pytest.mark.torch
@pytest.mark.slow
@pytest.mark.parametrize("seq_len,rows", [(10, 0), (5, 2)])
def test_sparse_event_vpr_is_event_labs(tmp_path, seq_len, rows):
    """On the 80x80 Speck frames (150 pixels cannot sit 7 px apart there: the radius shrinks)."""
    import cv2

    root = shared_path("data", "lens_speck_example")
    out = tmp_path / "o"
    assert main(["evaluate", "--dataset", "frames", "--data-root", str(root), "--reference", "example-reference",
                 "--query", "example-query", "--method", "sparse-event-vpr", "--sparse-seq-len", str(seq_len),
                 "--sparse-gt-rows", str(rows), "--out", str(out), "--quiet"]) == 0
    doc = json.loads((out / "results.json").read_text())
    rec = doc["queries"]["example-query"]["methods"]["sparse-event-vpr"]
    info = rec["info"]
    pix = np.asarray(info["pixels_yx"])
    assert pix.shape == (150, 2) and 1.0 <= info["radius"] < 7.0 and info["seq_len"] == seq_len
    dd = np.hypot(*(pix[:, None, :] - pix[None, :, :]).transpose(2, 0, 1))
    assert (dd[~np.eye(150, dtype=bool)] > info["radius"]).all()

    def frames(name):
        return np.stack([cv2.imread(str(f), cv2.IMREAD_UNCHANGED) for f in sorted((root / name).glob("*.png"))])

    gt = np.load(root / "GT.npy").astype(int)
    want, seq = _eventlab_sparse_recall(frames("example-reference").astype(np.float32),
                                        frames("example-query").astype(np.float32), pix, seq_len, gt, rows)
    sim = np.load(out / "example-query" / "similarity_sparse-event-vpr.npy")
    n = 100 - seq_len + 1
    np.testing.assert_allclose(-sim[:n, :n], seq, rtol=1e-6, atol=1e-4)
    assert (sim[n:] < sim[:n, :n].min()).all()
    assert rec["ground_truth"]["scored_shape"] == [n, n] and rec["ground_truth"]["dilation_rows"] == rows
    assert rec["num_evaluated"] == n
    for k in (1, 5, 10):
        assert rec["recall_at"][str(k)] == pytest.approx(want[k], abs=1e-9)


def test_eventlab_metric_gt_matches_skimage_and_create_gttol():
    from skimage.transform import resize

    from eventgem_jax.evaluation.baselines import dilate_rows, eventlab_metric_gt
    from eventgem_jax.evaluation.groundtruth import nearest_resize_index

    rng = np.random.default_rng(0)
    for n_in, n_out in ((48, 44), (78, 69), (1000, 333), (641, 632), (37, 74)):
        want = resize(np.arange(n_in, dtype=float)[:, None], (n_out, 1), order=0, preserve_range=True,
                      anti_aliasing=False)[:, 0]
        np.testing.assert_array_equal(nearest_resize_index(n_in, n_out), want.astype(int))
    g = rng.random((50, 40)) < 0.05
    for rows in (0, 1, 3, 70):
        ref = np.zeros(g.shape, bool)
        for c in range(g.shape[1]):
            for r in np.flatnonzero(g[:, c]):
                ref[max(r - rows, 0):r + rows + 1, c] = True
        np.testing.assert_array_equal(dilate_rows(g, rows), ref)
    got = eventlab_metric_gt(g, (41, 31), 2)
    sk = resize(g.astype(float), (41, 31), order=0, preserve_range=True, anti_aliasing=False) > 0.5
    np.testing.assert_array_equal(got, dilate_rows(sk, 2))


# --------------------------------------------------------------------------- a method defined here alone


@dataclasses.dataclass(frozen=True)
class ToyOptions(Options):
    GROUP, PREFIX, TITLE = "toy", "toy-", "toy (tests only)"

    shift: int = option(0, "rows the similarity is rolled by", minimum=0)


def _toy_frames(td):
    return np.concatenate(list(td.count_batches())).reshape(-1, 1, *td.traverse.frames.shape[1:]).astype(np.float64)


def _toy_compute(ctx):
    ref, qry = _toy_frames(ctx.reference)[:, 0], _toy_frames(ctx.query)[:, 0]
    sim = -np.abs(ref[:, None] - qry[None]).mean(axis=(2, 3))
    return MethodResult(np.roll(sim, ctx.options(ToyOptions).shift, axis=0).astype(np.float32), {"matching": 0.01})


def _toy_latency(ctx, res):
    ref = _toy_frames(ctx.reference)[:, 0]
    shift = ctx.options(ToyOptions).shift
    return ranked(lambda frame, cap: np.asarray(frame, np.float64),
                  lambda f: np.roll(-np.abs(ref - f[None]).mean(axis=(1, 2)), shift), reads="frames")


@pytest.mark.slow
def test_a_method_defined_in_one_place_runs_everywhere(tmp_path, capsys):
    # One declaration: the method, its option group (flag, default, check, recorded settings) and
    # its batch-1 path; evaluate and its --help pick everything up from it.
    root = shared_path("data", "lens_speck_example")
    register(Method(name="toy-test", label="Toy", help="test only: -mean |r - q| of the frames, rolled",
                    compute=_toy_compute, options=(ToyOptions,), latency=_toy_latency, inputs="any", rerank=False))
    try:
        with pytest.raises(SystemExit):
            main(["evaluate", "--help"])
        help_text = capsys.readouterr().out
        assert "toy-test" in help_text and "--toy-shift" in help_text and "rows the similarity is rolled by" in help_text
        argv = ["evaluate", "--dataset", "frames", "--data-root", str(root), "--reference", "example-reference",
                "--query", "example-query", "--method", "toy-test", "--quiet", "--no-cache"]
        assert main(argv + ["--toy-shift", "-1", "--out", str(tmp_path / "bad")]) == 2
        assert "--toy-shift must be >= 0, got -1" in capsys.readouterr().err
        assert main(argv + ["--toy-shift", "2", "--latency-windows", "4", "--out", str(tmp_path / "o")]) == 0
    finally:
        unregister("toy-test")
    doc = json.loads((tmp_path / "o" / "results.json").read_text())
    rec = doc["queries"]["example-query"]["methods"]["toy-test"]
    assert rec["settings"] == {"toy": {"shift": 2}}
    # The saved similarity against numpy on the raw frames, and Recall@1 against recall_at_k.
    ref = np.stack([np.asarray(f, np.float64) for f in _frames_of(root, "example-reference")])
    qry = np.stack([np.asarray(f, np.float64) for f in _frames_of(root, "example-query")])
    want = np.roll(-np.abs(ref[:, None] - qry[None]).mean(axis=(2, 3)), 2, axis=0).astype(np.float32)
    got = np.load(tmp_path / "o" / "example-query" / "similarity_toy-test.npy")
    np.testing.assert_allclose(got, want, rtol=1e-6, atol=1e-6)
    gt = np.load(tmp_path / "o" / "example-query" / "gt.npy")
    assert rec["recall_at"]["1"] == pytest.approx(recall_at_k(want, gt)["recall_at"][1], abs=1e-12)
    lat = doc["latency"]["toy-test"]
    assert lat["windows"] == 4 and lat["hz"] > 0 and lat["top1_as_offline"] == "4 of 4"
    assert "toy-test" not in METHODS


def _frames_of(root, name):
    import cv2

    return [cv2.imread(str(p), cv2.IMREAD_UNCHANGED) for p in sorted((root / name).glob("*.png"))]


@pytest.mark.slow
def test_the_readme_example_method_runs(tmp_path):
    # The "Adding a method" block of the README, as a module of its own: it registers, runs through
    # evaluate with its option, and its similarity is the pooled-frame distance computed here.
    import importlib.util
    import re
    from pathlib import Path

    readme = (Path(__file__).resolve().parents[1] / "README.md").read_text()
    section = readme.split("## Adding a method", 1)[1]
    code = re.search(r"```python\n(.*?)```", section, re.S).group(1)
    (tmp_path / "mean_frame_example.py").write_text(code)
    spec = importlib.util.spec_from_file_location("mean_frame_example", tmp_path / "mean_frame_example.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    root = shared_path("data", "lens_speck_example")
    register(module.METHOD)
    try:
        assert main(["evaluate", "--dataset", "frames", "--data-root", str(root), "--reference", "example-reference",
                     "--query", "example-query", "--method", "mean-frame", "--mean-frame-cells", "2", "--quiet",
                     "--no-cache", "--latency-windows", "2", "--out", str(tmp_path / "o")]) == 0
    finally:
        unregister("mean-frame")
    doc = json.loads((tmp_path / "o" / "results.json").read_text())
    assert doc["queries"]["example-query"]["methods"]["mean-frame"]["settings"] == {"mean-frame": {"cells": 2}}

    def pooled(name):   # 2 x 2 cells of each frame's mean, by plain numpy slicing
        out = []
        for f in _frames_of(root, name):
            f = np.asarray(f, np.float64)
            h, w = f.shape[0] // 2, f.shape[1] // 2
            out.append([f[i * h:(i + 1) * h, j * w:(j + 1) * w].mean() for i in range(2) for j in range(2)])
        return np.asarray(out)

    ref, qry = pooled("example-reference"), pooled("example-query")
    want = -np.abs(ref[:, None] - qry[None]).sum(-1)
    got = np.load(tmp_path / "o" / "example-query" / "similarity_mean-frame.npy")
    np.testing.assert_allclose(got, want, rtol=1e-5, atol=1e-3)
    assert doc["latency"]["mean-frame"]["top1_as_offline"] == "2 of 2"


def _dilate_rows_loop(g: np.ndarray, rows: int) -> np.ndarray:
    """Event-LAB's create_GTtol as a loop: each true cell marks the rows cells above and below."""
    out = np.zeros_like(g, bool)
    for r, q in zip(*np.nonzero(g)):
        out[max(r - rows, 0):r + rows + 1, q] = True
    return out


@pytest.mark.slow
def test_lens_as_eventlab_runs_it(tmp_path):
    # --lens-frames event-lab --lens-dims 28: full-sensor 346 x 260 frames, 784 inputs, 1568
    # features; Recall@K of the sequence-matched matrix on Event-LAB's metric step: the ground
    # truth resized (skimage, nearest) to it and dilated by the tolerance number (5) of rows.
    from skimage.transform import resize

    _lens_traverse(tmp_path, n_windows=6)
    out = tmp_path / "o"
    args = ["evaluate", "--dataset", "generic", "--reference", str(tmp_path / "l.npz"), "--query",
            str(tmp_path / "l.npz"), "--reference-pose", str(tmp_path / "l.csv"), "--query-pose",
            str(tmp_path / "l.csv"), "--tolerance-m", "5", "--quiet", "--latency-windows", "2", "--no-cache",
            "--method", "lens", "--lens-frames", "event-lab", "--lens-dims", "28", "--lens-timebin", "30",
            "--lens-sequence", "2", "--lens-tolerance", "0", "--lens-epochs", "1", "--out", str(out)]
    assert main(args) == 0
    doc = json.loads((out / "results.json").read_text())
    rec = doc["queries"]["l"]["methods"]["lens"]
    info = rec["info"]["lens"]
    assert info["frames"] == "event-lab" and info["frame_hw"] == [260, 346] and info["dims"] == 28
    assert info["network"] == "IN784_FN1568_DB5" and info["sequence_length"] == 2
    assert rec["settings"]["lens"]["frames"] == "event-lab" and rec["settings"]["metric_step"]["gt"] == "auto"
    assert rec["ground_truth"]["rule"] == "eventlab" and rec["ground_truth"]["dilation_rows"] == 5
    seq = np.load(out / "l" / "similarity_lens_sequence_matched.npy")
    gt = np.load(out / "l" / "gt.npy")
    assert seq.shape == (4, 4) and gt.shape == (5, 5)
    resized = resize(gt.astype(float), seq.shape, order=0, preserve_range=True, anti_aliasing=False) > 0.5
    want = recall_at_k(seq, _dilate_rows_loop(resized, 5))["recall_at"]
    assert {int(k): v for k, v in rec["recall_at"].items()} == {k: want[k] for k in want}
    assert doc["latency"]["lens"]["top1_as_offline"] == "2 of 2"  # the batch-1 path builds the same frames


def test_hot_pixels_are_a_per_method_setting(tmp_path):
    # --baseline-hot-pixels keep (Event-LAB v0.1.0's frames) for the Event-LAB baselines only:
    # EventGeM's histogram path (global, eventgem) and sad keep removing the dataset's list; a
    # per-method override reaches that method alone; --hot-pixels none turns them off for all.
    from eventgem_jax.evaluation import datasets as D
    from eventgem_jax.evaluation.methods import make_config
    from eventgem_jax.evaluation.methods.options import HotPixelOptions
    from eventgem_jax.evaluation.run import _side

    (tmp_path / "hot.txt").write_text("10, 20\n30, 40\n")
    t = D.Traverse(dataset="generic", name="a", events_path=tmp_path / "a.npz", hot_pixels_path=tmp_path / "hot.txt")
    base = dict(dataset="generic", reference="a", query="a", method=("lens",), out=str(tmp_path / "o"))
    keep = make_config(**base, baseline_hot_pixels="keep")
    for m in ("lens", "lens+rerank", "eventvlad", "sparse-event-vpr", "e2vid-apgem"):
        assert _side(keep, t, 50_000, m).hot_pixels is None, m
    for m in ("global", "eventgem", "sad"):
        np.testing.assert_array_equal(_side(keep, t, 50_000, m).hot_pixels, [[10, 20], [30, 40]])
    one = make_config(**base, method_options={"eventvlad": {"hot_pixels": HotPixelOptions(hot_pixels="keep")}})
    assert _side(one, t, 50_000, "eventvlad").hot_pixels is None
    assert _side(one, t, 50_000, "lens").hot_pixels is not None
    assert _side(make_config(**base, hot_pixels="none"), t, 50_000, "lens").hot_pixels is None


@pytest.mark.slow
def test_superevent_alone_stream_settings(tmp_path, weights, uniform_traverse):
    # --superevent-keypoints stream: the MCTS cropped from the data's height (rows 10-249, columns
    # 13-332 of the uncropped DAVIS346 MCTS: the reference slice below) and the top 170 keypoints;
    # the similarity stays -(mean L2 of OpenCV's cross-checked matches).
    import cv2

    from eventgem_jax.frames import representations as R
    from eventgem_jax.frames.build import KEYPOINT_STREAM_SPEC, RepresentationSpec, build_frames

    full = RepresentationSpec(kind="mcts", mcts=dataclasses.replace(R.MCTS_PRESETS["eventgem"], max_rows=None,
                                                                    crop_multiple=None))
    got = build_frames(open_events(uniform_traverse / "a.npz"), KEYPOINT_STREAM_SPEC, window_us=50_000).frames
    ref = build_frames(open_events(uniform_traverse / "a.npz"), full, window_us=50_000).frames
    assert ref.shape[1:3] == (260, 346) and got.shape[1:3] == (240, 320)
    np.testing.assert_array_equal(got, ref[:, 10:250, 13:333])
    out = tmp_path / "o"
    assert main(_generic(uniform_traverse, weights, "superevent", extra=("--superevent-keypoints", "stream",
                                                                         "--latency-windows", "2", "--out",
                                                                         str(out)))) == 0
    doc = json.loads((out / "results.json").read_text())
    rec = doc["queries"]["a"]["methods"]["superevent"]
    assert rec["info"]["keypoints_per_window"] == 170 and rec["settings"]["superevent"]["keypoints"] == "stream"
    assert doc["latency"]["superevent"]["top1_as_offline"] == "2 of 2"
    kps, _ = keypoint_sets(lambda: open_events(uniform_traverse / "a.npz"), str(weights / "superevent"), height=260,
                           width=346, window_kw={"window_us": 50_000}, timer=Timed(), spec=KEYPOINT_STREAM_SPEC,
                           k=170)
    ys = np.asarray(kps.keypoints)[..., 1][np.asarray(kps.valid)]
    assert ys.min() >= 10 and ys.max() <= 249
    se = np.load(out / "a" / "similarity_superevent.npy")
    bf = cv2.BFMatcher(cv2.NORM_L2, crossCheck=True)
    for r in range(se.shape[0]):
        for q in range(se.shape[1]):
            dq, dr = kps.descriptors[q][kps.valid[q]], kps.descriptors[r][kps.valid[r]]
            want = np.mean([m.distance for m in bf.match(dq.astype(np.float32), dr.astype(np.float32))])
            assert -se[r, q] == pytest.approx(want, abs=1e-5)


# --------------------------------------------------------------------------- --gem-p (the paper's Table IV)


def _numpy_gem(tokens, p):
    """EventGeM's GeM on (n, h, w, c) token grids in float64: mean(clamp(x, 1e-6) ** p) ** (1/p), L2."""
    g = np.mean(np.maximum(np.asarray(tokens, np.float64), 1e-6) ** p, axis=(1, 2)) ** (1.0 / p)
    return g / np.linalg.norm(g, axis=1, keepdims=True)


@pytest.mark.slow
def test_gem_p_is_the_ecdpt_descriptors_exponent(tmp_path, weights, uniform_traverse):
    # --gem-p 2.5: the descriptors and the similarity are GeM p = 2.5 (numpy, float64) of the ECDPT
    # token grids; the feature-cache key differs from the default p's (its run computes, no hit),
    # whose descriptors are p = 5's; --gem-p 5 is the default's entry (a hit); the batch-1 path's
    # descriptor has the same p. Tolerance 1e-5: float32 tokens, powers and sums against float64.
    import jax

    from eventgem_jax.deploy.query import query_spec
    from eventgem_jax.frames.build import GLOBAL_SPEC, iter_frames
    from eventgem_jax.models import ecdpt

    cache = tmp_path / "c"
    runs = {}
    for name, extra in (("p2.5", ("--gem-p", "2.5")), ("default", ()), ("p5", ("--gem-p", "5"))):
        out = tmp_path / name
        assert main(_generic(uniform_traverse, weights, "global", extra=(*extra, "--save-descriptors", "--cache",
                                                                         str(cache), "--out", str(out)))) == 0
        doc = json.loads((out / "results.json").read_text())
        rec = doc["queries"]["a"]["methods"]["global"]
        runs[name] = (np.load(out / "reference_descriptors_ecdpt-gem.npz")["descriptors"],
                      np.load(out / "a" / "similarity_global.npy"), rec["features"]["reference/global"], rec)
    frames = np.concatenate([b.frames for b in iter_frames(open_events(uniform_traverse / "a.npz"), GLOBAL_SPEC,
                                                           window_us=50_000, batch_size=8)])
    model, _ = ecdpt.load(weights / "ecdpt")
    tokens = np.asarray(jax.jit(lambda x: model.backbone(x))(frames))
    assert tokens.shape == (4, 14, 14, 384)  # 4 whole windows (the 5th ends after the last event)
    for name, p in (("p2.5", 2.5), ("default", 5.0), ("p5", 5.0)):
        desc, sim, _, rec = runs[name]
        want = _numpy_gem(tokens, p)
        np.testing.assert_allclose(desc, want, atol=1e-5, err_msg=name)
        np.testing.assert_allclose(sim, want @ want.T, atol=1e-5, err_msg=name)
        assert rec["info"]["gem_p"] == p and rec["settings"]["gem"]["gem_p"] == (None if name == "default" else p)
    assert np.abs(_numpy_gem(tokens, 2.5) - _numpy_gem(tokens, 5.0)).max() > 1e-3  # p matters at this tolerance
    (_, _, f25, _), (_, _, f5, _), (_, _, g5, _) = runs["p2.5"], runs["default"], runs["p5"]
    assert f25["key"] != f5["key"] and f25["cache"] == "computed" and f5["cache"] == "computed"
    assert g5["key"] == f5["key"] and g5["cache"] == "hit"
    spec = query_spec({"ecdpt": str(weights / "ecdpt")}, method="global", sensor_hw=(260, 346), top_k=3, gem_p=2.5)
    stage = next(s for s in spec.stages if s.name == "global")
    one = np.asarray(jax.jit(stage.fn)(frames[:1])["descriptor"])
    np.testing.assert_allclose(one, _numpy_gem(tokens[:1], 2.5)[0], atol=1e-5)


def test_gem_p_refusals(tmp_path, capsys, uniform_traverse):
    # one-line errors before any work (the weights folder is empty: nothing is loaded)
    (tmp_path / "w" / "ecdpt").mkdir(parents=True)
    run = tmp_path / "gem-run"
    run.mkdir()
    for extra, msg in ((("--gem-p", "0"), "--gem-p must be positive, got 0.0"),
                       (("--gem-p", "inf"), "--gem-p must be positive and finite, got inf"),
                       (("--gem-p", "2.5", "--gem", str(run)), "--gem-p 2.5 and --gem")):
        rc = main(_generic(uniform_traverse, tmp_path / "w", "eventgem", extra=(*extra, "--out", str(tmp_path / "o"))))
        err = capsys.readouterr().err.strip()
        assert rc == 2 and msg in err and err.count("\n") == 0 and not (tmp_path / "o").exists(), err
