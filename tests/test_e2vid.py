"""E2VID port vs the golden fixture (rpg_e2vid @ d0a7c00 run as Event-LAB runs it, seeded weights).

Tolerances: the fixture's suggested ones (``shared/golden/e2vid/README.md``): 1e-5 on voxel
grids, activations and outputs (its fp32-vs-fp64 noise floor is 1.6e-6 / <= 6.4e-6 / 5.1e-7),
and on the 8-bit images at most as many flipped bytes as truncation makes likely
(+-3 on <= 0.01 %; the reference's own fp32/fp64 runs differ in 0-6 pixels a channel).
"""

from __future__ import annotations

import argparse
import subprocess
import sys

import jax.numpy as jnp
import numpy as np
import pytest
from conftest import shared_path

from eventgem_jax.errors import EventGemError
from eventgem_jax.events import Events
from eventgem_jax.frames import voxel
from eventgem_jax.frames.windows import PaddedEvents
from eventgem_jax.stages import e2vid as R

N_EXPORTED = 89_711
H, W = 260, 346


@pytest.fixture(scope="module")
def golden():
    with np.load(shared_path("golden", "e2vid", "cases.npz"), allow_pickle=False) as d:
        return {k: d[k] for k in d.files}


@pytest.fixture(scope="module")
def events():
    with np.load(shared_path("data", "events", "davis346_events.npz")) as e:
        return Events(e["x"][:N_EXPORTED].astype(np.int32), e["y"][:N_EXPORTED].astype(np.int32),
                      e["t"][:N_EXPORTED].astype(np.int64), e["p"][:N_EXPORTED].astype(np.uint8), H, W)


@pytest.fixture(scope="module")
def golden_pth(tmp_path_factory):
    pytest.importorskip("torch")
    out = tmp_path_factory.mktemp("e2vid") / "E2VID_lightweight.pth.tar"
    subprocess.run([sys.executable, str(shared_path("golden", "materialize.py")),
                    str(shared_path("golden", "e2vid", "spec.json")), str(out)], check=True)
    return out


@pytest.fixture(scope="module")
def weights_root(golden_pth, tmp_path_factory):
    """A --weights folder holding e2vid/ (converted from the golden checkpoint)."""
    from weights_convert import e2vid as conv

    root = tmp_path_factory.mktemp("converted")
    conv.run(argparse.Namespace(src=str(golden_pth), dst=str(root / "e2vid"), overwrite=False))
    return root


@pytest.fixture(scope="module")
def model(weights_root):
    from eventgem_jax.models import e2vid

    m, meta = e2vid.load(weights_root / "e2vid")
    assert meta["config"]["norm"] == "BN" and meta["config"]["num_encoders"] == 3  # read from the file
    return m


def _chunks(ev, size=20_000):
    for i in range(0, len(ev), size):
        yield ev[i:i + size]


@pytest.mark.golden
def test_txt_seconds_and_reader_windows(events, golden):
    ts = voxel.txt_seconds(events.t, int(events.t[0]))
    np.testing.assert_array_equal(ts, golden["events_t_txt_s"])  # bit-exact text-file seconds
    wins = list(voxel.eventlab_windows(_chunks(events), window_ms=30))
    got = np.cumsum([0] + [len(ev) for ev, _ in wins])
    np.testing.assert_array_equal(np.stack([got[:-1], got[1:]], 1), golden["window_event_index"])
    np.testing.assert_array_equal([t[-1] for _, t in wins], golden["window_last_t_s"])


@pytest.mark.slow
@pytest.mark.golden
def test_voxel_grid_golden(events, golden):
    ts = golden["events_t_txt_s"]
    mask = voxel.hot_pixel_mask(golden["hot_pixels_xy"], H, W)
    for w, (a, b) in enumerate(golden["window_event_index"]):
        tb, fr = voxel.split_seconds(ts[a:b])
        args = (events.x[None, a:b], events.y[None, a:b], tb[None], fr[None], events.p[None, a:b],
                np.ones((1, b - a), bool))
        if w == 0:
            raw = np.asarray(voxel.voxel_grids_from_bins(*args, height=H, width=W, normalized=False))[0]
            np.testing.assert_allclose(raw.transpose(2, 0, 1), golden["voxel_raw_w0"][0], rtol=0, atol=1e-5)
        norm = np.asarray(voxel.voxel_grids_from_bins(*args, mask, height=H, width=W))[0]
        np.testing.assert_allclose(norm.transpose(2, 0, 1), golden["voxel_norm"][w], rtol=0, atol=1e-5)


