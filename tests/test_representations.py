"""Representations against the golden fixture (the authors' code run on real events), against
straightforward numpy references on random streams, jit against eager, and bad input.

Tolerances: counts, crops, Tencode (compat) and PNG bytes are exact. Float outputs are held
to 1e-5 (the issue's bound); the golden README's float32-vs-float64 noise floor is 9e-8
(MCTS) and 1e-7 (Tencode G), and with torch's float32 resize arithmetic reproduced the ECDPT
input comes out bit-exact, so these tests assert the tighter figures that hold.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from eventgem_jax.errors import EventGemError
from eventgem_jax.frames import representations as R
from eventgem_jax.frames.windows import Window, pad_window


def golden_window(g, ev, i, capacity=1 << 16):
    a, b = g["window_event_slices"][i]
    ts, te = (int(v) for v in g["window_bounds_us"][i])
    return pad_window(Window(i, ts, te, ev[a:b]), capacity), ts, te, (a, b)


@pytest.mark.slow
@pytest.mark.golden
@pytest.mark.parametrize("i", [0, 1, 2])
def test_histogram_and_ecdpt_input_match_golden(golden_representations, davis_events, i):
    g = golden_representations
    pe, *_ = golden_window(g, davis_events, i)
    h = jax.jit(functools.partial(R.histogram, height=260, width=346))(pe.x, pe.y, pe.p, pe.valid)
    np.testing.assert_array_equal(np.asarray(h), g["hist"][i])
    assert float(np.asarray(h).sum()) == g["hist_event_count"][i]
    e = np.asarray(jax.jit(R.ecdpt_input)(h))
    np.testing.assert_allclose(e, g["ecdpt_input"][i].transpose(1, 2, 0), rtol=0, atol=1e-6)
    assert (e == g["ecdpt_input"][i].transpose(1, 2, 0)).mean() > 0.999
    # the resized counts: torch's float32 taps reproduced; the remaining differences are
    # 1-2 ulp of the accumulation order (the golden README: 4e-6 with float32 weights).
    r = R.resize_bilinear(h, (224, 224))
    np.testing.assert_allclose(np.asarray(r), g["ecdpt_resized_counts"][i].transpose(1, 2, 0), rtol=3e-7, atol=1e-7)
    # the robust max, as torch.kthvalue picked it
    assert float(R.robust_max(r)) == float(g["ecdpt_robust_max"][i])


@pytest.mark.slow
@pytest.mark.golden
def test_histogram_other_order(golden_representations, davis_events):
    g = golden_representations
    pe, *_ = golden_window(g, davis_events, 0)
    h = R.histogram(pe.x, pe.y, pe.p, pe.valid, height=260, width=346, order="neg_pos")
    np.testing.assert_array_equal(np.asarray(h), g["hist"][0][..., ::-1])


@pytest.mark.golden
@pytest.mark.parametrize("i", [0, 1, 2])
def test_mcts_eventgem_matches_golden(golden_representations, davis_events, i):
    g = golden_representations
    pe, ts, te, _ = golden_window(g, davis_events, i)
    fn = jax.jit(R.mcts, static_argnames=("height", "width", "cfg"))
    m = np.asarray(fn(pe.x, pe.y, pe.t, pe.p, pe.valid, t_end=te - ts, height=260, width=346))
    assert m.shape == tuple(g["mcts_crop_hw"]) + (10,)
    np.testing.assert_allclose(m, g["mcts_eventgem_cropped"][i].transpose(1, 2, 0), rtol=0, atol=2e-7)
    # the same zero pattern: a pixel fired within tau or it did not
    np.testing.assert_array_equal(m == 0, g["mcts_eventgem_cropped"][i].transpose(1, 2, 0) == 0)
    uncropped = np.asarray(fn(pe.x, pe.y, pe.t, pe.p, pe.valid, t_end=te - ts, height=260, width=346,
                              cfg=R.mcts_preset("eventgem", crop_multiple=None)))
    np.testing.assert_allclose(uncropped, g["mcts_eventgem"][i].transpose(1, 2, 0), rtol=0, atol=2e-7)


@pytest.mark.golden
def test_mcts_crop_offsets_match_golden(golden_representations):
    g = golden_representations
    assert R.crop_offsets(240, 346, 40) == tuple(g["mcts_crop_offsets_tlbr"])
    assert R.mcts_output_hw(260, 346, R.MCTS_PRESETS["eventgem"]) == tuple(g["mcts_crop_hw"])
    assert R.crop_offsets(250, 347, 40) == (5, 14, 5, 13)  # odd excess: ceil off the top/left
    with pytest.raises(EventGemError, match="smaller than one 40x40"):
        R.crop_offsets(30, 346, 40)


@pytest.mark.golden
@pytest.mark.parametrize("i", [0, 1, 2])
def test_mcts_superevent_window_matches_golden(golden_representations, davis_events, i):
    g = golden_representations
    pe, ts, te, _ = golden_window(g, davis_events, i)
    cfg = R.MCTS_PRESETS["superevent"]
    m = jax.jit(R.mcts, static_argnames=("height", "width", "cfg"))(
        pe.x, pe.y, pe.t, pe.p, pe.valid, t_end=te - ts, height=260, width=346, cfg=cfg,
        t_origin_us=float(ts - int(g["t0_us"])))
    np.testing.assert_allclose(np.asarray(m), g["mcts_superevent_window"][i], rtol=0, atol=1e-6)
    if i == 0:  # never-fired pixels read 1 - t_ref / 100 ms in the first 100 ms of a recording
        t_ref = float(g["superevent_t_ref_s"][0])
        never = np.asarray(m)[..., 4] == np.asarray(m)[..., 4].min()
        assert abs(float(np.asarray(m)[never, 4].mean()) - (1 - t_ref / 0.1)) < 1e-5


@pytest.mark.slow
@pytest.mark.golden
def test_mcts_superevent_history_matches_golden(golden_representations, davis_events):
    """State carried across windows = a surface fed every event from t0 (events2ts)."""
    g = golden_representations
    cfg = R.MCTS_PRESETS["superevent"]
    t0 = int(g["t0_us"])
    ev = davis_events
    for j, i in enumerate((1, 2)):
        te = int(g["window_bounds_us"][i][1])
        hist = Window(0, t0, te, ev[: int(g["window_event_slices"][i][1])])
        pe = pad_window(hist, 1 << 17)
        stamps = R.superevent_stamps(jnp.zeros((260, 346, 2)), *pe, t_origin_us=0.0, cfg=cfg)
        m = np.asarray(R.surface_from_stamps(stamps, cfg=cfg)).reshape(260, 346, 10)
        np.testing.assert_allclose(m, g["mcts_superevent_history_W1W2"][j], rtol=0, atol=1e-6)


@pytest.mark.slow
@pytest.mark.golden
@pytest.mark.parametrize("i", [0, 1, 2])
def test_tencode_matches_golden(golden_representations, davis_events, i):
    g = golden_representations
    pe, ts, te, (a, b) = golden_window(g, davis_events, i)
    fn = jax.jit(R.tencode, static_argnames=("height", "width", "max_rows"))
    rel = np.asarray(fn(pe.x, pe.y, pe.t, pe.p, pe.valid, height=260, width=346))
    np.testing.assert_allclose(rel, g["tencode_eventgem_reltime"][i].transpose(1, 2, 0), rtol=0, atol=2e-7)
    t_norm = np.zeros(pe.t.shape, np.float32)
    t_norm[: b - a] = R.tencode_compat_times(davis_events.t[a:b])
    compat = np.asarray(fn(pe.x, pe.y, pe.t, pe.p, pe.valid, height=260, width=346, t_norm=t_norm))
    np.testing.assert_array_equal(compat, g["tencode_eventgem"][i].transpose(1, 2, 0))
    np.testing.assert_array_equal(R.tencode_to_uint8(compat), g["tencode_png_u8"][i])
    np.testing.assert_array_equal(R.tencode_depth_input(compat), g["tencode_depth_input"][i].transpose(1, 2, 0))


@pytest.mark.slow
@pytest.mark.golden
def test_tencode_tie_rule_matches_golden(golden_representations):
    g = golden_representations
    e = g["tie_events_xytp"]
    t_us = e[:, 2] // 1000
    x, y, p = (jnp.asarray(e[:, k], jnp.int32) for k in (0, 1, 3))
    valid = jnp.ones(len(e), bool)
    t_rel = jnp.asarray(t_us - t_us.min(), jnp.int32)
    rel = np.asarray(R.tencode(x, y, t_rel, p, valid, height=260, width=346))
    np.testing.assert_allclose(rel, g["tie_tencode_eventgem_reltime"].transpose(1, 2, 0), rtol=0, atol=2e-7)
    compat = np.asarray(R.tencode(x, y, t_rel, p, valid, height=260, width=346,
                                  t_norm=jnp.asarray(R.tencode_compat_times(t_us))))
    np.testing.assert_array_equal(compat, g["tie_tencode_eventgem"].transpose(1, 2, 0))


# --------------------------------------------------------------------------- numpy references


def random_window(seed, n=5000, h=60, w=80, span=50_000, cap=8192):
    rng = np.random.default_rng(seed)
    x = rng.integers(-3, w + 3, n)  # some out of range: must be ignored
    y = rng.integers(-3, h + 3, n)
    t = np.sort(rng.integers(0, span, n))
    p = rng.integers(0, 2, n)
    pad = lambda a: np.concatenate([a, np.zeros(cap - n, a.dtype)]).astype(np.int32)  # noqa: E731
    valid = np.concatenate([np.ones(n, bool), np.zeros(cap - n, bool)])
    return (pad(x), pad(y), pad(t), pad(p), valid), (x, y, t, p)


def np_histogram(x, y, p, h, w):
    ok = (x >= 0) & (x < w) & (y >= 0) & (y < h)
    ch = np.where(p[ok] > 0, 0, 1)
    return np.bincount((y[ok] * w + x[ok]) * 2 + ch, minlength=h * w * 2).reshape(h, w, 2).astype(np.float32)


def np_latest(x, y, t, p, h, w):
    ok = (x >= 0) & (x < w) & (y >= 0) & (y < h)
    out = np.full(h * w * 2, -1, np.int64)
    np.maximum.at(out, (y[ok] * w + x[ok]) * 2 + np.where(p[ok] > 0, 0, 1), t[ok])
    return out.reshape(h, w, 2)


@pytest.mark.parametrize("seed", [0, 1])
def test_histogram_against_bincount(seed):
    pe, (x, y, t, p) = random_window(seed)
    np.testing.assert_array_equal(np.asarray(R.histogram(*pe[:2], pe[3], pe[4], height=60, width=80)),
                                  np_histogram(x, y, p, 60, 80))


@pytest.mark.slow
@pytest.mark.parametrize("seed", [0, 1])
def test_mcts_against_numpy_loop(seed):
    pe, (x, y, t, p) = random_window(seed)
    cfg = R.mcts_preset("eventgem", max_rows=None, crop_multiple=None)
    m = np.asarray(R.mcts(*pe, t_end=50_000, height=60, width=80, cfg=cfg))
    latest = np_latest(x, y, t, p, 60, 80)
    age = (50_000 - latest) * 1e-6
    ref = np.zeros((60, 80, 2, 5))
    for k, tau in enumerate(np.array(cfg.taus_ms) * 1e-3):
        ref[..., k] = np.where((latest >= 0) & (age <= tau), np.exp(-age / tau), 0.0)
    np.testing.assert_allclose(m, ref.reshape(60, 80, 10), rtol=0, atol=1e-6)


@pytest.mark.slow
@pytest.mark.parametrize("seed", [0, 1])
def test_tencode_against_numpy_loop(seed):
    pe, (x, y, t, p) = random_window(seed)
    m = np.asarray(R.tencode(*pe, height=60, width=80, max_rows=50))
    ok = (x >= 0) & (x < 80) & (y >= 0) & (y < 50)
    tmin, tmax = t[ok].min(), t[ok].max()
    ref = np.zeros((50, 80, 3))
    last_t = np.full((50, 80), -1)
    for xi, yi, ti, pi in zip(x[ok], y[ok], t[ok], p[ok]):  # stream order: >= keeps the later tie
        if ti >= last_t[yi, xi]:
            last_t[yi, xi] = ti
            ref[yi, xi] = (pi > 0, 1 - (ti - tmin) / (tmax - tmin), pi == 0)
    np.testing.assert_allclose(m, ref, rtol=0, atol=1e-6)
    fast = np.asarray(R.tencode(*pe, height=60, width=80, max_rows=50, time_ordered=True))
    np.testing.assert_array_equal(fast, m)  # the time-ordered fast path picks the same winners


@pytest.mark.slow
def test_empty_window_is_all_zero():
    cap = 1024
    z = np.zeros(cap, np.int32)
    pe = (z, z, z, z, np.zeros(cap, bool))
    assert not np.asarray(R.histogram(z, z, z, pe[4], height=20, width=30)).any()
    assert not np.asarray(R.mcts(*pe, t_end=50_000, height=20, width=30,
                                 cfg=R.mcts_preset("eventgem", crop_multiple=None))).any()
    assert not np.asarray(R.tencode(*pe, height=20, width=30)).any()
    e = np.asarray(R.ecdpt_input(jnp.zeros((20, 30, 2))))
    np.testing.assert_array_equal(e, -1.0)  # robust max < 1e-6 -> 1, everything maps to -1


@pytest.mark.slow
def test_jit_equals_eager_and_vmap_equals_loop():
    pes = [random_window(s)[0] for s in range(3)]
    batch = tuple(np.stack(f) for f in zip(*pes))
    cfg = R.mcts_preset("eventgem", max_rows=None, crop_multiple=40)
    f = functools.partial(R.mcts, t_end=50_000, height=60, width=80, cfg=cfg)
    with jax.disable_jit():
        eager = [np.asarray(f(*pe)) for pe in pes]
    batched = np.asarray(jax.jit(jax.vmap(f))(*batch))
    for k in range(3):  # XLA fuses exp differently under jit: within 2 float32 ulp of 1
        np.testing.assert_allclose(batched[k], eager[k], rtol=0, atol=2.4e-7)
    tf = functools.partial(R.tencode, height=60, width=80)
    with jax.disable_jit():
        eager_t = np.asarray(tf(*pes[0]))
    np.testing.assert_array_equal(np.asarray(jax.jit(tf)(*pes[0])), eager_t)


def test_exact_div_is_correctly_rounded():
    a = jnp.arange(100_000, dtype=jnp.float32) * 1.37 + 80_000
    ref = np.asarray(a) / np.float32(1e6)
    np.testing.assert_array_equal(np.asarray(jax.jit(lambda v: R.exact_div(v, np.float32(1e6)))(a)), ref)
    batched = jax.jit(jax.vmap(lambda v, d: R.exact_div(v, d)))(jnp.stack([a, a]), jnp.full(2, 1e6, jnp.float32))
    np.testing.assert_array_equal(np.asarray(batched)[1], ref)  # vmap must not bring the rewrite back


def test_bad_configuration_is_a_clear_error():
    with pytest.raises(EventGemError, match="decay"):
        R.MCTSConfig(decay="cubic")
    with pytest.raises(EventGemError, match="taus must be positive"):
        R.mcts_preset("eventgem", taus_ms=(10.0, -1.0))
    with pytest.raises(EventGemError, match="unknown MCTS preset"):
        R.mcts_preset("nope")
    with pytest.raises(EventGemError, match="polarity order"):
        R.histogram(np.zeros(4, np.int32), np.zeros(4, np.int32), np.zeros(4, np.int32), np.ones(4, bool),
                    height=4, width=4, order="up_down")
    with pytest.raises(EventGemError, match=r"histogram \(H, W, 2\)"):
        R.ecdpt_input(jnp.zeros((10, 10, 3)))


# --------------------------------------------------------------------------- the sensor's rows


def _nsavp_recording(path, n=4000, seed=3):
    """An NSAVP-layout DVXplorer file (480x640, ns): one 50 ms window, half its events in rows >= 240."""
    import h5py

    rng = np.random.default_rng(seed)
    t0 = 1_600_000_000_000_000_000
    t = t0 + np.sort(rng.integers(0, 50_000, n)) * 1000  # whole microseconds, in ns
    y = np.concatenate([rng.integers(0, 240, n // 2), rng.integers(240, 480, n - n // 2)])
    rng.shuffle(y)
    x, p = rng.integers(0, 640, n), rng.integers(0, 2, n)
    # one more event 120 ms in, so that the first window is complete (the windowing emits no partial last one)
    ex, ey, et, ep = np.append(x, 5), np.append(y, 5), np.append(t, t0 + 120_000_000), np.append(p, 1)
    with h5py.File(path, "w") as h5:
        g = h5.create_group("events")
        g.attrs["height"], g.attrs["width"] = 480, 640
        g["x_coordinates"], g["y_coordinates"] = ex.astype(np.uint16), ey.astype(np.uint16)
        g["timestamps"], g["polarities"] = et.astype(np.uint64), ep.astype(np.uint8)
        g["timestamps"].attrs["units"] = "nanoseconds"
    return x, y, (t - t.min()) // 1000, p  # us since the window start (the first event)


def _numpy_mcts_tencode(x, y, t, p, h, w, t_end_us=50_000, taus_ms=(10, 20, 30, 40, 50)):
    """EventGeM's MCTS (exp decay, t_ref = window end, [pos x5, neg x5]) and the paper's Tencode, by loops."""
    last = np.full((h, w, 2), -1, np.int64)
    last_any = np.full((h, w), -1, np.int64)
    pol = np.zeros((h, w), np.int64)
    for xi, yi, ti, pi in zip(x, y, t, p):  # time-ordered: the later event wins
        last[yi, xi, 0 if pi else 1] = ti
        last_any[yi, xi], pol[yi, xi] = ti, pi
    mcts = np.zeros((h, w, 10))
    for c in range(2):
        age = (t_end_us - last[..., c]) * 1e-6
        for k, tau in enumerate(taus_ms):
            mcts[..., c * 5 + k] = np.where((last[..., c] >= 0) & (age <= tau / 1000), np.exp(-age / (tau / 1000)), 0)
    fired = last_any >= 0
    g = np.where(fired, 1 - (last_any - t.min()) / (t.max() - t.min()), 0)
    tenc = np.stack([fired & (pol == 1), g, fired & (pol == 0)], -1).astype(np.float64)
    return mcts, tenc


def test_nsavp_representations_keep_every_row(tmp_path):
    """EventGeM builds MCTS and Tencode at the full 480x640 on NSAVP (generate_mcts.py,
    feature_extraction.py); the 240-row cut is the DAVIS346 rule only."""
    from eventgem_jax.events.readers import open_events
    from eventgem_jax.frames.build import KEYPOINT_SPEC, build_frames, depth_spec
    from eventgem_jax.stages.keypoints import default_top_k

    x, y, t, p = _nsavp_recording(tmp_path / "R0_FA0_dvxplorer_left.h5")
    src = open_events(tmp_path / "R0_FA0_dvxplorer_left.h5")
    assert (src.height, src.width) == (480, 640)
    mcts = build_frames(src, KEYPOINT_SPEC, window_us=50_000, max_windows=1).frames
    tenc = build_frames(src, depth_spec(None), window_us=50_000, max_windows=1).frames
    assert mcts.shape == (1, 480, 640, 10) and tenc.shape == (1, 480, 640, 3)
    assert KEYPOINT_SPEC.frame_hw(480, 640) == (480, 640) and default_top_k(480, 640) == 320
    ref_m, ref_t = _numpy_mcts_tencode(x, y, t, p, 480, 640)
    np.testing.assert_allclose(mcts[0], ref_m, rtol=0, atol=1e-5)
    np.testing.assert_allclose(tenc[0], ref_t, rtol=0, atol=1e-6)
    assert (mcts[0, 240:] > 0).sum() > 1000  # the lower half is there
    # A DAVIS346 (260 rows) keeps 240 rows as before: MCTS 240x320 after the crop, Tencode 240x346.
    assert KEYPOINT_SPEC.frame_hw(260, 346) == (240, 320) and depth_spec(None).frame_hw(260, 346) == (240, 346)
    assert R.kept_rows(260, 240) == 240 and R.kept_rows(480, None) == 480 and R.kept_rows(80, "sensor") == 80
    with pytest.raises(EventGemError, match="max_rows"):
        R.mcts_preset("eventgem", max_rows="all")
