"""Keypoint extraction (pure functions) and the ``eventgem keypoints`` command.

References: a numpy NMS / stable-sort top-k written from the description of SuperEvent's
``fast_nms``, and torch's own ``interpolate(bilinear, align_corners=False)`` for the
descriptor sampling. Extraction tests use small maps; the CLI tests use 40x80 frames (the
smallest size the network takes with a 2:1 aspect) and the golden random weights.
"""

from __future__ import annotations

import subprocess
import sys

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import REPO, shared_path


def numpy_reference(prob, k, *, box=5, threshold=1e-6):
    """fast_nms(prob, top_k=k) restated: -inf-padded box max, equality, > threshold, stable
    descending sort of the row-major candidates, first k."""
    h, w = prob.shape
    r = box // 2
    pad = np.full((h + 2 * r, w + 2 * r), -np.inf, prob.dtype)
    pad[r:r + h, r:r + w] = prob
    pooled = np.max([pad[i:i + h, j:j + w] for i in range(box) for j in range(box)], axis=0)
    rows, cols = np.nonzero((prob == pooled) & (prob > threshold))
    s = prob[rows, cols]
    order = np.argsort(-s, kind="stable")[:k]
    return np.stack([rows[order], cols[order]], -1), s[order]


def random_prob(seed, h=40, w=56, levels=None):
    rng = np.random.default_rng(seed)
    p = rng.random((h, w)).astype(np.float32) * 0.03
    if levels:  # quantised: many exact ties and plateaus
        p = np.round(p * levels) / levels
    return p


@pytest.mark.parametrize("seed,levels", [(0, None), (1, None), (2, 8), (3, 3)])
def test_top_k_matches_numpy_reference(seed, levels):
    from eventgem_jax.stages.keypoints import top_k_keypoints

    prob = random_prob(seed, levels=levels)
    k = 60
    rc, scores, valid = jax.jit(top_k_keypoints, static_argnames="k")(jnp.asarray(prob), k=k)
    want_rc, want_s = numpy_reference(prob, k)
    n = len(want_s)
    assert int(valid.sum()) == n and valid[:n].all()
    np.testing.assert_array_equal(np.asarray(rc)[:n], want_rc)  # order too: ties in row-major order
    np.testing.assert_array_equal(np.asarray(scores)[:n], want_s)


def test_plateaus_survive_nms():
    from eventgem_jax.stages.keypoints import nms_mask, top_k_keypoints

    prob = np.zeros((20, 20), np.float32)
    prob[5:7, 5:8] = 0.5  # a 2x3 plateau: every pixel equals its 5x5 max
    prob[15, 15] = 0.7
    prob[15, 13] = 0.6  # suppressed by its neighbour
    m = np.asarray(nms_mask(jnp.asarray(prob)))
    assert m[5:7, 5:8].all() and m[15, 15] and not m[15, 13]
    rc, scores, valid = top_k_keypoints(jnp.asarray(prob), k=10)
    assert int(valid.sum()) == 7
    np.testing.assert_array_equal(np.asarray(rc)[:7], [[15, 15], [5, 5], [5, 6], [5, 7], [6, 5], [6, 6], [6, 7]])
    # Fewer than k candidates: the rest is invalid and zero.
    assert not np.asarray(valid)[7:].any()
    assert (np.asarray(rc)[7:] == 0).all() and (np.asarray(scores)[7:] == 0).all()


def test_threshold_is_strict():
    from eventgem_jax.stages.keypoints import top_k_keypoints

    prob = np.zeros((10, 10), np.float32)
    prob[2, 2], prob[7, 7] = 1e-6, 2e-6
    rc, _, valid = top_k_keypoints(jnp.asarray(prob), k=4)
    assert int(valid.sum()) == 1 and tuple(np.asarray(rc)[0]) == (7, 7)