@pytest.mark.slow
def test_voxel_grid_int_us_against_numpy_loop():
    rng = np.random.default_rng(0)
    n, h, w = 300, 6, 7
    x, y = rng.integers(0, w, n), rng.integers(0, h, n)
    t = np.sort(rng.integers(0, 10_000, n)).astype(np.int32)
    p = rng.integers(0, 2, n).astype(np.uint8)
    ref = np.zeros((h, w, 5))
    tn = 4 * (t - t[0]) / (t[-1] - t[0])
    for xi, yi, ti, pi in zip(x, y, tn, p):
        b, f, s = int(np.floor(ti)), ti - np.floor(ti), 1.0 if pi else -1.0
        ref[yi, xi, b] += s * (1 - f)
        if b + 1 < 5:
            ref[yi, xi, b + 1] += s * f
    cap = 512
    pad = lambda a, dt: np.concatenate([a, np.zeros(cap - n, a.dtype)]).astype(dt)[None]  # noqa: E731
    ev = PaddedEvents(pad(x, np.int16), pad(y, np.int16), pad(t, np.int32), pad(p, np.uint8),
                      np.concatenate([np.ones(n, bool), np.zeros(cap - n, bool)])[None])
    got = np.asarray(voxel.voxel_grids(ev, height=h, width=w, normalized=False))[0]
    np.testing.assert_allclose(got, ref, rtol=0, atol=2e-6)
    eager = np.asarray(voxel.voxel_grid(PaddedEvents(*(a[0] for a in ev)), height=h, width=w, normalized=False))
    np.testing.assert_allclose(eager, got, rtol=0, atol=1e-6)
    m = ref != 0
    mu = ref.sum() / m.sum()
    ref_n = m * (ref - mu) / np.sqrt((ref ** 2).sum() / m.sum() - mu ** 2)
    np.testing.assert_allclose(np.asarray(voxel.normalize(jnp.asarray(got))), ref_n, rtol=0, atol=1e-5)


