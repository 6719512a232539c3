"""ECDPT ViT + GeM: golden parity (EventGeM 0.1.0's own outputs), timm parity, converter.

Tolerances come from the golden README's noise floor (max |fp32 - fp64| of the reference
run): 3.3e-6 on the token stages, 6.9e-7 on ``gem``, 4.2e-8 on ``gem_l2``, 2.4e-7 on the
similarity matrix. Two correct fp32 implementations may each sit that far from fp64, so
we allow about 3x the floor: 1e-5 (tokens), 2e-6 (gem), 1.5e-7 (gem_l2), 1e-6 (sims).
A wrong head count (6 instead of 12) moves these by 7e-3 / 1.7e-2 / 5.4e-4 - three
orders of magnitude above the tolerances.
"""

from __future__ import annotations

import json
import os

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import materialize_golden, shared_path
from flax import nnx

from eventgem_jax.checkpoint import model_params, save_weights
from eventgem_jax.errors import EventGemError
from eventgem_jax.models.ecdpt import SPEC, EcdptConfig, EcdptGeM, Fixed
from eventgem_jax.models.ecdpt import load as load_model
from eventgem_jax.models.gem import gem, l2_normalize
from weights_convert import __main__ as wc_main
from weights_convert.core import sha256_file
from weights_convert.ecdpt import convert_state_dict

TOL_TOKENS = 1e-5
TOL_GEM = 2e-6
TOL_GEM_L2 = 1.5e-7
TOL_SIM = 1e-6


def convert_cli(src, dst, *extra):
    return wc_main.main(["ecdpt", str(src), str(dst), *extra])


@pytest.fixture(scope="session")
def golden():
    p = shared_path("golden", "ecdpt", "cases.npz")
    with np.load(p) as d:
        return {k: d[k] for k in d.files}


@pytest.fixture(scope="session")
def golden_weights(tmp_path_factory):
    """The golden spec materialised to a .pth (tmp), converted with the CLI: (sha256, dir)."""
    tmp = tmp_path_factory.mktemp("ecdpt_golden")
    pth = materialize_golden("ecdpt", tmp / "pr.pt")
    out = tmp / "weights"
    assert convert_cli(pth, out) == 0
    sha = sha256_file(pth)
    pth.unlink()  # 504 MB: do not leave it in pytest's kept temp dirs
    return sha, out


# --------------------------------------------------------------------------- golden


@pytest.mark.slow
@pytest.mark.golden
@pytest.mark.torch
def test_golden_parity(golden, golden_weights):
    model, meta = load_model(golden_weights[1])
    assert model.cfg == EcdptConfig()  # the shapes give the reference config
    x = jnp.asarray(golden["inputs"].transpose(0, 2, 3, 1))  # NCHW -> NHWC
    inter = jax.jit(lambda x: model.intermediates(x))(x)
    for name in ("patch_embed_out", "x_embed", "block0_out", "prefix_tokens_out", "patch_tokens"):
        np.testing.assert_allclose(np.asarray(inter[name]), golden[name], rtol=0, atol=TOL_TOKENS, err_msg=name)
    np.testing.assert_allclose(np.asarray(inter["gem"]), golden["gem"], rtol=0, atol=TOL_GEM)
    np.testing.assert_allclose(np.asarray(inter["gem_l2"]), golden["gem_l2"], rtol=0, atol=TOL_GEM_L2)
    desc = np.asarray(jax.jit(model)(x))
    np.testing.assert_allclose(desc, golden["gem_l2"], rtol=0, atol=TOL_GEM_L2)
    sim = desc @ desc.T  # refs = queries = the 3 frames; (q @ r.T).T is symmetric here
    np.testing.assert_allclose(sim, golden["sim_matrix"], rtol=0, atol=TOL_SIM)
    assert abs(float(sim[0, 1]) - float(golden["cos_W0_W1"])) < 1e-6
    # The converter records the source file's hash and the config.
    assert meta["source_sha256"] == golden_weights[0]
    assert meta["model"] == "ecdpt" and meta["config"]["num_heads"] == 12


