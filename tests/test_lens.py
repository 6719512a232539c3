"""LENS against the authors' code (shared/golden/lens, AdamDHines/LENS @ f44a08c) and their data.

Inference: inputs, noise matrix, every per-step spike and the similarity / sequence matrices are
asserted exactly (integers and half-integers); the W1/W2 currents within 5e-7 (the golden f32 run
sums in another order; its own f32-vs-f64 floor is 2.7e-7). Training: every snapshot and the
final weights exactly (the port follows torch's float32 arithmetic, see training/lens.py).
"""

from __future__ import annotations

import numpy as np
import pytest

from eventgem_jax.errors import EventGemError
from eventgem_jax.frames.lens_frames import lens_frame
from eventgem_jax.metrics import recall_at_k
from eventgem_jax.models import lens as L
from eventgem_jax.stages.lens import lens_ground_truth, recall_tie_band, sequence_match
from eventgem_jax.training import lens as T
from tests.conftest import shared_path

KS = (1, 5, 10, 15, 20, 25)


@pytest.fixture(scope="module")
def golden():
    with np.load(shared_path("golden", "lens", "cases.npz"), allow_pickle=False) as d:
        return {k: d[k] for k in d.files}


@pytest.fixture(scope="module")
def inference(golden):
    import jax.numpy as jnp

    cfg = L.LensConfig()
    x = L.input_intensity(golden["query_images"], cfg.dims)
    noise = L.noise_matrix(cfg.timebin, 80, cfg.dims, cfg.noise_seed)
    out = L.spike_counts(jnp.asarray(golden["model_feature_w"]), jnp.asarray(golden["model_output_w"]),
                         jnp.asarray(x), jnp.asarray(noise), L.zero_state(cfg), with_spikes=True)
    return x, noise, {k: np.asarray(v) for k, v in out.items() if k != "state"}


@pytest.mark.golden
def test_inputs_and_noise_matrix_exact(golden, inference):
    x, noise, out = inference
    np.testing.assert_array_equal(x, golden["input_intensity"])
    np.testing.assert_array_equal(noise, golden["rand_uniform_sel"])
    np.testing.assert_array_equal(out["raster"], golden["input_raster"])


@pytest.mark.golden
def test_spikes_and_similarity_exact(golden, inference):
    _, _, out = inference
    np.testing.assert_array_equal(out["feature_spikes"], golden["feature_spikes"])
    np.testing.assert_array_equal(out["output_spikes"], golden["output_spikes"])
    np.testing.assert_array_equal(out["feature_spikes"].sum(axis=1), golden["feature_spike_counts"])
    np.testing.assert_array_equal(out["counts"], golden["sim_matrix"])
    assert out["output_spikes"].max() >= 2 or out["feature_spikes"].max() >= 2  # multi-spike steps occur
    np.testing.assert_allclose(out["feature_current"][:3], golden["feature_current_q012"], rtol=0, atol=5e-7)
    np.testing.assert_allclose(out["output_current"][:3], golden["output_current_q012"], rtol=0, atol=5e-7)


@pytest.mark.golden
def test_sequence_matching_ground_truth_and_recall(golden):
    seq = np.asarray(sequence_match(golden["sim_matrix"], 2))
    np.testing.assert_array_equal(seq, golden["sim_seq"])
    gt = lens_ground_truth(golden["GT"], 2, 3)
    np.testing.assert_array_equal(gt, golden["GTtol"].astype(bool))
    r = recall_at_k(seq, gt, ks=KS)["recall_at"]
    # The project's tie rule (lower reference index first) is the fixture's "stable, low index" row.
    np.testing.assert_allclose([r[k] for k in KS], golden["recall_stable_low_index_wins"], rtol=0, atol=1e-12)
    assert all(golden["recall_tie_lo"][i] <= r[k] <= golden["recall_tie_hi"][i] for i, k in enumerate(KS))
    band = recall_tie_band(seq, gt, ks=KS)
    np.testing.assert_allclose([band["hi"][k] for k in KS], golden["recall_tie_hi"], rtol=0, atol=1e-12)
    # Our worst case counts a max tied only by true references as a hit, the fixture's as a miss.
    assert all(golden["recall_tie_lo"][i] <= band["lo"][k] <= r[k] for i, k in enumerate(KS))
    assert golden["recall_numpy_argsort"][0] <= band["hi"][1] and golden["recall_numpy_argsort"][0] >= band["lo"][1]


