"""EventVLAD (denoiser -> VGG16 -> NetVLAD) vs the golden fixture ``shared/golden/eventvlad``.

Tolerances: the README states the fp32-vs-fp64 noise floor of the denoiser output, the
descriptors and the distances; for the other taps the floor below was measured the same
way (the authors' modules in float64 on the fixture's fp32 inputs,
``experiments/eventvlad_fp64_floors.py``, ``experiments/results/eventvlad_floors.json``).
Two correct fp32 implementations may each sit a floor away from fp64 in opposite
directions, and XLA and ATen reduce in different orders: every tolerance is 5x the floor
(the superevent tests' rule). The uint8 PNG is the hand-off between the two networks and a
pixel on a rounding boundary may flip between fp32 runs (the reference flips one of its
own against fp64), so the VGG stage is fed the fixture's PNG, and the PNG itself may differ
in a few pixels by 1.
"""

from __future__ import annotations

import numpy as np
import pytest
from conftest import shared_path

FLOOR = {  # README "Noise floor" (max over ref / qry), then measured (eventvlad_floors.json)
    "denoiser_output": 8.3e-7, "recon_steps_triplet0": 8.3e-7, "descriptor": 2.7e-7, "distance_matrix": 1.0e-7,
    "conv5_3_relu": 1.3e-3, "pool5": 1.2e-3, "fc6_relu": 1.3e-3, "fc7_relu": 8.7e-4, "fc8": 7.7e-4,
    "assign_logits": 1.1e-5, "soft_assign": 5.1e-7, "vlad_intra": 3.0e-7,
}
TOL = {k: 5 * v for k, v in FLOOR.items()}
MAX_U8_FLIPS = 4  # per traverse, each by 1 (the reference flips 1 of 3 x 65,536 against fp64)


def nchw(a):
    a = np.asarray(a)
    return a.transpose(0, 3, 1, 2) if a.ndim == 4 else a


@pytest.fixture(scope="session")
def golden():
    with np.load(shared_path("golden", "eventvlad", "cases.npz"), allow_pickle=False) as d:
        return {k: d[k] for k in d.files}


@pytest.fixture(scope="session")
def checkpoints(tmp_path_factory):
    """Both golden specs materialised in the authors' on-disk layouts (../shared is read-only)."""
    import subprocess
    import sys

    out = tmp_path_factory.mktemp("eventvlad_ckpt")
    paths = {"denoiser": out / "denoiser_brisbane", "netvlad": out / "vgg16_eventvlad.tar"}
    for name, spec in (("denoiser", "denoiser_spec.json"), ("netvlad", "vgg16_eventvlad_spec.json")):
        subprocess.run([sys.executable, str(shared_path("golden", "materialize.py")),
                        str(shared_path("golden", "eventvlad", spec)), str(paths[name])], check=True)
    return paths


@pytest.fixture(scope="session")
def weights(checkpoints, tmp_path_factory):
    """The two checkpoints converted with the CLI."""
    from weights_convert.__main__ import main

    out = tmp_path_factory.mktemp("eventvlad_weights")
    dirs = {"denoiser": out / "denoiser", "netvlad": out / "netvlad"}
    assert main(["eventvlad-denoiser", str(checkpoints["denoiser"]), str(dirs["denoiser"])]) == 0
    assert main(["eventvlad-netvlad", str(checkpoints["netvlad"]), str(dirs["netvlad"])]) == 0
    return dirs


@pytest.fixture(scope="session")
def pipeline(weights):
    from eventgem_jax.models import eventvlad as V
    from eventgem_jax.models import eventvlad_denoiser as Dn
    from eventgem_jax.stages.eventvlad import EventVLAD

    return EventVLAD(Dn.load(weights["denoiser"])[0], V.load(weights["netvlad"])[0], batch_size=2)


# --------------------------------------------------------------------------- frames and preprocessing