@pytest.mark.slow
@pytest.mark.golden
@pytest.mark.torch
def test_golden_describe_from_events(golden, golden_weights, tmp_path):
    """Recording -> windows -> ecdpt-input -> descriptors, through the CLI: W0 and W1."""
    from eventgem_jax.cli import main

    events = shared_path("data", "events", "davis346_events.npz")
    out = tmp_path / "d.npz"
    assert main(["describe", str(events), "--weights", str(golden_weights[1]), "--out", str(out),
                 "--batch-size", "2", "--quiet"]) == 0
    with np.load(out) as d:
        assert d["descriptors"].shape == (2, 384) and d["descriptors"].dtype == np.float32
        np.testing.assert_allclose(d["descriptors"], golden["gem_l2"][:2], rtol=0, atol=TOL_GEM_L2)
        assert np.all(d["t_end_us"] - d["t_start_us"] == 50_000)
        assert json.loads(str(d["model"]))["source_sha256"] == golden_weights[0]


# --------------------------------------------------------------------------- timm

SMALL = {"img_size": 224, "patch_size": 16, "in_chans": 2, "embed_dim": 384, "depth": 2, "num_heads": 12}


def _timm_model(seed=0):
    import timm.models.vision_transformer as vt
    import torch

    torch.manual_seed(seed)
    m = vt.VisionTransformer(**SMALL, qkv_bias=True, class_token=False, reg_tokens=2, no_embed_class=True,
                             global_pool="", num_classes=0).eval()
    with torch.no_grad():  # timm initialises norms to 1/0: randomise so scale/bias mapping is tested
        for name, p in m.named_parameters():
            if "norm" in name:
                p.add_(0.1 * torch.randn_like(p))
    return m


def _ecdpt_state_dict(tm):
    """timm names -> the authors' ECDPT names (reg_token -> tokens), under encoder_q."""
    return {"encoder_q." + k.replace("reg_token", "tokens"): v.detach().numpy() for k, v in tm.state_dict().items()}


@pytest.mark.slow
@pytest.mark.torch
@pytest.mark.parametrize("batch", [1, 4])
def test_timm_parity(batch):
    import torch

    tm = _timm_model()
    params, cfg = convert_state_dict(_ecdpt_state_dict(tm), num_heads=12)
    assert cfg == EcdptConfig(depth=2)
    model = SPEC.from_params(params, cfg)
    x = np.random.default_rng(batch).uniform(-1, 1, (batch, 224, 224, 2)).astype(np.float32)
    with torch.inference_mode():
        xt = torch.from_numpy(x.transpose(0, 3, 1, 2).copy())
        pe = tm.patch_embed(xt)
        h = tm._pos_embed(pe)
        b0 = tm.blocks[0](h)
        feats = tm.forward_features(xt)
        patches = feats[:, 2:]
        g = patches.clamp(min=1e-6).pow(5.0).mean(1).pow(1 / 5.0)
        g_l2 = torch.nn.functional.normalize(g, dim=1)
    inter = jax.jit(lambda x: model.intermediates(x))(jnp.asarray(x))
    pairs = {"patch_embed_out": pe, "x_embed": h, "block0_out": b0, "prefix_tokens_out": feats[:, :2],
             "patch_tokens": patches}
    for name, ref in pairs.items():
        np.testing.assert_allclose(np.asarray(inter[name]), ref.numpy(), rtol=0, atol=TOL_TOKENS, err_msg=name)
    np.testing.assert_allclose(np.asarray(inter["gem"]), g.numpy(), rtol=0, atol=TOL_GEM)
    np.testing.assert_allclose(np.asarray(inter["gem_l2"]), g_l2.numpy(), rtol=0, atol=TOL_GEM_L2)


