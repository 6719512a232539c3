"""Deployment: reference banks, jax.export artefacts and the online localiser.

Random-init weights (2-block ECDPT) know no places, so the checks are against independent
references: numpy ranking of the bank against the query descriptor, np.interp positions, the
live pipeline's descriptors, and window event counts from np.histogram.
"""

from __future__ import annotations

import json
import os
import pathlib
import subprocess
import sys

import numpy as np
import pytest

from eventgem_jax.cli import main
from eventgem_jax.deploy.artefact import Artefact, resolve_signature
from eventgem_jax.deploy.bank import bank_inputs, build_bank, load_bank, save_bank
from eventgem_jax.deploy.export import export_query, save_artefact
from eventgem_jax.deploy.localize import bucket_ladder, latency_summary, localize
from eventgem_jax.deploy.query import live_query, state_names
from eventgem_jax.errors import EventGemError
from eventgem_jax.events.readers import open_events
from eventgem_jax.models.registry import write_random_weights
from eventgem_jax.pipeline.runners import Timed, global_descriptors

CAP, BANK, K = 16384, 8, 3


@pytest.fixture(scope="module")
def weights(tmp_path_factory):
    root = tmp_path_factory.mktemp("weights")
    write_random_weights(root, small=True, models=("ecdpt",))
    return root


@pytest.fixture(scope="module")
def traverse(tmp_path_factory):
    d = tmp_path_factory.mktemp("trav")
    rng = np.random.default_rng(0)
    n = 60_000
    t = np.sort(rng.integers(0, 250_000, n)).astype(np.int64)
    x = rng.integers(0, 346, n).astype(np.uint16)
    # window 1 (50-100 ms) gets a structure the others lack, so the places differ
    x[(t >= 50_000) & (t < 100_000)] %= 100
    np.savez(d / "a.npz", x=x, y=rng.integers(0, 260, n).astype(np.uint16), t=t,
             p=rng.integers(0, 2, n).astype(np.uint8), sensor_hw=np.array([260, 346]))
    (d / "a.csv").write_text("t,x,y\n0,0,0\n0.125,50,0\n0.25,100,0\n")  # x = 400 m/s * t
    return d


@pytest.fixture(scope="module")
def bank(tmp_path_factory, weights, traverse):
    out = tmp_path_factory.mktemp("b") / "bank"
    assert main(["build-bank", str(traverse / "a.npz"), "--weights", str(weights), "--pose",
                 str(traverse / "a.csv"), "--out", str(out)]) == 0
    return out


@pytest.fixture(scope="module")
def artefact(tmp_path_factory, weights):
    out = tmp_path_factory.mktemp("a") / "art"
    assert main(["export", "--weights", str(weights), "--method", "global", "--sensor", "346x260", "--platforms",
                 "cpu,cuda,tpu", "--capacity", str(CAP), "--bank-size", str(BANK), "--top-k", str(K), "--fused",
                 "--out", str(out)]) == 0
    return out


DEPTH_CFG = {"recurrent": True, "input_size_height": 84, "input_size_width": 112}  # a RecDAv2 on 6x9 tokens


@pytest.fixture(scope="module")
def weights_all(tmp_path_factory, weights):
    """ecdpt (the 2-block one above), SuperEvent and a recurrent Depth AnyEvent."""
    root = tmp_path_factory.mktemp("wall")
    write_random_weights(root, small=True, models=("superevent", "depthanyevent"),
                         configs={"depthanyevent": DEPTH_CFG})
    (root / "ecdpt").symlink_to(weights / "ecdpt")
    return root


def _windows(path, window_us=50_000):
    from eventgem_jax.frames.windows import time_windows

    return list(time_windows(open_events(path).chunks(), window_us=window_us))


