"""``eventgem evaluate`` with the two baselines: outputs, atomic writes, bad input."""

import json
import shutil

import h5py
import numpy as np
import pytest
from conftest import shared_path

from eventgem_jax.cli import main
from eventgem_jax.evaluation.context import MethodResult
from eventgem_jax.evaluation.methods import Method, register, unregister


@pytest.mark.slow
def test_frames_lens_end_to_end(tmp_path, capsys):
    root = shared_path("data", "lens_speck_example")
    out = tmp_path / "res"
    argv = ["evaluate", "--dataset", "frames", "--data-root", str(root), "--reference", "example-reference",
            "--query", "example-query", "--method", "sad", "--method", "sparse-event-vpr", "--sparse-pixels", "30",
            "--out", str(out), "--quiet"]
    assert main(argv) == 0
    doc = json.loads((out / "results.json").read_text())
    q = doc["queries"]["example-query"]
    assert [q["methods"]["sad"]["recall_at"][k] for k in "1 5 10".split()] == pytest.approx([0.09, 0.62, 0.70])
    for name in ("sad", "sparse-event-vpr"):
        r = q["methods"][name]
        # sparse-event-vpr scores its (100 - 10 + 1)^2 sequence-matched matrix (Event-LAB's seq length 10)
        assert r["num_evaluated"] == (100 if name == "sad" else 91)
        assert r["hz_batched"] > 0 and set(r["stages"]) >= {"features", "matching"}
        assert np.load(out / "example-query" / f"similarity_{name}.npy").shape == (100, 100)
        assert (out / "example-query" / f"distance_matrix_{name}.png").stat().st_size > 1000
        # Frames are the windows: the batch-1 path is features + distances + best, on 10 frames.
        assert doc["latency"][name]["windows"] == 10 and doc["summary"][name]["hz_latency"] > 0
    # The paper's layout: best bold, second underlined per column (sparse-event-vpr's sequence-matched
    # R@1 is lower, its R@5 and R@10 higher).
    assert "| sad | **0.090** | <u>0.620</u> | <u>0.700</u> |" in (out / "results.md").read_text()
    curve = q["methods"]["sad"]["recall_curve"]
    assert list(curve) == ["1", "2", "5", "10", "20", "50"] and curve["10"] == pytest.approx(0.70)
    assert all(a <= b for a, b in zip(list(curve.values()), list(curve.values())[1:]))
    assert (out / "recall_at_k.png").stat().st_size > 1000
    np.testing.assert_array_equal(np.load(out / "example-query" / "gt.npy"), np.load(root / "GT.npy").astype(bool))
    # Deterministic: a second run gives the same matrices (into a refused, then overwritten, folder).
    assert main(argv) == 2
    assert "exists" in capsys.readouterr().err
    first = np.load(out / "example-query" / "similarity_sparse-event-vpr.npy")
    assert main(argv + ["--overwrite"]) == 0
    np.testing.assert_array_equal(np.load(out / "example-query" / "similarity_sparse-event-vpr.npy"), first)
    assert not list(tmp_path.glob(".res.*"))  # no temporary folders left behind


def test_registered_method_is_used(tmp_path):
    root = shared_path("data", "lens_speck_example")

    def oracle(ctx):
        n = sum(len(b) for b in ctx.reference.count_batches())
        m = sum(len(b) for b in ctx.query.count_batches())
        return MethodResult(np.eye(n, m, dtype=np.float32), {"matching": 0.01})

    register(Method(name="oracle-test", label="oracle", help="test only", compute=oracle, inputs="any"))
    try:
        import argparse

        from eventgem_jax.commands import evaluate as E
        p = argparse.ArgumentParser()
        E.add_arguments(p)
        args = p.parse_args(["--dataset", "frames", "--data-root", str(root), "--reference", "example-reference",
                             "--query", "example-query", "--method", "oracle-test", "--out", str(tmp_path / "o"),
                             "--quiet"])
        assert E.run(args) == 0
        doc = json.loads((tmp_path / "o" / "results.json").read_text())
        r = doc["queries"]["example-query"]["methods"]["oracle-test"]
        assert r["recall_at"]["1"] == 1.0 and r["hz_batched"] == pytest.approx(100 / 0.01)
        assert doc["latency"]["oracle-test"] == {"hz": None, "reason": "the method declares no batch-1 path"}
    finally:
        unregister("oracle-test")


def _brisbane_traverse(root, name, t0_s, seed):
    d = root / name
    d.mkdir()
    rng = np.random.default_rng(seed)
    n = 20000
    t_us = int(t0_s * 1e6) + np.sort(rng.integers(0, 1_000_000, n))
    with h5py.File(d / f"{name}.hdf5", "w") as h5:
        h5["events/x"] = rng.integers(0, 346, n).astype(np.uint16)
        h5["events/y"] = rng.integers(0, 260, n).astype(np.uint16)
        h5["events/t"] = (t_us * 1000).astype(np.uint64)
        h5["events/p"] = rng.integers(0, 2, n).astype(np.uint8)
    shutil.copy(shared_path("data", "brisbane_gps", f"{name}.nmea"), d / f"{name}_ground_truth.nmea")
    (d / f"{name}_hot_pixels.txt").write_text("1, 2\n")