# --------------------------------------------------------------------------- GeM


@pytest.mark.slow
def test_gem_reference_and_jit():
    rng = np.random.default_rng(0)
    x = rng.normal(size=(3, 4, 5, 7)).astype(np.float32)
    x[..., 0] = -np.abs(x[..., 0])  # a channel negative everywhere gives eps (to 2 ulp; torch: exactly)
    want = np.mean(np.maximum(x.astype(np.float64), 1e-6) ** 5.0, axis=(1, 2)) ** (1 / 5.0)
    got = gem(jnp.asarray(x), 5.0)
    np.testing.assert_allclose(np.asarray(got), want, rtol=2e-6)
    np.testing.assert_allclose(np.asarray(got)[:, 0], 1e-6, rtol=3e-7)
    np.testing.assert_array_equal(np.asarray(jax.jit(gem)(jnp.asarray(x), 5.0)), np.asarray(got))
    v = np.asarray(l2_normalize(got))
    np.testing.assert_allclose(np.linalg.norm(v, axis=1), 1.0, rtol=1e-6)


@pytest.mark.slow
def test_gem_p_is_learnable():
    cfg = EcdptConfig(img_size=32, embed_dim=32, depth=1, num_heads=2, mlp_dim=64)
    model = EcdptGeM(cfg)
    assert isinstance(model.gem.p, nnx.Param) and float(model.gem.p[...]) == 5.0
    assert isinstance(model.backbone.pos_embed, Fixed)  # frozen in ECDPT: not a Param
    x = jnp.asarray(np.random.default_rng(0).uniform(-1, 1, (2, 32, 32, 2)), jnp.float32)
    graphdef, p_state, rest = nnx.split(model, nnx.PathContains("gem"), ...)

    def loss(p_state):
        return nnx.merge(graphdef, p_state, rest)(x)[:, :4].sum()

    grad = jax.jit(jax.grad(loss))(p_state)
    g = float(grad["gem"]["p"][...])
    eps = 1e-2
    f = jax.jit(loss)
    plus, minus = (f(jax.tree.map(lambda v, d=d: v + d, p_state)) for d in (eps, -eps))
    fd = (float(plus) - float(minus)) / (2 * eps)
    assert np.isfinite(g) and abs(g - fd) < 1e-2 * max(1.0, abs(g)), (g, fd)


@pytest.mark.slow
def test_model_jit_matches_eager():
    cfg = EcdptConfig(img_size=32, embed_dim=32, depth=1, num_heads=4, mlp_dim=64)
    model = EcdptGeM(cfg, rngs=nnx.Rngs(1))
    x = jnp.asarray(np.random.default_rng(0).uniform(-1, 1, (3, 32, 32, 2)), jnp.float32)
    np.testing.assert_allclose(np.asarray(jax.jit(model)(x)), np.asarray(model(x)), rtol=0, atol=1e-6)


@pytest.mark.slow
def test_model_rejects_wrong_window_shape():
    model = EcdptGeM(EcdptConfig(embed_dim=32, depth=1, num_heads=2, mlp_dim=64))
    for shape in [(1, 224, 224, 3), (224, 224, 2), (2, 2, 224, 224), (1, 112, 112, 2)]:
        with pytest.raises(EventGemError, match="window batches of shape"):
            model(jnp.zeros(shape))


def test_config_validation():
    with pytest.raises(EventGemError, match="divisible"):
        EcdptConfig(embed_dim=384, num_heads=5)
    with pytest.raises(EventGemError, match="unknown"):
        EcdptConfig.from_dict({"widht": 3})
    assert hash(EcdptConfig()) == hash(EcdptConfig())


# --------------------------------------------------------------------------- runtime loading