@pytest.mark.slow
def test_bank_contents(bank, weights, traverse):
    b = load_bank(bank)
    assert b.size == 4 and b.method == "global"  # floor(0.25 s / 50 ms) minus the partial last window
    np.testing.assert_array_equal(b.arrays["t_start_us"], [0, 50_000, 100_000, 150_000])
    # positions at the window centres (25, 75, 125, 175 ms) on x = 400 t
    np.testing.assert_allclose(b.arrays["positions"], [[10, 0], [30, 0], [50, 0], [70, 0]], atol=1e-9)
    desc, _ = global_descriptors(lambda: open_events(traverse / "a.npz"), str(weights / "ecdpt"),
                                 window_kw={"window_us": 50_000}, timer=Timed(), batch_size=4)
    np.testing.assert_allclose(b.arrays["descriptors"], desc, atol=1e-6)
    man = b.manifest
    assert man["sensor_hw"] == [260, 346] and man["window"]["window_us"] == 50_000
    assert len(man["weights"]["ecdpt"]["params_sha256"]) == 64 and man["eventgem_jax"]


@pytest.mark.slow
def test_bank_refuses_existing_and_leaves_nothing_on_failure(tmp_path, bank, traverse, capsys):
    assert main(["build-bank", str(traverse / "a.npz"), "--weights", str(tmp_path / "none"), "--out",
                 str(tmp_path / "b")]) == 2
    assert "no ecdpt weights" in capsys.readouterr().err
    assert list(tmp_path.iterdir()) == []  # no partial bank, no temporary folder
    assert main(["build-bank", str(traverse / "a.npz"), "--weights", str(tmp_path), "--out", str(bank)]) == 2
    assert "already exists" in capsys.readouterr().err


@pytest.mark.slow
def test_artefact_matches_live_pipeline(artefact, bank, traverse):
    art = Artefact(artefact)
    assert art.manifest["platforms"] == ["cpu", "cuda", "tpu"]  # lowered for all three; only cpu runs here
    assert art.stage_names == ("representations", "global", "rank") and art.manifest["format"] == 3
    assert art.capacities == (CAP,) and art.manifest["capacities"] == [CAP]  # --capacity: a ladder of one
    fused = Artefact(artefact, timing="fused")
    assert fused.stage_names == ("query",)
    b = load_bank(bank)
    ref = b.arrays["descriptors"]
    bank_arr = np.zeros((BANK, ref.shape[1]), np.float32)
    bank_arr[:len(ref)] = ref
    valid = np.arange(BANK) < len(ref)
    from eventgem_jax.frames.windows import pad_window

    for w in _windows(traverse / "a.npz")[:4]:
        ev = pad_window(w, CAP)
        out = art(x=ev.x, y=ev.y, t=ev.t, p=ev.p, valid=ev.valid, t_len=np.int32(50_000), bank=bank_arr,
                  bank_valid=valid)
        # the live pipeline's descriptor of the same window (batched, micro-batched jit)
        np.testing.assert_allclose(out["descriptor"], ref[w.index], atol=1e-5)
        sim = ref.astype(np.float64) @ out["descriptor"].astype(np.float64)
        order = np.argsort(-sim, kind="stable")[:K]  # numpy reference ranking over the real rows only
        np.testing.assert_array_equal(out["indices"], order)
        np.testing.assert_allclose(out["scores"], sim[order], atol=1e-5)
        assert out["indices"][0] == w.index
        f = fused(x=ev.x, y=ev.y, t=ev.t, p=ev.p, valid=ev.valid, t_len=np.int32(50_000), bank=bank_arr,
                  bank_valid=valid)
        # the chain equals the one fused function (XLA may fuse across the stage boundaries: float32 rounding)
        np.testing.assert_array_equal(f["indices"], out["indices"])
        np.testing.assert_allclose(f["descriptor"], out["descriptor"], atol=1e-6)
        np.testing.assert_allclose(f["scores"], out["scores"], atol=1e-6)


def test_artefact_refuses_other_formats(artefact, tmp_path):
    import shutil

    shutil.copytree(artefact, tmp_path / "old")
    man = json.loads((tmp_path / "old" / "manifest.json").read_text())
    (tmp_path / "old" / "manifest.json").write_text(json.dumps(dict(man, format=1)))
    with pytest.raises(EventGemError, match="artefact format 1, this version reads 3"):
        Artefact(tmp_path / "old")
    (tmp_path / "old" / "manifest.json").write_text(json.dumps(dict(man, fused=None)))
    with pytest.raises(EventGemError, match="holds no fused function"):
        Artefact(tmp_path / "old", timing="fused")


