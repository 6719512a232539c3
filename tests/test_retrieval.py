"""Batched extraction (padding never leaks), chunked top-k (ties, bounds), multi-device
sharding, and the describe / retrieve commands with their bad-input paths."""

from __future__ import annotations

import os
import pathlib
import subprocess
import sys
import textwrap

import jax.numpy as jnp
import numpy as np
import pytest
from conftest import xla_flags
from flax import nnx

from eventgem_jax.checkpoint import model_params, save_weights
from eventgem_jax.cli import main
from eventgem_jax.errors import EventGemError
from eventgem_jax.frames.build import save_npz_atomic
from eventgem_jax.models.ecdpt import EcdptConfig, EcdptGeM
from eventgem_jax.stages.retrieval import DescriptorExtractor, similarity_matrix, top_k

REPO = pathlib.Path(__file__).resolve().parents[1]
TINY = EcdptConfig(img_size=32, embed_dim=32, depth=1, num_heads=4, mlp_dim=64)


def _unit(rng, n, d=16):
    x = rng.standard_normal((n, d)).astype(np.float32)
    return x / np.linalg.norm(x, axis=1, keepdims=True)


def _numpy_topk(refs, queries, k):
    sim = queries @ refs.T
    order = np.argsort(-sim, axis=1, kind="stable")[:, :k]  # stable: ties lowest index first
    return order, np.take_along_axis(sim, order, 1)


# --------------------------------------------------------------------------- top-k


@pytest.mark.parametrize("ref_chunk,query_chunk", [(7, 5), (64, 13), (100, 1000), (1000, 1000)])
def test_topk_chunked_equals_unchunked(ref_chunk, query_chunk):
    rng = np.random.default_rng(0)
    refs, qs = _unit(rng, 300), _unit(rng, 77)
    idx, sim = top_k(refs, qs, 10, ref_chunk=ref_chunk, query_chunk=query_chunk)
    full_idx, full_sim = top_k(refs, qs, 10, ref_chunk=300, query_chunk=77)
    np.testing.assert_array_equal(idx, full_idx)
    np.testing.assert_allclose(sim, full_sim, rtol=0, atol=1e-6)  # same dot products, another blocking
    want_idx, want_sim = _numpy_topk(refs, qs, 10)
    np.testing.assert_array_equal(idx, want_idx)
    np.testing.assert_allclose(sim, want_sim, rtol=0, atol=1e-6)
    assert idx.dtype == np.int32 and sim.dtype == np.float32 and idx.shape == (77, 10)
    np.testing.assert_allclose(similarity_matrix(refs, qs), (qs @ refs.T).T, rtol=0, atol=1e-6)


@pytest.mark.slow
def test_topk_ties_lowest_index_first():
    rng = np.random.default_rng(1)
    a, b, c = _unit(rng, 3)
    refs = np.stack([b, a, c, a, b, a, c, a, a, b])  # a at 1, 3, 5, 7, 8
    for rc in (1, 2, 3, 4, 10):
        idx, sim = top_k(refs, a[None], 6, ref_chunk=rc)
        np.testing.assert_array_equal(idx[0, :5], [1, 3, 5, 7, 8])
        assert np.all(sim[0, :5] == sim[0, 0])
    # k = the whole bank: every reference, once.
    idx, _ = top_k(refs, a[None], 10, ref_chunk=3)
    assert sorted(idx[0].tolist()) == list(range(10))


def test_topk_bad_input():
    rng = np.random.default_rng(2)
    refs, qs = _unit(rng, 5), _unit(rng, 3)
    with pytest.raises(EventGemError, match="empty"):
        top_k(np.zeros((0, 16), np.float32), qs, 1)
    with pytest.raises(EventGemError, match="fewer than k = 6"):
        top_k(refs, qs, 6)
    with pytest.raises(EventGemError, match="positive"):
        top_k(refs, qs, 0)
    with pytest.raises(EventGemError, match="widths differ"):
        top_k(refs, _unit(rng, 3, 8), 2)
    bad = qs.copy()
    bad[0, 0] = np.nan
    with pytest.raises(EventGemError, match="non-finite"):
        top_k(refs, bad, 2)
    with pytest.raises(EventGemError, match="max_elements"):
        similarity_matrix(refs, qs, max_elements=10)


