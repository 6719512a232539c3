"""The EventGeM methods end to end through ``eventgem evaluate`` with random-init weights.

Random weights know no places, so these tests assert behaviour, not accuracy: identical
traverses retrieve themselves, re-ranking changes nothing outside the shortlist, features are
shared between methods, runs are deterministic, and missing weights name the converter.
"""

from __future__ import annotations

import json

import numpy as np
import pytest

from eventgem_jax.cli import main
from eventgem_jax.models.registry import write_random_weights
from eventgem_jax.pipeline.runners import MODELS, RankConfig, eventgem_rank


@pytest.fixture(scope="module")
def weights(tmp_path_factory):
    root = tmp_path_factory.mktemp("weights")
    write_random_weights(root, small=True, models=MODELS)
    return root


@pytest.mark.slow
def test_eventgem_methods_end_to_end(tmp_path, weights, uniform_traverse):
    root = str(weights)
    args = ["evaluate", "--dataset", "generic", "--reference", str(uniform_traverse / "a.npz"), "--query",
            str(uniform_traverse / "a.npz"), "--reference-pose", str(uniform_traverse / "a.csv"), "--query-pose",
            str(uniform_traverse / "a.csv"), "--tolerance-m", "5", "--method", "global", "--method", "eventgem",
            "--method", "eventgem-d", "--method", "superevent-inliers", "--method", "global+depth", "--weights", root,
            "--quiet", "--latency-windows", "2"]
    assert main(args + ["--out", str(tmp_path / "o")]) == 0
    doc = json.loads((tmp_path / "o" / "results.json").read_text())
    assert doc["reference"]["windows"] == 4  # floor(0.25 s / 50 ms) - the partial last window
    _check_figures(tmp_path / "o", doc)
    q = doc["queries"]["a"]
    for m in ("global", "eventgem", "eventgem-d", "global+depth"):
        assert q["methods"][m]["recall_at"]["1"] == 1.0  # a traverse against itself
        assert q["methods"][m]["hz_batched"] > 0
        # the batch-1 deploy chain against this run's reference bank, on 2 windows
        assert doc["latency"][m]["windows"] == 2 and doc["summary"][m]["hz_latency"] > 0
    for m in ("global", "eventgem", "superevent-inliers", "global+depth"):  # each ranks its windows as offline
        assert doc["latency"][m]["top1_as_offline"] == "2 of 2", m
    assert doc["latency"]["superevent-inliers"]["hz"] > 0
    assert set(q["methods"]["eventgem-d"]["stages"]) >= {"representations", "global", "keypoints", "depth",
                                                          "rerank", "depth_rerank"}
    g = np.load(tmp_path / "o" / "a" / "similarity_global.npy")
    # global+depth (the authors' --rerank_mode depth): the depth rule on the global shortlist only.
    # A window against itself: SSIM 1, err 0, the full 0.15 bonus; nothing else in reach of the
    # 4-window top-50 moves by more than that bonus.
    gd = np.load(tmp_path / "o" / "a" / "similarity_global+depth.npy")
    np.testing.assert_allclose(np.diag(gd) - np.diag(g), 0.15, atol=1e-5)
    assert ((gd - g) >= -1e-6).all() and ((gd - g) <= 0.15 + 1e-5).all()
    assert set(q["methods"]["global+depth"]["stages"]) >= {"global", "depth", "depth_rerank"}
    assert "keypoints" not in q["methods"]["global+depth"]["stages"]
    # the global descriptors are computed once and shared by the methods that need them
    np.testing.assert_array_equal(np.load(tmp_path / "o" / "a" / "similarity_eventgem_before_rerank.npy"), g)
    np.testing.assert_allclose(np.diag(g), 1.0, atol=1e-5)  # L2-normalised descriptors
    # deterministic: the same run again gives the same matrices
    assert main(args + ["--out", str(tmp_path / "o2")]) == 0
    for f in ("similarity_eventgem.npy", "similarity_eventgem-d.npy"):
        np.testing.assert_array_equal(np.load(tmp_path / "o" / "a" / f), np.load(tmp_path / "o2" / "a" / f))


@pytest.mark.slow
def test_global_descriptors_compile_once_per_model(ecdpt_traces, weights, uniform_traverse):
    """A second call with the same weights (loaded again) reuses the compiled forward."""
    from eventgem_jax.events.readers import open_events
    from eventgem_jax.pipeline.runners import Timed, global_descriptors

    def run():
        return global_descriptors(lambda: open_events(uniform_traverse / "a.npz"), str(weights / "ecdpt"),
                                  window_kw={"window_us": 50_000}, timer=Timed(), batch_size=4)

    traces = ecdpt_traces
    d1, t1 = run()
    n = len(traces)
    assert n >= 1
    d2, t2 = run()
    assert len(traces) == n  # no retrace (so no recompilation) on the second call
    np.testing.assert_array_equal(d2, d1)
    np.testing.assert_array_equal(t2, t1)