@pytest.mark.slow
@pytest.mark.golden
def test_polarity_frames_are_event_lab_frames(golden, davis_events):
    """Event-LAB's polarity frames are this package's histogram windows; they differ only where
    Event-LAB's builder loses the events at exactly the first start tick (the project keeps them)."""
    from eventgem_jax.frames.representations import histogram
    from eventgem_jax.frames.windows import pad_windows, time_windows

    ev = davis_events
    for name in ("ref", "qry"):
        start = int(golden[f"{name}_start_tick_us"])
        wins = list(time_windows([ev], window_us=int(golden["window_ms"]) * 1000,
                                 offset_us=None if name == "ref" else start))
        assert wins[0].t_start_us == start
        pe = pad_windows(wins)
        frames = np.asarray(histogram(pe.x, pe.y, pe.p, pe.valid, height=260, width=346))
        want = golden[f"{name}_frames"]
        assert frames.shape == want.shape
        at_start = (ev.t == start)
        lost = np.zeros_like(frames)
        np.add.at(lost[0], (ev.y[at_start], ev.x[at_start], np.where(ev.p[at_start] > 0, 0, 1)), 1)
        np.testing.assert_array_equal(frames - lost, want)
    assert np.count_nonzero(ev.t == int(golden["ref_start_tick_us"])) == 2  # what the fixture lost


@pytest.mark.golden
def test_denoiser_input_matches_fixture(golden):
    import jax

    from eventgem_jax.frames import triplets as T

    for name in ("ref", "qry"):
        frames = golden[f"{name}_frames"]
        vmax = [float(T.percentile_linear(f.sum(-1), 99.0)) for f in frames]
        np.testing.assert_array_equal(vmax, golden[f"{name}_vmax"])
        imgs = jax.jit(jax.vmap(T.denoiser_image))(frames)
        trip = np.asarray(T.sliding_triplets(imgs))
        # float32 area resize in another summation order: one ulp at most
        np.testing.assert_allclose(nchw(trip), golden[f"{name}_denoiser_input"], rtol=0, atol=6e-8)
    np.testing.assert_array_equal(T.triplet_centres(4), [1, 2])


@pytest.mark.parametrize("q", [99.0, 50.0, 98.5, 0.0, 100.0, 37.3])
def test_percentile_matches_numpy(q):
    from eventgem_jax.frames import triplets as T

    rng = np.random.default_rng(int(q * 10))
    x = rng.standard_normal((17, 59)).astype(np.float32)
    np.testing.assert_allclose(float(T.percentile_linear(x, q)), np.percentile(x, q), rtol=2.4e-7, atol=1e-12)
    counts = rng.poisson(0.3, (260, 346)).astype(np.float32)  # plateaus: exact
    assert float(T.percentile_linear(counts, q)) == np.float32(np.percentile(counts, q))


def _to_float01_numpy(arr, percentile=99.0):
    """Event-LAB's ``to_float01`` restated (float32 input branch)."""
    maxv = float(arr.max())
    if maxv <= 1.0 + 1e-6 and arr.min() >= -1e-6:
        return np.clip(arr, 0.0, 1.0)
    vmax = float(np.percentile(arr, percentile))
    if not np.isfinite(vmax) or vmax <= 0:
        vmax = max(maxv, 1.0)
    return np.clip(arr / vmax, 0.0, 1.0)


def test_to_float01_branches():
    from eventgem_jax.frames import triplets as T

    rng = np.random.default_rng(0)
    sparse = np.zeros((40, 50), np.float32)
    sparse[3, 4], sparse[7, 8] = 7.0, 2.0  # p99 = 0: divides by the max
    cases = {"counts": rng.poisson(2.0, (40, 50)).astype(np.float32), "in_unit": rng.uniform(0, 1, (40, 50)).astype(np.float32),
             "sparse": sparse, "zeros": np.zeros((40, 50), np.float32)}
    for name, g in cases.items():
        np.testing.assert_array_equal(np.asarray(T.to_float01(g)), _to_float01_numpy(g), err_msg=name)


@pytest.mark.golden
def test_vgg_gray_is_bit_exact_with_opencv(golden):
    import cv2

    from eventgem_jax.stages.eventvlad import vgg_gray

    for name in ("ref", "qry"):
        np.testing.assert_array_equal(np.asarray(vgg_gray(golden[f"{name}_denoised_u8"])),
                                      golden[f"{name}_vgg_input_gray_u8"])
    u8 = np.random.default_rng(1).integers(0, 256, (256, 256), dtype=np.uint8)
    want = cv2.resize(cv2.cvtColor(u8, cv2.COLOR_GRAY2RGB), (224, 224), interpolation=cv2.INTER_AREA)
    np.testing.assert_array_equal(np.asarray(vgg_gray(u8)), want[..., 0])


