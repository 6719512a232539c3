"""The on-disk feature cache of ``eventgem evaluate``: hits, invalidation, resume, damaged chunks,
batch-size and device-count independence, per-stage statistics.

Data: a 2 s synthetic traverse pair (:func:`eventgem_jax.events.synthetic.generate_dataset`, Brisbane
layout, with hot pixels), 100 ms windows. Weights: random-init (small ECDPT; SuperEvent; Depth
AnyEvent with a 28x28 (feed-forward) or 70x70 (recurrent: its coarsest ConvLSTM map needs 3x3)
network input, so the depth stages run in seconds).
"""

from __future__ import annotations

import json
import os
import pathlib
import shutil
import subprocess
import sys

import jax
import numpy as np
import pytest
from conftest import xla_flags

from eventgem_jax.cli import main
from eventgem_jax.errors import EventGemError
from eventgem_jax.frames import build as B
from eventgem_jax.frames import representations as R
from eventgem_jax.models import depthanyevent
from eventgem_jax.models.registry import write_random_weights
from eventgem_jax.pipeline.feature_cache import StageCache
from eventgem_jax.pipeline.runners import Timed, depth_maps, global_descriptors, keypoint_sets
from eventgem_jax.stages.retrieval import DescriptorExtractor

REPO = pathlib.Path(__file__).resolve().parents[1]
REF, QRY = "synthetic_reference", "synthetic_query"
WINDOW_US = 100_000


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    from eventgem_jax.events.synthetic import generate_dataset

    root = tmp_path_factory.mktemp("synthetic")
    generate_dataset(root, route_seconds=2.0, fps=60.0)
    return root


@pytest.fixture(scope="module")
def weights(tmp_path_factory):
    from eventgem_jax.models.depthanyevent import DepthAnyEventConfig

    root = tmp_path_factory.mktemp("weights")
    out = write_random_weights(root, small=True, models=("ecdpt", "superevent"))
    ff = DepthAnyEventConfig(input_size_height=28, input_size_width=28)
    rec = DepthAnyEventConfig(recurrent=True, input_size_height=70, input_size_width=70)
    out["depth-ff"] = write_random_weights(root / "ff", models=("depthanyevent",),
                                           configs={"depthanyevent": ff})["depthanyevent"]
    out["depth-rec"] = write_random_weights(root / "rec", models=("depthanyevent",),
                                            configs={"depthanyevent": rec})["depthanyevent"]
    out["root"] = root
    return out


def _traverse(data, name=REF):
    from eventgem_jax.evaluation.datasets import open_traverse

    return open_traverse("brisbane", data, name)


def _kw(tr, max_windows=8):
    return dict(window_us=WINDOW_US, offset_us=tr.offset_us, max_windows=max_windows, hot_pixels=None)


class Counter:
    """Counts calls of a function attribute (and raises on call number ``fail_at``)."""

    def __init__(self, monkeypatch, owner, name, fail_at=None):
        self.n, self.fail_at = 0, fail_at
        orig = getattr(owner, name)

        def wrapped(*a, **k):
            self.n += 1
            if self.fail_at is not None and self.n == self.fail_at:
                raise KeyboardInterrupt("simulated interrupt")
            return orig(*a, **k)

        monkeypatch.setattr(owner, name, wrapped)


# --------------------------------------------------------------------------- building blocks


@pytest.mark.slow
def test_skip_windows_windows_identically(data):
    tr = _traverse(data)
    spec = B.RepresentationSpec(kind="histogram")
    full = B.build_frames(tr.open_events(), spec, batch_size=3, **_kw(tr, None))
    part = B.build_frames(tr.open_events(), spec, batch_size=3, skip_windows=5, **_kw(tr, None))
    assert len(full.frames) == 20 and len(part.frames) == 15
    np.testing.assert_array_equal(part.frames, full.frames[5:])
    np.testing.assert_array_equal(part.t_start_us, full.t_start_us[5:])
    # max_windows counts the skipped windows too
    capped = B.build_frames(tr.open_events(), spec, batch_size=3, skip_windows=5, **_kw(tr, 8))
    np.testing.assert_array_equal(capped.t_start_us, full.t_start_us[5:8])
    hist = B.RepresentationSpec(kind="mcts", mcts=R.MCTS_PRESETS["superevent"], history=True)
    with pytest.raises(EventGemError, match="history"):
        next(B.iter_frames(tr.open_events(), hist, skip_windows=1, **_kw(tr)))


