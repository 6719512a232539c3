"""SuperEvent port vs the golden fixture (authors' code @ 7d71ec5, random fan-in weights).

Tolerances: the golden README states the fp32-vs-fp64 noise floor per output (max over its
three cases). Two correct fp32 implementations can each sit that far from the fp64 result
in opposite directions, so they may differ by 2x the floor; different reduction orders
(XLA vs ATen) add a little more. Every tolerance below is 5x the stated floor, far under
the smallest porting mistake the README measures (tanh GELU moves the FPN output by
3.6e-4, 250x its floor; a q/k swap by 0.65).
"""

from __future__ import annotations

import io
import json
import pickle
import subprocess
import sys
import zipfile

import numpy as np
import pytest
from conftest import REPO, shared_path

FLOOR = {  # golden/superevent/README.md, "fp32 vs fp64 noise floor"
    "backbone_s1": 2.7e-6, "backbone_s2": 4.7e-6, "backbone_s3": 5.3e-6, "fpn": 1.4e-6, "logits": 6.6e-7,
    "prob": 1.7e-8, "scores": 1.6e-8, "descriptors_raw": 7.3e-7, "descriptors_dense": 2.3e-7, "desc_sampled": 2e-7,
}
TOL = {k: 5 * v for k, v in FLOOR.items()}
OFFSET = (10, 13)  # meta_crop_offsets_top_left


def nchw(a):
    return np.asarray(a).transpose(0, 3, 1, 2)


@pytest.fixture(scope="session")
def golden():
    with np.load(shared_path("golden", "superevent", "cases.npz"), allow_pickle=False) as d:
        return {k: d[k] for k in d.files}


@pytest.fixture(scope="session")
def outputs(superevent_model, golden):
    """All three golden cases in one batch, with intermediates."""
    from eventgem_jax.models import superevent as S

    x = np.concatenate([golden[f"case{i}_input"] for i in range(3)]).transpose(0, 2, 3, 1)
    out = S.forward(superevent_model, x, intermediates=True)
    return {k: (v if k == "stages" else np.asarray(v)) for k, v in out.items()}


@pytest.fixture(scope="session")
def torch_sd(superevent_pth):
    from weights_convert.core import load_torch_checkpoint, to_numpy_state_dict

    return to_numpy_state_dict(load_torch_checkpoint(superevent_pth), "golden", containers=())


# --------------------------------------------------------------------------- converter


@pytest.mark.golden
@pytest.mark.torch
def test_converter_metadata_and_param_count(superevent_weights, superevent_pth, golden):
    from eventgem_jax.models import superevent as S
    from weights_convert.core import sha256_file

    meta = json.loads((superevent_weights / "eventgem_weights.json").read_text())
    assert meta["model"] == "superevent"
    assert meta["source_sha256"] == sha256_file(superevent_pth)
    assert S.SuperEventConfig.from_dict(meta["config"]) == S.SuperEventConfig()
    assert S.count_params() == int(golden["meta_param_count"]) == 1_535_683


@pytest.mark.golden
@pytest.mark.torch
def test_converter_carries_batchnorm_statistics(torch_sd):
    from weights_convert.superevent import convert_state_dict

    p = convert_state_dict(torch_sd)
    bn = p["fpn"]["C3_n"]["1"]["m"]["0"]["conv2"]["bn"]
    np.testing.assert_array_equal(bn["mean"], torch_sd["fpn.C3_n.1.m.0.conv2.bn.running_mean"])
    np.testing.assert_array_equal(bn["var"], torch_sd["fpn.C3_n.1.m.0.conv2.bn.running_var"])
    np.testing.assert_array_equal(p["detector"]["layers"]["0"]["layers"]["0"]["kernel"],
                                  torch_sd["detector.layers.0.layers.0.weight"].transpose(2, 3, 1, 0))
    qkv = p["backbone"]["stages"]["2"]["att_blocks"]["0"]["att_grid"]["self_attn"]["qkv"]["kernel"]
    np.testing.assert_array_equal(qkv, torch_sd["backbone.stages.2.att_blocks.0.att_grid.self_attn.qkv.weight"].T)
    assert "norm1" not in p["backbone"]["stages"]["0"]["att_blocks"]["0"]["att_window"]