@pytest.mark.golden
def test_reset_state_option_changes_counts_as_the_readme_says(golden):
    import jax.numpy as jnp

    cfg = L.LensConfig(reset_state=True)
    x = L.input_intensity(golden["query_images"], cfg.dims)
    out = L.spike_counts(jnp.asarray(golden["model_feature_w"]), jnp.asarray(golden["model_output_w"]),
                         jnp.asarray(x), jnp.asarray(L.noise_matrix(250, 80, 10)), L.zero_state(cfg), reset_state=True)
    # README: "resetting per query changes 2,395 of the 10,000 output counts".
    assert int((np.asarray(out["counts"]) != golden["sim_matrix"]).sum()) == 2395


@pytest.mark.slow
@pytest.mark.parametrize("reset_state", [False, True])
def test_state_carries_across_blocks(reset_state):
    """Blocks of frames give the same counts and final membranes as one block, bit for bit: the
    state flows across calls, and the masked frames that pad a short last block (7 frames in
    blocks of 3 -> 3, 3, 1 + 2 padding) change nothing. A second traverse continued from the
    returned state sees it too."""
    import jax.numpy as jnp
    from flax import nnx

    rng = np.random.default_rng(0)
    cfg = L.LensConfig(n_input=16, n_feature=24, n_places=8, timebin=20, reset_state=reset_state)
    model = L.Lens(cfg)
    nnx.update(model, {"feature_layer": {"w": {"kernel": jnp.asarray(rng.normal(0, 0.5, (16, 24)), jnp.float32)}},
                       "output_layer": {"w": {"kernel": jnp.asarray(rng.normal(0, 0.5, (24, 8)), jnp.float32)}}})
    frames = rng.integers(0, 256, (11, 12, 12), dtype=np.uint8)
    one, one_state = L.run(model, frames, block=64)
    for block in (3, 2):
        parts, state = L.run(model, frames[:7], block=block)
        rest, rest_state = L.run(model, frames[7:], state=state, block=block)
        np.testing.assert_array_equal(np.concatenate([parts, rest]), one)
        for a, b in zip(rest_state, one_state):
            np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    assert one.sum() > 0
    # The padding frames are masked, whatever they hold: here three real, bright frames.
    x = jnp.asarray(L.input_intensity(frames, cfg.dims))
    noise = jnp.asarray(L.noise_matrix(cfg.timebin, 12, cfg.dims, cfg.noise_seed))
    w1, w2 = model.weights()
    alone = L.spike_counts(w1, w2, x[:4], noise, L.zero_state(cfg), reset_state=reset_state)
    padded = L.spike_counts(w1, w2, x[:7], noise, L.zero_state(cfg), reset_state=reset_state, n_valid=4)
    np.testing.assert_array_equal(np.asarray(padded["counts"][:4]), np.asarray(alone["counts"]))
    assert float(np.abs(np.asarray(padded["counts"][4:])).sum()) == 0.0
    for a, b in zip(padded["state"], alone["state"]):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))


