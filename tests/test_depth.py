"""Depth AnyEvent (models/dinov2.py, models/depthanyevent.py, depth.py, its converter and CLI).

Parity against ../shared/golden/depthanyevent{,_recurrent}: the spec is materialised into a
.pth under a temp dir, converted with the converter CLI, and every stored intermediate is
compared. Our network input is bit-identical to the golden one (tested), so the network's
error is judged against the golden README's "fp64 fed fp32 net_input" noise floor (the
fp32 rounding noise of the network alone) and, where only the full-chain floor is stated,
against that: we allow 3x the floor (two fp32 implementations each carry up to ~1x of
independent rounding noise, plus margin); the measured maxima are ~0.1-1.5x the floor.
"""

from __future__ import annotations

import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import materialize_golden, shared_path
from flax import nnx

from eventgem_jax.errors import EventGemError
from eventgem_jax.models import depthanyevent
from eventgem_jax.models.depthanyevent import DepthAnyEventConfig, state_shapes
from eventgem_jax.models.dinov2 import DINOv2Config, DinoVisionTransformer
from eventgem_jax.stages import depth as D

NET_HW, FRAME_HW = (266, 378), (240, 346)

# Noise floors from the golden READMEs (max |fp32 - fp64|).
FLOOR_DAV2 = {"taps": 3.8e-6, "cls": 1.8e-6, "path4": 2.8e-6, "path1": 5.2e-5, "logits": 1.8e-5, "pred": 3.1e-5}
FLOOR_REC = {"taps": 3.8e-6, "cls": 1.8e-6, "path4": 3.3e-7, "path1": 4.8e-6, "logits_w1": 1.8e-6,
             "logits_w2": 5.6e-6, "path4_w2": 2.6e-6, "pred": 2.9e-6,
             "l4_h": 3.4e-6, "l4_c": 6.0e-6, "l3_h": 5.4e-6, "l3_c": 8.3e-6, "l2_h": 9.0e-6, "l2_c": 1.5e-5,
             "l1_h": 1.2e-5, "l1_c": 1.6e-5}
MARGIN = 3.0


def nhwc(a):
    return np.asarray(a).transpose(0, 2, 3, 1)


def close(got, want, floor, what):
    np.testing.assert_allclose(np.asarray(got), want, rtol=0, atol=MARGIN * floor, err_msg=what)


def _materialize_and_convert(tmp, name):
    from weights_convert.__main__ import main

    pth = materialize_golden(name, tmp / f"{name}.pth")
    out = tmp / f"{name}_weights"

    assert main(["depthanyevent", str(pth), str(out)]) == 0
    return pth, out