def test_artefact_refuses_other_shapes(artefact):
    art = Artefact(artefact)
    inp = {k: np.zeros(s, d) for k, (s, d) in resolve_signature(art.signature, CAP).items()}
    with pytest.raises(EventGemError, match="a window padded to 16385 events, but it was exported for the "
                                            "capacities 16384"):
        art(**dict(inp, x=np.zeros(CAP + 1, np.int16)))
    with pytest.raises(EventGemError, match=r"y \(16385,\) int16 \(expected \(16384,\) int16\)"):
        art(**dict(inp, y=np.zeros(CAP + 1, np.int16)))
    with pytest.raises(EventGemError, match=r"bank \(8, 384\) float64 \(expected \(8, 384\) float32\)"):
        art(**dict(inp, bank=np.zeros((BANK, 384))))
    with pytest.raises(EventGemError, match="missing inputs bank_valid"):
        art(**{k: v for k, v in inp.items() if k != "bank_valid"})


def _lines(text):
    return [json.loads(s) for s in text.strip().splitlines()]


def _per_window(lines):
    """The per-window lines (stream events such as ended_mid_window and the summary left out)."""
    return [r for r in lines if "window" in r and "event" not in r]


@pytest.mark.slow
def test_localize_artefact_and_weights_agree(artefact, bank, weights, traverse, capsys):
    assert main(["localize", "--bank", str(bank), "--artefact", str(artefact), "--source",
                 str(traverse / "a.npz")]) == 0
    lines = _lines(capsys.readouterr().out)
    summary, a = lines[-1]["summary"], _per_window(lines)
    assert main(["localize", "--bank", str(bank), "--weights", str(weights), "--source",
                 str(traverse / "a.npz"), "--top-k", "3"]) == 0
    wl = _lines(capsys.readouterr().out)
    w = _per_window(wl)
    assert main(["localize", "--bank", str(bank), "--artefact", str(artefact), "--source",
                 str(traverse / "a.npz"), "--timing", "fused"]) == 0
    fl = _lines(capsys.readouterr().out)
    assert [r["place"] for r in _per_window(fl)] == [0, 1, 2, 3]
    assert set(fl[-1]["summary"]["stages"]) == {"read", "pad", "query", "end_to_end"}
    assert [r["place"] for r in a] == [0, 1, 2, 3] == [r["place"] for r in w]  # itself
    np.testing.assert_allclose([r["score"] for r in a], 1.0, atol=1e-5)
    np.testing.assert_allclose([r["score"] for r in a], [r["score"] for r in w], atol=1e-5)
    np.testing.assert_allclose([r["position"] for r in a], [[10, 0], [30, 0], [50, 0], [70, 0]], atol=1e-9)
    names = {"read", "pad", "representations", "global", "rank", "query", "end_to_end"}
    assert summary["windows"] == 4 and set(summary["stages"]) == names == set(wl[-1]["summary"]["stages"])
    st = summary["stages"]  # the stages are timed one after another inside the query
    assert sum(st[s]["mean_ms"] for s in ("representations", "global", "rank")) <= st["query"]["mean_ms"]
    # the events after 200 ms are a partial window, said so in a line, not localised
    assert lines[-2]["event"] == "ended_mid_window" and lines[-2]["window"] == 4 and lines[-2]["t_start_us"] == 200_000
    assert summary["ended_mid_window"] and summary["end"] == "end of file"
    e2e = [r["latency_ms"] for r in a]
    s = summary["stages"]["end_to_end"]
    np.testing.assert_allclose([s["mean_ms"], s["median_ms"], s["max_ms"]],
                               [np.mean(e2e), np.median(e2e), np.max(e2e)], rtol=1e-9)
    assert summary["over_budget"] == sum(v > 50.0 for v in e2e)