def test_block_graphs_compiled_by_a_traverse(caplog):
    """Equal blocks compile one graph (6 frames in blocks of at most 4 -> 3, 3). A traverse with
    a short last block (7 frames in blocks of at most 3 -> 3, 3, 1 + 2 padding) reuses it and
    adds only the masked graph at the same shape, and a later traverse with that block size
    reuses both (8 -> 3, 3, 2 + 1). (Shapes no other test uses, so the counts are these
    traverses' own.)"""
    import logging

    import jax

    cfg = L.LensConfig(n_input=9, n_feature=11, n_places=5, timebin=13)
    frames = np.random.default_rng(1).integers(0, 256, (8, 9, 9), dtype=np.uint8)
    model = L.Lens(cfg)
    compiled = []
    for n, block in ((6, 4), (7, 3), (8, 3)):
        caplog.clear()
        with caplog.at_level(logging.WARNING), jax.log_compiles():
            L.run(model, frames[:n], block=block)
        compiled.append(sum("Compiling jit(_spike_counts)" in r.getMessage() for r in caplog.records))
    assert compiled == [1, 1, 0]


@pytest.mark.golden
@pytest.mark.slow
def test_training_snapshots_and_final_weights_exact(golden):
    import jax.numpy as jnp

    def layer(n):
        keys = {"w": "w", "thr": "thr", "fire_rate": "fire_rate", "exc": "havconnCombinedExc",
                "inh": "havconnCombinedInh", "eta_ip": "eta_ip", "eta_stdp": "eta_stdp"}
        return {k: golden[f"train_init_{n}_{v}"] for k, v in keys.items()}

    for n, force in (("feature", False), ("output", True)):
        lay = layer(n)
        ip, stdp = T.layer_schedule(lay["eta_ip"], lay["eta_stdp"], 12800)
        np.testing.assert_array_equal(ip, golden[f"train_eta_ip_{n}"])
        np.testing.assert_array_equal(stdp, golden[f"train_eta_stdp_{n}"])
        order = golden[f"train_order_{n}"].reshape(-1).astype(np.int32)
        inputs = golden["train_inputs"] if not force else T.feature_outputs(
            golden["train_final_feature_w"], golden["train_final_feature_thr"], golden["train_inputs"])
        consts = T.layer_consts(lay, golden["train_init_feature_fire_rate"] if force else None)
        carry = (jnp.asarray(lay["w"]), jnp.asarray(lay["thr"].reshape(-1)))
        done = 0
        for stop in (1, 10, 100, 1000, 12800):
            carry = T.run_layer_steps(consts, carry, jnp.asarray(inputs), jnp.asarray(order[done:stop]),
                                      jnp.asarray(ip[done:stop]), jnp.asarray(stdp[done:stop]), jnp.uint32(0),
                                      exact=True, force=force)
            done = stop
            tag = f"{n}_{{}}_after{stop}" if stop < 12800 else f"final_{n}_{{}}"
            np.testing.assert_array_equal(np.asarray(carry[0]), golden["train_" + tag.format("w")], err_msg=tag)
            np.testing.assert_array_equal(np.asarray(carry[1]), golden["train_" + tag.format("thr")].reshape(-1))


@pytest.mark.golden
@pytest.mark.slow
def test_train_from_fixture_state_reproduces_final_weights(golden):
    def layer(n):
        keys = {"w": "w", "thr": "thr", "fire_rate": "fire_rate", "exc": "havconnCombinedExc",
                "inh": "havconnCombinedInh", "eta_ip": "eta_ip", "eta_stdp": "eta_stdp"}
        return {k: golden[f"train_init_{n}_{v}"] for k, v in keys.items()}

    out = T.train(golden["train_inputs"], L.LensConfig(), init={"feature": layer("feature"), "output": layer("output")},
                  orders={"feature": golden["train_order_feature"], "output": golden["train_order_output"]})
    for n in ("feature", "output"):
        np.testing.assert_array_equal(out[n]["w"], golden[f"train_final_{n}_w"])
        np.testing.assert_array_equal(out[n]["thr"], golden[f"train_final_{n}_thr"])


@pytest.mark.golden
def test_training_inputs_match_within_one_powf_ulp(golden):
    import imageio.v3 as iio

    folder = shared_path("data", "lens_speck_example", "example-reference")
    frames = np.stack([iio.imread(p) for p in sorted(folder.glob("*.png"))])
    x = T.training_inputs(frames, 10)
    g = golden["train_inputs"]
    ulps = np.abs(x.view(np.int32).astype(np.int64) - g.view(np.int32).astype(np.int64))
    assert ulps.max() <= 3 and (ulps == 0).mean() >= 0.99  # torch's SLEEF powf is 1-ulp accurate


