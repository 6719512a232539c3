"""``eventgem demo`` end to end on a tiny configuration (short route, small random weights)."""

import json

import numpy as np
import pytest

from eventgem_jax.cli import main


@pytest.mark.slow
def test_demo_end_to_end(tmp_path, capsys):
    out = tmp_path / "demo"
    base = ["demo", "--out", str(out), "--route-seconds", "4", "--window-ms", "500", "--small-weights",
            "--ransac-hypotheses", "64", "--tolerance-m", "6"]
    assert main(base + ["--method", "sad", "--method", "global", "--method", "eventgem"]) == 0
    cap = capsys.readouterr()
    assert "RANDOM-INIT WEIGHTS" in cap.err
    assert "| sad |" in cap.out and "| eventgem |" in cap.out and "weights_convert" in cap.out
    res = out / "results"
    doc = json.loads((res / "results.json").read_text())
    q = doc["queries"]["synthetic_query"]
    assert list(q["methods"]) == ["sad", "global", "eventgem"]
    assert doc["reference"]["dataset"] == "brisbane" and q["ground_truth"]["tolerance_m"] == 6.0
    n_ref, n_qry = doc["reference"]["windows"], q["traverse"]["windows"]
    assert n_ref == 7 and 4 <= n_qry <= n_ref  # 4 s route at 500 ms; the query drives faster
    gt = np.load(res / "synthetic_query" / "gt.npy")
    assert gt.shape == (n_ref, n_qry) and gt.any(0).all()
    for m in q["methods"]:
        assert (res / "synthetic_query" / f"distance_matrix_{m}.png").stat().st_size > 1000
        assert doc["latency"][m]["windows"] == 3 and doc["summary"][m]["hz_latency"] > 0
        r = q["methods"][m]["recall_at"]
        assert 0.0 <= r["1"] <= r["5"] <= r["10"] <= 1.0
    # sad needs no training: on this scene its top-1 is right for most queries.
    assert q["methods"]["sad"]["recall_at"]["1"] >= 0.5
    assert (res / "recall_at_k.png").stat().st_size > 1000
    # A second run reuses the data and weights and gives the same sad matrix.
    first = np.load(res / "synthetic_query" / "similarity_sad.npy")
    assert main(base + ["--method", "sad"]) == 0
    assert "reusing the synthetic dataset" in capsys.readouterr().err
    np.testing.assert_array_equal(np.load(res / "synthetic_query" / "similarity_sad.npy"), first)


def test_demo_bad_input(tmp_path, capsys):
    assert main(["demo", "--out", str(tmp_path / "d"), "--route-seconds", "0"]) == 2
    assert "--route-seconds" in capsys.readouterr().err
    assert main(["demo", "--out", str(tmp_path / "d"), "--route-seconds", "1", "--window-ms", "500"]) == 2
    assert "fewer than 3 windows" in capsys.readouterr().err