@pytest.mark.slow
def test_localize_refuses_other_weights(tmp_path, artefact, bank, traverse, capsys):
    write_random_weights(tmp_path / "w2", small=True, models=("ecdpt",), seed=1)
    assert main(["localize", "--bank", str(bank), "--weights", str(tmp_path / "w2"), "--source",
                 str(traverse / "a.npz")]) == 2
    assert "other weights" in capsys.readouterr().err
    (tmp_path / "hot.txt").write_text("3, 4\n")
    assert main(["localize", "--bank", str(bank), "--artefact", str(artefact), "--source",
                 str(traverse / "a.npz"), "--hot-pixels", str(tmp_path / "hot.txt")]) == 2
    assert "hot pixels" in capsys.readouterr().err


@pytest.mark.slow
def test_windows_above_the_largest_capacity_keep_their_latest_events(weights, bank, traverse):
    """--weights with a largest bucket below some windows: those are localised on their last
    `cap` events, flagged and counted; none is dropped. Reference: the same query run on a
    window built by hand from the window's last `cap` events."""
    from eventgem_jax.frames.windows import Window, pad_window

    b = load_bank(bank)
    wins = _windows(traverse / "a.npz")
    counts = [len(w.events) for w in wins]
    cap = int(np.median(counts))  # some windows fit, some do not
    assert bucket_ladder(cap) == (cap,)  # below the smallest bucket: a ladder of one
    live, _ = live_query(weights, sensor_hw=(260, 346), top_k=K)
    out = []
    summary = localize(open_events(traverse / "a.npz"), b, live, window_kw={"window_us": 50_000, "max_capacity": cap},
                       emit=out.append)
    out = _per_window(out)
    assert [r["window"] for r in out] == list(range(len(wins))) and not any("error" in r for r in out)
    assert [r.get("truncated") for r in out] == [
        {"events": c, "kept": cap, "rule": "the window's latest events"} if c > cap else None for c in counts]
    assert summary["truncated_windows"] == sum(c > cap for c in counts) > 0
    assert summary["capacities"][str(cap)]["windows"] == len(wins) and summary["max_window_events"] == max(counts)
    bank_in = bank_inputs(b, b.size)
    for w, r in zip(wins, out):
        kept = Window(w.index, w.t_start_us, w.t_end_us, w.events[max(len(w.events) - cap, 0):])
        assert len(kept.events) == min(len(w.events), cap)
        ev = pad_window(kept, cap)
        want = live(x=ev.x, y=ev.y, t=ev.t, p=ev.p, valid=ev.valid, t_len=np.int32(50_000), **bank_in)
        assert r["place"] == int(want["indices"][0]) and r["capacity"] == cap
        np.testing.assert_allclose(r["score"], want["scores"][0], atol=1e-6)


@pytest.mark.slow
def test_localize_realtime_paces_at_the_recorded_rate(weights, bank, traverse):
    b = load_bank(bank)
    live, _ = live_query(weights, sensor_hw=(260, 346), top_k=K)
    now, waits = [0.0], []

    def clock():
        return now[0]

    def sleep(dt):
        waits.append(dt)
        now[0] += dt

    out = []
    localize(open_events(traverse / "a.npz"), b, live, window_kw={"window_us": 50_000}, emit=out.append,
             realtime=True, clock=clock, sleep=sleep)
    # a frozen clock: window i waits until (i + 1) * 50 ms after the start, once each
    np.testing.assert_allclose(np.cumsum(waits), [0.05, 0.10, 0.15, 0.20], atol=1e-12)
    assert len(_per_window(out)) == 4


BUSY = [6_000, 20_000, 40_000, 10_000, 70_000]  # events per 50 ms window
LADDER = (16384, 32768, 65536)  # windows 0-3 take three different capacities, window 4 is above them all


