"""ResNet101-AP-GeM port vs the golden fixture (VPR-methods-evaluation @ adbb6e2 + dirtorch @ 610247f),
and the restricted unpickler that reads its pickled PCA.

Tolerances are the fixture's suggested ones (``shared/golden/apgem/README.md``): 1e-5
relative on backbone outputs (3e-4 absolute at their scale), 1e-4 on GeM and FC, 1e-6 on the
L2-normalised and whitened descriptors and on the similarities (noise floor 2.1e-5 / 2.9e-6 /
5.3e-6 / 6e-8 / 5.2e-8 / 1.2e-7).
"""

from __future__ import annotations

import argparse
import contextlib
import importlib.machinery
import importlib.util
import json
import os
import pathlib
import sys
import types

import numpy as np
import pytest
from conftest import shared_path

from weights_convert import safe_pickle
from weights_convert.core import ConversionError


def _fake_sklearn_pca(module: str):
    """A class that pickles as ``{module}.PCA``, as scikit-learn's does, without scikit-learn.

    Pickling a class looks it up by module name, so ``_save`` installs the modules for the length
    of ``torch.save`` only: a module left in ``sys.modules`` would shadow a real scikit-learn for
    every later test (torch._dynamo probes ``sklearn.__spec__``).
    """
    class PCA:
        pass

    PCA.__module__, PCA.__qualname__ = module, "PCA"
    return PCA


@contextlib.contextmanager
def _importable(cls):
    """``cls`` importable as ``cls.__module__.PCA`` while the block runs; sys.modules restored after."""
    parts = cls.__module__.split(".")
    names = [".".join(parts[:i]) for i in range(1, len(parts) + 1)]
    saved = {n: sys.modules.get(n) for n in names}
    try:
        for n in names:
            sys.modules[n] = types.ModuleType(n)
            sys.modules[n].__spec__ = importlib.machinery.ModuleSpec(n, None)
        for parent, child in zip(names, names[1:]):
            setattr(sys.modules[parent], child.rsplit(".", 1)[1], sys.modules[child])
        sys.modules[names[-1]].PCA = cls
        yield
    finally:
        for n, m in saved.items():
            if m is None:
                sys.modules.pop(n, None)
            else:
                sys.modules[n] = m


def _save(torch, obj, path, **kw):
    """torch.save with every fake PCA class in OBJ importable for the pickler."""
    with contextlib.ExitStack() as stack:
        for pca in obj.get("pca", {}).values():
            if type(pca).__qualname__ == "PCA":
                stack.enter_context(_importable(type(pca)))
        torch.save(obj, path, **kw)


def _make_pca(module, fields):
    pca = _fake_sklearn_pca(module)()
    pca.__dict__.update(n_components=2048, copy=True, whiten=True, svd_solver="auto", tol=0.0, iterated_power="auto",
                        n_oversamples=10, power_iteration_normalizer="auto", random_state=None)
    pca.__dict__.update(fields)
    return pca


@pytest.fixture(scope="module")
def golden():
    with np.load(shared_path("golden", "apgem", "cases.npz"), allow_pickle=False) as d:
        return {k: d[k] for k in d.files}


def build_golden_checkpoint(golden_dir, out):
    """Writes the AP-GeM fixture checkpoint as its README builds it (``golden_dir``'s
    materialize.py + the PCA on top) to ``out``; also used by experiments/precision_report.py."""
    import torch

    golden_dir = pathlib.Path(golden_dir)
    spec = json.loads((golden_dir / "apgem" / "spec.json").read_text())
    m = importlib.util.spec_from_file_location("materialize", golden_dir / "materialize.py")
    mat = importlib.util.module_from_spec(m)
    m.loader.exec_module(mat)
    ckpt = mat.build_checkpoint(spec)
    pca_sd = mat.build_state_dict({"seed": spec["pca"]["seed"], "tensors": spec["pca"]["tensors"]})
    fields = {k: v.numpy().astype(np.float64) for k, v in pca_sd.items()}
    fields.update(n_components_=2048, n_features_in_=2048)
    ckpt["pca"] = {"Landmarks_clean": _make_pca("sklearn.decomposition._pca", fields)}
    _save(torch, ckpt, out)
    return out