@pytest.mark.slow
@pytest.mark.golden
def test_init_layer_draws_as_the_authors(golden):
    """Distributions as the authors' (seeded) draw: masks, magnitudes, fire rates, thresholds."""
    import jax

    specs = {"feature": (100, 200, (0, 0.75), (0.4, 0.6), (0.35, 0.75)), "output": (200, 100, (0, 0.5), (0.5, 0.5), (1, 1))}
    for name, (n_in, n_out, thr, fire, p) in specs.items():
        lay = T.init_layer(jax.random.key(0), n_in, n_out, thr_range=thr, fire_range=fire, p=p, eta_ip=0.02,
                           eta_stdp=0.01)
        g = golden[f"train_init_{name}_w"]
        np.testing.assert_allclose(lay["fire_rate"], golden[f"train_init_{name}_fire_rate"], rtol=0, atol=1e-7)
        assert lay["thr"].min() >= thr[0] and lay["thr"].max() <= thr[1] and lay["thr"].shape == (1, n_out)
        np.testing.assert_array_equal(lay["exc"], lay["w"] > 0)
        np.testing.assert_array_equal(lay["inh"], lay["w"] < 0)
        assert abs(lay["exc"].mean() - (g > 0).mean()) < 0.06 and abs(lay["inh"].mean() - (g < 0).mean()) < 0.06
        mag, gmag = np.abs(lay["w"][lay["w"] != 0]).mean(), np.abs(g[g != 0]).mean()
        assert abs(mag / gmag - 1) < 0.15, (name, mag, gmag)


def test_torch_order_matvec_against_numpy_loop():
    """The lane order of torch_sse_matvec, written independently as a loop over the products."""
    import jax
    import jax.numpy as jnp

    rng = np.random.default_rng(3)
    for k in (1, 3, 4, 7, 49, 100, 200):
        w = rng.standard_normal((8, k)).astype(np.float32)
        x = rng.standard_normal(k).astype(np.float32)
        peel = (k - 1) % 4 + 1
        want = np.zeros(8, np.float32)
        for r in range(8):
            lanes = [np.float32(0)] * 4
            lane0 = np.float32(0)
            for i in range(peel):
                lane0 = np.float32(lane0 + np.float32(w[r, i] * x[i]))
            lanes[0] = lane0
            for i in range(peel, k):
                lanes[(i - peel) % 4] = np.float32(lanes[(i - peel) % 4] + np.float32(w[r, i] * x[i]))
            want[r] = np.float32(np.float32(lanes[0] + lanes[2]) + np.float32(lanes[1] + lanes[3]))
        got = jax.jit(T.torch_sse_matvec)(jnp.asarray(w), jnp.asarray(x), jnp.uint32(0))
        np.testing.assert_array_equal(np.asarray(got), want, err_msg=f"K={k}")


def test_lens_frame_against_the_authors_loop():
    rng = np.random.default_rng(1)
    h, w, roi = 30, 40, 16
    xs, ys = rng.integers(0, w, 3000), rng.integers(0, h, 3000)
    xs[:400], ys[:400] = 20, 15  # a pixel with more than 255 events wraps
    counts = np.zeros((h, w), np.int64)
    np.add.at(counts, (ys, xs), 1)
    x0, y0 = (w - roi) // 2, (h - roi) // 2
    want = np.zeros((roi, roi), np.int64)
    for x, y in zip(xs, ys):
        if x0 <= x < x0 + roi and y0 <= y < y0 + roi:
            want[y - y0 - 1, x - x0 - 1] += 1  # the authors' frame[event.y-1, event.x-1] += 1
    got = np.asarray(lens_frame(counts.astype(np.float32), roi=roi))
    np.testing.assert_array_equal(got, want.astype(np.uint8))
    assert want.max() > 255
    with pytest.raises(EventGemError, match="does not fit"):
        lens_frame(counts.astype(np.float32), roi=64)