@pytest.fixture(scope="module")
def busy(tmp_path_factory, weights):
    """A traverse whose windows span the ladder, its bank, and an artefact for the ladder."""
    d = tmp_path_factory.mktemp("busy")
    rng = np.random.default_rng(5)
    t = np.concatenate([np.sort(rng.integers(i * 50_000, (i + 1) * 50_000, n))
                        for i, n in enumerate(BUSY + [50])])  # 50 events of a partial window close the last one
    t[0] = 0
    n = len(t)
    np.savez(d / "busy.npz", x=rng.integers(0, 346, n).astype(np.uint16), y=rng.integers(0, 260, n).astype(np.uint16),
             t=t.astype(np.int64), p=rng.integers(0, 2, n).astype(np.uint8), sensor_hw=np.array([260, 346]))
    src = lambda: open_events(d / "busy.npz")  # noqa: E731
    save_bank(d / "bank", *build_bank(src, weights, window_kw={"window_us": 50_000}, batch_size=8))
    save_artefact(d / "art", *export_query(weights, method="global", sensor_hw=(260, 346), capacities=LADDER,
                                           bank_size=BANK, top_k=K))
    return d


@pytest.mark.slow
def test_capacity_ladder_localises_every_window_as_weights_do(busy, weights, capsys):
    """Windows spanning three exported capacities and one above them: each runs at the smallest
    capacity that holds it and agrees with --weights (which buckets as the offline pipeline
    does); the one above is localised on its latest events, flagged and counted; the weights
    are stored once, each capacity adding one small representations file."""
    from eventgem_jax.frames.windows import Window, bucket_capacity, pad_window

    path = busy / "busy.npz"
    assert main(["localize", "--bank", str(busy / "bank"), "--artefact", str(busy / "art"), "--source", str(path)]) == 0
    out = capsys.readouterr()
    lines = _lines(out.out)
    a, summary = _per_window(lines), lines[-1]["summary"]
    assert "windows per event capacity 16,384: 2, 32,768: 1, 65,536: 2; 1 above the largest" in out.err
    assert main(["localize", "--bank", str(busy / "bank"), "--weights", str(weights), "--source", str(path),
                 "--top-k", str(K)]) == 0
    w = _per_window(_lines(capsys.readouterr().out))
    t = np.load(path)["t"]
    counts = np.diff(np.searchsorted(t, 50_000 * np.arange(len(BUSY) + 1)))  # events per window, from the file
    assert list(counts) == BUSY and len(a) == len(w) == len(BUSY)
    assert not any("error" in r for r in a + w)
    assert [r["capacity"] for r in a] == [16384, 32768, 65536, 16384, 65536]
    assert [r["capacity"] for r in w] == [bucket_capacity(n) for n in BUSY]  # 16384, 24576, 49152, 16384, 98304
    for ra, rw, n in zip(a[:4], w[:4], BUSY[:4]):
        assert ra["place"] == rw["place"] and "truncated" not in ra
        np.testing.assert_allclose(ra["score"], rw["score"], atol=1e-5)
    assert a[4]["truncated"] == {"events": 70_000, "kept": 65536, "rule": "the window's latest events"}
    # the window above the ladder, by hand: the artefact on its last 65536 events
    win = _windows(path)[4]
    ev = pad_window(Window(4, win.t_start_us, win.t_end_us, win.events[70_000 - 65536:]), 65536)
    b = load_bank(busy / "bank")
    want = Artefact(busy / "art")(x=ev.x, y=ev.y, t=ev.t, p=ev.p, valid=ev.valid, t_len=np.int32(50_000),
                                  **bank_inputs(b, BANK))
    assert a[4]["place"] == int(want["indices"][0])
    np.testing.assert_allclose(a[4]["score"], want["scores"][0], atol=1e-6)
    assert summary["truncated_windows"] == 1 and summary["max_window_events"] == 70_000
    assert summary["largest_capacity"] == 65536
    caps = summary["capacities"]
    assert {c: v["windows"] for c, v in caps.items()} == {"16384": 2, "32768": 1, "65536": 2}
    assert all(v["compiled"] == "before the stream" and v["first_call_ms"] > 0 for v in caps.values())
    # sizes: the folder's files, less one capacity's representations file, are the folder of a ladder without it
    man = json.loads((busy / "art" / "manifest.json").read_text())
    sizes = {f.name: f.stat().st_size for f in (busy / "art").iterdir()}
    assert man["capacities"] == list(LADDER) and man["bytes"] == {k: v for k, v in sizes.items() if k != "manifest.json"}
    rungs = [sizes[f] for f in man["stages"][0]["files"].values()]
    smallest_folder = sum(sizes.values()) - sum(rungs) + min(rungs)  # the same export for one capacity
    assert max(rungs) < 0.1 * smallest_folder, (rungs, smallest_folder)