@pytest.mark.slow
def test_brisbane_events_end_to_end_and_bad_input(tmp_path, capsys):
    from eventgem_jax.evaluation.datasets import BRISBANE_OFFSETS_S

    for i, name in enumerate(("sunset1", "sunset2")):
        _brisbane_traverse(tmp_path, name, BRISBANE_OFFSETS_S[name], i)
    out = tmp_path / "out"

    def cli(ref="sunset2", out=out, extra=()):
        return ["evaluate", "--dataset", "brisbane", "--data-root", str(tmp_path), "--reference", ref,
                "--query", "sunset1", "--method", "sad", "--window-ms", "100", "--out", str(out), "--quiet", *extra]

    assert main(cli()) == 0, capsys.readouterr().err
    doc = json.loads((out / "results.json").read_text())
    # 1 s of events at 100 ms: the windows the windowing emits (the last, incomplete one is not).
    assert doc["reference"]["windows"] == 9 and doc["queries"]["sunset1"]["traverse"]["windows"] == 9
    # The default: EventGeM 0.1.0's ground truth, Event-LAB virtual frames over the whole GPS track, resized.
    gi = doc["queries"]["sunset1"]["ground_truth"]
    assert gi["rule"] == "eventgem-0.1.0" and gi["tolerance_m"] == 70.0 and gi["virtual_shape"] == [6300, 7140]
    assert doc["reference"]["hot_pixels"].endswith("sunset2_hot_pixels.txt")
    assert np.load(out / "sunset1" / "gt.npy").shape == (9, 9)
    # The per-window rule: 9 windows from the first NMEA sentence, inside the track (none clamped).
    assert main(cli(out=tmp_path / "pw", extra=("--gt-rule", "per-window"))) == 0
    gi = json.loads((tmp_path / "pw" / "results.json").read_text())["queries"]["sunset1"]["ground_truth"]
    assert gi["rule"] == "per-window" and gi["clamped"]["query"] == {"before_track": 0, "after_track": 0}
    # Bad input: a missing traverse, and --gt with the wrong shape: clear one-line errors, no output.
    assert main(cli(ref="night", out=tmp_path / "x")) == 2
    assert "not found" in capsys.readouterr().err and not (tmp_path / "x").exists()
    np.save(tmp_path / "gt.npy", np.ones((3, 3)))
    assert main(cli(out=tmp_path / "y", extra=("--gt", str(tmp_path / "gt.npy")))) == 2
    assert "windows were evaluated" in capsys.readouterr().err and not (tmp_path / "y").exists()


@pytest.mark.slow
def test_generic_and_no_overlap(tmp_path, capsys):
    import cv2

    rng = np.random.default_rng(5)
    for name in ("a", "b"):
        n = 4000
        np.savez(tmp_path / f"{name}.npz", x=rng.integers(0, 64, n).astype(np.uint16),
                 y=rng.integers(0, 48, n).astype(np.uint16), t=np.sort(rng.integers(0, 1_000_000, n)).astype(np.int64),
                 p=rng.integers(0, 2, n).astype(np.uint8), sensor_hw=np.array([48, 64]))
        (tmp_path / f"{name}.csv").write_text("t,x,y\n0,0,0\n0.5,5,0\n1.0,10,0\n")
    base = ["evaluate", "--dataset", "generic", "--reference", str(tmp_path / "a.npz"), "--query", str(tmp_path / "b.npz"),
            "--method", "sad", "--sad-size", "16x12", "--window-ms", "100", "--quiet"]
    assert main(base + ["--reference-pose", str(tmp_path / "a.csv"), "--query-pose", str(tmp_path / "b.csv"),
                        "--tolerance-m", "1.0", "--out", str(tmp_path / "o")]) == 0, capsys.readouterr().err
    doc = json.loads((tmp_path / "o" / "results.json").read_text())
    assert doc["queries"]["b"]["ground_truth"]["tolerance_m"] == 1.0
    assert np.load(tmp_path / "o" / "b" / "gt.npy").diagonal().all()
    assert main(base + ["--out", str(tmp_path / "p")]) == 2
    assert "--reference-pose" in capsys.readouterr().err
    # Frames whose ground truth has no match at all: a clear error, nothing written.
    for name in ("r", "q"):
        (tmp_path / "fr" / name).mkdir(parents=True)
        for i in range(3):
            cv2.imwrite(str(tmp_path / "fr" / name / f"{i}.png"), np.full((8, 8), i, np.uint8))
    np.save(tmp_path / "fr" / "GT.npy", np.zeros((3, 3)))
    assert main(["evaluate", "--dataset", "frames", "--data-root", str(tmp_path / "fr"), "--reference", "r", "--query", "q",
                 "--method", "sad", "--sad-size", "4x4", "--out", str(tmp_path / "z"), "--quiet"]) == 2
    assert "do not overlap" in capsys.readouterr().err and not (tmp_path / "z").exists()