def test_to_uint8_rounds_as_numpy():
    from eventgem_jax.stages.eventvlad import to_uint8

    k = np.arange(256, dtype=np.float32)
    edges = np.concatenate([(k + 0.5) / 255, (k - 0.5) / 255]).astype(np.float32)
    y = np.concatenate([np.nextafter(edges, np.float32(-1)), edges, np.nextafter(edges, np.float32(2)),
                        np.float32([-0.3, 0.0, 1.0, 1.7])])
    want = (np.clip(y, 0.0, 1.0) * 255.0 + 0.5).astype(np.uint8)
    np.testing.assert_array_equal(np.asarray(to_uint8(y)), want)


@pytest.mark.torch
def test_upsample2_matches_torch():
    torch = pytest.importorskip("torch")
    from eventgem_jax.models.eventvlad_denoiser import upsample2_bilinear

    x = np.random.default_rng(2).standard_normal((2, 5, 7, 3)).astype(np.float32)
    want = torch.nn.functional.interpolate(torch.from_numpy(x.transpose(0, 3, 1, 2)), scale_factor=2,
                                           mode="bilinear", align_corners=False).numpy().transpose(0, 2, 3, 1)
    np.testing.assert_allclose(np.asarray(upsample2_bilinear(x)), want, rtol=0, atol=1e-6)


@pytest.mark.golden
def test_distance_matrix_orientation(golden):
    from eventgem_jax.stages.eventvlad import distance_matrix

    d = distance_matrix(golden["ref_descriptor"], golden["qry_descriptor"])
    assert d.shape == (2, 1)  # rows = references
    np.testing.assert_allclose(d, golden["distance_matrix"], rtol=0, atol=TOL["distance_matrix"])


# --------------------------------------------------------------------------- networks (golden)


@pytest.mark.golden
@pytest.mark.slow
def test_denoiser_parity(weights, golden):
    import jax
    import jax.numpy as jnp
    from flax import nnx

    from eventgem_jax.models import eventvlad_denoiser as Dn

    model, meta = Dn.load(weights["denoiser"])
    assert meta["model"] == Dn.MODEL_NAME
    g, s = nnx.split(model)
    full = jax.jit(lambda s, x: nnx.merge(g, s)(x))
    steps = jax.jit(lambda s, x: nnx.merge(g, s).ReconNet(x, all_steps=True))
    for name in ("ref", "qry"):
        x = jnp.asarray(golden[f"{name}_denoiser_input"].transpose(0, 2, 3, 1))
        np.testing.assert_allclose(nchw(full(s, x)), golden[f"{name}_denoiser_output"], rtol=0,
                                   atol=TOL["denoiser_output"], err_msg=name)
        np.testing.assert_allclose(np.asarray(steps(s, x[:1]))[:, 0, ..., 0], golden[f"{name}_recon_steps_triplet0"],
                                   rtol=0, atol=TOL["recon_steps_triplet0"], err_msg=name)


@pytest.mark.golden
@pytest.mark.slow
def test_vgg_netvlad_parity_from_the_png(pipeline, golden):
    from eventgem_jax.stages.eventvlad import distance_matrix

    desc = {}
    for name in ("ref", "qry"):
        d, gray, taps = pipeline.describe_png(golden[f"{name}_denoised_u8"], trace=True)
        np.testing.assert_array_equal(gray, golden[f"{name}_vgg_input_gray_u8"])
        for tap, v in taps.items():
            np.testing.assert_allclose(nchw(v), golden[f"{name}_{tap}"], rtol=0, atol=TOL[tap], err_msg=f"{name} {tap}")
        np.testing.assert_allclose(d, golden[f"{name}_descriptor"], rtol=0, atol=TOL["descriptor"], err_msg=name)
        assert np.all(np.abs(np.linalg.norm(d, axis=1) - 0.771) < 1e-3)  # not unit vectors
        desc[name] = d
    np.testing.assert_allclose(distance_matrix(desc["ref"], desc["qry"]), golden["distance_matrix"], rtol=0,
                               atol=TOL["distance_matrix"])


