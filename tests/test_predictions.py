"""``eventgem evaluate``'s precision-recall record, per-query predictions CSV and saved descriptors
(evaluation/predictions.py) against recomputations from the files the run saved."""

import csv
import json

import numpy as np
import pytest
from conftest import shared_path, write_generic_recording
from sklearn.metrics import average_precision_score, precision_recall_curve

from eventgem_jax.cli import main
from eventgem_jax.errors import EventGemError
from eventgem_jax.evaluation.context import MethodResult
from eventgem_jax.evaluation.methods import Method, register, unregister
from eventgem_jax.evaluation.predictions import normalised, prediction_table
from eventgem_jax.models.registry import write_random_weights


def _csv(path):
    with open(path, newline="") as f:
        rows = list(csv.DictReader(f))
    return rows


def _sklearn_pr(sim, gt):
    """AUC-PR and R@100%P recomputed with numpy's argmax (first maximum) and scikit-learn:
    its recall divides by the correct predictions, ours by the evaluated queries."""
    ev = gt.any(axis=0)
    best = np.argmax(sim[:, ev], axis=0)
    conf, ok = sim[:, ev][best, np.arange(ev.sum())], gt[:, ev][best, np.arange(ev.sum())]
    scale = ok.sum() / ev.sum()
    precision, recall, _ = precision_recall_curve(ok, conf)
    r100 = recall[precision == 1].max() * scale
    return average_precision_score(ok, conf) * scale, r100, ok


def _random_descriptor_method(ctx):
    """A test method with a global descriptor: random unnormalised (n, 8) rows, similarity their dot product."""
    n = sum(len(b) for b in ctx.reference.count_batches())
    m = sum(len(b) for b in ctx.query.count_batches())
    rng = np.random.default_rng(5)
    ref, qry = rng.normal(size=(n, 8)).astype(np.float32) * 3, rng.normal(size=(m, 8)).astype(np.float32) * 3
    return MethodResult((ref @ qry.T).astype(np.float32), {"matching": 0.01},
                        descriptors={"kind": "random-test", "reference": ref, "query": qry})