def test_latency_summary_against_numpy():
    v = [0.01, 0.02, 0.03, 0.2, 0.06]
    s = latency_summary({"end_to_end": v, "query": v}, budget_s=0.05)
    e = s["stages"]["end_to_end"]
    np.testing.assert_allclose([e["mean_ms"], e["median_ms"], e["p95_ms"], e["max_ms"]],
                               [64.0, 30.0, np.percentile(np.array(v) * 1e3, 95), 200.0], rtol=1e-12)
    assert s["over_budget"] == 2 and s["windows"] == 5
    np.testing.assert_allclose(s["hz"], 5 / 0.32)


def test_export_refuses_bad_settings(weights, tmp_path, capsys):
    base = ["export", "--weights", str(weights), "--sensor", "346x260", "--out", str(tmp_path / "a")]
    assert main(base + ["--platforms", "cpu,gpu9"]) == 2
    assert "unknown gpu9" in capsys.readouterr().err
    assert main(base + ["--bank-size", "4", "--top-k", "5"]) == 2
    assert "exceeds the bank size" in capsys.readouterr().err
    assert not (tmp_path / "a").exists()


@pytest.mark.slow
def test_eventgem_artefact_matches_pipeline_rerank(tmp_path, weights_all, traverse):
    from eventgem_jax.frames.windows import pad_window
    from eventgem_jax.pipeline.runners import RankConfig, eventgem_rank
    from eventgem_jax.rerank.pairs import KeypointSet

    root = weights_all
    arrays, man = build_bank(lambda: open_events(traverse / "a.npz"), root, method="eventgem",
                             window_kw={"window_us": 50_000}, batch_size=4)
    save_bank(tmp_path / "bank", arrays, man)
    files, aman = export_query(root, method="eventgem", sensor_hw=(260, 346), capacities=(CAP,), bank_size=4,
                               top_k=K, platforms=("cpu",))  # cpu, cuda and tpu lowering: test_artefact_matches_live_pipeline
    save_artefact(tmp_path / "art", files, aman)
    art = Artefact(tmp_path / "art")
    b = load_bank(tmp_path / "bank")
    bank_in = bank_inputs(b, 4)
    ref = KeypointSet(b.arrays["keypoints"], b.arrays["kp_descriptors"], b.arrays["kp_valid"])
    desc = b.arrays["descriptors"]
    for w in _windows(traverse / "a.npz")[:2]:
        ev = pad_window(w, CAP)
        out = art(x=ev.x, y=ev.y, t=ev.t, p=ev.p, valid=ev.valid, t_len=np.int32(50_000), **bank_in)
        np.testing.assert_allclose(out["descriptor"], desc[w.index], atol=1e-5)
        # the pipeline's re-rank of this one query (its keypoints from the bank: the same traverse)
        i = w.index
        qry = KeypointSet(*(a[i:i + 1] for a in ref))
        col = eventgem_rank(desc @ desc[i:i + 1].T, ref, qry, config=RankConfig(top_k=K, query_batch=1))["keypoints"][:, 0]
        np.testing.assert_allclose(out["scores"], np.sort(col)[::-1][:K], atol=1e-4)
        np.testing.assert_allclose(col[out["indices"]], out["scores"], atol=1e-4)
        assert out["indices"][0] == i and out["scores"][0] > 1.0  # itself, with inliers added