@pytest.mark.golden
@pytest.mark.slow
def test_pipeline_from_frames(pipeline, golden):
    """Frames -> denoiser -> PNG on the device: the PNG within a few 1-level flips of the
    reference's; descriptors those of the VGG stage on this PNG; streaming in batches that
    cut triplets apart gives the same descriptors."""
    described = {}
    for name in ("ref", "qry"):
        out = described[name] = pipeline.describe(golden[f"{name}_frames"], keep_u8=True)
        np.testing.assert_array_equal(out.windows, np.arange(1, len(golden[f"{name}_frames"]) - 1))
        diff = out.denoised_u8.astype(int) - golden[f"{name}_denoised_u8"]
        assert np.abs(diff).max() <= 1 and np.count_nonzero(diff) <= MAX_U8_FLIPS, (name, np.count_nonzero(diff))
        own, _ = pipeline.describe_png(out.denoised_u8)
        np.testing.assert_allclose(out.descriptors, own, rtol=0, atol=1e-6)
        if np.count_nonzero(diff) == 0:
            np.testing.assert_allclose(out.descriptors, golden[f"{name}_descriptor"], rtol=0, atol=TOL["descriptor"])
    frames = golden["ref_frames"]
    streamed = list(pipeline.stream([frames[:1], frames[1:3], frames[3:]]))
    assert [len(s) for s in streamed] == [0, 1, 1]
    np.testing.assert_allclose(np.concatenate(streamed), described["ref"].descriptors, rtol=0, atol=1e-6)


# --------------------------------------------------------------------------- bad input


def _zeros_state_dict(shapes, rename):
    import jax


    sd = {}
    for path, leaf in jax.tree_util.tree_flatten_with_path(shapes)[0]:
        keys = [str(p.key) for p in path]
        shape = tuple(leaf.shape)
        if keys[-1] == "kernel":
            keys[-1] = "weight"
            shape = (shape[3], shape[2], shape[0], shape[1]) if len(shape) == 4 else shape[::-1]
        sd[rename(keys)] = np.zeros(shape, np.float32)
    return sd


def _denoiser_sd():
    from eventgem_jax.models.eventvlad_denoiser import SPEC

    def name(keys):
        if keys[:2] == ["ErrorNet", "mid_layer"]:
            keys = keys[:2] + [str(2 * int(keys[2]))] + keys[3:]
        return "module." + ".".join(keys)

    return _zeros_state_dict(SPEC.param_shapes(), name)


def test_denoiser_converter_is_strict():
    from weights_convert.core import ConversionError
    from weights_convert.eventvlad import convert_denoiser_state_dict

    sd = _denoiser_sd()
    params, _ = convert_denoiser_state_dict(dict(sd))
    assert params["ErrorNet"]["mid_layer"]["2"]["kernel"].shape == (3, 3, 64, 64)
    missing = dict(sd)
    del missing["module.ReconNet.unetrecurrent.encoders.2.recurrent_block.reset_gate.weight"]
    with pytest.raises(ConversionError, match=r"1 missing key.*encoders\.2\.recurrent_block\.reset_gate\.weight"):
        convert_denoiser_state_dict(missing)
    wrong = dict(sd)
    wrong["module.ReconNet.unetrecurrent.decoders.0.conv2d.weight"] = np.zeros((256, 512, 3, 3), np.float32)
    with pytest.raises(ConversionError, match=r"shape mismatch.*decoders\.0\.conv2d\.weight \(256, 512, 3, 3\)"):
        convert_denoiser_state_dict(wrong)
    extra = dict(sd, **{"module.ReconNet.unetrecurrent.encoders.4.conv.conv2d.weight": np.zeros(1, np.float32)})
    with pytest.raises(ConversionError, match=r"unexpected key.*encoders\.4"):
        convert_denoiser_state_dict(extra)


def test_checkpoints_swapped_are_named():
    from weights_convert.core import ConversionError
    from weights_convert.eventvlad import convert_denoiser_state_dict, convert_vlad_state_dict

    den = {"module.ReconNet.unetrecurrent.head.conv2d.weight": np.zeros((32, 1, 5, 5), np.float32)}
    vlad = {"encoder.conv1_1.weight": np.zeros((64, 3, 3, 3), np.float32), "pool.centroids": np.zeros((64, 1000))}
    with pytest.raises(ConversionError, match="denoiser checkpoint.*eventvlad-denoiser"):
        convert_vlad_state_dict(den)
    with pytest.raises(ConversionError, match="VGG16 \\+ NetVLAD checkpoint.*eventvlad-netvlad"):
        convert_denoiser_state_dict(vlad)
    with pytest.raises(ConversionError, match="pool.centroids"):
        convert_vlad_state_dict({"encoder.conv1_1.weight": np.zeros(1), "pool.conv.weight": np.zeros(1)})