def test_bad_inputs_raise_clear_errors():
    with pytest.raises(EventGemError, match="do not subsample"):  # square (v0.1.1): 11 // 4 = 2 gives 5 blocks, not 4
        L.input_intensity(np.zeros((2, 11, 11), np.uint8), 4)
    with pytest.raises(EventGemError, match="do not subsample"):  # v0.1.1's network would not take 40x40
        L.subsample_index(80, 28)
    assert L.input_intensity(np.zeros((2, 8, 11), np.uint8), 4).shape == (2, 16)  # W x H: 5 columns, the first 4
    with pytest.raises(EventGemError, match="stack"):
        L.input_intensity(np.zeros((8, 8), np.uint8), 4)
    with pytest.raises(EventGemError, match="uint8"):
        L.input_intensity(np.zeros((2, 8, 8), np.float32), 4)
    with pytest.raises(EventGemError, match="do not subsample"):
        L.subsample_index(5, 10)
    with pytest.raises(EventGemError, match="INxx_FNxx_DBxx"):
        L.LensConfig.from_name("model.pth")
    with pytest.raises(EventGemError, match="square"):
        L.LensConfig(n_input=50)
    with pytest.raises(EventGemError, match="reference vectors"):
        T.train(np.zeros((5, 100), np.float32), L.LensConfig(), key=None)
    with pytest.raises(EventGemError, match="non-empty"):
        L.run(L.Lens(L.LensConfig()), np.zeros((0, 80, 80), np.uint8))


@pytest.mark.torch
@pytest.mark.slow
@pytest.mark.golden
def test_converter_real_models(golden, tmp_path):
    pytest.importorskip("torch")
    from weights_convert import lens as C
    from weights_convert.__main__ import main

    src = shared_path("data", "lens_models", "example-reference_LENS_IN100_FN200_DB100.pth")
    assert main(["lens", str(src), str(tmp_path / "example")]) == 0
    model, meta = L.load(tmp_path / "example")
    assert model.cfg == L.LensConfig() and meta["model"] == "lens"
    w1, w2 = model.weights()
    np.testing.assert_array_equal(np.asarray(w1), golden["model_feature_w"])
    np.testing.assert_array_equal(np.asarray(w2), golden["model_output_w"])
    np.testing.assert_array_equal(np.asarray(model.feature_layer.thr[...]), golden["model_feature_thr"])

    sun = shared_path("data", "lens_models", "sunset2_LENS_IN49_FN63_DB641.pth")
    assert main(["lens", str(sun), str(tmp_path / "sunset2")]) == 0
    assert L.load(tmp_path / "sunset2")[0].cfg.name == "IN49_FN63_DB641"

    # a name whose tag disagrees with the tensors, and a state dict with a key missing
    import shutil

    import torch

    bad = tmp_path / "x_LENS_IN100_FN200_DB100.pth"
    shutil.copy(sun, bad)
    assert main(["lens", str(bad), str(tmp_path / "bad")]) == 2
    sd = torch.load(src, weights_only=True)
    with pytest.raises(EventGemError, match="shape mismatch"):
        C.convert_state_dict({k: v.numpy() for k, v in torch.load(sun, weights_only=True).items()}, L.LensConfig())
    del sd["output_layer.thr"]
    sd["extra"] = torch.zeros(1)
    with pytest.raises(EventGemError, match=r"missing key.*output_layer\.thr.*unexpected key.*extra"):
        C.convert_state_dict({k: v.numpy() for k, v in sd.items()}, L.LensConfig())


