"""One evaluation run: an :class:`~eventgem_jax.evaluation.context.EvalConfig` in, a results folder out.

:func:`evaluate` opens the reference and every query, runs every requested method of the
registry (:mod:`eventgem_jax.evaluation.methods`) on every query with one shared
:class:`~eventgem_jax.evaluation.context.RunContext` (the reference's features are computed
once), builds each query's ground truth, computes Recall@K, the batched throughput and the
batch-1 latency Hz (:mod:`eventgem_jax.evaluation.latency`), and writes the results folder (:func:`eventgem_jax.evaluation.reports.write_outputs`):
into a temporary folder next to ``out``, renamed into place at the end, so an interrupted or
failed run leaves nothing half-written.
"""

from __future__ import annotations

import pathlib
import platform
import sys
import time

import numpy as np

from eventgem_jax import __version__, distributed
from eventgem_jax.errors import EventGemError
from eventgem_jax.evaluation import datasets as D
from eventgem_jax.evaluation.context import EvalConfig, EvalContext, RunContext, TraverseData, needs_events
from eventgem_jax.evaluation.groundtruth import canonical_rule, check_overlap
from eventgem_jax.evaluation.latency import measure_latency
from eventgem_jax.evaluation.methods import METHODS, get, method_models, option_groups
from eventgem_jax.evaluation.methods.network import GlobalOptions, check_gem
from eventgem_jax.evaluation.methods.options import HotPixelOptions
from eventgem_jax.evaluation.predictions import NOTES as PREDICTION_NOTES
from eventgem_jax.evaluation.predictions import traverse_positions
from eventgem_jax.evaluation.reports import write_outputs
from eventgem_jax.metrics import PR_DEFINITIONS, SUMMARY_METRICS, precision_recall, recall_at_k
from eventgem_jax.models import registry
from eventgem_jax.pipeline.feature_cache import default_root
from eventgem_jax.pipeline.runners import stage_stats, weights_dirs
from eventgem_jax.provenance import EVALUATION_LIBRARIES, versions
from eventgem_jax.stages.retrieval import mesh_for

CURVE_KS = (1, 2, 5, 10, 20, 50)  # Recall@K curve; 1, 5, 10 are the reported figures


def check_config(cfg: EvalConfig) -> None:
    """Refuses bad options before any work is done."""
    for name, v in (("--window-ms", cfg.window_ms), ("--batch-size", cfg.batch_size)):
        if not v > 0:
            raise EventGemError(f"{name} must be positive, got {v}")
    if cfg.max_windows is not None and cfg.max_windows <= 0:
        raise EventGemError(f"--max-windows must be positive, got {cfg.max_windows}")
    if cfg.save_top < 1:
        raise EventGemError(f"--save-top must be positive, got {cfg.save_top}")
    if cfg.summary_metric not in SUMMARY_METRICS:
        raise EventGemError(f"unknown --summary-metric {cfg.summary_metric!r}; expected one of "
                            f"{', '.join(SUMMARY_METRICS)}")
    if cfg.latency_windows < 0:
        raise EventGemError(f"--latency-windows must be >= 0, got {cfg.latency_windows}")
    if str(cfg.devices) != "all" and not (str(cfg.devices).isdigit() and int(cfg.devices) > 0):
        raise EventGemError(f"--devices must be 'all' or a positive count, got {cfg.devices!r}")
    unknown = [m for m in cfg.method if m not in METHODS]
    if unknown or not cfg.method:
        raise EventGemError(f"unknown method {', '.join(unknown) or '(none given)'}; expected one of "
                            f"{', '.join(METHODS)}")
    for cls in option_groups(cfg.method):  # each method's settings: the run's, and its own overrides
        for opts in (cfg.options.get(cls.GROUP), *(cfg.method_options.get(m, {}).get(cls.GROUP) for m in cfg.method)):
            if opts is not None:
                opts.check()
    for m in cfg.method:
        if GlobalOptions in get(m).options:
            check_gem(cfg, m)
    if not cfg.query:
        raise EventGemError("give at least one --query")
    canonical_rule(cfg.gt_rule)
    if cfg.nsavp_distance not in D.NSAVP_DISTANCES:
        raise EventGemError(f"--nsavp-distance must be one of {', '.join(D.NSAVP_DISTANCES)}, got "
                            f"{cfg.nsavp_distance!r}")