@pytest.mark.slow
@pytest.mark.torch
def test_descriptor_sampling_equals_torch_upsample_then_lookup():
    """Bilinear taps on the coarse grid == F.interpolate(x8, bilinear) then / (||d|| + 1e-6),
    read at the pixel, then F.normalize (EventGeM), within 1e-6 (fp32 rounding only)."""
    import torch
    import torch.nn.functional as F

    from eventgem_jax.stages.keypoints import dense_descriptors, sample_descriptors

    rng = np.random.default_rng(0)
    raw = rng.standard_normal((5, 7, 16)).astype(np.float32)
    rc = np.stack(np.meshgrid(np.arange(40), np.arange(56), indexing="ij"), -1).reshape(-1, 2)
    rc = np.concatenate([rc[rng.choice(len(rc), 200, replace=False)], [[0, 0], [39, 55], [0, 55], [39, 0]]])
    t = F.interpolate(torch.from_numpy(raw.transpose(2, 0, 1))[None], scale_factor=8, mode="bilinear")
    t = t / ((t * t).sum(1, keepdim=True).sqrt() + 1e-6)
    ref = F.normalize(t[0, :, rc[:, 0], rc[:, 1]].T, p=2, dim=1).numpy()
    got = np.asarray(jax.jit(sample_descriptors)(jnp.asarray(raw), jnp.asarray(rc, jnp.int32)))
    np.testing.assert_allclose(got, ref, rtol=0, atol=1e-6)
    dense = np.asarray(dense_descriptors(jnp.asarray(raw)))
    np.testing.assert_allclose(dense, t[0].numpy().transpose(1, 2, 0), rtol=0, atol=1e-6)


@pytest.mark.slow
def test_extract_offsets_jit_eager_and_vmap():
    from eventgem_jax.stages.keypoints import extract, extract_batch

    rng = np.random.default_rng(4)
    prob = np.stack([random_prob(s) for s in range(3)])
    raw = rng.standard_normal((3, 5, 7, 16)).astype(np.float32)
    batch = extract_batch(jnp.asarray(prob), jnp.asarray(raw), k=30, offset=(10, 13))
    for i in range(3):
        eager = extract(jnp.asarray(prob[i]), jnp.asarray(raw[i]), k=30, offset=(10, 13))
        for key in ("keypoints", "scores", "valid"):
            np.testing.assert_array_equal(np.asarray(batch[key][i]), np.asarray(eager[key]))
        # Descriptors: fused vs op-by-op float32 may differ in the last bit.
        np.testing.assert_allclose(np.asarray(batch["descriptors"][i]), np.asarray(eager["descriptors"]), rtol=0,
                                   atol=1e-6)
        want_rc, _ = numpy_reference(prob[i], 30)
        np.testing.assert_array_equal(np.asarray(batch["keypoints"][i]), np.stack([want_rc[:, 1] + 13,
                                                                                   want_rc[:, 0] + 10], -1))
    assert batch["keypoints"].dtype == jnp.float32 and batch["valid"].dtype == jnp.bool_


def test_top_k_larger_than_map():
    from eventgem_jax.errors import EventGemError
    from eventgem_jax.stages.keypoints import top_k_keypoints

    with pytest.raises(EventGemError, match="exceeds"):
        top_k_keypoints(jnp.zeros((4, 4)), k=17)


# --------------------------------------------------------------------------- CLI


def _cli(*args):
    return subprocess.run([sys.executable, "-m", "eventgem_jax", *map(str, args)], capture_output=True, text=True,
                          cwd=REPO, check=False)


def _frames_file(path, frames, kind="mcts decay=exp taus_ms=10,20,30,40,50 t_ref=window_end order=pos_neg "
                                     "max_rows=240 crop_multiple=40 history=False"):
    n = len(frames)
    np.savez(path, frames=frames.astype(np.float32), t_start_us=np.arange(n, dtype=np.int64) * 50_000,
             t_end_us=np.arange(1, n + 1, dtype=np.int64) * 50_000, kind=np.array(kind))