def test_load_refuses_missing_and_foreign_directories(tmp_path):
    with pytest.raises(EventGemError, match="no such weights directory"):
        load_model(tmp_path / "nope")
    cfg = EcdptConfig(img_size=32, embed_dim=32, depth=1, num_heads=2, mlp_dim=64)
    params = model_params(EcdptGeM(cfg))
    save_weights(tmp_path / "other", params, model="superevent", config=cfg.to_dict())
    with pytest.raises(EventGemError, match="for model 'superevent', not 'ecdpt'"):
        load_model(tmp_path / "other")
    # A tree that does not fit the recorded config.
    save_weights(tmp_path / "bad", params, model="ecdpt", config=EcdptConfig(img_size=32, embed_dim=32, depth=2,
                                                                              num_heads=2, mlp_dim=64).to_dict())
    with pytest.raises(EventGemError, match="missing"):
        load_model(tmp_path / "bad")
    save_weights(tmp_path / "ok", params, model="ecdpt", config=cfg.to_dict())
    m, _ = load_model(tmp_path / "ok")
    jax.tree.map(np.testing.assert_array_equal, model_params(m), params)


# --------------------------------------------------------------------------- converter


TINY = {"embed": 32, "depth": 2, "mlp": 64, "grid": 2, "patch": 4, "chans": 2}


def _tiny_sd(prefix="encoder_q.", extras=True):
    """A synthetic ECDPT pre-training state dict (torch tensors) at a tiny size."""
    import torch

    g = torch.Generator().manual_seed(0)
    d, m = TINY["embed"], TINY["mlp"]

    def r(*s):
        return torch.randn(*s, generator=g)

    sd = {"tokens": r(1, 2, d), "pos_embed": r(1, TINY["grid"] ** 2, d),
          "patch_embed.proj.weight": r(d, TINY["chans"], TINY["patch"], TINY["patch"]),
          "patch_embed.proj.bias": r(d), "norm.weight": r(d), "norm.bias": r(d)}
    for i in range(TINY["depth"]):
        b = f"blocks.{i}."
        sd.update({b + "norm1.weight": r(d), b + "norm1.bias": r(d), b + "norm2.weight": r(d), b + "norm2.bias": r(d),
                   b + "attn.qkv.weight": r(3 * d, d), b + "attn.qkv.bias": r(3 * d),
                   b + "attn.proj.weight": r(d, d), b + "attn.proj.bias": r(d),
                   b + "mlp.fc1.weight": r(m, d), b + "mlp.fc1.bias": r(m),
                   b + "mlp.fc2.weight": r(d, m), b + "mlp.fc2.bias": r(d)})
    out = {prefix + k: v for k, v in sd.items()}
    if extras:
        out.update({"encoder_k." + k: v.clone() for k, v in sd.items()})
        out.update({prefix + "event_head.0.weight": r(8, d), prefix + "image_head.1.num_batches_tracked":
                    torch.tensor(0), "pred1.0.weight": r(8, 8), "to_event.0.weight": r(8, 8),
                    "head.0.weight": r(8)})
    return out


def _save(tmp_path, obj, name="ck.pth"):
    import torch

    p = tmp_path / name
    torch.save(obj, p)
    return p


def _params_of(dst):
    model, meta = load_model(dst)
    return model_params(model), meta


@pytest.mark.slow
@pytest.mark.torch
def test_converter_accepts_layouts(tmp_path):
    import torch

    ref = None
    layouts = {
        "checkpoint": {"checkpoint": _tiny_sd(), "optimizer": {"state": {}, "lr": 1e-3}},
        "model": {"model": _tiny_sd()},
        "state_dict": {"state_dict": {"module." + k: v for k, v in _tiny_sd().items()}},
        "bare": _tiny_sd(prefix="", extras=False),
    }
    for name, obj in layouts.items():
        dst = tmp_path / f"w_{name}"
        assert convert_cli(_save(tmp_path, obj, f"{name}.pth"), dst, "--num-heads", "4") == 0, name
        params, meta = _params_of(dst)
        assert meta["config"]["num_heads"] == 4 and meta["config"]["depth"] == TINY["depth"]
        if ref is None:
            ref = params
            want = _tiny_sd(prefix="", extras=False)
            np.testing.assert_array_equal(params["backbone"]["blocks"]["1"]["mlp"]["fc1"]["kernel"],
                                          want["blocks.1.mlp.fc1.weight"].numpy().T)
            np.testing.assert_array_equal(params["backbone"]["patch_embed"]["proj"]["kernel"],
                                          want["patch_embed.proj.weight"].numpy().transpose(2, 3, 1, 0))
            assert float(params["gem"]["p"]) == 5.0
        else:
            jax.tree.map(np.testing.assert_array_equal, params, ref)
    del torch