def check_out(cfg: EvalConfig) -> pathlib.Path:
    out = pathlib.Path(cfg.out)
    if out.exists() and not cfg.overwrite:
        raise EventGemError(f"output folder {out} exists (pass --overwrite to replace it)")
    if out.exists() and not out.is_dir():
        raise EventGemError(f"--out {out} exists and is not a folder")
    return out


def open_traverses(cfg: EvalConfig):
    """(reference, [queries], frames ground truth or None): the traverses of the run, plus the
    frames dataset's ground truth when it has one (one query only)."""
    queries = list(dict.fromkeys(cfg.query))
    if cfg.dataset == "generic":
        if cfg.reference_pose and cfg.query_pose:
            if len(cfg.query_pose) != len(queries):
                raise EventGemError(f"{len(queries)} --query files but {len(cfg.query_pose)} --query-pose CSVs: "
                                    f"give one pose CSV per query, in the same order")
            return (D.generic_traverse(cfg.reference, cfg.reference_pose),
                    [D.generic_traverse(q, p) for q, p in zip(queries, cfg.query_pose)], None)
        if cfg.gt is None:
            raise EventGemError("--dataset generic needs --reference-pose and --query-pose CSVs (or --gt)")
        ref, *qry = (D.Traverse(dataset="generic", name=pathlib.Path(f).stem, events_path=pathlib.Path(f))
                     for f in (cfg.reference, *queries))
        return ref, qry, None
    if cfg.data_root is None:
        raise EventGemError(f"--dataset {cfg.dataset} needs --data-root")
    if cfg.gt is not None and len(queries) > 1:
        raise EventGemError(f"--gt is one pair's ground truth but {len(queries)} queries were given")
    if cfg.dataset == "frames":
        if len(queries) > 1:
            raise EventGemError("--dataset frames takes one --query (its ground truth ROOT/GT.npy is one pair's)")
        pair = D.load_frames_traverse_pair(cfg.data_root, reference=cfg.reference, query=queries[0], gt=cfg.gt)
        return pair.reference, [pair.query], pair.gt
    kw = {"distance": cfg.nsavp_distance} if cfg.dataset == "nsavp" else {}
    return (D.open_traverse(cfg.dataset, cfg.data_root, cfg.reference, **kw),
            [D.open_traverse(cfg.dataset, cfg.data_root, q, **kw) for q in queries], None)


def ground_truth(cfg: EvalConfig, ref, qry, n_ref, n_qry, ref_start_us, qry_start_us, frames_gt):
    """(R, Q) bool ground truth and its description, from ``--gt``, the frames dataset's file
    or the traverses' poses under ``--gt-rule``."""
    if frames_gt is not None:
        g, info = frames_gt[:n_ref, :n_qry], {"rule": "file", "path": cfg.gt or "GT.npy"}
    elif cfg.gt is not None:
        try:
            g = np.load(cfg.gt, allow_pickle=False).astype(bool)
        except (OSError, ValueError) as exc:
            raise EventGemError(f"--gt {cfg.gt}: not a readable .npy array ({exc})") from None
        if g.shape[0] < n_ref or g.shape[1] < n_qry:
            raise EventGemError(f"--gt {cfg.gt} is {g.shape} but {n_ref} x {n_qry} windows were evaluated")
        g, info = g[:n_ref, :n_qry], {"rule": "file", "path": cfg.gt}
    else:
        kw = {}
        if cfg.align == "absolute":
            kw = dict(ref_origin_s=ref.offset_s if ref.offset_s is not None else ref_start_us / 1e6,
                      qry_origin_s=qry.offset_s if qry.offset_s is not None else qry_start_us / 1e6)
        tol = {"radius_m": cfg.tolerance_m} if cfg.gt_rule == "radius" else {"tol_m": cfg.tolerance_m}
        g, info = D.ground_truth(ref, qry, n_ref=n_ref, n_qry=n_qry, window_s=cfg.window_ms / 1000,
                                 rule=cfg.gt_rule, align=cfg.align, **tol, **kw)
        info = {k: (v.tolist() if isinstance(v, np.ndarray) else v) for k, v in info.items() if k != "nearest_reference"}
    check_overlap(g)
    return g, info