@pytest.mark.golden
@pytest.mark.torch
@pytest.mark.parametrize("case", ["missing", "extra", "shape", "dustbin", "other_model"])
def test_converter_rejects_bad_checkpoints(torch_sd, case):
    from weights_convert.core import ConversionError
    from weights_convert.superevent import convert_state_dict

    sd = dict(torch_sd)
    if case == "missing":
        del sd["fpn.bu_conv.1.bn.running_var"]
        match = r"1 missing key\(s\): \['fpn\.bu_conv\.1\.bn\.running_var'\]"
    elif case == "extra":
        sd["backbone.stages.0.mask_token"] = np.zeros((1, 1, 1, 32), np.float32)
        match = r"1 unexpected key\(s\): \['backbone\.stages\.0\.mask_token'\]"
    elif case == "shape":
        sd["descriptor.layers.1.layers.0.weight"] = np.zeros((128, 256, 1, 1), np.float32)
        match = r"1 shape mismatch"
    elif case == "dustbin":
        sd["detector.remove_dustbin.indices"] = np.arange(1, 65)
        match = r"remove_dustbin\.indices must be 0\.\.63"
    else:
        sd = {"encoder_q.patch_embed.proj.weight": np.zeros((384, 2, 16, 16), np.float32)}
        match = r"not a SuperEvent checkpoint"
    with pytest.raises(ConversionError, match=match) as exc:
        convert_state_dict(sd)
    assert "\n" not in str(exc.value)


@pytest.mark.slow
@pytest.mark.golden
@pytest.mark.torch
def test_converter_cli_one_line_error(tmp_path, torch_sd):
    import torch

    bad = tmp_path / "bad.pth"
    sd = {k: torch.from_numpy(np.asarray(v)) for k, v in torch_sd.items() if k != "fpn.C3_p.0.conv3.bn.bias"}
    torch.save(sd, bad)
    r = subprocess.run([sys.executable, "-m", "weights_convert", "superevent", str(bad), str(tmp_path / "out")],
                       capture_output=True, text=True, cwd=REPO, check=False)
    assert r.returncode == 2
    assert r.stderr.count("\n") == 1 and "fpn.C3_p.0.conv3.bn.bias" in r.stderr
    assert not (tmp_path / "out").exists()


@pytest.mark.golden
@pytest.mark.torch
def test_load_rejects_wrong_weights_dir(tmp_path, superevent_weights):
    import shutil

    from eventgem_jax.errors import EventGemError
    from eventgem_jax.models import superevent as S

    with pytest.raises(EventGemError, match="no such weights directory"):
        S.load(tmp_path / "nope")
    other = tmp_path / "other"
    shutil.copytree(superevent_weights, other)
    meta = json.loads((other / "eventgem_weights.json").read_text())
    meta["model"] = "ecdpt"
    (other / "eventgem_weights.json").write_text(json.dumps(meta))
    with pytest.raises(EventGemError, match="holds weights for model 'ecdpt', not 'superevent'"):
        S.load(other)


# --------------------------------------------------------------------------- parity, layer by layer


@pytest.mark.slow
@pytest.mark.golden
@pytest.mark.torch
def test_backbone_stages(outputs, golden):
    s1, s2, s3 = (nchw(s) for s in outputs["stages"])
    assert s1.shape == (3, 32, 120, 160) and s2.shape == (3, 64, 60, 80) and s3.shape == (3, 128, 30, 40)
    np.testing.assert_allclose(s1[:1, :, 40:80, 48:112], golden["case0_backbone_s1_win"], rtol=0, atol=TOL["backbone_s1"])
    np.testing.assert_allclose(s2[:1, :, 20:40, 24:56], golden["case0_backbone_s2_win"], rtol=0, atol=TOL["backbone_s2"])
    np.testing.assert_allclose(s3[:1], golden["case0_backbone_s3"], rtol=0, atol=TOL["backbone_s3"])


@pytest.mark.slow
@pytest.mark.golden
@pytest.mark.torch
def test_fpn(outputs, golden):
    np.testing.assert_allclose(nchw(outputs["fpn"])[:1], golden["case0_fpn"], rtol=0, atol=TOL["fpn"])


@pytest.mark.slow
@pytest.mark.golden
@pytest.mark.torch
@pytest.mark.parametrize("i", [0, 1, 2])
def test_detector_logits_and_prob(outputs, golden, i):
    np.testing.assert_allclose(nchw(outputs["logits"])[i:i + 1], golden[f"case{i}_logits"], rtol=0, atol=TOL["logits"])
    np.testing.assert_allclose(outputs["prob"][i:i + 1], golden[f"case{i}_prob"], rtol=0, atol=TOL["prob"])


