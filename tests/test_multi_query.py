"""``eventgem evaluate`` with one reference and two queries on generated data: the reference's
features computed once, the paper-layout table and figure, the latency Hz beside the batched Hz."""

import json

import numpy as np
import pytest

from eventgem_jax.cli import main
from eventgem_jax.evaluation import reports
from eventgem_jax.events import synthetic as S
from eventgem_jax.models.registry import write_random_weights


@pytest.fixture(scope="module")
def three_traverses(tmp_path_factory):
    root = tmp_path_factory.mktemp("three")
    ref, qry = S.default_traverses(0)
    q2 = S.TraverseConfig(name="synthetic_query2", start_utc="2024-05-03T12:00:00", speed_mps=5.0, gain=0.8,
                          noise_scale=1.5, lateral_m=0.2, seed=7)
    S.generate_dataset(root / "data", route_seconds=3.0, traverses=(ref, qry, q2), fps=60.0)
    write_random_weights(root / "weights", models=("ecdpt",), small=True)
    return root, ref.name, (qry.name, q2.name)


def _brute_force_pr(sim, gt):
    """The issue's definitions evaluated threshold by threshold: each query with a true reference
    predicts its first-maximum reference; at each distinct confidence t (high to low) the
    predictions with confidence >= t are admitted."""
    ev = np.flatnonzero(gt.any(axis=0))
    best = sim[:, ev].argmax(axis=0)
    conf, ok = sim[best, ev], gt[best, ev]
    auc, r_prev, r100, p0 = 0.0, 0.0, 0.0, None
    for t in sorted(set(conf.tolist()), reverse=True):
        admitted = conf >= t
        p, r = ok[admitted].sum() / admitted.sum(), ok[admitted].sum() / len(ev)
        auc += (r - r_prev) * p
        r_prev = r
        p0 = p if p0 is None else p0
        if ok[admitted].all():
            r100 = r
    return {"auc_pr": auc, "recall_at_100_precision": r100, "extended_precision": (p0 + r100) / 2,
            "precision_at_lowest_recall": p0}


@pytest.mark.slow
def test_two_queries_one_reference(three_traverses, tmp_path, monkeypatch):
    root, ref, (q1, q2) = three_traverses
    from eventgem_jax.evaluation.methods import network as methods

    calls = []
    real = methods.global_descriptors

    def counting(*a, **kw):
        calls.append(1)
        return real(*a, **kw)

    monkeypatch.setattr(methods, "global_descriptors", counting)
    out = tmp_path / "res"
    argv = ["evaluate", "--dataset", "brisbane", "--data-root", str(root / "data"), "--reference", ref,
            "--query", q1, "--query", q2, "--method", "sad", "--method", "global", "--window-ms", "500",
            "--tolerance-m", "2",
            "--latency-windows", "2", "--weights", str(root / "weights"), "--no-cache", "--out", str(out), "--quiet"]
    assert main(argv) == 0
    # The reference's global descriptors once for both queries, each query's once.
    assert len(calls) == 3
    doc = json.loads((out / "results.json").read_text())
    assert list(doc["queries"]) == [q1, q2] and doc["ground_truth_rule"] == "eventgem-0.1.0"
    for q in (q1, q2):
        d = doc["queries"][q]
        assert list(d["methods"]) == ["sad", "global"]
        n_q = d["traverse"]["windows"]
        assert np.load(out / q / "gt.npy").shape == (doc["reference"]["windows"], n_q)
        for m in d["methods"]:
            sim = np.load(out / q / f"similarity_{m}.npy")
            assert sim.shape == (doc["reference"]["windows"], n_q)
            assert (out / q / f"distance_matrix_{m}.png").stat().st_size > 1000
            assert d["methods"][m]["hz_batched"] > 0
    # +-2 m (1-2 true references a query): the queries' AUC-PR differ, so their mean is a real mean.
    sad = [doc["queries"][q]["methods"]["sad"]["auc_pr"] for q in (q1, q2)]
    assert sad[0] != sad[1] and 0 < min(sad) < 1
    # Summary: R@1 averaged over the two queries; the latency Hz measured on 2 windows per query.
    for m in ("sad", "global"):
        s = doc["summary"][m]
        want = np.mean([doc["queries"][q]["methods"][m]["recall_at"]["1"] for q in (q1, q2)])
        assert s["recall_at_mean"]["1"] == pytest.approx(want)
        lat = doc["latency"][m]
        assert lat["windows"] == 4 and s["hz_latency"] == lat["hz"] > 0
        assert lat["hz"] == pytest.approx(1e3 / lat["end_to_end"]["mean_ms"])
    # AUC-PR, R@100%P and EP: each query's record is a brute-force recomputation from its saved
    # matrices, and the summary their mean over the two queries, as for Recall@K.
    for m in ("sad", "global"):
        per_q = {q: _brute_force_pr(np.load(out / q / f"similarity_{m}.npy"), np.load(out / q / "gt.npy"))
                 for q in (q1, q2)}
        for q in (q1, q2):
            rec = doc["queries"][q]["methods"][m]
            for key, v in per_q[q].items():
                assert rec[key] == pytest.approx(v, abs=1e-12), (m, q, key)
        for key in ("auc_pr", "recall_at_100_precision", "extended_precision"):
            assert doc["summary"][m][f"{key}_mean"] == pytest.approx(np.mean([per_q[q][key] for q in (q1, q2)]),
                                                                   abs=1e-12)
    assert (out / "pr_curves.png").stat().st_size > 1000
    md = (out / "results.md").read_text()
    assert f"| Method | {q1} R@1 | {q1} R@5 | {q1} R@10 | {q2} R@1 |" in md
    assert "Hz (latency, batch 1) | Hz (batched) |" in md
    assert (out / "runtime_vs_recall.png").stat().st_size > 1000 and (out / "recall_at_k.png").stat().st_size > 1000