def run_context(cfg: EvalConfig) -> RunContext:
    """The run's shared state: the weights folders of every model the methods need, the device
    mesh and the feature cache's root (none of them when no method needs a network)."""
    needed = list(dict.fromkeys(m for name in cfg.method for m in method_models(name)))
    root = None if cfg.no_cache else pathlib.Path(cfg.cache or default_root())
    cluster = distributed.current()
    if not needed:  # a method may still keep what it trains in the cache (lens)
        return RunContext(cache_root=root if any(get(n).uses_cache for n in cfg.method) else None, cluster=cluster)
    return RunContext(weights=weights_dirs(cfg.weights, needed),
                      mesh=mesh_for(0 if str(cfg.devices) == "all" else int(cfg.devices)), cache_root=root,
                      cluster=cluster)


def _method_record(res, rec, pr, n_qry: int, wall: float, settings: dict) -> dict:
    qstages = res.query_stages or tuple(res.stages)
    q_seconds = sum(res.stages[s] for s in qstages if s in res.stages)
    # hz_batched: offline throughput, query windows per second of the stages that scale with the
    # queries, computed in compiled batches (for the baselines: both traverses' representations +
    # features + matching, an upper bound on cost). Not the paper's Hz: that is "latency".
    out = {
        "recall_at": {str(k): rec["recall_at"][k] for k in (1, 5, 10)},
        "recall_curve": {str(k): v for k, v in rec["recall_at"].items()},
        "hits": {str(k): rec["hits"][k] for k in (1, 5, 10)},
        "ties_at_k": {str(k): rec["ties_at_k"][k] for k in (1, 5, 10)},
        "num_queries": rec["num_queries"], "num_evaluated": rec["num_evaluated"],
        "num_dropped": rec["num_dropped"],
        **{k: pr[k] for k in ("auc_pr", "recall_at_100_precision", "extended_precision", "precision_at_lowest_recall")},
        "hz_batched": (n_qry / q_seconds) if q_seconds > 0 else None,
        "stages": {k: {**stage_stats(v, res.per_window.get(k)), "per_query_ms": 1000 * v / n_qry}
                   for k, v in res.stages.items()},
        "wall_s": wall,
        "settings": settings,
        "info": res.info,
    }
    if res.features:
        out["features"] = res.features
    return out


def _traverse_record(t, cfg: EvalConfig, windows: int) -> dict:
    return {"name": t.name, "dataset": t.dataset, "windows": windows,
            "events": str(t.events_path) if t.events_path else None, "offset_s": t.offset_s,
            "hot_pixels": str(t.hot_pixels_path) if (t.hot_pixels_path and cfg.hot_pixels == "dataset") else None}


def _side(cfg: EvalConfig, t, window_us: int, method: str | None = None) -> TraverseData:
    """One side as ``method`` sees it: its hot pixels are the dataset's unless the run turns them
    off (``--hot-pixels none``) or the method keeps them (:class:`HotPixelOptions`)."""
    keep = method is not None and HotPixelOptions in get(method).options and \
        cfg.options_for(method, HotPixelOptions).hot_pixels == "keep"
    hp = t.hot_pixels() if cfg.hot_pixels == "dataset" and t.hot_pixels_path is not None and not keep else None
    return TraverseData(traverse=t, window_us=window_us, max_windows=cfg.max_windows, hot_pixels=hp,
                        batch_size=cfg.batch_size)