@pytest.mark.slow
def test_lens_speck_pr_predictions_and_descriptors(tmp_path):
    root = shared_path("data", "lens_speck_example")
    out = tmp_path / "res"
    register(Method(name="random-desc-test", label="random", help="test only", compute=_random_descriptor_method,
                    inputs="any", rerank=False))
    try:
        assert main(["evaluate", "--dataset", "frames", "--data-root", str(root), "--reference", "example-reference",
                     "--query", "example-query", "--method", "sad", "--method", "random-desc-test", "--save-top", "3",
                     "--save-descriptors", "--summary-metric", "auc_pr", "--latency-windows", "0", "--out", str(out),
                     "--quiet"]) == 0
    finally:
        unregister("random-desc-test")
    doc = json.loads((out / "results.json").read_text())
    q = out / "example-query"
    sim, gt = np.load(q / "similarity_sad.npy"), np.load(q / "gt.npy")
    rec = doc["queries"]["example-query"]["methods"]["sad"]
    auc, r100, ok = _sklearn_pr(sim, gt)
    assert rec["auc_pr"] == pytest.approx(auc, abs=1e-12)
    assert rec["recall_at_100_precision"] == pytest.approx(r100, abs=1e-12)
    assert rec["extended_precision"] == pytest.approx((rec["precision_at_lowest_recall"] + r100) / 2, abs=1e-12)
    assert ok.mean() == pytest.approx(rec["recall_at"]["1"], abs=1e-12)  # the predictions are R@1's top-1s
    assert doc["summary"]["sad"]["auc_pr_mean"] == rec["auc_pr"]  # one query: the mean is its value
    assert set(doc["notes"]["precision_recall"]) >= {"auc_pr", "recall_at_100_precision", "extended_precision"}
    # The CSV: correct@K over the evaluated rows is Recall@K; the listed references are a stable ranking.
    rows = _csv(q / "predictions_sad.csv")
    assert len(rows) == 100 and rows[0]["query_file"] == "image_0000.png"
    ev = [r for r in rows if r["evaluated"] == "1"]
    assert len(ev) == rec["num_evaluated"]
    for k in ("1", "5", "10"):
        assert np.mean([int(r[f"correct@{k}"]) for r in ev]) == pytest.approx(rec["recall_at"][k], abs=1e-12)
    order = np.argsort(-sim, axis=0, kind="stable")[:3]
    np.testing.assert_array_equal([[int(r[f"ref_{i}"]) for r in rows] for i in (1, 2, 3)], order)
    np.testing.assert_allclose([float(r["sim_1"]) for r in rows], sim[order[0], np.arange(100)], rtol=1e-7)
    assert "ref_4" not in rows[0] and rec["predictions"] == {
        "file": "example-query/predictions_sad.csv", "rows": 100, "top": 3, "wrong_only": False, "positions": False}
    # --save-wrong-only keeps the evaluated rows whose top-1 is wrong.
    head, wrong = prediction_table(sim, gt, evaluated=np.ones(100, bool), top=3, wrong_only=True)
    assert len(wrong) == rec["num_evaluated"] - rec["hits"]["1"]
    assert {r[head.index("correct@1")] for r in wrong} == {0}
    # Descriptors: sad has none; the test method's rows saved L2-normalised with the frame files.
    assert "no global descriptor" in doc["queries"]["example-query"]["methods"]["sad"]["descriptors"]
    ref_d = np.load(out / "reference_descriptors_random-test.npz")
    qry_d = np.load(q / "descriptors_random-test.npz")
    assert ref_d["descriptors"].dtype == np.float32 and ref_d["descriptors"].shape == (100, 8)
    np.testing.assert_allclose(np.linalg.norm(qry_d["descriptors"], axis=1), 1.0, atol=1e-6)
    rng = np.random.default_rng(5)  # the test method's draw
    ref, qry = rng.normal(size=(100, 8)) * 3, rng.normal(size=(100, 8)) * 3
    np.testing.assert_allclose(ref_d["descriptors"], ref / np.linalg.norm(ref, axis=1, keepdims=True), atol=1e-6)
    np.testing.assert_allclose(qry_d["descriptors"], qry / np.linalg.norm(qry, axis=1, keepdims=True), atol=1e-6)
    # Their cosine times the norms is the method's similarity (the rows are the method's, in order).
    s2 = np.load(q / "similarity_random-desc-test.npy")
    cos = ref_d["descriptors"].astype(np.float64) @ qry_d["descriptors"].T
    np.testing.assert_allclose(cos * np.outer(np.linalg.norm(ref, axis=1), np.linalg.norm(qry, axis=1)), s2,
                               rtol=1e-4, atol=1e-4)
    assert str(qry_d["frame_files"][3]) == "image_0003.png" and qry_d["valid"].all()
    assert str(ref_d["traverse"]) == "example-reference" and str(qry_d["kind"]) == "random-test"
    md = (out / "results.md").read_text()
    head = next(line for line in md.splitlines() if line.startswith("| Method"))
    row = next(line for line in md.splitlines() if line.startswith("| sad |"))
    cells = dict(zip(head.split(" | "), row.split(" | ")))
    assert cells["mean AUC-PR"].strip("*<u>/") == f"{rec['auc_pr']:.3f}"
    assert cells["example-query AUC-PR"] == cells["mean AUC-PR"]
    assert (out / "pr_curves.png").stat().st_size > 1000 and "pr_curves.png" in doc["outputs"]