@pytest.fixture(scope="module")
def golden_pt(tmp_path_factory):
    """The fixture checkpoint as its README builds it: materialize.py + the PCA on top."""
    pytest.importorskip("torch")
    return build_golden_checkpoint(shared_path("golden"), tmp_path_factory.mktemp("apgem") / "Resnet-101-AP-GeM.pt")


@pytest.fixture(scope="module")
def weights_root(golden_pt, tmp_path_factory):
    """A --weights folder holding apgem/ (and e2vid/, both from the golden checkpoints)."""
    import subprocess

    from weights_convert import apgem as conv
    from weights_convert import e2vid as conv_e2vid

    root = tmp_path_factory.mktemp("converted")
    conv.run(argparse.Namespace(src=str(golden_pt), dst=str(root / "apgem"), overwrite=False, whiten="Landmarks_clean"))
    e2 = golden_pt.parent / "E2VID_lightweight.pth.tar"
    subprocess.run([sys.executable, str(shared_path("golden", "materialize.py")),
                    str(shared_path("golden", "e2vid", "spec.json")), str(e2)], check=True)
    conv_e2vid.run(argparse.Namespace(src=str(e2), dst=str(root / "e2vid"), overwrite=False))
    return root


@pytest.fixture(scope="module")
def model(weights_root):
    from eventgem_jax.models import apgem

    net, meta = apgem.load(weights_root / "apgem")
    return net, net.whitening


@pytest.mark.torch
@pytest.mark.golden
@pytest.mark.slow
def test_apgem_golden(model, golden):
    from eventgem_jax.models import apgem

    net, white = model
    assert float(net.adpool.p[...][0]) == pytest.approx(float(golden["gem_p"]), abs=0)  # read from the file
    q0 = np.asarray(apgem.prepare_images(golden["query_images_rgb"][:1]))[0]
    np.testing.assert_allclose(q0.transpose(2, 0, 1), golden["query_input_q0"], rtol=0, atol=1e-6)
    stem = np.asarray(net.stem(apgem.prepare_images(golden["db_images_rgb"][:1])))[0]
    np.testing.assert_allclose(stem.transpose(2, 0, 1), golden["db_stem_out_i0"], rtol=0, atol=1e-5)
    descs = {}
    # Database as one batch of 3 (main.py: batch 4), queries one at a time (batch 1).
    for pre, batches in (("db", [golden["db_images_rgb"]]), ("query", [q[None] for q in golden["query_images_rgb"]])):
        outs = [apgem.forward(net, b, intermediates=True) for b in batches]
        out = np.concatenate([np.asarray(o[0]) for o in outs])
        taps = {k: np.concatenate([np.asarray(o[1][k]) for o in outs]) for k in ("backbone", "gem", "fc")}
        ref_bb = golden[f"{pre}_backbone_out"]
        np.testing.assert_allclose(taps["backbone"].transpose(0, 3, 1, 2), ref_bb, rtol=0,
                                   atol=1e-5 * np.abs(ref_bb).max() * 2)
        np.testing.assert_allclose(taps["gem"], golden[f"{pre}_gem"], rtol=0, atol=1e-4)
        np.testing.assert_allclose(taps["fc"], golden[f"{pre}_fc"], rtol=0, atol=1e-4)
        np.testing.assert_allclose(out, golden[f"{pre}_net_out"], rtol=0, atol=1e-6)
        descs[pre] = white(out)
        np.testing.assert_allclose(descs[pre], golden[f"{pre}_whitened_f64"], rtol=0, atol=1e-6)
        np.testing.assert_allclose(descs[pre], golden[f"{pre}_desc"], rtol=0, atol=1e-6)
        np.testing.assert_allclose(apgem.describe(net, batches[0]), descs[pre][:len(batches[0])],
                                   rtol=0, atol=1e-6)
    db, q = descs["db"], descs["query"]
    np.testing.assert_allclose(db @ q.T, golden["sim_db_query"], rtol=0, atol=1e-6)
    np.testing.assert_allclose(db @ db.T, golden["sim_db_db"], rtol=0, atol=1e-6)
    l2 = ((db[:, None] - q[None]) ** 2).sum(-1)
    np.testing.assert_allclose(l2, golden["l2sq_db_query"], rtol=0, atol=2e-6)