@pytest.mark.torch
@pytest.mark.golden
def test_real_data_real_weights(golden, tmp_path):
    """The converted shipped model on the real Speck query frames reproduces the authors' matrix."""
    pytest.importorskip("torch")
    import imageio.v3 as iio

    from weights_convert.__main__ import main

    src = shared_path("data", "lens_models", "example-reference_LENS_IN100_FN200_DB100.pth")
    assert main(["lens", str(src), str(tmp_path / "m")]) == 0
    model, _ = L.load(tmp_path / "m")
    folder = shared_path("data", "lens_speck_example", "example-query")
    frames = np.stack([iio.imread(p) for p in sorted(folder.glob("*.png"))])
    counts, _ = L.run(model, frames, block=32)
    np.testing.assert_array_equal(counts, golden["sim_matrix"])
    gt = np.load(shared_path("data", "lens_speck_example", "GT.npy"))
    r1 = recall_at_k(sequence_match(counts, 2), lens_ground_truth(gt, 2, 3), ks=(1,))["recall_at"][1]
    assert 0.535 <= r1 <= 0.697 and abs(r1 - golden["recall_stable_low_index_wins"][0]) < 1e-12


# --------------------------------------------------------------------------- the commands


def _frames_dataset(root, n=8, size=20, seed=0, sizes=None):
    import imageio.v3 as iio

    rng = np.random.default_rng(seed)
    base = rng.integers(0, 40, (n, size, size), dtype=np.uint8)
    for name, noise in (("ref", 0), ("qry", 3)):
        d = root / name
        d.mkdir(parents=True)
        for i in range(n):
            img = np.clip(base[i].astype(int) + rng.integers(0, noise + 1, (size, size)), 0, 255).astype(np.uint8)
            if sizes is not None and name == "qry" and i == 1:
                img = np.zeros(sizes, np.uint8)
            iio.imwrite(d / f"image_{i:04d}.png", img)
    np.save(root / "GT.npy", np.eye(n, dtype=bool))
    return root


@pytest.mark.torch
@pytest.mark.slow
@pytest.mark.golden
def test_evaluate_command_real_data_real_weights(golden, tmp_path):
    pytest.importorskip("torch")
    from eventgem_jax.cli import main as eventgem
    from weights_convert.__main__ import main as convert

    src = shared_path("data", "lens_models", "example-reference_LENS_IN100_FN200_DB100.pth")
    assert convert(["lens", str(src), str(tmp_path / "m")]) == 0
    out = tmp_path / "ev"
    data = shared_path("data", "lens_speck_example")
    assert eventgem(["evaluate", "--dataset", "frames", "--data-root", str(data), "--reference", "example-reference",
                     "--query", "example-query", "--method", "lens", "--lens-model", str(tmp_path / "m"),
                     "--no-cache", "--quiet", "--latency-windows", "1000", "--out", str(out)]) == 0
    np.testing.assert_array_equal(np.load(out / "example-query" / "similarity_lens.npy"), golden["sim_matrix"].T)
    np.testing.assert_array_equal(np.load(out / "example-query" / "similarity_lens_sequence_matched.npy"), golden["sim_seq"])
    import json

    doc = json.loads((out / "results.json").read_text())
    r1 = doc["queries"]["example-query"]["methods"]["lens"]["recall_at"]["1"]
    assert 0.535 <= r1 <= 0.697 and abs(r1 - golden["recall_stable_low_index_wins"][0]) < 1e-12
    assert "lower reference index ranks first" in (out / "results.md").read_text()
    # The batch-1 path, one Speck frame at a time over every query frame in order (the membranes
    # carried as the authors' code carries them): each frame's best place is the golden matrix's.
    n_q = golden["sim_matrix"].shape[0]
    lat = doc["latency"]["lens"]
    assert lat["windows"] == n_q and lat["hz"] > 0 and lat["top1_as_offline"] == f"{n_q} of {n_q}", lat
    # a model of another size than the data
    assert convert(["lens", str(shared_path("data", "lens_models", "sunset2_LENS_IN49_FN63_DB641.pth")),
                    str(tmp_path / "sun")]) == 0
    with pytest.raises(EventGemError, match="641 places but the reference traverse has 100 frames"):
        from eventgem_jax.evaluation.methods import make_config
        from eventgem_jax.evaluation.run import evaluate

        evaluate(make_config(dataset="frames", data_root=str(data), reference="example-reference",
                            query="example-query", method=("lens",), lens_model=str(tmp_path / "sun"),
                            out=str(tmp_path / "ev2"), no_cache=True, quiet=True))