def _assert_fails(tmp_path, src, match, capsys, *extra):
    extra = extra or ("--num-heads", "4")
    dst = tmp_path / "out"
    before = set(os.listdir(tmp_path))
    assert convert_cli(src, dst, *extra) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and err.startswith("weights_convert: error:"), err
    assert match in err, err
    assert not dst.exists() and set(os.listdir(tmp_path)) == before  # nothing written, no temp dirs
    return err


@pytest.mark.torch
def test_converter_bad_inputs(tmp_path, capsys):
    import torch

    # Wrong model kind (a SuperEvent-style state dict).
    src = _save(tmp_path, {"backbone.stages.0.downsample.conv.weight": torch.zeros(32, 10, 3, 3)}, "se.pth")
    _assert_fails(tmp_path, src, "not an ECDPT ViT checkpoint", capsys)
    # Missing keys: every one is listed.
    sd = _tiny_sd()
    del sd["encoder_q.blocks.1.mlp.fc2.weight"], sd["encoder_q.norm.bias"]
    err = _assert_fails(tmp_path, _save(tmp_path, {"checkpoint": sd}, "miss.pth"), "2 missing key(s)", capsys)
    assert "blocks.1.mlp.fc2.weight" in err and "norm.bias" in err
    # Unexpected key (not in the explicit skip list).
    sd = _tiny_sd()
    sd["encoder_q.blocks.0.ls1.gamma"] = torch.zeros(TINY["embed"])
    _assert_fails(tmp_path, _save(tmp_path, {"checkpoint": sd}, "extra.pth"), "blocks.0.ls1.gamma", capsys)
    # Shape mismatch.
    sd = _tiny_sd()
    sd["encoder_q.blocks.0.attn.proj.weight"] = torch.zeros(TINY["embed"], TINY["embed"] + 1)
    _assert_fails(tmp_path, _save(tmp_path, {"checkpoint": sd}, "shape.pth"), "shape mismatch", capsys)
    # Head count that does not divide the width.
    _assert_fails(tmp_path, _save(tmp_path, {"checkpoint": _tiny_sd()}, "heads.pth"), "--num-heads 5", capsys,
                  "--num-heads", "5")
    # A truncated file.
    full = _save(tmp_path, {"checkpoint": _tiny_sd()}, "full.pth")
    data = full.read_bytes()
    trunc = tmp_path / "trunc.pth"
    trunc.write_bytes(data[: len(data) // 2])
    _assert_fails(tmp_path, trunc, "unreadable or truncated", capsys)
    # A pickle that is not a plain tensor dict (weights_only refuses to run its code).
    evil = tmp_path / "evil.pth"
    torch.save({"checkpoint": _tiny_sd(), "cfg": _NotATensor()}, evil)
    _assert_fails(tmp_path, evil, "refused", capsys)
    # A dict of non-tensors.
    _assert_fails(tmp_path, _save(tmp_path, {"checkpoint": {"a": 1}}, "plain.pth"), "not a tensor", capsys)
    # A missing file.
    _assert_fails(tmp_path, tmp_path / "absent.pth", "no such checkpoint file", capsys)


class _NotATensor:
    pass