@pytest.mark.slow
@pytest.mark.golden
@pytest.mark.torch
def test_cli_frames_file(tmp_path, superevent_weights, superevent_model):
    from eventgem_jax.cli import main
    from eventgem_jax.stages.keypoints import KeypointExtractor

    rng = np.random.default_rng(0)
    frames = (rng.random((3, 40, 80, 10)) < 0.1).astype(np.float32) * rng.random((3, 40, 80, 10)).astype(np.float32)
    src = tmp_path / "frames.npz"
    _frames_file(src, frames)
    out = tmp_path / "kp.npz"
    assert main(["keypoints", str(src), "--weights", str(superevent_weights), "--out", str(out), "--png",
                 str(tmp_path / "png"), "--batch-size", "2", "--crop-offset", "10,13", "--quiet"]) == 0
    with np.load(out) as d:
        got = {k: d[k] for k in d.files}
    assert sorted(got) == ["descriptors", "keypoints", "scores", "t_end_us", "t_start_us", "valid"]
    k = 40  # max(40, 80) // 2
    assert got["keypoints"].shape == (3, k, 2) and got["keypoints"].dtype == np.float32
    assert got["scores"].shape == (3, k) and got["descriptors"].shape == (3, k, 256)
    assert got["descriptors"].dtype == np.float32 and got["valid"].dtype == bool
    np.testing.assert_array_equal(got["t_start_us"], [0, 50_000, 100_000])
    ex = KeypointExtractor(superevent_model, offset=(10, 13))  # the CLI's batches: 2, then 1 padded to 2
    parts = [ex(frames[:2]), ex(np.concatenate([frames[2:], np.zeros_like(frames[2:])]))]
    want = {k: np.concatenate([parts[0][k], parts[1][k][:1]]) for k in parts[0]}
    for key in ("keypoints", "valid"):
        np.testing.assert_array_equal(got[key], want[key])
    np.testing.assert_allclose(got["descriptors"], want["descriptors"], rtol=0, atol=1e-6)
    assert sorted(p.name for p in (tmp_path / "png").iterdir()) == [f"keypoints_{i:06d}.png" for i in range(3)]


@pytest.mark.slow
@pytest.mark.golden
@pytest.mark.torch
def test_batch_equals_windows_one_by_one(superevent_model):
    """A batch runs its windows two a step as independent graphs (batching.map_pairs) plus an
    odd one out: a batch of 3 gives each window exactly what it gives alone."""
    from eventgem_jax.stages.keypoints import KeypointExtractor

    rng = np.random.default_rng(1)
    frames = (rng.random((3, 40, 80, 10)) < 0.1).astype(np.float32) * rng.random((3, 40, 80, 10)).astype(np.float32)
    ex = KeypointExtractor(superevent_model, offset=(10, 13))
    batch = ex(frames)
    for i in range(3):
        alone = ex(frames[i:i + 1])
        for key in batch:
            np.testing.assert_array_equal(batch[key][i:i + 1], alone[key], err_msg=f"window {i} {key}")
    assert not np.array_equal(batch["keypoints"][0], batch["keypoints"][1])  # the windows differ


@pytest.mark.slow
@pytest.mark.golden
@pytest.mark.torch
@pytest.mark.parametrize("shape,match", [((2, 40, 80, 8), "needs 10 input channels"),
                                         ((2, 50, 80, 10), "not a multiple of 40")])
def test_cli_bad_frames(tmp_path, superevent_weights, shape, match, capsys):
    from eventgem_jax.cli import main

    src = tmp_path / "frames.npz"
    _frames_file(src, np.zeros(shape, np.float32))
    assert main(["keypoints", str(src), "--weights", str(superevent_weights), "--out", str(tmp_path / "kp.npz")]) == 2
    err = capsys.readouterr().err
    assert err.startswith("eventgem: error: ") and err.count("\n") == 1 and match in err, err
    assert not (tmp_path / "kp.npz").exists()


@pytest.mark.slow
def test_cli_bad_weights_dir(tmp_path):
    src = tmp_path / "frames.npz"
    _frames_file(src, np.zeros((1, 40, 80, 10), np.float32))
    r = _cli("keypoints", src, "--weights", tmp_path / "missing", "--out", tmp_path / "kp.npz")
    assert r.returncode == 2 and r.stderr.count("\n") == 1 and "no such weights directory" in r.stderr