@pytest.mark.slow
@pytest.mark.golden
@pytest.mark.torch
def test_descriptors_raw_and_dense(outputs, golden):
    from eventgem_jax.stages.keypoints import dense_descriptors

    raw = outputs["descriptors_raw"]
    np.testing.assert_allclose(nchw(raw)[:1], golden["case0_descriptors_raw"], rtol=0, atol=TOL["descriptors_raw"])
    dense = np.asarray(dense_descriptors(raw[0])).transpose(2, 0, 1)[None]
    np.testing.assert_allclose(dense[..., :12, :12], golden["case0_descriptors_dense_tl12"], rtol=0,
                               atol=TOL["descriptors_dense"])
    np.testing.assert_allclose(dense[..., 228:, 308:], golden["case0_descriptors_dense_br12"], rtol=0,
                               atol=TOL["descriptors_dense"])


@pytest.fixture(scope="session")
def golden_keypoints(superevent_model, golden):
    from eventgem_jax.stages.keypoints import KeypointExtractor

    x = np.concatenate([golden[f"case{i}_input"] for i in range(3)]).transpose(0, 2, 3, 1)
    return KeypointExtractor(superevent_model, offset=OFFSET)(x)


@pytest.mark.slow
@pytest.mark.golden
@pytest.mark.torch
@pytest.mark.parametrize("i", [0, 1, 2])
def test_keypoints_match_golden(golden_keypoints, golden, i):
    """Sets of (x, y) equal (the README's smallest cut-off gap, 2.1e-6, is 120x the prob floor,
    and it records no exact ties); scores and descriptors compared after aligning by position."""
    out = {k: v[i] for k, v in golden_keypoints.items()}
    assert out["keypoints"].shape == (160, 2) and out["descriptors"].shape == (160, 256)
    assert out["valid"].all()
    want = golden[f"case{i}_kpts_xy_full"]
    assert set(map(tuple, out["keypoints"].tolist())) == set(map(tuple, want.tolist()))
    np.testing.assert_array_equal(want, np.stack([golden[f"case{i}_kpts_rc"][:, 1] + OFFSET[1],
                                                  golden[f"case{i}_kpts_rc"][:, 0] + OFFSET[0]], -1))
    mine = np.lexsort(out["keypoints"].T)
    ref = np.lexsort(want.T)
    np.testing.assert_allclose(out["scores"][mine], golden[f"case{i}_scores"][ref], rtol=0, atol=TOL["scores"])
    np.testing.assert_allclose(out["descriptors"][mine], golden[f"case{i}_desc_sampled"][ref], rtol=0,
                               atol=TOL["desc_sampled"])
    np.testing.assert_allclose(np.linalg.norm(out["descriptors"], axis=-1), 1.0, atol=1e-6)
    # Scores come out sorted descending, as the reference's torch.sort.
    assert np.all(np.diff(out["scores"]) <= 0)


# --------------------------------------------------------------------------- real SuperEvent inputs


def _ts_files():
    root = shared_path("data", "superevent_examples")
    return sorted(root.glob("*/*/time_surfaces/*.npz"))


@pytest.mark.golden
def test_time_surface_loader_matches_golden_inputs(golden):
    from eventgem_jax.frames.superevent_ts import load_time_surface

    root = shared_path("data", "superevent_examples")
    for i, rel in [(0, "ddd20/rec1499023756/time_surfaces/00000867.npz"),
                   (1, "fpv/indoor_45_14_davis_with_gt/time_surfaces/00001566.npz")]:
        ts = load_time_surface(root / rel)
        assert ts.shape == (260, 346, 10) and ts.dtype == np.float32
        np.testing.assert_array_equal(ts[10:250, 13:333].transpose(2, 0, 1)[None], golden[f"case{i}_input"])


def _npz_with_object(tmp_path, payload):
    buf = io.BytesIO()
    arr = np.empty(1, object)
    arr[0] = payload
    np.lib.format.write_array(buf, arr, allow_pickle=True)
    p = tmp_path / "evil.npz"
    with zipfile.ZipFile(p, "w") as z:
        for k in ("data", "indices", "indptr", "shapes"):
            z.writestr(f"{k}.npy", buf.getvalue())
    return p


class _Boom:
    def __reduce__(self):
        return (print, ("PWNED",))


@pytest.mark.parametrize("payload", [_Boom(), {"a": 1}, "text"])
def test_time_surface_loader_refuses_non_arrays(tmp_path, payload, capsys):
    from eventgem_jax.errors import EventGemError
    from eventgem_jax.frames.superevent_ts import load_time_surface

    p = _npz_with_object(tmp_path, payload)
    with pytest.raises(EventGemError) as exc:
        load_time_surface(p)
    assert "PWNED" not in capsys.readouterr().out
    assert "\n" not in str(exc.value)
    pickle.dumps(payload)  # the payload itself was a valid pickle


