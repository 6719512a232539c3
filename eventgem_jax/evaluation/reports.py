"""The results folder of an evaluation: results.json, results.md, matrices and figures.

:data:`OUTPUTS` lists every file (the ``eventgem evaluate --help`` epilog); each run's
results.json also lists, under ``outputs``, the files it wrote with what each shows. The
figures are drawn by :mod:`eventgem_jax.evaluation.plots`.
"""

from __future__ import annotations

import json
import pathlib

import numpy as np

from eventgem_jax.errors import EventGemError
from eventgem_jax.evaluation.plots import (
    plot_distance_matrix,
    plot_recall_curves,
    plot_runtime_vs_recall,
    write_example_figures,
)
from eventgem_jax.fsutil import atomic_dir

OUTPUTS = """\
outputs (in --out; results.json's "outputs" lists the files of the run with what each shows):
  results.json                 configuration, versions, ground truth, per-method Recall@K, Hz, stage times,
                               the example pairs drawn (inlier counts, SSIM) and the list of outputs
  results.md                   the R@1/5/10 and Hz table
  gt.npy                       (R, Q) bool ground truth, refs x queries
  similarity_METHOD.npy        (R, Q) float32 similarity, higher = more similar
  similarity_METHOD_STAGE.npy  eventgem / eventgem-d: the similarity before_rerank, after_keypoint_rerank
  distance_matrix_METHOD.png   distance image, ground truth in white, top-1 matches green / red
  recall_at_k.png              Recall@K against K, every method
  runtime_vs_recall.png        queries per second (log) against R@1, every method with a rate
  matches_METHOD.png           superevent-inliers / eventgem / NAME+rerank: example queries (the first 2 with a correct and the
                               first 2 with a wrong top-1) beside their top-1 reference, the MCTS images the
                               keypoints were found on, ratio-test matches: RANSAC inliers green, outliers red
  depth_METHOD.png             eventgem-d: example queries (the same rule) with their depth maps beside their
                               top-1 reference's, and the 28x28 thumbnails the depth re-rank's SSIM compares
"""


def results_markdown(doc) -> str:
    lines = [f"# {doc['reference']['name']} (reference) vs {doc['query']['name']} (query)", "",
             f"{doc['reference']['windows']} references x {doc['query']['windows']} queries; ground truth: "
             f"{doc['ground_truth'].get('rule')}", "",
             "| Method | R@1 | R@5 | R@10 | Hz |", "|---|---|---|---|---|"]
    for name, r in doc["methods"].items():
        ra = r["recall_at"]
        hz = "-" if r["hz"] is None else f"{r['hz']:.2f}"
        lines.append(f"| {name} | {ra['1']:.3f} | {ra['5']:.3f} | {ra['10']:.3f} | {hz} |")
    ties = {n: r["ties_at_k"] for n, r in doc["methods"].items() if any(r["ties_at_k"].values())}
    lines += ["", f"Ties: {doc['recall_tie_rule']}."]
    if ties:
        lines.append("Queries with a tie across the K-th position: " + "; ".join(
            f"{n} " + ", ".join(f"K={k}: {v}" for k, v in t.items()) for n, t in ties.items()))
    return "\n".join(lines) + "\n"


def write_outputs(out: pathlib.Path, doc, gt, matrices, *, overwrite: bool, examples=None, sources=None,
                   progress: bool = False) -> None:
    """Writes every output file into a temporary folder, then renames it to ``out``.

    ``examples``: ``{method: (similarity, MethodResult.examples)}`` and ``sources`` the two
    traverses' (event source factory, keypoint-stage window keywords), for the example
    figures. ``doc["outputs"]`` lists every file written with what it shows, ``doc["examples"]``
    the example pairs drawn (with their inlier counts / SSIM).
    """
    with atomic_dir(out) as staging:
        tmp = pathlib.Path(staging)
        outputs = {"results.json": "configuration, versions, ground truth, per-method recall, Hz and stage times, "
                                   "the example pairs drawn (examples) and this list of outputs",
                   "results.md": "the R@1/5/10 and Hz table",
                   "gt.npy": "(R, Q) bool ground truth, refs x queries"}
        np.save(tmp / "gt.npy", gt)
        for name, (sim, extra) in matrices.items():
            np.save(tmp / f"similarity_{name}.npy", sim)
            outputs[f"similarity_{name}.npy"] = f"{name}: (R, Q) float32 similarity, higher = more similar"
            for k, m in extra.items():
                np.save(tmp / f"similarity_{name}_{k}.npy", np.asarray(m, np.float32))
                outputs[f"similarity_{name}_{k}.npy"] = f"{name}: the (R, Q) similarity {k.replace('_', ' ')}"
            plot_distance_matrix(tmp / f"distance_matrix_{name}.png", sim, gt, name)
            outputs[f"distance_matrix_{name}.png"] = (f"{name}: distance (-similarity) image, ground truth in white, "
                                                      f"top-1 matches green (correct) / red (wrong)")
        plot_recall_curves(tmp / "recall_at_k.png", doc)
        outputs["recall_at_k.png"] = "Recall@K against K for every method"
        plot_runtime_vs_recall(tmp / "runtime_vs_recall.png", doc)
        outputs["runtime_vs_recall.png"] = ("queries per second (log) against R@1, one point per method with a "
                                           "rate, the others named in a note")
        if examples and any(ex for _, ex in examples.values()):
            figs = write_example_figures(tmp, gt, examples, sources, progress=progress)
            outputs.update(figs["outputs"])
            doc["examples"] = figs["examples"]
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