@pytest.mark.slow
def test_train_lens_and_evaluate_commands(tmp_path, capsys):
    import json

    from eventgem_jax.cli import main as eventgem

    root = _frames_dataset(tmp_path / "data")
    common = ["--dataset", "frames", "--data-root", str(root), "--reference", "ref"]
    assert eventgem(["train-lens", *common, "--epochs", "3", "--seed", "1", "--quiet", "--out", str(tmp_path / "m")]) == 0
    model, meta = L.load(tmp_path / "m")
    assert model.cfg.name == "IN100_FN200_DB8" and "train-lens" in meta["source"]
    assert eventgem(["train-lens", *common, "--epochs", "3", "--quiet", "--out", str(tmp_path / "m")]) == 2
    assert "already exists" in capsys.readouterr().err
    ev = ["evaluate", *common, "--query", "qry", "--method", "lens", "--lens-epochs", "3", "--quiet",
          "--cache", str(tmp_path / "cache")]
    assert eventgem(ev + ["--lens-model", str(tmp_path / "m"), "--out", str(tmp_path / "e1")]) == 0
    # without --lens-model: trained on the reference, then read back from the cache
    assert eventgem(ev + ["--lens-seed", "1", "--out", str(tmp_path / "e2")]) == 0
    assert eventgem(ev + ["--lens-seed", "1", "--out", str(tmp_path / "e3")]) == 0
    d1, d2, d3 = (json.loads((tmp_path / e / "results.json").read_text())["queries"]["qry"]["methods"]["lens"] for e in ("e1", "e2", "e3"))
    assert d2["info"]["lens"]["cache"] and d3["stages"]["training"]["total_s"] == 0
    for e in ("e2", "e3"):  # the same seed and settings as train-lens: the same model, the same matrix
        np.testing.assert_array_equal(np.load(tmp_path / e / "qry" / "similarity_lens.npy"),
                                      np.load(tmp_path / "e1" / "qry" / "similarity_lens.npy"))
    assert d1["recall_at"]["1"] == d2["recall_at"]["1"]


def test_lens_commands_bad_input(tmp_path, capsys):
    from eventgem_jax.cli import main as eventgem

    mixed = _frames_dataset(tmp_path / "mixed", sizes=(30, 30))
    common = ["--dataset", "frames", "--reference", "ref", "--query", "qry", "--method", "lens", "--quiet"]
    assert eventgem(["evaluate", *common, "--data-root", str(mixed), "--out", str(tmp_path / "o1")]) == 2
    assert "different sizes" in capsys.readouterr().err
    empty = tmp_path / "empty"
    (empty / "ref").mkdir(parents=True)
    (empty / "qry").mkdir()
    assert eventgem(["evaluate", *common, "--data-root", str(empty), "--out", str(tmp_path / "o2")]) == 2
    assert "no .png frames" in capsys.readouterr().err
    assert eventgem(["train-lens", "--dataset", "frames", "--data-root", str(empty), "--reference", "ref",
                     "--out", str(tmp_path / "m")]) == 2
    small = _frames_dataset(tmp_path / "small", size=6)
    assert eventgem(["train-lens", "--dataset", "frames", "--data-root", str(small), "--reference", "ref",
                     "--out", str(tmp_path / "m")]) == 2
    assert "subsample" in capsys.readouterr().err


# --------------------------------------------------------------------------- Event-LAB's LENS (W x H)


