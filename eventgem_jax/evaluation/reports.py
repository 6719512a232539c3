"""The results folder of an evaluation: results.json, results.md, matrices and figures.

:data:`OUTPUTS` lists every file (the ``eventgem evaluate --help`` epilog); each run's
results.json also lists, under ``outputs``, the files it wrote with what each shows. One run
holds one reference and any number of queries: the paper-layout table and the two summary
figures sit at the top, each query's matrices and figures in a folder named after it. The
figures are drawn by :mod:`eventgem_jax.evaluation.plots`.
"""

from __future__ import annotations

import json
import pathlib

import numpy as np

from eventgem_jax.errors import EventGemError
from eventgem_jax.evaluation.plots import (
    plot_distance_matrix,
    plot_pr_curves,
    plot_recall_curves,
    plot_runtime_vs_recall,
    write_example_figures,
)
from eventgem_jax.evaluation.predictions import write_query_outputs
from eventgem_jax.fsutil import atomic_dir
from eventgem_jax.metrics import SUMMARY_METRICS, summary_value

OUTPUTS = """\
outputs (in --out; results.json's "outputs" lists the files of the run with what each shows):
  results.json                       configuration, versions, per query its ground truth and per method
                                     Recall@K, auc_pr, recall_at_100_precision, extended_precision, batched Hz
                                     and stage times; per method the latency Hz (batch 1); summary over the
                                     queries; the example pairs drawn; the metrics' definitions (notes); the
                                     list of outputs
  results.md                         the paper's table: one row per method, R@1/5/10 per query, then AUC-PR,
                                     R@100%P and EP per query, the mean of --summary-metric over the queries
                                     (best bold, second underlined per column), latency Hz and batched Hz
  runtime_vs_recall.png              per-query Hz (latency, log) against Recall@1 (--summary-metric) averaged
                                     over the queries
  recall_at_k.png                    Recall@K against K, one panel per query, every method
  pr_curves.png                      precision against recall, one panel per query, every method (AUC-PR in
                                     the legend)
  QUERY/gt.npy                       (R, Q) bool ground truth, refs x queries
  QUERY/similarity_METHOD.npy        (R, Q) float32 similarity, higher = more similar
  QUERY/similarity_METHOD_STAGE.npy  eventgem / eventgem-d: the similarity before_rerank, after_keypoint_rerank
  QUERY/arrays_METHOD.npz            superevent-gem / eventgem-se: the whitening fitted on the reference
                                     (whiten_mean (1, 128), whiten_components (k, 128), whiten_scale (k,))
  QUERY/distance_matrix_METHOD.png   distance image, ground truth in white, top-1 matches green / red
  QUERY/predictions_METHOD.csv       per query window: its time, the top --save-top references and their
                                     similarities, correct@1/5/10, positions and top-1 distance in metres where
                                     the dataset has poses (--save-wrong-only: the rows with a wrong top-1)
  reference_descriptors_KIND.npz     --save-descriptors: each traverse's global descriptors (float32,
  QUERY/descriptors_KIND.npz         L2-normalised, one row per window, with the window times); KIND:
                                     ecdpt-gem (global, eventgem, eventgem-d, global+depth), eventvlad,
                                     e2vid-apgem, apgem
  QUERY/matches_METHOD.png           superevent-inliers / eventgem / NAME+rerank: example queries (the first 2
                                     with a correct and the first 2 with a wrong top-1) beside their top-1
                                     reference, the MCTS images the keypoints were found on, ratio-test matches:
                                     RANSAC inliers green, outliers red
  QUERY/depth_METHOD.png             eventgem-d: example queries (the same rule) with their depth maps beside their
                                     top-1 reference's, and the 28x28 thumbnails the depth re-rank's SSIM compares
"""


def _marks(values: list) -> list[str]:
    """Per value: "best", "second" or "" (higher is better; None never ranks; ties share a rank)."""
    distinct = sorted({v for v in values if v is not None}, reverse=True)
    rank = {v: ("best" if i == 0 else "second") for i, v in enumerate(distinct[:2])}
    return [rank.get(v, "") if v is not None else "" for v in values]


def _cell(text: str, mark: str) -> str:
    return f"**{text}**" if mark == "best" else f"<u>{text}</u>" if mark == "second" else text