@pytest.mark.slow
@pytest.mark.golden
@pytest.mark.torch
def test_real_time_surfaces_through_the_port(superevent_model):
    """All real SuperEvent time surfaces: shapes, finiteness, determinism, jit == eager."""
    import jax.numpy as jnp

    from eventgem_jax.frames.superevent_ts import load_time_surface
    from eventgem_jax.models import superevent as S
    from eventgem_jax.stages.keypoints import KeypointExtractor

    files = _ts_files()
    assert len(files) == 8
    x = np.stack([load_time_surface(f)[10:250, 13:333] for f in files])
    ex = KeypointExtractor(superevent_model, offset=OFFSET)

    def run():  # batches of 3 (the golden batch shape: no extra compilation), last one padded
        parts = [ex(np.concatenate([x[i:i + 3], np.zeros((3 - len(x[i:i + 3]),) + x.shape[1:], np.float32)]))
                 for i in range(0, len(x), 3)]
        return {k: np.concatenate([p[k] for p in parts])[:len(x)] for k in parts[0]}

    a, b = run(), run()
    for k in a:
        np.testing.assert_array_equal(a[k], b[k])
    assert a["keypoints"].shape == (8, 160, 2) and a["descriptors"].shape == (8, 160, 256)
    for k in ("keypoints", "scores", "descriptors"):
        assert np.isfinite(a[k]).all()
    assert a["valid"].all()
    assert (a["keypoints"][..., 0] >= 13).all() and (a["keypoints"][..., 0] < 333).all()
    assert (a["keypoints"][..., 1] >= 10).all() and (a["keypoints"][..., 1] < 250).all()
    np.testing.assert_allclose(np.linalg.norm(a["descriptors"], axis=-1), 1.0, atol=1e-6)
    # Eager (op by op, no jit) equals the compiled path on three real surfaces (eager
    # dispatch compiles every op once: about 20 s on 2 cores; the jitted side reuses the
    # golden batch's compilation).
    eager = superevent_model(jnp.asarray(x[:3]), intermediates=True)
    jitted = S.forward(superevent_model, x[:3], intermediates=True)
    for k in ("fpn", "logits", "prob", "descriptors_raw"):
        np.testing.assert_allclose(np.asarray(eager[k]), np.asarray(jitted[k]), rtol=0, atol=TOL[k])


# --------------------------------------------------------------------------- bad input


@pytest.mark.golden
@pytest.mark.torch
@pytest.mark.parametrize("shape,match", [((1, 240, 320, 8), "needs 10 input channels"),
                                         ((1, 250, 320, 10), "not a multiple of 40"),
                                         ((1, 240, 330, 10), "not a multiple of 40"),
                                         ((240, 320, 10), r"must be \(n, H, W, 10\)")])
def test_bad_input_shapes(superevent_model, shape, match):
    from eventgem_jax.errors import EventGemError
    from eventgem_jax.stages.keypoints import KeypointExtractor

    with pytest.raises(EventGemError, match=match):
        KeypointExtractor(superevent_model)(np.zeros(shape, np.float32))


@pytest.mark.golden
@pytest.mark.torch
def test_nan_input(superevent_model):
    from eventgem_jax.errors import EventGemError
    from eventgem_jax.stages.keypoints import KeypointExtractor

    x = np.zeros((2, 40, 40, 10), np.float32)
    x[1, 3, 4, 5] = np.nan
    with pytest.raises(EventGemError, match="frame 1 holds NaN"):
        KeypointExtractor(superevent_model)(x)


@pytest.mark.parametrize("grid", [False, True])
def test_partition_folded_into_heads(grid):
    """to_heads == RVT's window/grid partition followed by the per-head split; from_heads inverts it."""
    from eventgem_jax.models import superevent as S

    x = np.random.default_rng(0).standard_normal((2, 10, 15, 12)).astype(np.float32)
    part = (S.grid_partition if grid else S.window_partition)(x, 5)  # (B', 25, C)
    want = np.asarray(part).reshape(len(part), 25, 3, 4).transpose(0, 2, 1, 3)
    got = np.asarray(S.to_heads(x, 5, 3, grid=grid))
    np.testing.assert_array_equal(got, want)
    np.testing.assert_array_equal(np.asarray(S.from_heads(got, 5, (10, 15), grid=grid)), x)