@pytest.mark.slow
def test_eventgem_d_artefact_matches_live_and_offline_pipeline(tmp_path, weights_all, traverse):
    """eventgem-d with a recurrent depth model: the artefact's stage chain, its fused function and
    the live (--weights) chain agree, the localiser threading the depth state; and each window's
    ranking equals the offline pipeline's (eventgem_rank on depth_maps of the same windows)."""
    from eventgem_jax.pipeline.runners import RankConfig, Timed, depth_maps, eventgem_rank
    from eventgem_jax.rerank.pairs import KeypointSet

    src = lambda: open_events(traverse / "a.npz")
    arrays, man = build_bank(src, weights_all, method="eventgem-d", window_kw={"window_us": 50_000}, batch_size=4)
    save_bank(tmp_path / "bank", arrays, man)
    b = load_bank(tmp_path / "bank")
    files, aman = export_query(weights_all, method="eventgem-d", sensor_hw=(260, 346), capacities=(CAP,),
                               bank_size=4, top_k=K, platforms=("cpu", "cuda", "tpu"), fused=True)
    assert aman["platforms"] == ["cpu", "cuda", "tpu"]
    assert [s["name"] for s in aman["stages"]] == ["representations", "global", "keypoints", "depth", "rank"]
    assert aman["state"] == list(state_names()) and aman["depth_compat"] == "eventgem-0.1.0"
    depth_stage = aman["stages"][3]
    assert depth_stage["input_order"] == ["depth_input", *state_names()]
    for name in state_names():  # the state goes in and comes out with the same signature
        assert aman["inputs"][name] == aman["outputs"][name] == depth_stage["outputs"][name]
    save_artefact(tmp_path / "art", files, aman)
    runs = {}
    for name, q, size in (("stages", Artefact(tmp_path / "art"), 4),
                          ("fused", Artefact(tmp_path / "art", timing="fused"), 4),
                          ("live", live_query(weights_all, sensor_hw=(260, 346), top_k=K, method="eventgem-d")[0],
                           None)):
        out = []
        s = localize(src(), b, q, window_kw={"window_us": 50_000}, emit=out.append, bank_size=size)
        runs[name] = _per_window(out)
        if name != "fused":
            assert {"representations", "global", "keypoints", "depth", "rank"} <= set(s["stages"])
    # the offline pipeline: a fresh depth pass over the same windows (state from zeros, as the localiser)
    dq = depth_maps(src, str(weights_all / "depthanyevent"), window_kw={"window_us": 50_000}, timer=Timed())
    np.testing.assert_allclose(dq, b.arrays["depth"], atol=1e-4)
    ref = KeypointSet(b.arrays["keypoints"], b.arrays["kp_descriptors"], b.arrays["kp_valid"])
    desc = b.arrays["descriptors"]
    for i, rec in enumerate(runs["stages"]):
        qry = KeypointSet(*(a[i:i + 1] for a in ref))
        col = eventgem_rank(desc @ desc[i:i + 1].T, ref, qry, b.arrays["depth"], dq[i:i + 1],
                            config=RankConfig(top_k=K, query_batch=1))["depth"][:, 0]
        assert rec["place"] == int(np.argmax(col)) == i
        np.testing.assert_allclose(rec["score"], col.max(), atol=1e-4)
        for other in ("fused", "live"):
            assert runs[other][i]["place"] == rec["place"]
            np.testing.assert_allclose(runs[other][i]["score"], rec["score"], atol=1e-5)
    assert len(runs["stages"]) == 4