def _run_query(cfg: EvalConfig, run: RunContext, ref, qry, window_us: int, frames_gt) -> dict:
    """Every method on one query: its records, matrices, examples, ground truth and contexts."""
    records, matrices, examples, contexts, arrays = {}, {}, {}, {}, {}
    curves, scored_on, descriptors = {}, {}, {}
    gt = gt_info = positions = None
    for name in dict.fromkeys(cfg.method):
        method = get(name)
        ctx = EvalContext(reference=_side(cfg, ref, window_us, name), query=_side(cfg, qry, window_us, name), config=cfg,
                          run=run,
                          method=name)
        if method.inputs == "events":
            needs_events(ctx, name)
        t0 = time.perf_counter()
        res = method.compute(ctx)
        wall = time.perf_counter() - t0
        sim = np.asarray(res.similarity, np.float32)
        n_ref, n_qry = ctx.reference.n, ctx.query.n
        if sim.shape != (n_ref, n_qry):
            raise EventGemError(f"method {name} returned a {sim.shape} matrix for {n_ref} x {n_qry} windows")
        if gt is None:
            r0 = int(ctx.reference.t_start_us[0]) if ctx.reference.t_start_us is not None and n_ref else 0
            q0 = int(ctx.query.t_start_us[0]) if ctx.query.t_start_us is not None and n_qry else 0
            gt, gt_info = ground_truth(cfg, ref, qry, n_ref, n_qry, r0, q0, frames_gt)
            positions = traverse_positions(cfg, ref, qry, n_ref, n_qry, r0, q0)
        elif gt.shape != sim.shape:
            raise EventGemError(f"method {name} evaluated {sim.shape} windows but an earlier method {gt.shape}")
        s_eval, scored, scored_info = sim, gt, None
        if res.recall_on is not None:  # the method's own protocol (LENS: sequences; sparse-event-vpr: its GT)
            s_own, gt_fn = res.recall_on
            got = gt_fn(gt)
            scored, scored_info = got if isinstance(got, tuple) else (got, None)
            s_eval = sim if s_own is None else s_own
        keep = np.ones(s_eval.shape[1], bool)  # excluded_queries index the (R, Q) similarity's queries
        if res.excluded_queries and s_eval is sim:
            keep[list(res.excluded_queries)] = False
        settings = {cls.GROUP: ctx.options(cls).settings() for cls in method.options}
        curves[name] = pr = precision_recall(s_eval[:, keep], scored[:, keep])
        records[name] = _method_record(res, recall_at_k(s_eval[:, keep], scored[:, keep], ks=CURVE_KS), pr, n_qry,
                                       wall, settings)
        scored_on[name] = (s_eval, scored, keep)
        descriptors[name] = res.descriptors and {**res.descriptors, "sides": (ctx.reference, ctx.query)}
        if scored_info is not None:
            records[name]["ground_truth"] = scored_info
        if not keep.all():
            records[name]["excluded_queries"] = {
                "count": int((~keep).sum()), "windows": [int(i) for i in np.flatnonzero(~keep)],
                "why": "the method has no feature for these query windows; left out of Recall@K (num_queries "
                       "counts the others)"}
        matrices[name] = (sim, res.matrices)
        if res.arrays:
            arrays[name] = res.arrays
        examples[name] = (sim, res.examples)
        contexts[name] = (ctx, res)
    return dict(records=records, matrices=matrices, examples=examples, gt=gt, gt_info=gt_info, contexts=contexts,
                curves=curves, scored=scored_on, descriptors=descriptors, positions=positions,
                windows=next(iter(contexts.values()))[0].query, arrays=arrays)


def summarise(doc: dict) -> dict:
    """Per method over the queries: mean Recall@1/5/10, AUC-PR, recall at 100 % precision and
    extended precision, mean batched Hz and the latency Hz."""
    out = {}
    for name in doc["config"]["method"]:
        recs = [q["methods"][name] for q in doc["queries"].values() if name in q["methods"]]
        hz = [r["hz_batched"] for r in recs if r["hz_batched"]]
        lat = doc["latency"].get(name) or {}
        out[name] = {"recall_at_mean": {k: float(np.mean([r["recall_at"][k] for r in recs])) for k in ("1", "5", "10")},
                     **{f"{k}_mean": float(np.mean([r[k] for r in recs]))
                        for k in ("auc_pr", "recall_at_100_precision", "extended_precision")},
                     "hz_batched_mean": float(np.mean(hz)) if hz else None, "hz_latency": lat.get("hz")}
    return out