# --------------------------------------------------------------------------- extraction


def _frames(n, seed=0, size=32):
    return np.random.default_rng(seed).uniform(-1, 1, (n, size, size, 2)).astype(np.float32)


@pytest.mark.slow
def test_extraction_padding_never_leaks():
    model = EcdptGeM(TINY, rngs=nnx.Rngs(0))
    frames = _frames(7)
    one = DescriptorExtractor(model, batch_size=1)(frames)  # no padding at all
    for bs, mb in ((3, None), (16, 8), (16, 4)):  # last batch padded with 2 / 9 empty windows
        ex = DescriptorExtractor(model, batch_size=bs, micro_batch=mb)
        assert ex.micro_batch == mb
        got = ex(frames)
        assert got.shape == (7, 32)
        np.testing.assert_allclose(got, one, rtol=0, atol=1e-6)
    np.testing.assert_allclose(np.linalg.norm(one, axis=1), 1.0, rtol=1e-6)


def test_extraction_rejects_wrong_shapes():
    ex = DescriptorExtractor(EcdptGeM(TINY), batch_size=2)
    for shape in [(2, 32, 32, 3), (32, 32, 2), (2, 16, 16, 2)]:
        with pytest.raises(EventGemError, match=r"window batches"):
            ex(np.zeros(shape, np.float32))
    with pytest.raises(EventGemError, match="batch size"):
        DescriptorExtractor(EcdptGeM(TINY), batch_size=0)


@pytest.mark.slow
def test_extractors_of_one_structure_share_the_compiled_forward(ecdpt_traces):
    """A new extractor of an already-seen model structure and batch size neither retraces nor
    recompiles, still uses its own weights, and the shared cache keeps no weights alive."""
    import gc
    import weakref

    from eventgem_jax.stages import retrieval

    traces = ecdpt_traces
    frames = _frames(5)
    a = DescriptorExtractor(EcdptGeM(TINY, rngs=nnx.Rngs(0)), batch_size=4)(frames)
    n = len(traces)
    assert n >= 1
    again = DescriptorExtractor(EcdptGeM(TINY, rngs=nnx.Rngs(0)), batch_size=4)(frames)
    assert len(traces) == n  # same structure and batch size: no retrace
    np.testing.assert_array_equal(again, a)
    model_b = EcdptGeM(TINY, rngs=nnx.Rngs(1))
    b = DescriptorExtractor(model_b, batch_size=4)(frames)
    assert len(traces) == n and retrieval._compiled_forward.cache_info().currsize == 1
    assert not np.allclose(b, a)  # the weights are an argument, not baked into the shared jit
    np.testing.assert_allclose(b, np.asarray(model_b(jnp.asarray(frames))), atol=1e-5)
    DescriptorExtractor(EcdptGeM(TINY, rngs=nnx.Rngs(0)), batch_size=2)(frames)
    assert len(traces) > n  # another batch size is another program

    model = EcdptGeM(TINY, rngs=nnx.Rngs(2))
    ex = DescriptorExtractor(model, batch_size=4)
    ex(frames)
    param = weakref.ref(model.backbone.patch_embed.proj.kernel[...])
    del model, ex
    gc.collect()
    assert param() is None  # the cached forward holds no parameters


# --------------------------------------------------------------------------- multi-device

_SHARDED = textwrap.dedent("""
    import sys, numpy as np, jax
    from flax import nnx
    from eventgem_jax.models.ecdpt import EcdptConfig, EcdptGeM
    from eventgem_jax.stages.retrieval import DescriptorExtractor, make_mesh, top_k
    assert len(jax.devices()) == 4, jax.devices()
    cfg = EcdptConfig(img_size=32, embed_dim=32, depth=1, num_heads=4, mlp_dim=64)
    model = EcdptGeM(cfg, rngs=nnx.Rngs(0))
    d = np.load(sys.argv[1])
    mesh = make_mesh()
    ex = DescriptorExtractor(model, batch_size=6, mesh=mesh)  # rounded up to 8
    assert ex.batch_size == 8
    desc = ex(d["frames"])
    idx, sim = top_k(d["refs"], d["queries"], 5, ref_chunk=16, query_chunk=10, mesh=mesh)
    np.savez(sys.argv[2], desc=desc, idx=idx, sim=sim, n=len(mesh.devices.flat))
""")