@pytest.mark.golden
@pytest.mark.torch
@pytest.mark.slow
def test_grayscale_input_is_replicated(model, golden):
    from eventgem_jax.models import apgem

    net, white = model
    gray = golden["db_images_rgb"][:1, :64, :96, 0]
    np.testing.assert_array_equal(np.asarray(apgem.forward(net, gray)),
                                  np.asarray(apgem.forward(net, np.repeat(gray[..., None], 3, -1))))


def test_bad_images():
    from eventgem_jax.errors import EventGemError
    from eventgem_jax.models import apgem

    with pytest.raises(EventGemError, match="8-bit"):
        apgem.prepare_images(np.zeros((1, 64, 64, 3), np.float32))
    with pytest.raises(EventGemError, match="smaller than 32x32"):
        apgem.prepare_images(np.zeros((1, 16, 64, 3), np.uint8))
    with pytest.raises(EventGemError, match="RGB or"):
        apgem.prepare_images(np.zeros((1, 64, 64, 4), np.uint8))


def _small_ckpt(torch, pca_module="sklearn.decomposition.pca"):
    rng = np.random.default_rng(0)
    fields = {"mean_": rng.normal(size=4), "components_": rng.normal(size=(4, 4)),
              "explained_variance_": rng.uniform(size=4).astype(np.float32), "noise_variance_": np.float64(0.5)}
    sd = {"conv1.weight": torch.randn(2, 3, 3, 3), "bn1.num_batches_tracked": torch.tensor(7),
          "fc.weight": torch.randn(4, 6)[:, ::2], "adpool.p": torch.nn.Parameter(torch.tensor([3.1]))}
    return {"state_dict": sd, "model_options": {"arch": "resnet101_rmac"},
            "pca": {"Landmarks_clean": _make_pca(pca_module, fields)}}, fields


@pytest.mark.torch
@pytest.mark.parametrize("zip_format", [True, False])
def test_safe_pickle_reads_tensors_arrays_and_pca(tmp_path, zip_format):
    torch = pytest.importorskip("torch")
    obj, fields = _small_ckpt(torch)
    path = tmp_path / "small.pt"
    before = {n for n in sys.modules if n.split(".")[0] == "sklearn"}
    _save(torch, obj, path, _use_new_zipfile_serialization=zip_format)
    assert {n for n in sys.modules if n.split(".")[0] == "sklearn"} == before  # nothing fake left behind
    got = safe_pickle.load(path)
    for k, v in obj["state_dict"].items():
        np.testing.assert_array_equal(got["state_dict"][k], v.detach().numpy())
    assert got["state_dict"]["bn1.num_batches_tracked"].dtype == np.int64
    pca = got["pca"]["Landmarks_clean"]
    assert isinstance(pca, safe_pickle.PCAFields) and pca.whiten is True
    for k, v in fields.items():
        np.testing.assert_array_equal(getattr(pca, k), v)
        assert np.asarray(getattr(pca, k)).dtype == np.asarray(v).dtype


class _Evil:
    def __init__(self, marker):
        self.marker = marker

    def __reduce__(self):
        return (os.system, (f"touch {self.marker}",))


@pytest.mark.torch
@pytest.mark.parametrize("zip_format", [True, False])
def test_safe_pickle_refuses_code(tmp_path, zip_format):
    torch = pytest.importorskip("torch")
    marker = tmp_path / "ran"
    path = tmp_path / "evil.pt"
    torch.save({"state_dict": {"fc.bias": torch.zeros(2)}, "pca": {"Landmarks_clean": _Evil(marker)}}, path,
               _use_new_zipfile_serialization=zip_format)
    with pytest.raises(ConversionError, match=r"refused: .* names (posix|os|nt)\.system.*nothing was executed"):
        safe_pickle.load(path)
    assert not marker.exists()
    from weights_convert import apgem as conv

    with pytest.raises(ConversionError, match="refused"):
        conv.run(argparse.Namespace(src=str(path), dst=str(tmp_path / "out"), overwrite=False, whiten="Landmarks_clean"))
    assert not marker.exists() and not (tmp_path / "out").exists()