def evaluate(cfg: EvalConfig) -> dict:
    """Runs the evaluation ``cfg`` describes and writes its results folder; returns results.json's document
    (``queries.QUERY.methods.METHOD``: one query's records; ``summary.METHOD``: over the queries)."""
    check_config(cfg)
    cluster = distributed.current()
    out = check_out(cfg) if cluster.writer else pathlib.Path(cfg.out)
    run = run_context(cfg)
    ref, queries, frames_gt = open_traverses(cfg)
    window_us = int(round(cfg.window_ms * 1000))
    per_query = {q.name: _run_query(cfg, run, ref, q, window_us, frames_gt) for q in queries}
    # Latency is one process timing single windows: process 0 alone, on its own features.
    latency = {}
    if cluster.writer:
        with distributed.local_only():
            latency = measure_latency(cfg, {name: [r["contexts"][name] for r in per_query.values()]
                                            for name in dict.fromkeys(cfg.method)})
    doc = {
        "eventgem_jax_version": __version__,
        "python": sys.version.split()[0], "platform": platform.platform(),
        "versions": versions(*EVALUATION_LIBRARIES),
        "config": cfg.record(),
        "reference": _traverse_record(ref, cfg, int(next(iter(per_query.values()))["gt"].shape[0])),
        "queries": {q.name: {"traverse": _traverse_record(q, cfg, int(per_query[q.name]["gt"].shape[1])),
                             "ground_truth": per_query[q.name]["gt_info"], "methods": per_query[q.name]["records"]}
                    for q in queries},
        "ground_truth_rule": next(iter(per_query.values()))["gt_info"].get("rule"),
        "recall_tie_rule": "stable descending sort: among equal similarities the lower reference index ranks first",
        "similarity_convention": "refs x queries, higher = more similar",
        "notes": {"precision_recall": PR_DEFINITIONS, **PREDICTION_NOTES,
                  "summary_metric": f"runtime_vs_recall.png and results.md's mean column: "
                                    f"{SUMMARY_METRICS[cfg.summary_metric][0]} (--summary-metric)"},
        "hz": {"latency": "the paper's Hz: one query window at a time (batch 1, compiled once), its events in "
                          "memory read once and shared by the stages, timed end to end to the final ranking "
                          "(the file read excluded), on a sample of query windows (latency.METHOD)",
               "hz_batched": "offline throughput: query windows / seconds of the query-side stages computed in "
                             "compiled batches (methods.METHOD.hz_batched); not the paper's measure"},
        "latency": latency,
        "stage_statistics": "queries.QUERY.methods.NAME.stages.STAGE: total_s = seconds of the stage over the run's "
                            "windows; mean_ms / median_ms / p95_ms / max_ms over per-window samples, each window's "
                            "share of the compiled batch (or re-rank query batch) that computed it (batch "
                            "seconds / windows in the batch; representations: summed over the representations "
                            "a window needs); samples = how many (0: the stage is timed as a whole, totals "
                            "only); per_query_ms = total_s / queries. EventGeM methods: query side only.",
        "feature_cache": {"dir": None if run.cache_root is None else str(run.cache_root),
                          "sharded_over_devices": 1 if run.mesh is None else int(run.mesh.devices.size)},
        "processes": {"count": cluster.count,
                      "split": "independent windows of each traverse in contiguous shares, one share per process; "
                               "a stateful stream (recurrent depth, EventVLAD, E2VID) on one process; re-rank query "
                               "batches in contiguous shares; stage seconds summed over the processes",
                      "coordination_process0": distributed.stats()}
        if cluster.count > 1 else {"count": 1},
    }
    doc["info"] = {"precision": registry.precision_record()}  # the networks' compute precision (--precision)
    doc["summary"] = summarise(doc)
    sources = {"reference": (ref.open_events, _side(cfg, ref, window_us).window_kw(hot_pixels=False)),
               **{f"query:{q.name}": (q.open_events, _side(cfg, q, window_us).window_kw(hot_pixels=False))
                  for q in queries}}
    distributed.barrier("evaluate: every process done")  # outputs only once all of them have finished
    if cluster.writer:
        write_outputs(out, doc, {name: {k: r[k] for k in ("gt", "matrices", "examples", "curves", "scored",
                                                          "descriptors", "positions", "windows", "arrays")}
                                 for name, r in per_query.items()},
                      overwrite=cfg.overwrite, sources=sources, progress=not cfg.quiet)
    return doc