def test_unsharp_kernel_and_crop():
    # gkern(5, 1.0) from its definition: sqrt of the outer product of normal-CDF differences.
    from math import erf, sqrt

    xs = np.linspace(-1.3, 1.3, 6)
    k1 = np.diff([0.5 * (1 + erf(v / sqrt(2))) for v in xs])
    k = np.sqrt(np.outer(k1, k1))
    np.testing.assert_allclose(R.gkern(), k / k.sum(), rtol=1e-6)
    full, half = R.Crop(H, W, 3), R.Crop(H // 2, W // 2, 3)
    assert full.padded_hw == (264, 352) and full.pads == ((2, 2), (3, 3)) and full.window == (2, 262, 3, 349)
    assert half.padded_hw == (136, 176) and half.pads == ((3, 3), (2, 1)) and half.window == (3, 133, 2, 175)


@pytest.mark.torch
@pytest.mark.golden
@pytest.mark.slow
def test_network_taps_golden(model, golden):
    vox = jnp.asarray(golden["voxel_norm"].transpose(0, 2, 3, 1))
    st = R.initial_state(model, H, W, compat="event-lab")
    g, hs = st["gray"], st["half"]
    full, half = R.Crop(H, W, 3), R.Crop(H // 2, W // 2, 3)
    for w in range(3):
        img, g, taps = model(full.pad(vox[w][None]), g, intermediates=True)
        np.testing.assert_allclose(np.asarray(img[0, ..., 0]), golden["net_out_grayscale"][w], rtol=0, atol=1e-5)
        if w == 0:
            np.testing.assert_allclose(np.asarray(taps["enc0_h"][0, ..., :8]).transpose(2, 0, 1),
                                       golden["enc0_h_gray_w0_c0_7"], rtol=0, atol=1e-5)
            np.testing.assert_allclose(np.asarray(R.unsharp(img))[0, ..., 0], golden["unsharp_grayscale_w0"][0],
                                       rtol=0, atol=1e-5)
        if w == 1:
            h2, c2 = g[2]
            np.testing.assert_allclose(np.asarray(h2[0, ..., :32]).transpose(2, 0, 1),
                                       golden["state_w1_gray_enc2_h_c0_31"], rtol=0, atol=1e-5)
            np.testing.assert_allclose(np.asarray(c2[0, ..., :32]).transpose(2, 0, 1),
                                       golden["state_w1_gray_enc2_c_c0_31"], rtol=0, atol=1e-5)
        himg, hs = model(half.pad(R.half_lattices(vox[w])), hs)
        for i, ch in enumerate("RGWB"):
            np.testing.assert_allclose(np.asarray(himg[i, ..., 0]), golden[f"net_out_{ch}"][w], rtol=0, atol=1e-5)


def _assert_bytes(got, want, *, max_frac=1e-4, max_diff=3):
    d = np.abs(got.astype(int) - want.astype(int))
    assert d.max() <= max_diff and np.count_nonzero(d) <= max_frac * d.size, (d.max(), np.count_nonzero(d))


@pytest.mark.torch
@pytest.mark.golden
@pytest.mark.slow
def test_reconstruct_stream_eventlab_golden(model, golden, events):
    import cv2

    outs = list(R.reconstruct_stream(model, _chunks(events), window_ms=30, compat="event-lab",
                                     hot_pixels=golden["hot_pixels_xy"], chunk_windows=2))
    frames = np.concatenate([f for f, _, _ in outs])
    assert frames.shape == (3, H, W, 3) and frames.dtype == np.uint8
    np.testing.assert_array_equal(np.concatenate([i["event_end"] for _, i, _ in outs]),
                                  golden["window_event_index"][:, 1])
    _assert_bytes(frames[..., ::-1], golden["saved_png_bgr"])
    gray = np.stack([cv2.imdecode(cv2.imencode(".png", np.ascontiguousarray(f[..., ::-1]))[1], cv2.IMREAD_GRAYSCALE)
                     for f in frames])
    _assert_bytes(gray, golden["eventlab_gray_u8"])
    # The channel passes before the merge.
    vox = jnp.asarray(golden["voxel_norm"].transpose(0, 2, 3, 1))
    out, _ = R.reconstruct_voxels(model, vox, compat="event-lab")
    _assert_bytes(np.asarray(out["gray"]), golden["rescaled_u8_grayscale"])
    for i, ch in enumerate("RGWB"):
        _assert_bytes(np.asarray(out["half"][:, i]), golden[f"rescaled_u8_{ch}"])
    # The default mode's grayscale pass is the compat mode's grayscale pass.
    plain, _ = R.reconstruct_voxels(model, vox)
    np.testing.assert_array_equal(np.asarray(plain["gray"]), np.asarray(out["gray"]))


@pytest.mark.golden
@pytest.mark.torch
@pytest.mark.slow
def test_reconstruct_stream_grid_mode_and_state_chunks(model, events):
    a = list(R.reconstruct_stream(model, _chunks(events), window_ms=30, chunk_windows=1))
    b = list(R.reconstruct_stream(model, _chunks(events), window_ms=30, chunk_windows=8))
    fa, fb = np.concatenate([f for f, _, _ in a]), np.concatenate([f for f, _, _ in b])
    n = int((events.t[-1] - events.t[0]) // 30_000)  # the project's grid: trailing partial window dropped
    assert fa.shape == (n, H, W) and fa.dtype == np.uint8
    _assert_bytes(fa, fb, max_frac=1e-4, max_diff=1)  # state carried across jit calls
    np.testing.assert_array_equal(np.concatenate([i["t_end_us"] for _, i, _ in a]),
                                  int(events.t[0]) + 30_000 * np.arange(1, n + 1))


@pytest.mark.slow
@pytest.mark.golden
@pytest.mark.torch
def test_bad_inputs(model, events):
    with pytest.raises(EventGemError, match="shorter than one"):
        list(R.reconstruct_stream(model, _chunks(events[:1000]), window_ms=30, compat="event-lab"))
    with pytest.raises(EventGemError, match="shorter than one"):
        list(R.reconstruct_stream(model, _chunks(events[:1000]), window_ms=30))
    gap = Events(events.x[:20], events.y[:20], np.concatenate([events.t[:10], events.t[:10] + 500_000]),
                 events.p[:20], H, W)
    with pytest.raises(EventGemError, match="holds no events"):
        list(R.reconstruct_stream(model, [gap], window_ms=30))
    with pytest.raises(EventGemError, match="empty window"):
        voxel.split_seconds(np.zeros(0))
    with pytest.raises(EventGemError, match="compat mode"):
        R.reconstruct_voxels(model, np.zeros((1, 8, 8, 5), np.float32), compat="vid2e")
    with pytest.raises(EventGemError, match=r"\(T, H, W, 5\)"):
        R.reconstruct_voxels(model, np.zeros((8, 8, 5), np.float32))
    with pytest.raises(EventGemError, match="outside"):
        voxel.hot_pixel_mask([[346, 0]], H, W)


@pytest.mark.slow
@pytest.mark.golden
@pytest.mark.torch
def test_converter_bad_checkpoints(golden_pth, tmp_path):
    import torch

    from weights_convert import e2vid as conv
    from weights_convert.core import ConversionError, load_torch_checkpoint, to_numpy_state_dict

    obj = load_torch_checkpoint(golden_pth)
    cfg = conv.read_config(obj, "x")
    sd = to_numpy_state_dict(obj["state_dict"], "x", containers=())
    missing = dict(sd)
    del missing["unetrecurrent.encoders.1.recurrent_block.Gates.weight"]
    with pytest.raises(ConversionError, match=r"1 missing key\(s\).*encoders\.1\.recurrent_block\.Gates\.weight"):
        conv.convert_state_dict(missing, cfg)
    bad = dict(sd, **{"unetrecurrent.pred.conv2d.weight": np.zeros((1, 16, 1, 1), np.float32)})
    with pytest.raises(ConversionError, match=r"shape mismatch.*pred\.conv2d\.weight"):
        conv.convert_state_dict(bad, cfg)
    with pytest.raises(ConversionError, match="not an E2VID checkpoint"):
        conv.convert_state_dict({"layer4.0.conv1.weight": np.zeros((1,), np.float32)}, cfg)
    with pytest.raises(ConversionError, match="arch 'E2VID' is not"):
        conv.read_config(dict(obj, arch="E2VID"), "x")
    with pytest.raises(ConversionError, match="not an E2VID checkpoint"):
        conv.read_config({"state_dict_ema": {}}, "x")
    # Another model's file (an AP-GeM-shaped state dict) through the command.
    other = tmp_path / "resnet.pt"
    torch.save({"state_dict": {"conv1.weight": torch.zeros(64, 3, 7, 7)}, "model_options": {"arch": "resnet101_rmac"}},
               other)
    with pytest.raises(ConversionError, match="not an E2VID checkpoint"):
        conv.run(argparse.Namespace(src=str(other), dst=str(tmp_path / "out"), overwrite=False))
    # The config is read from the file: a norm-less config wants conv biases the file lacks.
    with pytest.raises(ConversionError, match="missing key"):
        conv.convert_state_dict(sd, conv.read_config(dict(obj, model=dict(obj["model"], norm=None)), "x"))


@pytest.mark.torch
@pytest.mark.golden
@pytest.mark.slow
def test_cli_reconstruct_eventlab(weights_root, golden, tmp_path):
    import cv2

    from eventgem_jax.cli import main

    hot = tmp_path / "hot.txt"
    hot.write_text("".join(f"{x}, {y}\n" for x, y in golden["hot_pixels_xy"]))
    out = tmp_path / "frames.npz"
    rc = main(["reconstruct", str(shared_path("data", "events", "davis346_events.npz")), "--weights", str(weights_root),
               "--out", str(out), "--png", str(tmp_path / "png"), "--compat", "event-lab", "--window-ms", "30",
               "--hot-pixels", str(hot), "--quiet"])
    assert rc == 0
    with np.load(out) as d:
        frames, event_end = d["frames"], d["event_end"]
    # The reader is causal: the first three windows of the whole file are the fixture's.
    assert frames.ndim == 4 and len(frames) >= 3
    np.testing.assert_array_equal(event_end[:3], golden["window_event_index"][:, 1])
    _assert_bytes(frames[:3, ..., ::-1], golden["saved_png_bgr"])
    png = cv2.imread(str(tmp_path / "png" / str(golden["png_names"][0])), cv2.IMREAD_COLOR)
    np.testing.assert_array_equal(png, frames[0, ..., ::-1])
    assert main(["reconstruct", str(shared_path("data", "events", "davis346_events.npz")), "--weights",
                 str(tmp_path), "--out", str(tmp_path / "x.npz"), "--quiet"]) == 2  # no weights there: clear error