@pytest.mark.slow
def test_generic_global_positions_and_descriptors(tmp_path):
    # Two 12-window (600 ms) recordings on straight tracks of 10 m a window (window i's centre at
    # x = 10 (i + 0.5) m), random small ECDPT weights: the CSV's positions and distances, and the
    # saved ECDPT descriptors, whose cosine is global's similarity.
    write_generic_recording(tmp_path, "r", seed=0)
    write_generic_recording(tmp_path, "q", seed=1)
    write_random_weights(tmp_path / "w", models=("ecdpt",), small=True)
    out = tmp_path / "o"
    assert main(["evaluate", "--dataset", "generic", "--reference", str(tmp_path / "r.npz"), "--query",
                 str(tmp_path / "q.npz"), "--reference-pose", str(tmp_path / "r.csv"), "--query-pose",
                 str(tmp_path / "q.csv"), "--gt-rule", "radius", "--tolerance-m", "25", "--method", "global",
                 "--method", "sad", "--weights", str(tmp_path / "w"), "--no-cache", "--latency-windows", "0",
                 "--save-descriptors", "--out", str(out), "--quiet"]) == 0
    doc = json.loads((out / "results.json").read_text())
    rows = _csv(out / "q" / "predictions_global.csv")
    # 11 windows: they start at the first event (15 us), so the twelfth would run past the last event.
    assert doc["queries"]["q"]["traverse"]["windows"] == 11
    assert len(rows) == 11 and doc["queries"]["q"]["methods"]["global"]["predictions"]["positions"]
    for j, r in enumerate(rows):
        top1 = int(r["ref_1"])
        assert float(r["query_x_m"]) == pytest.approx(10 * (j + 0.5), abs=1e-6)
        assert float(r["top1_x_m"]) == pytest.approx(10 * (top1 + 0.5), abs=1e-6)
        assert float(r["top1_distance_m"]) == pytest.approx(10 * abs(top1 - j), abs=1e-3)
        # radius 25 m: a top-1 within 2 windows is correct
        assert r["correct@1"] == str(int(abs(top1 - j) <= 2))
    t = np.array([float(r["query_t_start_s"]) for r in rows])
    np.testing.assert_allclose(np.diff(t), 0.05, atol=1e-6)
    ref_d = np.load(out / "reference_descriptors_ecdpt-gem.npz")
    qry_d = np.load(out / "q" / "descriptors_ecdpt-gem.npz")
    assert ref_d["descriptors"].shape == (11, 384) and ref_d["descriptors"].dtype == np.float32
    np.testing.assert_allclose(ref_d["descriptors"] @ qry_d["descriptors"].T, np.load(out / "q" / "similarity_global.npy"),
                               atol=1e-5)
    np.testing.assert_allclose(qry_d["t_start_us"] / 1e6, t, atol=1e-6)
    assert doc["queries"]["q"]["methods"]["global"]["descriptors"] == {
        "kind": "ecdpt-gem", "reference": "reference_descriptors_ecdpt-gem.npz", "query": "q/descriptors_ecdpt-gem.npz"}
    assert "no global descriptor" in doc["queries"]["q"]["methods"]["sad"]["descriptors"]


def test_prediction_table_rules_and_bad_input():
    # 3 refs x 4 queries; query 2 has no true reference, query 3 is excluded (no feature).
    sim = np.array([[0.9, 0.2, 0.5, 0.1], [0.9, 0.8, 0.5, 0.7], [0.1, 0.8, 0.4, 0.2]], np.float32)
    gt = np.array([[0, 0, 0, 0], [1, 0, 0, 1], [0, 1, 0, 0]], bool)
    head, rows = prediction_table(sim, gt, evaluated=[True, True, True, False], top=2, times_s=np.arange(4) * 0.05)
    assert head == ["query", "query_t_start_s", "evaluated", "correct@1", "correct@5", "correct@10", "ref_1", "sim_1",
                    "ref_2", "sim_2"]
    # q0: refs 0 and 1 tie at 0.9, ref 0 (lower index) first, wrong at 1, right at 5 (K clipped to 3).
    assert rows[0][:8] == [0, "0.000000", 1, 0, 1, 1, 0, "0.899999976"] and rows[0][8] == 1
    assert rows[1][3] == 0 and rows[1][6:9:2] == [1, 2]  # q1: 1 and 2 tie at 0.8
    assert rows[2][2:6] == [0, "", "", ""] and rows[3][2:6] == [0, "", "", ""]
    _, wrong = prediction_table(sim, gt, evaluated=[True] * 4, wrong_only=True)
    assert [r[0] for r in wrong] == [0, 1]  # q3's top-1 (ref 1) is right; q2 is not evaluated
    with pytest.raises(EventGemError, match="same"):
        prediction_table(sim, gt[:, :2], evaluated=[True] * 2)
    with pytest.raises(EventGemError, match="--save-top must be positive"):
        prediction_table(sim, gt, evaluated=[True] * 4, top=0)
    # Descriptors: rows normalised, an invalid row and a zero row set to zero and marked invalid.
    d, ok = normalised(np.array([[3.0, 4.0], [1.0, 0.0], [0.0, 0.0]]), valid=[True, False, True])
    np.testing.assert_allclose(d, [[0.6, 0.8], [0, 0], [0, 0]], atol=1e-7)
    assert ok.tolist() == [True, False, False] and d.dtype == np.float32
    with pytest.raises(EventGemError, match=r"\(n, D\)"):
        normalised(np.zeros(3))
