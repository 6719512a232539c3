"""experiments/benchmarks/accelerator_check.py runs on CPU at small sizes: every stage is
measured at batch 1 and the large batch, and the candidate (here the CPU under the
accelerator policy) agrees with the CPU policy within each stage's stated tolerance. The
network stages and the localiser also run at bfloat16: it really ran (outputs differ from
float32) and ECDPT's descriptors keep cosine >= 0.99 to float32 (random-init 2-block ECDPT on
uniform events; the golden windows' figure is in experiments/results/precision.md)."""

from __future__ import annotations

import importlib.util
import json
import pathlib

import pytest

SCRIPT = pathlib.Path(__file__).resolve().parents[1] / "experiments" / "benchmarks" / "accelerator_check.py"


@pytest.mark.slow
def test_accelerator_check_small_on_cpu(tmp_path):
    spec = importlib.util.spec_from_file_location("accelerator_check", SCRIPT)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    out = tmp_path / "check.json"
    assert mod.main(["--small", "--batch", "3", "--out", str(out)]) == 0
    doc = json.loads(out.read_text())
    assert doc["candidate"]["policy"] == "accelerator"
    got = {(r["stage"], r["batch"]) for r in doc["rows"]}
    for stage in ("representations", "ecdpt+gem", "superevent", "depth"):
        assert {(stage, 1), (stage, 3)} <= got
    assert {("rerank", 3), ("localiser", 1)} <= got
    for r in doc["rows"]:
        assert r["max_abs_diff"] <= r["tolerance"], r
        assert r["candidate_ms_per_window"] > 0 and r["cpu_ms_per_window"] > 0
        if r["stage"] in ("ecdpt+gem", "superevent", "depth", "localiser"):
            assert r["bf16_ms_per_window"] > 0 and r["bf16_max_abs_diff"] > 0, r
        else:
            assert "bf16_ms_per_window" not in r
    assert all(r["bf16_min_cosine"] >= 0.99 for r in doc["rows"] if r["stage"] == "ecdpt+gem")