@pytest.mark.slow
@pytest.mark.golden
@pytest.mark.torch
def test_cli_nan_frames(tmp_path, superevent_weights, capsys):
    from eventgem_jax.cli import main

    src = tmp_path / "frames.npz"
    f = np.zeros((2, 40, 80, 10), np.float32)
    f[0, 0, 0, 0] = np.nan
    _frames_file(src, f)
    assert main(["keypoints", str(src), "--weights", str(superevent_weights), "--out", str(tmp_path / "kp.npz")]) == 2
    assert "frame 0 holds NaN" in capsys.readouterr().err


@pytest.mark.slow
@pytest.mark.golden
@pytest.mark.torch
def test_cli_superevent_time_surface(tmp_path, superevent_weights):
    ts = shared_path("data", "superevent_examples", "ddd20", "rec1499023756", "time_surfaces", "00000867.npz")
    from eventgem_jax.cli import main

    out = tmp_path / "kp.npz"
    assert main(["keypoints", str(ts), "--weights", str(superevent_weights), "--out", str(out), "--quiet"]) == 0
    golden = shared_path("golden", "superevent", "cases.npz")
    with np.load(out) as d, np.load(golden) as g:
        assert set(map(tuple, d["keypoints"][0].tolist())) == set(map(tuple, g["case0_kpts_xy_full"].tolist()))


@pytest.mark.slow
@pytest.mark.golden
@pytest.mark.torch
def test_cli_event_recording(tmp_path, superevent_weights):
    """A real DAVIS346 recording: EventGeM's MCTS per 50 ms window (240x320, left offset 13)."""
    from eventgem_jax.cli import main

    rec = shared_path("data", "events", "davis346_events.npz")
    out = tmp_path / "kp.npz"
    assert main(["keypoints", str(rec), "--weights", str(superevent_weights), "--out", str(out), "--max-windows", "1",
                 "--batch-size", "1", "--quiet"]) == 0
    with np.load(out) as d, np.load(rec) as ev:
        assert d["keypoints"].shape == (1, 160, 2) and d["valid"].all()
        x, y = d["keypoints"][0].T
        assert (x >= 13).all() and (x < 333).all() and (y >= 0).all() and (y < 240).all()
        assert d["t_start_us"][0] == ev["t"][0] and d["t_end_us"][0] == ev["t"][0] + 50_000


@pytest.mark.slow
@pytest.mark.golden
@pytest.mark.torch
def test_frames_file_from_represent_keeps_sensor_coordinates(tmp_path, superevent_weights):
    """`represent --kind mcts` records the crop offset, so keypoints from its frames file are
    the same as keypoints straight from the recording (full sensor frame, +13 columns)."""
    from eventgem_jax.cli import main

    rec = shared_path("data", "events", "davis346_events.npz")
    frames = tmp_path / "mcts.npz"
    assert main(["represent", str(rec), "--kind", "mcts", "--max-windows", "1", "--out", str(frames), "--quiet"]) == 0
    with np.load(frames) as d:
        assert tuple(d["crop_offset"]) == (0, 13) and tuple(d["sensor_hw"]) == (260, 346)
    a, b = tmp_path / "a.npz", tmp_path / "b.npz"
    assert main(["keypoints", str(frames), "--weights", str(superevent_weights), "--out", str(a), "--batch-size", "1",
                 "--quiet"]) == 0
    assert main(["keypoints", str(rec), "--weights", str(superevent_weights), "--out", str(b), "--max-windows", "1",
                 "--batch-size", "1", "--quiet"]) == 0
    with np.load(a) as da, np.load(b) as db:
        np.testing.assert_array_equal(da["keypoints"], db["keypoints"])
        np.testing.assert_allclose(da["descriptors"], db["descriptors"], rtol=0, atol=1e-6)