def _check_figures(out, doc):
    """The outputs list is the folder; the example figures are PNGs; the inliers and SSIM drawn
    are the ones the re-ranks fused into the saved similarities."""
    from test_plots import check_png

    assert set(doc["outputs"]) == {str(p.relative_to(out)) for p in out.rglob("*") if p.is_file()}
    check_png(out / "runtime_vs_recall.png", min_hw=(300, 400))
    out = out / "a"
    for f in ("matches_eventgem.png", "matches_superevent-inliers.png", "depth_eventgem-d.png"):
        check_png(out / f, min_hw=(300, 400))
    assert not (out / "matches_global.png").exists() and not (out / "depth_eventgem.png").exists()
    ex = doc["queries"]["a"]["examples"]
    # a traverse against itself: every top-1 is correct, so the examples are queries 0 and 1 (the rule)
    assert [(e["query"], e["reference"], e["correct"]) for e in ex["eventgem"]] == [(0, 0, True), (1, 1, True)]
    sim = {m: np.load(out / f"similarity_{m}.npy") for m in ("eventgem", "superevent-inliers", "eventgem-d")}
    before = np.load(out / "similarity_eventgem_before_rerank.npy")
    kp_d = np.load(out / "similarity_eventgem-d_after_keypoint_rerank.npy")
    for e in ex["eventgem"]:
        q, r = e["query"], e["reference"]
        assert e["inliers"] > 0 and e["inliers"] == round((sim["eventgem"][r, q] - before[r, q]) / 0.05)
    for e in ex["superevent-inliers"]:
        assert e["inliers"] == round(sim["superevent-inliers"][e["reference"], e["query"]] / 0.05)
    for e in ex["eventgem-d"]:
        q, r = e["query"], e["reference"]
        bonus = 0.15 * np.exp(-e["err"] / 0.3) if e["err"] < 0.7 else 0.0  # EventGeM-D's fusion
        assert sim["eventgem-d"][r, q] - kp_d[r, q] == pytest.approx(bonus, abs=1e-5)


@pytest.mark.slow
def test_rerank_changes_only_the_shortlist():
    rng = np.random.default_rng(1)
    sim = rng.uniform(-1, 1, (30, 5)).astype(np.float32)
    depth = rng.uniform(1, 20, (30, 60, 80)).astype(np.float32)
    out = eventgem_rank(sim, depth_ref=depth, depth_qry=depth[:5], config=RankConfig(top_k=7))
    changed = out["depth"] != sim
    top = np.argsort(-sim, axis=0, kind="stable")[:7]
    inside = np.zeros_like(changed)
    inside[top, np.arange(5)] = True
    assert not (changed & ~inside).any()  # nothing outside the top-7 shortlist moves
    # query q's own depth map sits at reference q: SSIM 1 there -> the largest bonus if it is shortlisted
    for q in range(5):
        if inside[q, q]:
            assert out["depth"][q, q] == pytest.approx(sim[q, q] + 0.15, abs=1e-5)


@pytest.mark.slow
def test_depth_rerank_thumbnails_every_map_once(monkeypatch):
    """eventgem_rank area-resizes each reference and each query depth map exactly once (not
    the whole reference set again for every query batch), and ranks exactly as re-ranking
    each query batch on the depth maps themselves."""
    from eventgem_jax.rerank import fusion as RR

    rng = np.random.default_rng(2)
    n_ref, n_q, k, batch = 30, 7, 5, 2  # four query batches
    sim = rng.uniform(-1, 1, (n_ref, n_q)).astype(np.float32)
    depth_ref = rng.uniform(1, 20, (n_ref, 60, 80)).astype(np.float32)
    depth_qry = depth_ref[:n_q] * rng.uniform(0.9, 1.1, (n_q, 60, 80)).astype(np.float32)
    # the reference: the shortlist, then each batch re-ranked on the maps (public rerank_depth)
    idx, d = (np.asarray(a) for a in RR.shortlist(1.0 - sim.T, k))
    want = sim.copy()
    for s in range(0, n_q, batch):
        i2, d2 = (np.asarray(a) for a in RR.rerank_depth(idx[s:s + batch], d[s:s + batch], depth_qry[s:s + batch],
                                                          depth_ref))
        for j in range(len(i2)):
            want[i2[j], s + j] = 1.0 - d2[j]
    resized = []
    real = RR.area_resize

    def counting(x, out_hw):
        resized.append(x.shape[0])
        return real(x, out_hw)

    monkeypatch.setattr(RR, "area_resize", counting)
    out = eventgem_rank(sim, depth_ref=depth_ref, depth_qry=depth_qry, config=RankConfig(top_k=k, query_batch=batch))
    assert sorted(resized) == sorted([n_ref] + [batch] * 3 + [1])  # the bank once, each query batch once
    np.testing.assert_array_equal(out["depth"], want)


def test_missing_weights_name_the_converter(tmp_path, capsys, uniform_traverse):
    rc = main(["evaluate", "--dataset", "generic", "--reference", str(uniform_traverse / "a.npz"), "--query",
               str(uniform_traverse / "a.npz"), "--reference-pose", str(uniform_traverse / "a.csv"), "--query-pose",
               str(uniform_traverse / "a.csv"), "--method", "eventgem", "--weights", str(tmp_path / "none"),
               "--out", str(tmp_path / "o"), "--quiet"])
    err = capsys.readouterr().err
    assert rc == 2 and "python -m weights_convert ecdpt SRC" in err and not (tmp_path / "o").exists()
    rc = main(["evaluate", "--dataset", "frames", "--data-root", str(tmp_path), "--reference", "a", "--query", "b",
               "--method", "global", "--out", str(tmp_path / "o"), "--quiet"])
    assert rc == 2 and "--weights DIR" in capsys.readouterr().err