def _strided_one_hot(image: np.ndarray, dims: int) -> np.ndarray:
    """The authors' subsampling as a convolution: a one-hot k_y x k_x kernel (its 1 at
    (k_y//2 - 1, k_x//2 - 1), torch's negative index for k = 1) at stride (k_y, k_x), by scipy."""
    from scipy.signal import correlate2d

    h, w = image.shape
    ky, kx = h // dims, w // dims
    kernel = np.zeros((ky, kx))
    kernel[(ky // 2 - 1) % ky, (kx // 2 - 1) % kx] = 1.0
    return correlate2d(image, kernel, mode="valid")[::ky, ::kx][:dims, :dims]


@pytest.mark.parametrize("hw,dims,blocks", [((260, 346), 28, (28, 28)), ((80, 80), 10, (10, 10)),
                                             ((30, 47), 4, (4, 4)), ((480, 640), 28, (28, 29))])
def test_subsampling_is_the_strided_one_hot_conv(hw, dims, blocks):
    # The conv's first dims x dims outputs; 640 // 28 = 22 gives 29 columns (the paper's NSAVP
    # setting), of which the W x H rule reads the first 28.
    ky, kx = hw[0] // dims, hw[1] // dims
    assert ((hw[0] - ky) // ky + 1, (hw[1] - kx) // kx + 1) == blocks
    idx_image = np.arange(hw[0] * hw[1], dtype=np.float64).reshape(hw)
    conv = _strided_one_hot(idx_image, dims)
    assert conv.shape == (dims, dims)
    np.testing.assert_array_equal(L.subsample_index(hw, dims), conv.reshape(-1).astype(np.int64))
    if hw[0] == hw[1]:  # v0.1.1's square form is the same selection
        np.testing.assert_array_equal(L.subsample_index(hw[0], dims), L.subsample_index(hw, dims))


def test_full_sensor_noise_columns_are_the_full_matrix_columns():
    # 346 x 260 (89,960 pixels) exceeds the one-block path; its row-by-row draw must keep the
    # same mt19937 sequence as drawing the whole (timebin, H*W) matrix at once.
    timebin, hw, dims = 3, (260, 346), 28
    full = L._noise_full(timebin, hw[0] * hw[1], 50)
    np.testing.assert_array_equal(L.noise_matrix(timebin, hw, dims), full[:, L.subsample_index(hw, dims)])


def test_eventlab_frames_clip_and_keep_the_sensor():
    from eventgem_jax.frames.lens_frames import eventlab_frames

    counts = np.zeros((2, 260, 346), np.float32)
    counts[0, 0, 0], counts[0, 259, 345], counts[1, 10, 20] = 300, 7, 255
    got = eventlab_frames([counts[:1], counts[1:]])
    want = np.clip(counts, 0, 255).astype(np.uint8)  # Event-LAB: np.clip(0, 255).astype(np.uint8)
    np.testing.assert_array_equal(got, want)
    assert got.shape == (2, 260, 346) and got[0, 0, 0] == 255 and got[0, 259, 345] == 7


def test_lens_28x28_over_346x260_runs_and_trains():
    # Inference and training on full-sensor frames at --dims 28: the inputs are the frames at the
    # strided one-hot pixels (scipy reference), / 255; 784 inputs, 1568 features, one place a frame.
    rng = np.random.default_rng(0)
    frames = rng.integers(0, 256, (3, 260, 346)).astype(np.uint8)
    x = L.input_intensity(frames, 28)
    want = np.stack([_strided_one_hot(f.astype(np.float64), 28).reshape(-1) for f in frames]) / 255
    np.testing.assert_allclose(x, want, rtol=0, atol=1e-7)
    model = T.train_model(frames, dims=28, tcfg=T.LensTrainConfig(epochs_feature=1, epochs_output=1), timebin=20)
    assert model.cfg.name == "IN784_FN1568_DB3"
    counts, _ = L.run(model, frames)
    assert counts.shape == (3, 3)
    with pytest.raises(EventGemError, match="do not subsample"):
        T.check_fits(model.cfg, n_reference=3, roi=(260, 20))