def test_timed_per_window_samples():
    t = Timed()
    t.add("global", 0.4, (0, 4))   # a batch of 4 windows
    t.add("global", 0.3, (4, 6))   # the last batch of 2
    t.add("representations", 0.2, (0, 2))
    t.add("representations", 0.1, (0, 2))  # a second representation of the same windows
    other = Timed()
    other.add_per_window("global", 0, [0.0] * 6)
    t.merge(other)
    np.testing.assert_allclose(t.per_window["global"], [0.1] * 4 + [0.15] * 2)
    np.testing.assert_allclose(t.per_window["representations"], [0.15, 0.15])
    s = t.stats("global")
    assert s["samples"] == 6 and s["mean_ms"] * 6 / 1000 == pytest.approx(s["total_s"], rel=1e-12)
    assert s["median_ms"] == pytest.approx(100.0) and s["p95_ms"] == pytest.approx(150.0)
    assert Timed().stats("x")["mean_ms"] is None


# --------------------------------------------------------------------------- pipeline level


def _global(tr, weights, timer=None, cache=None, batch_size=2, max_windows=8):
    return global_descriptors(tr.open_events, weights["ecdpt"], window_kw=_kw(tr, max_windows),
                              timer=timer or Timed(), batch_size=batch_size, cache=cache)