@pytest.mark.slow
@pytest.mark.torch
def test_converter_bad_checkpoints(tmp_path):
    torch = pytest.importorskip("torch")
    from eventgem_jax.models.apgem import SPEC
    from weights_convert import apgem as conv

    # The other model's checkpoint (E2VID's layout).
    other = tmp_path / "e2vid.pth.tar"
    torch.save({"arch": "E2VIDRecurrent", "model": {"num_bins": 5},
                "state_dict": {"unetrecurrent.head.conv2d.weight": torch.zeros(32, 5, 5, 5)}}, other)
    with pytest.raises(ConversionError, match="not an AP-GeM checkpoint"):
        conv.run(argparse.Namespace(src=str(other), dst=str(tmp_path / "o"), overwrite=False, whiten="Landmarks_clean"))
    # A full-shaped state dict (zeros) with one key missing / one wrong shape / no PCA.
    table, expected = conv.build_table(SPEC.param_shapes())
    sd = {}
    for path, (key, rule) in table.items():
        shape = expected[path]
        if rule == "conv":
            shape = (shape[3], shape[2], shape[0], shape[1])
        elif rule == "linear":
            shape = shape[::-1]
        sd[key] = np.zeros(shape, np.float32)
    pca = safe_pickle.PCAFields()
    pca.__setstate__({"mean_": np.zeros(2048), "components_": np.eye(2048), "explained_variance_": np.ones(2048),
                      "whiten": True})
    obj = {"state_dict": {"module." + k: v for k, v in sd.items()}, "pca": {"Landmarks_clean": pca}}
    params, white = conv.convert_checkpoint(obj)  # the module. prefix is stripped
    assert params["adpool"]["p"].shape == (1,) and white["components"].dtype == np.float64
    missing = dict(sd)
    del missing["layer3.22.bn2.running_var"]
    with pytest.raises(ConversionError, match=r"1 missing key\(s\): \['layer3\.22\.bn2\.running_var'\]"):
        conv.convert_checkpoint(dict(obj, state_dict=missing))
    bad = dict(sd, **{"fc.weight": np.zeros((1024, 2048), np.float32)})
    with pytest.raises(ConversionError, match=r"shape mismatch.*fc\.weight"):
        conv.convert_checkpoint(dict(obj, state_dict=bad))
    with pytest.raises(ConversionError, match="no PCA whitening 'Landmarks_clean'"):
        conv.convert_checkpoint({"state_dict": sd, "pca": {"Landmarks_noisy": pca}})
    with pytest.raises(ConversionError, match="arch 'resnet50_rmac'"):
        conv.convert_checkpoint(dict(obj, model_options={"arch": "resnet50_rmac"}))