@pytest.mark.golden
@pytest.mark.slow
def test_converter_cli_refuses_swapped_files(checkpoints, weights, tmp_path, capsys):
    from eventgem_jax.errors import EventGemError
    from eventgem_jax.models import eventvlad as V
    from eventgem_jax.models import eventvlad_denoiser as Dn
    from weights_convert.__main__ import main

    assert main(["eventvlad-netvlad", str(checkpoints["denoiser"]), str(tmp_path / "a")]) == 2
    assert "denoiser checkpoint" in capsys.readouterr().err
    assert main(["eventvlad-denoiser", str(checkpoints["netvlad"]), str(tmp_path / "b")]) == 2
    assert "VGG16 + NetVLAD checkpoint" in capsys.readouterr().err
    assert not (tmp_path / "a").exists() and not (tmp_path / "b").exists()
    with pytest.raises(EventGemError, match="not 'eventvlad-denoiser'"):
        Dn.load(weights["netvlad"])
    with pytest.raises(EventGemError, match="not 'eventvlad-netvlad'"):
        V.load(weights["denoiser"])


def test_bad_frames_are_refused():
    from eventgem_jax.errors import EventGemError
    from eventgem_jax.models import eventvlad as V
    from eventgem_jax.models import eventvlad_denoiser as Dn
    from eventgem_jax.stages.eventvlad import EventVLAD

    ev = EventVLAD(Dn.SPEC.abstract(), V.SPEC.abstract())
    with pytest.raises(EventGemError, match="at least 3 windows"):
        ev.describe(np.zeros((2, 260, 346, 2), np.float32))
    with pytest.raises(EventGemError, match=r"polarity frames \(n, H, W, 2\)"):
        ev.describe(np.zeros((4, 260, 346, 3), np.float32))
    with pytest.raises(EventGemError, match="smaller than the denoiser"):
        ev.describe(np.zeros((4, 200, 346, 2), np.float32))
    with pytest.raises(EventGemError, match="uint8"):
        ev.describe_png(np.zeros((1, 256, 256), np.float32))


# --------------------------------------------------------------------------- eventgem evaluate


@pytest.fixture(scope="module")
def small_weights(tmp_path_factory):
    """Small random EventVLAD networks (4-channel denoiser, narrow VGG) and SuperEvent."""
    from eventgem_jax.models.registry import write_random_weights

    root = tmp_path_factory.mktemp("eventvlad_small")
    write_random_weights(root, small=True, models=("eventvlad-denoiser", "eventvlad-netvlad", "superevent"))
    return root