@pytest.mark.slow
def test_multi_device_equals_one_device(tmp_path):
    rng = np.random.default_rng(3)
    frames, refs, queries = _frames(11, seed=4), _unit(rng, 50), _unit(rng, 37)
    np.savez(tmp_path / "in.npz", frames=frames, refs=refs, queries=queries)
    env = dict(os.environ, XLA_FLAGS=xla_flags("--xla_force_host_platform_device_count=4"), JAX_PLATFORMS="cpu",
               PYTHONPATH=str(REPO) + os.pathsep + os.environ.get("PYTHONPATH", ""))
    r = subprocess.run([sys.executable, "-c", _SHARDED, str(tmp_path / "in.npz"), str(tmp_path / "out.npz")],
                       env=env, capture_output=True, text=True, timeout=300, check=False)
    assert r.returncode == 0, r.stderr[-2000:]
    got = np.load(tmp_path / "out.npz")
    assert int(got["n"]) == 4
    model = EcdptGeM(TINY, rngs=nnx.Rngs(0))
    want = DescriptorExtractor(model, batch_size=8)(frames)
    np.testing.assert_allclose(got["desc"], want, rtol=0, atol=1e-6)
    idx, sim = top_k(refs, queries, 5, ref_chunk=16, query_chunk=10)
    np.testing.assert_array_equal(got["idx"], idx)
    np.testing.assert_allclose(got["sim"], sim, rtol=0, atol=1e-6)


# --------------------------------------------------------------------------- CLI

CLI_CFG = EcdptConfig(embed_dim=32, depth=1, num_heads=4, mlp_dim=64)  # 224x224x2 input, tiny width


@pytest.fixture(scope="module")
def tiny_weights(tmp_path_factory):
    d = tmp_path_factory.mktemp("w") / "ecdpt"
    save_weights(d, model_params(EcdptGeM(CLI_CFG, rngs=nnx.Rngs(0))), model="ecdpt", config=CLI_CFG.to_dict())
    return d


def _frames_file(path, frames, kind):
    n = len(frames)
    save_npz_atomic(path, frames=frames, t_start_us=np.arange(n, dtype=np.int64) * 50_000,
                    t_end_us=np.arange(1, n + 1, dtype=np.int64) * 50_000, kind=np.array(kind))
    return path