@pytest.mark.slow
def test_global_depth_artefact_matches_live_and_offline_pipeline(tmp_path, weights_all, traverse):
    """global+depth (the authors' --rerank_mode depth): a bank of descriptors and depth maps, no
    keypoints; the artefact (representations -> global -> depth -> rank) and the live chain agree,
    and each window's ranking equals the offline pipeline's depth re-rank of the global shortlist
    (eventgem_rank with depth maps and no keypoints)."""
    from eventgem_jax.pipeline.runners import RankConfig, depth_maps, eventgem_rank

    src = lambda: open_events(traverse / "a.npz")
    arrays, man = build_bank(src, weights_all, method="global+depth", window_kw={"window_us": 50_000}, batch_size=4)
    assert "depth" in arrays and "keypoints" not in arrays and man["depth_compat"] == "eventgem-0.1.0"
    save_bank(tmp_path / "bank", arrays, man)
    b = load_bank(tmp_path / "bank")
    assert set(bank_inputs(b, 4)) == {"bank", "bank_valid", "bank_depth_thumbs"}
    files, aman = export_query(weights_all, method="global+depth", sensor_hw=(260, 346), capacities=(CAP,),
                               bank_size=4, top_k=K, platforms=("cpu",))
    assert [s["name"] for s in aman["stages"]] == ["representations", "global", "depth", "rank"]
    assert aman["state"] == list(state_names())
    save_artefact(tmp_path / "art", files, aman)
    runs = {}
    for name, q in (("artefact", Artefact(tmp_path / "art")),
                    ("live", live_query(weights_all, sensor_hw=(260, 346), top_k=K, method="global+depth")[0])):
        out = []
        localize(src(), b, q, window_kw={"window_us": 50_000}, emit=out.append, bank_size=4 if name == "artefact" else None)
        runs[name] = _per_window(out)
    dq = depth_maps(src, str(weights_all / "depthanyevent"), window_kw={"window_us": 50_000}, timer=Timed())
    desc = b.arrays["descriptors"]
    for i, rec in enumerate(runs["artefact"]):
        col = eventgem_rank(desc @ desc[i:i + 1].T, depth_ref=b.arrays["depth"], depth_qry=dq[i:i + 1],
                            config=RankConfig(top_k=K, query_batch=1))["depth"][:, 0]
        assert rec["place"] == int(np.argmax(col)) == i
        np.testing.assert_allclose(rec["score"], col.max(), atol=1e-4)
        # itself: cosine 1 and the full depth bonus (SSIM 1, error 0), so the score is 1.15
        np.testing.assert_allclose(rec["score"], 1.15, atol=1e-4)
        assert runs["live"][i]["place"] == rec["place"]
        np.testing.assert_allclose(runs["live"][i]["score"], rec["score"], atol=1e-5)
    assert len(runs["artefact"]) == 4

_JAX_ONLY = """
import sys
for mod in ("flax", "optax", "orbax", "torch", "cv2", "h5py", "eventgem_jax.models", "eventgem_jax.pipeline.runners"):
    sys.modules[mod] = None  # any import of these now fails
import numpy as np
from eventgem_jax.deploy.artefact import Artefact, resolve_signature
art = Artefact(sys.argv[1])
inp = dict(np.load(sys.argv[2]))
out = art(**inp)
np.savez(sys.argv[3], **{k: np.asarray(v) for k, v in out.items()})
print(sorted(m for m, v in sys.modules.items() if v is not None and m.split(".")[0] in ("flax", "optax", "orbax", "torch")))
"""


@pytest.mark.slow
def test_artefact_runs_with_jax_only(tmp_path, artefact, bank):
    """Loading and running an artefact needs jax (and numpy) only: in a fresh interpreter where
    flax, optax, orbax, torch, OpenCV, h5py and the model code cannot be imported, it gives the
    outputs this process gets."""
    art = Artefact(artefact)
    rng = np.random.default_rng(3)
    inp = bank_inputs(load_bank(bank), BANK)
    n = 5000
    inp.update(x=np.zeros(CAP, np.int16), y=np.zeros(CAP, np.int16), t=np.zeros(CAP, np.int32),
               p=np.zeros(CAP, np.uint8), valid=np.zeros(CAP, bool), t_len=np.int32(50_000))
    inp["x"][:n] = rng.integers(0, 346, n)
    inp["y"][:n] = rng.integers(0, 260, n)
    inp["t"][:n] = np.sort(rng.integers(0, 50_000, n))
    inp["p"][:n] = rng.integers(0, 2, n)
    inp["valid"][:n] = True
    np.savez(tmp_path / "in.npz", **inp)
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([str(pathlib.Path(__file__).parents[1]),
                                                        os.environ.get("PYTHONPATH", "")]))
    r = subprocess.run([sys.executable, "-c", _JAX_ONLY, str(artefact), str(tmp_path / "in.npz"),
                        str(tmp_path / "out.npz")], capture_output=True, text=True, env=env, timeout=300)
    assert r.returncode == 0, r.stderr[-3000:]
    assert r.stdout.strip().splitlines()[-1] == "[]"  # none of them was loaded
    got, want = np.load(tmp_path / "out.npz"), art(**inp)
    assert set(got.files) == set(want)
    for k in want:
        np.testing.assert_array_equal(got[k], np.asarray(want[k]), err_msg=k)