@pytest.mark.slow
def test_evaluate_eventvlad_excludes_windows_without_a_triplet(tmp_path, small_weights):
    """``--method eventvlad`` / ``eventvlad+rerank``: 5 windows a side give descriptors for
    windows 1..3; the similarity is q . r there (the stage run directly on the traverse's
    polarity frames), reference windows 0 and 4 rank below everything, query windows 0 and 4
    are excluded from Recall@K and counted; a second run reads the feature cache."""
    import json

    from eventgem_jax.cli import main
    from eventgem_jax.events.readers import open_events
    from eventgem_jax.events.synthetic import write_uniform_events
    from eventgem_jax.frames.build import EVENTVLAD_SPEC, build_frames
    from eventgem_jax.models import eventvlad as V
    from eventgem_jax.models import eventvlad_denoiser as Dn
    from eventgem_jax.stages.eventvlad import EventVLAD

    # 300 ms: the last event just before 0.3 s, so 5 whole 50 ms windows (the partial 6th is dropped)
    write_uniform_events(tmp_path / "a.npz", 40_000, duration_us=300_000, seed=3)
    (tmp_path / "a.csv").write_text("t,x,y\n0,0,0\n0.15,50,0\n0.3,100,0\n")
    cache = tmp_path / "cache"

    def run(out, *methods, latency=0, save_descriptors=False):
        args = ["evaluate", "--dataset", "generic", "--reference", str(tmp_path / "a.npz"), "--query",
                str(tmp_path / "a.npz"), "--reference-pose", str(tmp_path / "a.csv"), "--query-pose",
                str(tmp_path / "a.csv"), "--tolerance-m", "5", "--weights", str(small_weights), "--quiet",
                "--baseline-rerank-top-k", "3", "--cache", str(cache), "--out", str(out), "--latency-windows", str(latency)]
        for m in methods:
            args += ["--method", m]
        if save_descriptors:
            args.append("--save-descriptors")
        assert main(args) == 0
        return json.loads((out / "results.json").read_text())

    doc = run(tmp_path / "o", "eventvlad", "eventvlad+rerank", latency=5)
    # The batch-1 paths: windows 2, 3, 4 arrive (each after the two it completes a triplet with)
    # and rank windows 1, 2, 3, the ones with a descriptor, as the evaluated similarity does.
    for name in ("eventvlad", "eventvlad+rerank"):
        lat = doc["latency"][name]
        assert lat["windows"] == 3 and lat["hz"] > 0 and lat["top1_as_offline"] == "3 of 3", (name, lat)
    sim = np.load(tmp_path / "o" / "a" / "similarity_eventvlad.npy")
    assert sim.shape == (5, 5)
    frames = build_frames(open_events(tmp_path / "a.npz"), EVENTVLAD_SPEC, window_us=50_000).frames
    ev = EventVLAD(Dn.load(small_weights / "eventvlad-denoiser")[0], V.load(small_weights / "eventvlad-netvlad")[0])
    d = ev.describe(frames).descriptors
    np.testing.assert_allclose(sim[1:4, 1:4], d @ d.T, rtol=0, atol=1e-6)
    assert sim[[0, 4]].max() < sim[1:4, 1:4].min()
    for name in ("eventvlad", "eventvlad+rerank"):
        rec = doc["queries"]["a"]["methods"][name]
        assert rec["excluded_queries"]["windows"] == [0, 4] and rec["num_queries"] == 3, name
    # eventvlad scores on Event-LAB's metric step (its (R, Q) ground truth dilated by 5 rows), its
    # +rerank row on the ground truth resized, not dilated (the authors' rerank.py)
    vlad = doc["queries"]["a"]["methods"]["eventvlad"]
    assert vlad["ground_truth"]["rule"] == "eventlab" and vlad["ground_truth"]["dilation_rows"] == 5
    assert "ground_truth" not in doc["queries"]["a"]["methods"]["eventvlad+rerank"]
    feats = doc["queries"]["a"]["methods"]["eventvlad"]["features"]
    # reference and query are one recording: its features are computed once and serve both sides
    assert feats["reference/eventvlad"]["cache"] == feats["query/eventvlad"]["cache"] == "computed"
    np.testing.assert_array_equal(np.load(tmp_path / "o" / "a" / "similarity_eventvlad+rerank_before_rerank.npy"), sim)
    again = run(tmp_path / "o2", "eventvlad", save_descriptors=True)
    assert again["queries"]["a"]["methods"]["eventvlad"]["features"]["query/eventvlad"]["cache"] == "hit"
    np.testing.assert_array_equal(np.load(tmp_path / "o2" / "a" / "similarity_eventvlad.npy"), sim)
    # --save-descriptors: the stage's descriptors L2-normalised on windows 1..3; the windows
    # without a triplet zero rows, marked invalid.
    assert again["queries"]["a"]["methods"]["eventvlad"]["descriptors"]["kind"] == "eventvlad"
    for f in (tmp_path / "o2" / "reference_descriptors_eventvlad.npz", tmp_path / "o2" / "a" / "descriptors_eventvlad.npz"):
        saved = np.load(f)
        assert saved["valid"].tolist() == [False, True, True, True, False] and saved["descriptors"].dtype == np.float32
        np.testing.assert_allclose(saved["descriptors"][1:4], d / np.linalg.norm(d, axis=1, keepdims=True), atol=1e-6)
        assert not saved["descriptors"][[0, 4]].any()
        np.testing.assert_array_equal(np.diff(saved["t_start_us"]), 50_000)