@pytest.fixture(scope="module")
def converted(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("dae")
    return {name: _materialize_and_convert(tmp, name) for name in ("depthanyevent", "depthanyevent_recurrent")}


def golden(name):
    with np.load(shared_path("golden", name, "cases.npz")) as d:
        return {k: d[k] for k in d.files}


def traced(model):
    """jit(frames -> (net input, depth (B, H, W), new state, trace)) for one window batch."""
    graphdef, params = nnx.split(model)

    @jax.jit
    def f(params, frames, state):
        m = nnx.merge(graphdef, params)
        tr = {}
        x = D.preprocess(frames, NET_HW)
        d, new = m(x, state, trace=tr)
        return x, D.postprocess(d, FRAME_HW), new, tr

    return lambda frames, state=None: f(params, frames, state)


def test_network_size_rule():
    assert D.network_size(240, 346) == NET_HW  # EventGeM-D's Brisbane input
    assert D.network_size(260, 346, target_hw=(518, 518)) == (518, 686)
    with pytest.raises(EventGemError, match="positive"):
        D.network_size(0, 346)


@pytest.mark.slow
@pytest.mark.golden
@pytest.mark.torch
def test_dav2_parity_layer_by_layer(converted):
    g = golden("depthanyevent")
    model = depthanyevent.load(converted["depthanyevent"][1])[0]
    assert not model.cfg.recurrent and model.cfg.encoder == "vits" and model.cfg.activation == "softplus"
    frames = np.concatenate([nhwc(g["tencode_w1"]), nhwc(g["tencode_w2"])])  # batch of 2 windows
    x, pred, _, tr = traced(model)(frames)
    np.testing.assert_array_equal(np.asarray(x), np.concatenate([nhwc(g["net_input_w1"]), nhwc(g["net_input_w2"])]))
    for i in range(4):
        close(tr["taps"][i][0][:1], g["enc_taps_w1"][i], FLOOR_DAV2["taps"], f"tap {i}")
        close(tr["taps"][i][1][:1], g["enc_cls_w1"][i], FLOOR_DAV2["cls"], f"cls {i}")
    close(tr["path4"][:1], nhwc(g["head_path4_w1"]), FLOOR_DAV2["path4"], "path_4")
    close(tr["path1"][:1, ..., :4], nhwc(g["head_path1_w1_c0_4"]), FLOOR_DAV2["path1"], "path_1")
    close(tr["logits"][:1], nhwc(g["head_logits_w1"]), FLOOR_DAV2["logits"], "logits")
    close(pred[0], g["pred_w1"][0, 0], FLOOR_DAV2["pred"], "pred w1")
    close(pred[1], g["pred_w2"][0, 0], FLOOR_DAV2["pred"], "pred w2")
    # The public batched entry point gives the same clipped depth.
    depth = D.predict_depth(model, frames)
    assert depth.shape == (2,) + FRAME_HW and depth.dtype == jnp.float32
    np.testing.assert_allclose(np.asarray(depth), np.clip(np.asarray(pred), 0, 80), rtol=0, atol=1e-6)


@pytest.mark.slow
@pytest.mark.golden
@pytest.mark.torch
def test_recdav2_parity_two_windows_carried_state(converted):
    g = golden("depthanyevent_recurrent")
    model = depthanyevent.load(converted["depthanyevent_recurrent"][1])[0]
    assert model.cfg.recurrent
    run = traced(model)
    state = model.init_state(1, NET_HW)
    assert [s[0].shape for s in state] == [s for s in state_shapes(model.cfg, 1, NET_HW)]
    x1, pred1, state1, tr1 = run(nhwc(g["tencode_w1"]), state)
    np.testing.assert_array_equal(np.asarray(x1), nhwc(g["net_input_w1"]))
    close(tr1["taps"][0][0], g["enc_tap0_w1"], FLOOR_REC["taps"], "tap 0")
    close(tr1["taps"][3][0], g["enc_tap3_w1"], FLOOR_REC["taps"], "tap 3")
    close(tr1["rn"][3], nhwc(g["rn_w1_l4"]), FLOOR_REC["path4"] * 10, "layer4_rn")  # O(3) values, O(0.3) floor scale
    for lvl, key in ((0, "l4"), (1, "l3")):
        close(state1[lvl][0], nhwc(g[f"state_w1_{key}_h"]), FLOOR_REC[f"{key}_h"], f"state {key} h")
        close(state1[lvl][1], nhwc(g[f"state_w1_{key}_c"]), FLOOR_REC[f"{key}_c"], f"state {key} c")
    for lvl, key in ((2, "l2"), (3, "l1")):
        close(state1[lvl][0][..., :4], nhwc(g[f"state_w1_{key}_h_c0_4"]), FLOOR_REC[f"{key}_h"], f"state {key} h")
        close(state1[lvl][1][..., :4], nhwc(g[f"state_w1_{key}_c_c0_4"]), FLOOR_REC[f"{key}_c"], f"state {key} c")
    close(tr1["path4"], nhwc(g["head_path4_w1"]), FLOOR_REC["path4"], "path_4 w1")
    close(tr1["path1"][..., :4], nhwc(g["head_path1_w1_c0_4"]), FLOOR_REC["path1"], "path_1 w1")
    close(tr1["logits"], nhwc(g["head_logits_w1"]), FLOOR_REC["logits_w1"], "logits w1")
    close(pred1[0], g["pred_w1"][0, 0], FLOOR_REC["pred"], "pred w1")
    _, pred2, _, tr2 = run(nhwc(g["tencode_w2"]), state1)
    close(tr2["path4"], nhwc(g["head_path4_w2"]), FLOOR_REC["path4_w2"], "path_4 w2")
    close(tr2["logits"], nhwc(g["head_logits_w2"]), FLOOR_REC["logits_w2"], "logits w2")
    close(pred2[0], g["pred_w2"][0, 0], FLOOR_REC["pred"], "pred w2")
    # The scanned entry point, from zero state, gives both windows (window 2 from window 1's state).
    frames = np.concatenate([nhwc(g["tencode_w1"]), nhwc(g["tencode_w2"])])
    depth, final = D.predict_depth_sequence(model, frames)
    assert depth.shape == (2,) + FRAME_HW
    close(depth[0], g["pred_w1"][0, 0], FLOOR_REC["pred"], "scan pred w1")
    close(depth[1], g["pred_w2"][0, 0], FLOOR_REC["pred"], "scan pred w2")
    # Zero state for window 2 is measurably different (the golden README: up to 0.090).
    cold, _ = D.predict_depth_sequence(model, frames[1:])
    assert np.abs(np.asarray(cold[0]) - g["pred_w2"][0, 0]).max() > 0.01


@pytest.mark.slow
@pytest.mark.golden
@pytest.mark.torch
@pytest.mark.parametrize("name", ["depthanyevent", "depthanyevent_recurrent"])
def test_batch_equals_windows_one_by_one(converted, name):
    """A CPU batch runs its windows in pairs of batch-1 graphs plus an odd one out: a batch of
    3 must give each window exactly what it gives alone (output, recurrent state, trace)."""
    g = golden(name)
    model = depthanyevent.load(converted[name][1])[0]
    w1, w2 = nhwc(g["tencode_w1"]), nhwc(g["tencode_w2"])
    frames = np.concatenate([w1, w2, w1[:, ::-1]])  # 3 windows: one pair, one odd
    state = None
    if model.cfg.recurrent:  # three streams, each with its own (non-zero) state
        _, _, state, _ = traced(model)(frames, model.init_state(3, NET_HW))
    _, pred, new, tr = traced(model)(frames, state)
    for i in range(3):
        si = None if state is None else jax.tree.map(lambda a: a[i:i + 1], state)
        _, pi, ni, ti = traced(model)(frames[i:i + 1], si)
        np.testing.assert_array_equal(np.asarray(pred[i:i + 1]), np.asarray(pi), err_msg=f"window {i}")
        np.testing.assert_array_equal(np.asarray(tr["logits"][i:i + 1]), np.asarray(ti["logits"]))
        np.testing.assert_array_equal(np.asarray(tr["taps"][3][0][i:i + 1]), np.asarray(ti["taps"][3][0]))
        if new is not None:
            for a, b in zip(jax.tree.leaves(new), jax.tree.leaves(ni)):
                np.testing.assert_array_equal(np.asarray(a[i:i + 1]), np.asarray(b))
    assert np.abs(np.asarray(pred[0]) - np.asarray(pred[2])).max() > 0.01  # the windows differ


@pytest.mark.slow
@pytest.mark.torch
def test_encoder_matches_timm_dinov2_random_weights():
    import torch

    timm = pytest.importorskip("timm")

    from weights_convert.core import convert
    from weights_convert.depthanyevent import table_for

    torch.manual_seed(0)
    ref = timm.create_model("vit_small_patch14_dinov2", pretrained=False, img_size=56, num_classes=0).eval()
    with torch.no_grad():  # timm inits LayerScale at 1e-5 and pos_embed small: make every path visible
        for name, p in ref.named_parameters():
            if name.endswith("gamma") or "norm" in name and name.endswith("weight"):
                p.copy_(1 + 0.1 * torch.randn_like(p))
            elif name in ("pos_embed", "cls_token"):
                p.copy_(0.5 * torch.randn_like(p))
    cfg = DINOv2Config(img_size=56)
    abstract = nnx.eval_shape(lambda: DinoVisionTransformer(cfg, rngs=nnx.Rngs(0)))
    table, expected = table_for(abstract)
    params = convert({k: v.numpy() for k, v in ref.state_dict().items()}, table, expected)
    graphdef, state = nnx.split(abstract)
    nnx.replace_by_pure_dict(state, jax.tree.map(jnp.asarray, params))
    model = nnx.merge(graphdef, state)
    x = np.random.default_rng(0).standard_normal((2, 56, 56, 3)).astype(np.float32)
    with torch.no_grad():
        want = ref.forward_intermediates(torch.from_numpy(x.transpose(0, 3, 1, 2)), indices=[2, 5, 8, 11], norm=True,
                                         output_fmt="NLC", intermediates_only=True, return_prefix_tokens=True)
    got = jax.jit(lambda v: model.get_intermediate_layers(v, (2, 5, 8, 11)))(x)
    for (tok, cls), (wtok, wpre) in zip(got, want):
        # 4x4 grid, no pos-embed interpolation on either side; fp32 reassociation noise only.
        np.testing.assert_allclose(np.asarray(tok), wtok.numpy(), rtol=0, atol=2e-5)
        np.testing.assert_allclose(np.asarray(cls), wpre[:, 0].numpy(), rtol=0, atol=2e-5)


def _hf_to_ours(hf_key: str) -> str:
    """transformers' DepthAnything neck/head names -> the authors' (= our) DPT head names."""
    import re

    k = hf_key
    k = re.sub(r"^neck\.reassemble_stage\.layers\.(\d)\.projection", r"projects.\1", k)
    k = re.sub(r"^neck\.reassemble_stage\.layers\.(\d)\.resize", r"resize_layers.\1", k)
    k = re.sub(r"^neck\.convs\.(\d)", lambda m: f"scratch.layer{int(m[1]) + 1}_rn", k)
    k = re.sub(r"^neck\.fusion_stage\.layers\.(\d)", lambda m: f"scratch.refinenet{4 - int(m[1])}", k)
    k = k.replace(".projection", ".out_conv").replace("residual_layer", "resConfUnit").replace("convolution", "conv")
    k = k.replace("head.conv1", "scratch.output_conv1").replace("head.conv2", "scratch.output_conv2.0")
    k = k.replace("head.conv3", "scratch.output_conv2.2")
    return "depth_head." + k


@pytest.mark.slow
@pytest.mark.torch
def test_dpt_neck_and_head_against_transformers():
    """transformers' DepthAnything (V2 vits sizes) neck and relative head, random weights.

    Their semantics coincide with Depth AnyEvent's head configured as upstream DAv2 (head
    upsample align_corners=True, ReLU output, no inversion); the fused maps (path_4 ..
    path_1) are the neck's outputs and do not depend on those options.
    """
    import torch

    pytest.importorskip("transformers", reason="transformers is not installed in this environment")
    from transformers import DepthAnythingConfig, Dinov2Config
    from transformers.models.depth_anything.modeling_depth_anything import (
        DepthAnythingDepthEstimationHead,
        DepthAnythingNeck,
    )

    from eventgem_jax.models.depthanyevent import DPTHead
    from weights_convert.core import convert
    from weights_convert.depthanyevent import table_for

    hf_cfg = DepthAnythingConfig(backbone_config=Dinov2Config(hidden_size=384, num_attention_heads=6),
                                 reassemble_hidden_size=384, neck_hidden_sizes=[48, 96, 192, 384],
                                 fusion_hidden_size=64, head_hidden_size=32, depth_estimation_type="relative")
    torch.manual_seed(0)
    neck, head = DepthAnythingNeck(hf_cfg).eval(), DepthAnythingDepthEstimationHead(hf_cfg).eval()
    with torch.no_grad():  # keep the final ReLU mostly active, so the head output is not all zeros
        head.conv3.bias.fill_(0.5)
    sd = {f"neck.{k}": v.numpy() for k, v in neck.state_dict().items()}
    sd.update({f"head.{k}": v.numpy() for k, v in head.state_dict().items()})
    sd = {_hf_to_ours(k): v for k, v in sd.items()}
    cfg = DepthAnyEventConfig(activation="relu", inv_prediction=False, head_align_corners=True)
    abstract = nnx.eval_shape(lambda: DPTHead(cfg, 384, rngs=nnx.Rngs(0)))
    table, expected = table_for(abstract)
    table = {p: (k.removeprefix("depth_head."), r) for p, (k, r) in table.items()}
    sd = {k.removeprefix("depth_head."): v for k, v in sd.items()}
    params = convert(sd, table, expected, ignore=[r"scratch\.refinenet4\.resConfUnit1\..*"])
    graphdef, state = nnx.split(abstract)
    nnx.replace_by_pure_dict(state, jax.tree.map(jnp.asarray, params))
    ours = nnx.merge(graphdef, state)

    gh, gw = 5, 7  # odd grid: maps 20x28, 10x14, 5x7, 3x4
    rng = np.random.default_rng(0)
    tokens = [rng.standard_normal((2, 1 + gh * gw, 384)).astype(np.float32) for _ in range(4)]
    with torch.no_grad():
        fused = neck([torch.from_numpy(t) for t in tokens], gh, gw)
        depth = head(fused, gh, gw).numpy()

    @jax.jit
    def run(ts):
        tr = {}
        out, _ = ours([(t[:, 1:], t[:, 0]) for t in ts], (gh, gw), trace=tr)
        return out, tr

    got, tr = run(tokens)
    close(tr["path4"], nhwc(fused[0].numpy()), 1e-6, "path_4")
    close(tr["path1"], nhwc(fused[-1].numpy()), 1e-5, "path_1")
    assert (depth > 0).mean() > 0.5
    close(got[..., 0], depth, 1e-5, "relative depth")


@pytest.mark.slow
@pytest.mark.golden
@pytest.mark.torch
def test_cli_depth_on_recording_matches_golden(converted, tmp_path):
    from eventgem_jax.cli import main

    g = golden("depthanyevent_recurrent")
    events = shared_path("data", "events", "davis346_events.npz")
    out = tmp_path / "depth.npz"
    assert main(["depth", str(events), "--weights", str(converted["depthanyevent_recurrent"][1]),
                 "--compat", "eventgem-0.1.0", "--batch-size", "2", "--max-windows", "2", "--out", str(out),
                 "--png", str(tmp_path / "png"), "--quiet"]) == 0
    with np.load(out) as d:
        assert d["depth"].shape == (2,) + FRAME_HW and d["depth"].dtype == np.float32
        np.testing.assert_array_equal(np.stack([d["t_start_us"], d["t_end_us"]], 1), g["window_bounds_us"])
        close(d["depth"][0], g["pred_w1"][0, 0], FLOOR_REC["pred"], "cli w1")
        close(d["depth"][1], g["pred_w2"][0, 0], FLOOR_REC["pred"], "cli w2")
    assert len(list((tmp_path / "png").glob("depth_*.png"))) == 2


# --------------------------------------------------------------------------- bad input


def _save(path, obj):
    import torch

    torch.save(obj, path)
    return str(path)


def _run_convert(src, dst):
    from weights_convert.__main__ import main
    from weights_convert.depthanyevent import convert_file

    with pytest.raises(EventGemError):  # the library call raises; the CLI turns it into exit 2
        convert_file(src)
    assert main(["depthanyevent", src, str(dst)]) == 2
    convert_file(src)


@pytest.fixture(scope="module")
def dav2_ckpt(converted):
    import torch

    return torch.load(converted["depthanyevent"][0], weights_only=True)


@pytest.mark.slow
@pytest.mark.golden
@pytest.mark.torch
def test_converter_reads_variant_and_encoder_from_config(converted):
    meta = json.loads((converted["depthanyevent_recurrent"][1] / "eventgem_weights.json").read_text())
    assert meta["model"] == "depthanyevent" and len(meta["source_sha256"]) == 64
    assert meta["config"]["recurrent"] is True and meta["config"]["encoder"] == "vits"


@pytest.mark.slow
@pytest.mark.golden
@pytest.mark.torch
def test_converter_unknown_encoder(dav2_ckpt, tmp_path):
    ck = {"config": {"model": {**dav2_ckpt["config"]["model"], "encoder": "vitx"}}, "state_dict": {}}
    with pytest.raises(EventGemError, match="unknown encoder 'vitx'"):
        _run_convert(_save(tmp_path / "a.pth", ck), tmp_path / "o")


@pytest.mark.slow
@pytest.mark.golden
@pytest.mark.torch
def test_converter_other_model_and_missing_config(dav2_ckpt, tmp_path):
    import torch

    sd = {"backbone.conv1.weight": torch.zeros(4, 3, 3, 3)}
    cfg = dav2_ckpt["config"]
    with pytest.raises(EventGemError, match="another model"):
        _run_convert(_save(tmp_path / "b.pth", {"config": cfg, "state_dict": sd}), tmp_path / "o")
    with pytest.raises(EventGemError, match="no embedded config"):
        _run_convert(_save(tmp_path / "c.pth", {"state_dict": dav2_ckpt["state_dict"]}), tmp_path / "o")
    with pytest.raises(EventGemError, match="not a Depth AnyEvent checkpoint"):
        _run_convert(_save(tmp_path / "d.pth", sd), tmp_path / "o")
    with pytest.raises(EventGemError, match="not a Depth AnyEvent variant"):
        bad = {"config": {"model": {**cfg["model"], "model_type": "ECDPT"}}, "state_dict": dav2_ckpt["state_dict"]}
        _run_convert(_save(tmp_path / "e.pth", bad), tmp_path / "o")


@pytest.mark.slow
@pytest.mark.golden
@pytest.mark.torch
def test_converter_strict_lists_every_problem(dav2_ckpt, tmp_path):
    import torch

    sd = dict(dav2_ckpt["state_dict"])
    del sd["pretrained.blocks.3.ls1.gamma"]
    sd["depth_head.extra.weight"] = torch.zeros(1)
    sd["depth_head.projects.0.bias"] = torch.zeros(7)
    with pytest.raises(EventGemError) as exc:
        _run_convert(_save(tmp_path / "f.pth", {"config": dav2_ckpt["config"], "state_dict": sd}), tmp_path / "o")
    msg = str(exc.value)
    assert "\n" not in msg
    assert "pretrained.blocks.3.ls1.gamma" in msg and "depth_head.extra.weight" in msg and "projects.0.bias" in msg


@pytest.mark.slow
@pytest.mark.golden
@pytest.mark.torch
def test_converter_variant_mismatch(converted, tmp_path):
    import torch

    # A DAv2 config over RecDAv2 weights: the ConvLSTM keys are unexpected.
    rec = torch.load(converted["depthanyevent_recurrent"][0], weights_only=True)
    rec["config"]["model"]["model_type"] = "DAv2"
    with pytest.raises(EventGemError, match="unexpected key.*gru_layer_1"):
        _run_convert(_save(tmp_path / "g.pth", rec), tmp_path / "o")


@pytest.mark.slow
@pytest.mark.golden
@pytest.mark.torch
def test_model_bad_input(converted):
    model = depthanyevent.load(converted["depthanyevent"][1])[0]
    with pytest.raises(EventGemError, match="2 channels; build them with --kind tencode"):
        D.predict_depth(model, np.zeros((1, 240, 346, 2), np.float32))
    with pytest.raises(EventGemError, match="smaller than one 14x14 patch"):
        D.predict_depth(model, np.zeros((1, 10, 346, 3), np.float32))
    with pytest.raises(EventGemError, match="not a multiple of the patch size"):
        model(jnp.zeros((1, 20, 28, 3)))
    with pytest.raises(EventGemError, match="input channels"):
        model(jnp.zeros((1, 28, 28, 4)))
    with pytest.raises(EventGemError, match="feed-forward"):
        D.predict_depth_sequence(model, np.zeros((2, 240, 346, 3), np.float32))
    with pytest.raises(EventGemError, match="unknown encoder"):
        DepthAnyEventConfig.named("vitg")
    with pytest.raises(EventGemError, match="not 'depthanyevent'|not a"):
        depthanyevent.load(converted["depthanyevent"][0].parent)[0]  # a folder that is not a weights dir


@pytest.mark.slow
@pytest.mark.parametrize("encoder,dim,depth,taps", [("vits", 384, 12, (2, 5, 8, 11)), ("vitb", 768, 12, (2, 5, 8, 11)),
                                                    ("vitl", 1024, 24, (4, 11, 17, 23))])
def test_encoder_sizes_build_the_reference_tree(encoder, dim, depth, taps):
    from weights_convert.depthanyevent import build_table

    cfg = DepthAnyEventConfig.from_reference({"model_type": "RecDAv2", "encoder": encoder, "activation": "softplus"})
    assert cfg.taps == taps and cfg.dinov2.embed_dim == dim
    table, expected = build_table(cfg)
    keys = {k for k, _ in table.values()}
    assert f"pretrained.blocks.{depth - 1}.ls2.gamma" in keys and f"pretrained.blocks.{depth}.ls1.gamma" not in keys
    assert expected[("pretrained", "pos_embed")] == (1, 1370, dim)
    assert expected[("depth_head", "resize_layers", 0, "kernel")] == (4, 4) + (cfg.out_channels[0],) * 2
    assert ("depth_head", "gru_layer_4", "recurrent_block", "Gates", "kernel") in expected
    # 239 / 255 tensors in the vits checkpoints, minus mask_token and refinenet4.resConfUnit1 (4).
    if encoder == "vits":
        assert len(table) == 255 - 5


@pytest.mark.torch
def test_softplus_threshold_and_activations():
    import torch

    from eventgem_jax.models.depthanyevent import final_activation

    x = jnp.asarray([-30.0, 0.0, 19.9, 20.0, 20.5, 50.0])
    got = np.asarray(final_activation(x, DepthAnyEventConfig()))
    want = torch.nn.functional.softplus(torch.tensor(np.asarray(x))).numpy()
    np.testing.assert_allclose(got, want, rtol=1e-6, atol=1e-12)
    relu_inv = DepthAnyEventConfig(activation="relu", inv_prediction=True)
    np.testing.assert_allclose(np.asarray(final_activation(jnp.asarray([1.0]), relu_inv)), [1 / (1 + 1e-6)], rtol=1e-6)
    with pytest.raises(EventGemError, match="unknown activation"):
        DepthAnyEventConfig(activation="gelu")


@pytest.mark.slow
def test_pre_and_postprocess_jit_vs_eager_and_shapes():
    frames = np.random.default_rng(0).random((2, 30, 44, 3)).astype(np.float32)
    net_hw = D.network_size(30, 44, target_hw=(28, 28))
    assert net_hw == (28, 42)
    eager = np.asarray(D.preprocess(frames, net_hw))
    jitted = np.asarray(jax.jit(lambda f: D.preprocess(f, net_hw))(frames))
    assert jitted.shape == (2,) + net_hw + (3,)
    np.testing.assert_allclose(eager, jitted, rtol=0, atol=1e-5)  # eager skips FMA fusion: ulp-level
    d = jnp.asarray(np.linspace(-5, 100, 2 * 28 * 42).reshape(2, 28, 42, 1).astype(np.float32))
    out = np.asarray(jax.jit(lambda v: D.postprocess(v, (30, 44)))(d))
    assert out.shape == (2, 30, 44) and out.min() == 0.0 and out.max() == 80.0
    np.testing.assert_allclose(np.asarray(D.postprocess(d, (30, 44))), out, rtol=0, atol=1e-4)