def _fails(argv, capsys, match, out):
    assert main([str(a) for a in argv]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and err.startswith("eventgem: error:") and match in err, err
    assert not pathlib.Path(out).exists()


@pytest.mark.slow
def test_describe_and_retrieve_cli(tmp_path, tiny_weights, capsys):
    from eventgem_jax.frames import representations as R
    from eventgem_jax.models.ecdpt import load as load_model

    rng = np.random.default_rng(5)
    hist = rng.poisson(0.3, (5, 60, 80, 2)).astype(np.float32)
    hfile = _frames_file(tmp_path / "hist.npz", hist, "histogram order=pos_neg")
    out = tmp_path / "desc.npz"
    assert main(["describe", str(hfile), "--weights", str(tiny_weights), "--out", str(out), "--batch-size", "2",
                 "--quiet"]) == 0
    model, _ = load_model(tiny_weights)
    import jax

    want = np.asarray(model(jax.vmap(R.ecdpt_input)(jnp.asarray(hist))))
    with np.load(out) as d:
        np.testing.assert_allclose(d["descriptors"], want, rtol=0, atol=1e-6)
        np.testing.assert_array_equal(d["t_start_us"], np.arange(5) * 50_000)
        assert d["descriptors"].dtype == np.float32
    topk = tmp_path / "topk.npz"
    assert main(["retrieve", "--reference", str(out), "--query", str(out), "--top-k", "3", "--out", str(topk),
                 "--ref-chunk", "2", "--quiet"]) == 0
    with np.load(topk) as d:
        assert d["indices"].shape == (5, 3) and d["similarity"].shape == (5, 3)
        np.testing.assert_array_equal(d["indices"][:, 0], np.arange(5))  # every window finds itself
        np.testing.assert_allclose(d["similarity"][:, 0], 1.0, atol=1e-6)


def test_describe_bad_input(tmp_path, tiny_weights, capsys):
    out = tmp_path / "d.npz"
    good = _frames_file(tmp_path / "in.npz", np.zeros((2, 224, 224, 2), np.float32), "ecdpt-input order=pos_neg")
    _fails(["describe", good, "--weights", tmp_path / "none", "--out", out], capsys, "no such weights directory", out)
    other = tmp_path / "other"
    save_weights(other, {"a": np.zeros(3, np.float32)}, model="superevent", config={})
    _fails(["describe", good, "--weights", other, "--out", out], capsys, "for model 'superevent'", out)
    wrong = _frames_file(tmp_path / "w.npz", np.zeros((2, 112, 112, 2), np.float32), "ecdpt-input order=pos_neg")
    _fails(["describe", wrong, "--weights", tiny_weights, "--out", out], capsys, "window batches of shape", out)
    three = _frames_file(tmp_path / "c.npz", np.zeros((2, 60, 80, 3), np.float32), "histogram order=pos_neg")
    _fails(["describe", three, "--weights", tiny_weights, "--out", out], capsys, "2 channels", out)
    mcts = _frames_file(tmp_path / "m.npz", np.zeros((2, 240, 320, 10), np.float32), "mcts decay=exp")
    _fails(["describe", mcts, "--weights", tiny_weights, "--out", out], capsys, "holds 'mcts' frames", out)
    _fails(["describe", good, "--weights", tiny_weights, "--out", tmp_path / "d.txt"], capsys, "must end in .npz",
           tmp_path / "d.txt")


def test_retrieve_bad_input(tmp_path, capsys):
    out = tmp_path / "t.npz"
    rng = np.random.default_rng(6)
    q = tmp_path / "q.npz"
    np.savez(q, descriptors=_unit(rng, 4))
    empty = tmp_path / "e.npz"
    np.savez(empty, descriptors=np.zeros((0, 16), np.float32))
    small = tmp_path / "s.npz"
    np.savez(small, descriptors=_unit(rng, 3))
    _fails(["retrieve", "--reference", empty, "--query", q, "--out", out], capsys, "reference bank is empty", out)
    _fails(["retrieve", "--reference", small, "--query", q, "--out", out], capsys, "fewer than --top-k 50", out)
    _fails(["retrieve", "--reference", small, "--query", q, "--top-k", "0", "--out", out], capsys, "positive", out)
    nodesc = tmp_path / "n.npz"
    np.savez(nodesc, frames=np.zeros((2, 3)))
    _fails(["retrieve", "--reference", nodesc, "--query", q, "--out", out], capsys, "not a descriptor file", out)
    _fails(["retrieve", "--reference", tmp_path / "x.npz", "--query", q, "--out", out], capsys, "no such", out)


@pytest.mark.slow
def test_runtime_loads_weights_without_torch(tiny_weights):
    """The runtime path (load converted weights, run) never imports torch."""
    code = ("import sys, numpy as np\n"
            "from eventgem_jax.models.ecdpt import load as load_model\n"
            "m, meta = load_model(sys.argv[1])\n"
            "assert m(np.zeros((1, 224, 224, 2), np.float32)).shape == (1, 32)\n"
            "assert 'torch' not in sys.modules, 'torch was imported'\n")
    env = dict(os.environ, JAX_PLATFORMS="cpu", PYTHONPATH=str(REPO) + os.pathsep + os.environ.get("PYTHONPATH", ""))
    r = subprocess.run([sys.executable, "-c", code, str(tiny_weights)], env=env, capture_output=True, text=True,
                       timeout=300, check=False)
    assert r.returncode == 0, r.stderr[-2000:]