@pytest.mark.slow
def test_resume_after_interrupt_and_damaged_chunks(tmp_path, monkeypatch, data, weights):
    tr = _traverse(data)
    plain, starts = _global(tr, weights)  # no cache: the reference
    cache = StageCache(tmp_path, "global", {"test": "resume"})
    with monkeypatch.context() as m:
        Counter(m, DescriptorExtractor, "_one", fail_at=3)  # interrupted in the third of 4 batches
        with pytest.raises(KeyboardInterrupt):
            _global(tr, weights, cache=cache)
    assert sorted(p.name for p in cache.dir.glob("chunk-*")) == ["chunk-000000000-000000002.npz",
                                                                 "chunk-000000002-000000004.npz"]
    assert not (cache.dir / "complete.json").exists()
    assert json.loads((cache.dir / "meta.json").read_text())["test"] == "resume"
    stored = cache.load().seconds["global"]
    # Rerun: only the two missing batches are built and computed; the result is exact.
    calls, builds = Counter(monkeypatch, DescriptorExtractor, "_one"), Counter(monkeypatch, B, "_run")
    timer = Timed()
    cache = StageCache(tmp_path, "global", {"test": "resume"})
    got, got_starts = _global(tr, weights, timer=timer, cache=cache)
    assert (calls.n, builds.n) == (2, 2) and cache.status == "resumed at window 4"
    np.testing.assert_array_equal(got, plain)
    np.testing.assert_array_equal(got_starts, starts)
    assert len(timer.per_window["global"]) == 8
    np.testing.assert_array_equal(timer.per_window["global"][:4], stored)  # the recorded timings, not zero
    assert min(timer.per_window["global"]) > 0
    # A hit computes nothing.
    cache = StageCache(tmp_path, "global", {"test": "resume"})
    np.testing.assert_array_equal(_global(tr, weights, cache=cache)[0], plain)
    assert cache.status == "hit" and (calls.n, builds.n) == (2, 2)
    # A truncated chunk and a chunk with a flipped data byte (zip CRC) are found and recomputed.
    for damage, first_bad in (("truncate", 4), ("flip", 2)):
        name = f"chunk-{first_bad:09d}-{first_bad + 2:09d}.npz"
        raw = bytearray((cache.dir / name).read_bytes())
        if damage == "truncate":
            raw = raw[:len(raw) // 2]
        else:
            raw[len(raw) // 2] ^= 0xFF
        (cache.dir / name).write_bytes(bytes(raw))
        cache = StageCache(tmp_path, "global", {"test": "resume"})
        before = calls.n
        np.testing.assert_array_equal(_global(tr, weights, cache=cache)[0], plain)
        assert cache.status == f"resumed at window {first_bad}", damage
        assert calls.n - before == (8 - first_bad) // 2


@pytest.mark.slow
def test_recurrent_depth_resumes_exactly(tmp_path, monkeypatch, data, weights):
    import eventgem_jax.stages.depth as D

    tr = _traverse(data)

    def run(cache=None):
        return depth_maps(tr.open_events, weights["depth-rec"], window_kw=_kw(tr, 6), timer=Timed(), batch_size=2,
                          cache=cache)

    plain = run()
    with monkeypatch.context() as m:
        Counter(m, D.DepthPredictor, "sequence", fail_at=3)  # the pipeline calls DepthPredictor.sequence
        with pytest.raises(KeyboardInterrupt):
            run(StageCache(tmp_path, "depth", {"test": "rec"}))
    cache = StageCache(tmp_path, "depth", {"test": "rec"})
    state = cache.load().state
    assert state is not None and any(np.abs(s).max() > 0 for s in state)  # the carried ConvLSTM state
    np.testing.assert_array_equal(run(cache), plain)
    assert cache.status == "resumed at window 4"
    # Starting windows 4-5 from a zero state instead gives other depths: the stored state matters.
    from eventgem_jax.frames.representations import tencode_depth_input

    frames = B.build_frames(tr.open_events(), B.RepresentationSpec(kind="tencode", compat="eventgem-0.1.0"),
                            skip_windows=4, **_kw(tr, 6)).frames
    zero_start, _ = D.predict_depth_sequence(depthanyevent.load(weights["depth-rec"])[0], tencode_depth_input(frames))
    assert not np.array_equal(np.asarray(zero_start), plain[4:])


@pytest.mark.slow
def test_recurrent_depth_continues_from_a_given_state(tmp_path, data, weights):
    # The authors' prev_states: the query's stream continues the reference's. Reference: one
    # predict_depth_sequence over the reference's windows followed by the query's.
    import eventgem_jax.stages.depth as D
    from eventgem_jax.frames.representations import tencode_depth_input

    ref, qry = _traverse(data, REF), _traverse(data, QRY)
    final = []
    d_ref = depth_maps(ref.open_events, weights["depth-rec"], window_kw=_kw(ref, 3), timer=Timed(), batch_size=2,
                       state_out=final)
    spec = B.RepresentationSpec(kind="tencode", compat="eventgem-0.1.0")
    frames = np.concatenate([B.build_frames(ref.open_events(), spec, **_kw(ref, 3)).frames,
                             B.build_frames(qry.open_events(), spec, **_kw(qry, 4)).frames])
    model = depthanyevent.load(weights["depth-rec"])[0]
    want, want_state = D.predict_depth_sequence(model, tencode_depth_input(frames))
    np.testing.assert_allclose(d_ref, np.asarray(want)[:3], rtol=0, atol=1e-6)
    cache = StageCache(tmp_path, "depth", {"test": "carried"})
    d_qry = depth_maps(qry.open_events, weights["depth-rec"], window_kw=_kw(qry, 4), timer=Timed(), batch_size=2,
                       initial_state=final[0], cache=cache)
    # batches of 2 windows against one sequence of 7: the same arithmetic (tests/test_depth.py)
    np.testing.assert_allclose(d_qry, np.asarray(want)[3:], rtol=0, atol=1e-6)
    assert not np.allclose(d_qry, depth_maps(qry.open_events, weights["depth-rec"], window_kw=_kw(qry, 4),
                                             timer=Timed(), batch_size=2), atol=1e-6)  # zeros: other depths
    got = []
    again = depth_maps(qry.open_events, weights["depth-rec"], window_kw=_kw(qry, 4), timer=Timed(), batch_size=2,
                       initial_state=final[0], cache=cache, state_out=got)
    assert cache.status == "hit"
    np.testing.assert_array_equal(again, d_qry)
    for a, b in zip(got[0], jax.tree.leaves(want_state)):  # the final state, read back from the cache
        np.testing.assert_allclose(a, np.asarray(b), rtol=0, atol=1e-5)
    with pytest.raises(EventGemError, match="recurrent"):
        depth_maps(qry.open_events, weights["depth-ff"], window_kw=_kw(qry, 2), timer=Timed(), initial_state=final[0])


@pytest.mark.slow
def test_features_do_not_depend_on_batch_size(data, weights):
    tr = _traverse(data)
    a, _ = _global(tr, weights, batch_size=2, max_windows=6)
    b, _ = _global(tr, weights, batch_size=3, max_windows=6)
    # ECDPT on CPU: exact (measured: batches 1, 2, 3 and the micro-batched 16 all agree bit for bit).
    np.testing.assert_array_equal(a, b)
    src = tr.open_events()
    kw = dict(height=src.height, width=src.width, window_kw=_kw(tr, 6), timer=Timed())
    k2, _ = keypoint_sets(tr.open_events, weights["superevent"], batch_size=2, **kw)
    k3, _ = keypoint_sets(tr.open_events, weights["superevent"], batch_size=3, **kw)
    for x, y in zip(k2, k3):  # SuperEvent runs window by window (lax.map): exact
        np.testing.assert_array_equal(x, y)


SHARDED_SCRIPT = r"""
import json, sys
import jax, numpy as np
from eventgem_jax.evaluation.datasets import open_traverse
from eventgem_jax.pipeline.runners import Timed, depth_maps, global_descriptors, keypoint_sets
from eventgem_jax.stages.retrieval import make_mesh
assert len(jax.devices()) == 2, jax.devices()
data, w_ecdpt, w_se, w_depth = sys.argv[1:5]
tr = open_traverse("brisbane", data, "synthetic_reference")
kw = dict(window_us=100_000, offset_us=tr.offset_us, max_windows=5, hot_pixels=None)
src = tr.open_events()
out = {}
for mesh in (None, make_mesh()):
    g, _ = global_descriptors(tr.open_events, w_ecdpt, window_kw=kw, timer=Timed(), batch_size=4, mesh=mesh)
    k, _ = keypoint_sets(tr.open_events, w_se, height=src.height, width=src.width, window_kw=kw, timer=Timed(),
                         batch_size=3, mesh=mesh)
    d = depth_maps(tr.open_events, w_depth, window_kw=kw, timer=Timed(), batch_size=3, mesh=mesh)
    out["sharded" if mesh else "single"] = (g, k, d)
(g1, k1, d1), (g2, k2, d2) = out["single"], out["sharded"]
print(json.dumps({"global": float(np.abs(g1 - g2).max()), "depth": float(np.abs(d1 - d2).max()),
                  "kp_equal": all(np.array_equal(a, b) for a, b in zip(k1, k2)), "n": len(g1)}))
"""


@pytest.mark.slow
def test_sharded_equals_single_device(data, weights):
    env = {**os.environ, "XLA_FLAGS": xla_flags("--xla_force_host_platform_device_count=2"), "JAX_PLATFORMS": "cpu",
           "PYTHONPATH": os.pathsep.join([str(REPO), os.environ.get("PYTHONPATH", "")])}
    r = subprocess.run([sys.executable, "-c", SHARDED_SCRIPT, str(data), weights["ecdpt"], weights["superevent"],
                        weights["depth-ff"]], check=False, env=env, capture_output=True, text=True, timeout=900)
    assert r.returncode == 0, r.stderr[-3000:]
    got = json.loads(r.stdout.strip().splitlines()[-1])
    assert got["n"] == 5  # 5 windows: batches padded to a multiple of the 2 devices
    assert got["kp_equal"]  # keypoints: the same per-window program on each device, exact
    # Global: exact (measured 0.0). Depth: measured 4.8e-7 m (float32 convolutions at batch 2 vs 1
    # per device); the tolerance is 1e-5 m on depths up to 80 m.
    assert got["global"] == 0.0 and got["depth"] <= 1e-5


# --------------------------------------------------------------------------- evaluate


def _evaluate(data, weights_root, out, cache, *extra):
    return main(["evaluate", "--dataset", "brisbane", "--data-root", str(data), "--reference", REF, "--query", QRY,
                 "--method", "global", "--window-ms", "100", "--max-windows", "6", "--batch-size", "3",
                 "--weights", str(weights_root), "--cache", str(cache), "--out", str(out), "--quiet",
                 "--latency-windows", "0", *extra])


@pytest.mark.slow
def test_evaluate_depth_state_reference_or_fresh(tmp_path, data, weights):
    # --depth-state: a recurrent model's query stream from the reference's final state (default)
    # or from zeros; the two are separate cache entries, and the default matches the pipeline's
    # own carried stream (test above) through the cache.
    w = tmp_path / "w"
    w.mkdir()
    (w / "ecdpt").symlink_to(weights["root"] / "ecdpt")
    (w / "depthanyevent").symlink_to(weights["depth-rec"])
    cache = tmp_path / "cache"
    common = ("--method", "global+depth", "--top-k", "3")
    for out, extra in (("carried", ()), ("fresh", ("--depth-state", "fresh")), ("again", ())):
        assert _evaluate(data, w, tmp_path / out, cache, *common, *extra) == 0
    docs = {o: json.loads((tmp_path / o / "results.json").read_text()) for o in ("carried", "fresh", "again")}
    rec = {o: d["queries"][QRY]["methods"]["global+depth"] for o, d in docs.items()}
    assert rec["carried"]["settings"]["depth"]["depth_state"] == "reference"  # the default, recorded per method
    assert rec["fresh"]["settings"]["depth"]["depth_state"] == "fresh"
    assert rec["carried"]["info"]["depth_initial_state"] == "the reference's final state"
    assert rec["fresh"]["info"]["depth_initial_state"] == "zeros"
    keys = {o: {k: v["key"] for k, v in r["features"].items() if k.endswith("depth")} for o, r in rec.items()}
    assert keys["carried"]["reference/depth"] == keys["fresh"]["reference/depth"]
    assert keys["carried"]["query/depth"] != keys["fresh"]["query/depth"]
    assert keys["again"] == keys["carried"] and {v["cache"] for v in rec["again"]["features"].values()} == {"hit"}
    sims = {o: np.load(tmp_path / o / QRY / "similarity_global+depth.npy") for o in docs}
    np.testing.assert_array_equal(sims["again"], sims["carried"])
    assert not np.array_equal(sims["carried"], sims["fresh"])  # the initial state reaches the re-rank
    # the carried query depths are the pipeline's stream from the reference's final state
    ref, qry = _traverse(data, REF), _traverse(data, QRY)
    kw = dict(window_us=WINDOW_US, max_windows=6)
    final = []
    depth_maps(ref.open_events, w / "depthanyevent", window_kw={**kw, "offset_us": ref.offset_us,
                                                                 "hot_pixels": None}, timer=Timed(), state_out=final)
    want = depth_maps(qry.open_events, w / "depthanyevent", window_kw={**kw, "offset_us": qry.offset_us,
                                                                       "hot_pixels": None}, timer=Timed(),
                      initial_state=final[0])
    got = np.concatenate([np.load(c)["a/depth"] for c in sorted((cache / "depth" / keys["carried"]["query/depth"])
                                                                 .glob("chunk-*.npz"))])
    np.testing.assert_array_equal(got, want)


@pytest.mark.slow
def test_evaluate_cache_hits_invalidation_and_stage_stats(tmp_path, monkeypatch, data, weights):
    cache = tmp_path / "cache"
    assert _evaluate(data, weights["root"], tmp_path / "o1", cache) == 0
    doc1 = json.loads((tmp_path / "o1" / "results.json").read_text())
    r1 = doc1["queries"][QRY]["methods"]["global"]
    assert {k: v["cache"] for k, v in r1["features"].items()} == {"reference/global": "computed",
                                                                  "query/global": "computed"}
    for stage, st in r1["stages"].items():  # per-window samples, consistent with the totals
        assert st["samples"] == 6, stage
        assert st["mean_ms"] * st["samples"] / 1000 == pytest.approx(st["total_s"], rel=1e-9)
        assert st["median_ms"] <= st["p95_ms"] and st["per_query_ms"] == pytest.approx(st["mean_ms"], rel=1e-9)
    assert r1["hz_batched"] == pytest.approx(6 / (r1["stages"]["representations"]["total_s"] + r1["stages"]["global"]["total_s"]))
    key = r1["features"]["query/global"]["key"]
    meta = json.loads((cache / "global" / key / "meta.json").read_text())
    assert meta["window_us"] == WINDOW_US and meta["events"]["path"].endswith(f"{QRY}.hdf5")
    assert meta["hot_pixels_sha256"] and "batch_size" not in json.dumps(meta)

    # A second run computes nothing, and reports the timings stored when the features were made.
    calls, builds = Counter(monkeypatch, DescriptorExtractor, "_one"), Counter(monkeypatch, B, "_run")
    assert _evaluate(data, weights["root"], tmp_path / "o2", cache, "--batch-size", "2") == 0  # batch: not in the key
    r2 = json.loads((tmp_path / "o2" / "results.json").read_text())["queries"][QRY]["methods"]["global"]
    assert (calls.n, builds.n) == (0, 0)
    assert {v["cache"] for v in r2["features"].values()} == {"hit"} and "stored in the cache" in \
        r2["features"]["query/global"]["timing"]
    assert r2["stages"] == r1["stages"] and r2["hz_batched"] == r1["hz_batched"]
    np.testing.assert_array_equal(np.load(tmp_path / "o2" / QRY / "similarity_global.npy"),
                                  np.load(tmp_path / "o1" / QRY / "similarity_global.npy"))

    def statuses(out, *extra):
        assert _evaluate(data, weights["root"], out, cache, *extra) == 0
        r = json.loads((out / "results.json").read_text())["queries"][QRY]["methods"]["global"]
        return {k: v["cache"] for k, v in r["features"].items()}

    # Invalidation: the window length, the hot pixels (off; or another list), the weights.
    assert set(statuses(tmp_path / "o3", "--window-ms", "120").values()) == {"computed"}
    assert set(statuses(tmp_path / "o4", "--hot-pixels", "none").values()) == {"computed"}
    hp = data / QRY / f"{QRY}_hot_pixels.txt"
    original = hp.read_text()
    try:
        hp.write_text(original + "3, 4\n")
        assert statuses(tmp_path / "o5") == {"reference/global": "hit", "query/global": "computed"}
    finally:
        hp.write_text(original)
    other = tmp_path / "w2"
    write_random_weights(other, small=True, models=("ecdpt",), seed=1)
    before = calls.n
    assert _evaluate(data, other, tmp_path / "o6", cache) == 0
    r6 = json.loads((tmp_path / "o6" / "results.json").read_text())["queries"][QRY]["methods"]["global"]
    assert {v["cache"] for v in r6["features"].values()} == {"computed"} and calls.n > before
    # --no-cache: nothing read or written.
    n_dirs = len(list((cache / "global").iterdir()))
    assert _evaluate(data, weights["root"], tmp_path / "o7", cache, "--no-cache") == 0
    r7 = json.loads((tmp_path / "o7" / "results.json").read_text())["queries"][QRY]["methods"]["global"]
    assert {v["cache"] for v in r7["features"].values()} == {"disabled"}
    assert len(list((cache / "global").iterdir())) == n_dirs
    # --devices: a clear error for a bad value.
    assert _evaluate(data, weights["root"], tmp_path / "o8", cache, "--devices", "0") == 2


@pytest.mark.slow
def test_an_edit_anywhere_in_the_package_recomputes(tmp_path, data, weights):
    # The cache's code key covers the whole package (it once hashed evaluation/ alone, so an
    # edit to models/ was served features of the old code). Through the CLI, on a copy of the
    # package: an unchanged tree hits, a one-line edit in models/ recomputes.
    pkg = tmp_path / "src"
    shutil.copytree(REPO / "eventgem_jax", pkg / "eventgem_jax", ignore=shutil.ignore_patterns("__pycache__"))
    env = {**os.environ, "PYTHONPATH": str(pkg), "JAX_PLATFORMS": "cpu"}
    cache = tmp_path / "cache"

    def statuses(out):
        cmd = [sys.executable, "-m", "eventgem_jax", "evaluate", "--dataset", "brisbane", "--data-root", str(data),
               "--reference", REF, "--query", QRY, "--method", "global", "--window-ms", "100", "--max-windows", "3",
               "--batch-size", "3", "--weights", str(weights["root"]), "--cache", str(cache), "--out", str(out),
               "--quiet", "--latency-windows", "0"]
        done = subprocess.run(cmd, env=env, cwd=tmp_path, capture_output=True, text=True, timeout=600)
        assert done.returncode == 0, done.stderr
        doc = json.loads((out / "results.json").read_text())
        return {v["cache"] for v in doc["queries"][QRY]["methods"]["global"]["features"].values()}

    assert statuses(tmp_path / "o1") == {"computed"}
    assert statuses(tmp_path / "o2") == {"hit"}
    model = pkg / "eventgem_jax" / "models" / "ecdpt.py"
    model.write_text(model.read_text() + "\n# an edit outside evaluation/\n")
    assert statuses(tmp_path / "o3") == {"computed"}