def _doc(values, metric="recall@1"):
    """A results.json holding R@1 = values[m] on one query (R@5, R@10 = 1), AUC-PR = R@1 / 2,
    R@100%P = R@1 / 4 and EP = 1 - R@1."""
    methods = {m: {"recall_at": {"1": v, "5": 1.0, "10": 1.0}, "ties_at_k": {"1": 0, "5": 0, "10": 0},
                   "auc_pr": v / 2, "recall_at_100_precision": v / 4, "extended_precision": 1 - v}
               for m, v in values.items()}
    return {"reference": {"name": "r", "windows": 5}, "recall_tie_rule": "stable", "config": {"summary_metric": metric},
            "queries": {"q": {"traverse": {"windows": 5}, "ground_truth": {"rule": "eventgem-0.1.0", "tolerance_m": 70.0},
                              "methods": methods}},
            "summary": {m: {"hz_latency": 10.0 * (i + 1), "hz_batched_mean": None,
                            "recall_at_mean": {"1": v, "5": 1.0, "10": 1.0}, "auc_pr_mean": v / 2}
                        for i, (m, v) in enumerate(values.items())},
            "latency": {}}


def _rows(md):
    return {line.split(" | ")[0][2:]: line.split(" | ")[1:] for line in md.splitlines() if line.startswith("| ")}


def test_table_marks_best_bold_and_second_underlined():
    values = {"a": 0.5, "b": 0.9, "c": 0.7, "d": 0.9}
    md = reports.results_markdown(_doc(values))
    assert "| Method | q R@1 | q R@5 | q R@10 | q AUC-PR | q R@100%P | q EP | mean Recall@1 | Hz (latency, batch 1) |" in md
    rows = _rows(md)
    assert rows["b"][0] == rows["d"][0] == "**0.900**" and rows["c"][0] == "<u>0.700</u>" and rows["a"][0] == "0.500"
    assert rows["a"][1] == "**1.000**"  # all equal: all best
    assert rows["b"][3] == "**0.450**" and rows["c"][4] == "<u>0.175</u>" and rows["a"][5] == "**0.500**"
    assert rows["c"][6] == "<u>0.700</u>"  # the summary column: mean R@1
    assert rows["d"][7] == "**40.00**" and rows["c"][7] == "<u>30.00</u>" and rows["a"][8].startswith("-")
    # --summary-metric auc_pr: the mean column is AUC-PR's.
    md = reports.results_markdown(_doc(values, "auc_pr"))
    assert "| mean AUC-PR |" in md and _rows(md)["c"][6] == "<u>0.350</u>"