def results_markdown(doc) -> str:
    """The paper's table: one row per method, R@1/5/10 per query, then AUC-PR, recall at 100 %
    precision and extended precision per query, the mean over the queries of the summary metric
    (``config.summary_metric``, default Recall@1), the latency Hz and the batched Hz; per column
    the best value bold and the second underlined (at 3 decimals)."""
    queries = list(doc["queries"])
    methods = list(doc["summary"])
    gt = next(iter(doc["queries"].values()))["ground_truth"]
    tol = gt.get("tolerance_m", gt.get("radius_m"))
    metric = doc.get("config", {}).get("summary_metric", "recall@1")
    pr = (("auc_pr", "AUC-PR"), ("recall_at_100_precision", "R@100%P"), ("extended_precision", "EP"))
    head = (["Method"] + [f"{q} R@{k}" for q in queries for k in (1, 5, 10)]
            + [f"{q} {label}" for q in queries for _, label in pr]
            + [f"mean {SUMMARY_METRICS[metric][0]}", "Hz (latency, batch 1)", "Hz (batched)"])
    cols = []
    for q in queries:
        for k in ("1", "5", "10"):
            cols.append([round(doc["queries"][q]["methods"][m]["recall_at"][k], 3) for m in methods])
    for q in queries:
        for key, _ in pr:
            cols.append([round(doc["queries"][q]["methods"][m][key], 3) for m in methods])
    cols.append([round(summary_value(doc["summary"][m], metric), 3) for m in methods])
    cols.append([None if doc["summary"][m]["hz_latency"] is None else round(doc["summary"][m]["hz_latency"], 2)
                 for m in methods])
    cols.append([None if doc["summary"][m]["hz_batched_mean"] is None else round(doc["summary"][m]["hz_batched_mean"], 2)
                 for m in methods])
    fmt = ["{:.3f}"] * (6 * len(queries) + 1) + ["{:.2f}", "{:.2f}"]
    marks = [_marks(c) for c in cols]
    lines = [f"# {doc['reference']['name']} (reference) vs {', '.join(queries)} (queries)", "",
             f"{doc['reference']['windows']} references; queries: "
             + ", ".join(f"{q} {doc['queries'][q]['traverse']['windows']}" for q in queries)
             + f" windows; ground truth: {gt.get('rule')}" + ("" if tol is None else f", tolerance {tol:g} m"), "",
             "| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for i, m in enumerate(methods):
        cells = [m] + ["-" if c[i] is None else _cell(f.format(c[i]), mk[i]) for c, f, mk in zip(cols, fmt, marks)]
        lines.append("| " + " | ".join(cells) + " |")
    lat = doc.get("latency", {})
    lines += ["", "Best per column in bold, second underlined. Hz (latency, batch 1): the paper's measure, one query "
                  "window at a time end to end from its events in memory to the final ranking, compiled once; "
                  "Hz (batched): offline throughput of the query-side stages in compiled batches, mean over the "
                  "queries. AUC-PR, R@100%P (recall at 100 % precision) and EP (extended precision): each "
                  "query's best reference as its prediction, its similarity as the confidence (definitions in "
                  "results.json's notes and the README)."]
    notes = [f"{m}: {r['windows']} windows ({r['sample']})" if r.get("hz") else f"{m}: not measured ({r.get('reason')})"
             for m, r in lat.items()]
    if notes:
        lines.append("Latency samples: " + "; ".join(notes) + ".")
    lines.append(f"Ties: {doc['recall_tie_rule']}.")
    ties = [f"{q}/{n} " + ", ".join(f"K={k}: {v}" for k, v in r["ties_at_k"].items())
            for q, d in doc["queries"].items() for n, r in d["methods"].items() if any(r["ties_at_k"].values())]
    if ties:
        lines.append("Queries with a tie across the K-th position: " + "; ".join(ties))
    return "\n".join(lines) + "\n"


def _query_folder(name: str) -> str:
    safe = "".join(c if c.isalnum() or c in "-_." else "_" for c in name)
    return safe if safe.strip(".") else "query"


def write_outputs(out: pathlib.Path, doc, per_query: dict, *, overwrite: bool, sources=None,
                  progress: bool = False) -> None:
    """Writes every output file into a temporary folder, then renames it to ``out``.

    ``per_query``: ``{query: {"gt": (R, Q) bool, "matrices": {method: (similarity, extra
    matrices)}, "examples": {method: (similarity, MethodResult.examples)}, "curves": {method:
    precision_recall's dict}, "scored", "descriptors", "positions", "windows": what
    :func:`~eventgem_jax.evaluation.predictions.write_query_outputs` needs}}``; ``sources``:
    ``{"reference" | "query:NAME": (event source factory, keypoint-stage window keywords)}`` for
    the example figures. ``doc["outputs"]`` lists every file written with what it shows,
    ``doc["queries"][q]["examples"]`` the example pairs drawn (with their inlier counts / SSIM).
    """
    with atomic_dir(out) as staging:
        tmp = pathlib.Path(staging)
        outputs = {"results.json": "configuration, versions, per query ground truth and per method recall, batched "
                                   "Hz and stage times; per method the latency Hz; the summary over the queries; the "
                                   "example pairs drawn, the metrics' definitions (notes) and this list of outputs",
                   "results.md": "the paper's table: R@1/5/10, AUC-PR, R@100%P and EP per query, the mean "
                                 "summary metric, latency and batched Hz"}
        ref_written = {}  # reference descriptor files, written once for every query
        for q, data in per_query.items():
            sub = _query_folder(q)
            (tmp / sub).mkdir()
            gt = data["gt"]
            np.save(tmp / sub / "gt.npy", gt)
            outputs[f"{sub}/gt.npy"] = f"{q}: (R, Q) bool ground truth, refs x queries"
            for name, (sim, extra) in data["matrices"].items():
                np.save(tmp / sub / f"similarity_{name}.npy", sim)
                outputs[f"{sub}/similarity_{name}.npy"] = f"{q}, {name}: (R, Q) float32 similarity, higher = more similar"
                for k, m in extra.items():
                    np.save(tmp / sub / f"similarity_{name}_{k}.npy", np.asarray(m, np.float32))
                    outputs[f"{sub}/similarity_{name}_{k}.npy"] = f"{q}, {name}: the (R, Q) similarity {k.replace('_', ' ')}"
                plot_distance_matrix(tmp / sub / f"distance_matrix_{name}.png", sim, gt, f"{q}: {name}")
                outputs[f"{sub}/distance_matrix_{name}.png"] = (f"{q}, {name}: distance (-similarity) image, ground "
                                                                f"truth in white, top-1 matches green / red")
            for name, named in (data.get("arrays") or {}).items():
                np.savez(tmp / sub / f"arrays_{name}.npz", **named)
                outputs[f"{sub}/arrays_{name}.npz"] = f"{q}, {name}: {', '.join(named)}"
            examples = data.get("examples") or {}
            if examples and any(ex for _, ex in examples.values()):
                src = {"reference": sources["reference"], "query": sources[f"query:{q}"]}
                figs = write_example_figures(tmp / sub, gt, examples, src, progress=progress)
                outputs.update({f"{sub}/{k}": f"{q}: {v}" for k, v in figs["outputs"].items()})
                doc["queries"][q]["examples"] = figs["examples"]
            outputs.update(write_query_outputs(tmp, sub, q, data, doc, ref_written))
        plot_pr_curves(tmp / "pr_curves.png", {q: d["curves"] for q, d in per_query.items()})
        outputs["pr_curves.png"] = "precision against recall, one panel per query, every method (AUC-PR in the legend)"
        plot_recall_curves(tmp / "recall_at_k.png", doc)
        outputs["recall_at_k.png"] = "Recall@K against K, one panel per query, every method"
        plot_runtime_vs_recall(tmp / "runtime_vs_recall.png", doc)
        outputs["runtime_vs_recall.png"] = ("per-query Hz (latency, batch 1; batched where no latency was measured, "
                                           f"marked) against {SUMMARY_METRICS[doc['config'].get('summary_metric', 'recall@1')][0]} "
                                           "averaged over the queries, one point per method")
        doc["outputs"] = outputs
        (tmp / "results.json").write_text(json.dumps(doc, indent=2, default=_json_default))
        (tmp / "results.md").write_text(results_markdown(doc))
        if out.exists() and not overwrite:
            raise EventGemError(f"output folder {out} appeared while running (pass --overwrite)")


def _json_default(o):
    if isinstance(o, (np.integer,)):
        return int(o)
    if isinstance(o, (np.floating,)):
        return float(o)
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, pathlib.Path):
        return str(o)
    raise TypeError(f"not JSON serialisable: {type(o)}")