@pytest.mark.golden
@pytest.mark.torch
@pytest.mark.slow
def test_evaluate_e2vid_apgem_against_the_stages(weights_root, model, tmp_path, capsys):
    """``evaluate --method e2vid-apgem`` equals reconstruct_stream + AP-GeM run by hand, and a
    second run reads the feature cache (the E2VID state stored with its chunks)."""
    import shutil

    import h5py

    from eventgem_jax.cli import main
    from eventgem_jax.evaluation.datasets import BRISBANE_OFFSETS_S
    from eventgem_jax.events.readers import open_events
    from eventgem_jax.models import apgem, e2vid
    from eventgem_jax.stages import e2vid as R

    with np.load(shared_path("data", "events", "davis346_events.npz")) as e:
        ev = {k: e[k] for k in ("x", "y", "t", "p")}
    for name in ("sunset1", "sunset2"):
        d = tmp_path / name
        d.mkdir()
        t_us = ev["t"] - ev["t"][0] + int(BRISBANE_OFFSETS_S[name] * 1e6)
        with h5py.File(d / f"{name}.hdf5", "w") as h5:
            h5["events/x"], h5["events/y"] = ev["x"], ev["y"]
            h5["events/t"], h5["events/p"] = (t_us * 1000).astype(np.uint64), ev["p"]
        shutil.copy(shared_path("data", "brisbane_gps", f"{name}.nmea"), d / f"{name}_ground_truth.nmea")
    cli = ["evaluate", "--dataset", "brisbane", "--data-root", str(tmp_path), "--reference", "sunset2", "--query",
           "sunset1", "--method", "e2vid-apgem", "--window-ms", "40", "--weights", str(weights_root),
           "--cache", str(tmp_path / "cache"), "--quiet"]
    assert main(cli + ["--out", str(tmp_path / "a")]) == 0, capsys.readouterr().err
    sim = np.load(tmp_path / "a" / "sunset1" / "similarity_e2vid-apgem.npy")
    doc = json.loads((tmp_path / "a" / "results.json").read_text())
    assert doc["reference"]["windows"] == 3 and "e2vid-apgem" in doc["queries"]["sunset1"]["methods"]
    # The batch-1 path on all 3 windows (the default sample of 10 holds them all), in order: the
    # E2VID state carries as in the evaluation's query pass, so each window ranks as offline.
    lat = doc["latency"]["e2vid-apgem"]
    assert lat["windows"] == 3 and lat["hz"] > 0 and lat["top1_as_offline"] == "3 of 3", lat
    # By hand: the same windows (40 ms grid from the first event), E2VID grayscale, AP-GeM.
    m, _ = e2vid.load(weights_root / "e2vid")
    net, white = model
    src = open_events(tmp_path / "sunset1" / "sunset1.hdf5")
    frames = np.concatenate([f for f, _, _ in R.reconstruct_stream(m, src.chunks(), window_ms=40)])
    want = apgem.describe(net, frames)
    assert frames.shape == (3, 260, 346)
    # Both traverses hold the same events (shifted in time): refs x queries = want @ want.T.
    np.testing.assert_allclose(sim, want @ want.T, rtol=0, atol=1e-6)
    assert main(cli + ["--out", str(tmp_path / "b"), "--save-descriptors"]) == 0
    doc_b = json.loads((tmp_path / "b" / "results.json").read_text())
    # --save-descriptors: the by-hand descriptors L2-normalised (both sides hold the same events).
    for f in ("reference_descriptors_e2vid-apgem.npz", "sunset1/descriptors_e2vid-apgem.npz"):
        saved = np.load(tmp_path / "b" / f)
        np.testing.assert_allclose(saved["descriptors"], want / np.linalg.norm(want, axis=1, keepdims=True), atol=1e-5)
    assert doc_b["queries"]["sunset1"]["methods"]["e2vid-apgem"]["recall_at"] == doc["queries"]["sunset1"]["methods"]["e2vid-apgem"]["recall_at"]
    assert "hit" in json.dumps(doc_b)


# --------------------------------------------------------------------------- eventgem evaluate --method apgem


@pytest.mark.slow
def test_evaluate_apgem_on_image_folders(tmp_path, capsys):
    """``--method apgem`` on RGB and gray PNG folders of mixed sizes = AP-GeM run by hand, one
    image at a time, on the images as PIL reads them (an independent reader: checks the BGR ->
    RGB order, the gray replication and the alpha drop)."""
    import cv2
    from PIL import Image

    from eventgem_jax.cli import main
    from eventgem_jax.models import apgem
    from eventgem_jax.models.registry import write_random_weights

    rng = np.random.default_rng(0)
    data = tmp_path / "data"
    (data / "ref").mkdir(parents=True)
    (data / "qry").mkdir()
    # Reference: RGB of two sizes and one RGBA; query: grayscale of another size.
    for i, (h, w) in enumerate([(64, 80), (48, 64), (64, 80)]):
        cv2.imwrite(str(data / "ref" / f"{i:03d}.png"), rng.integers(0, 256, (h, w, 3), dtype=np.uint8))
    cv2.imwrite(str(data / "ref" / "003.png"), rng.integers(0, 256, (40, 56, 4), dtype=np.uint8))
    for i in range(3):
        cv2.imwrite(str(data / "qry" / f"{i:03d}.png"), rng.integers(0, 256, (56, 72), dtype=np.uint8))
    np.save(data / "GT.npy", np.eye(4, 3, dtype=bool))
    weights = tmp_path / "w"  # a one-block-a-stage ResNet, 16-d FC, random PCA
    write_random_weights(weights, models=("apgem",), small=True)
    base = ["evaluate", "--dataset", "frames", "--data-root", str(data), "--reference", "ref", "--query", "qry",
            "--weights", str(weights), "--quiet", "--no-cache"]
    assert main(base + ["--method", "apgem", "--save-descriptors", "--out", str(tmp_path / "o")]) == 0
    got = np.load(tmp_path / "o" / "qry" / "similarity_apgem.npy")

    net, _ = apgem.load(weights / "apgem")

    def by_hand(folder):
        files = sorted((data / folder).glob("*.png"))
        return np.concatenate([apgem.describe(net, np.asarray(Image.open(f).convert("RGB"))[None])
                               for f in files])

    want = by_hand("ref") @ by_hand("qry").T
    assert got.shape == (4, 3)
    np.testing.assert_allclose(got, want, atol=1e-5)  # float32 batch-of-2 vs batch-of-1 rounding
    assert np.abs(want).max() > 0.05  # not a degenerate (all-zero) similarity
    # --save-descriptors: the images' descriptors L2-normalised, with their file names.
    for f, folder in (("reference_descriptors_apgem.npz", "ref"), ("qry/descriptors_apgem.npz", "qry")):
        saved = np.load(tmp_path / "o" / f)
        d = by_hand(folder)
        np.testing.assert_allclose(saved["descriptors"], d / np.linalg.norm(d, axis=1, keepdims=True), atol=1e-5)
        assert saved["frame_files"].tolist() == [p.name for p in sorted((data / folder).glob("*.png"))]
    doc = json.loads((tmp_path / "o" / "results.json").read_text())
    assert doc["queries"]["qry"]["methods"]["apgem"]["stages"]["apgem"]["samples"] == 3  # the query side's images
    lat = doc["latency"]["apgem"]  # the batch-1 path: each query image as read, ranked as offline
    assert lat["windows"] == 3 and lat["hz"] > 0 and lat["top1_as_offline"] == "3 of 3", lat
    # The count-frame baselines refuse the mixed sizes; SAD is fine once they agree.
    assert main(base + ["--method", "sad", "--out", str(tmp_path / "s")]) == 2
    assert "different sizes" in capsys.readouterr().err
    # apgem+rerank: no such row (a frames dataset has no events for SuperEvent's keypoints).
    with pytest.raises(SystemExit):
        main(base + ["--method", "apgem+rerank", "--out", str(tmp_path / "r")])
    assert "invalid choice" in capsys.readouterr().err
    # An unreadable PNG, a 16-bit PNG: clear errors.
    (data / "qry" / "001.png").write_bytes(b"not a png")
    assert main(base + ["--method", "apgem", "--out", str(tmp_path / "u")]) == 2
    assert "001.png: not a readable image" in capsys.readouterr().err
    cv2.imwrite(str(data / "qry" / "001.png"), np.zeros((56, 72), np.uint16))
    assert main(base + ["--method", "apgem", "--out", str(tmp_path / "v")]) == 2
    assert "8-bit" in capsys.readouterr().err


def test_apgem_needs_frames_and_e2vid_apgem_needs_events(tmp_path, capsys):
    import cv2

    from eventgem_jax.cli import main

    for name in ("r", "q"):
        (tmp_path / name).mkdir()
        for i in range(2):
            cv2.imwrite(str(tmp_path / name / f"{i}.png"), np.full((40, 40), 10 * i, np.uint8))
    np.save(tmp_path / "GT.npy", np.eye(2, dtype=bool))
    (tmp_path / "w" / "e2vid").mkdir(parents=True)
    (tmp_path / "w" / "apgem").mkdir()
    assert main(["evaluate", "--dataset", "frames", "--data-root", str(tmp_path), "--reference", "r", "--query", "q",
                 "--weights", str(tmp_path / "w"), "--method", "e2vid-apgem", "--out", str(tmp_path / "o"),
                 "--quiet", "--no-cache"]) == 2
    assert "needs event traverses" in capsys.readouterr().err
