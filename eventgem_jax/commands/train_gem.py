"""``eventgem train-gem``: learn GeM's exponent p (and optionally a whitening) on GPS-defined pairs.

The frozen ECDPT backbone's token grids of each traverse are computed once and cached as
float16 under ``RUN_DIR/tokens/`` (keyed by the recording, the weights' hash and the window
settings: :mod:`eventgem_jax.training.tokens`); an epoch then costs pooling + loss only.
Outputs in RUN_DIR:
``log.jsonl`` (one line per epoch: loss, p, validation recall), ``p_recall.png``,
``gem.json`` + ``gem_params/`` (the best-validation head, for ``--gem RUN_DIR``) and
``checkpoints/`` (orbax; an interrupted run resumes where it stopped when started again).
"""

from __future__ import annotations

import json
import os

import numpy as np

from eventgem_jax import distributed
from eventgem_jax.checkpoint import weights_fingerprint
from eventgem_jax.commands import add_distributed_arguments, join_run
from eventgem_jax.errors import EventGemError
from eventgem_jax.evaluation.datasets import generic_traverse, ground_truth, open_traverse
from eventgem_jax.frames.build import save_npz_atomic
from eventgem_jax.pipeline.runners import weights_dirs
from eventgem_jax.training import gem as G
from eventgem_jax.training.tokens import token_grids, token_inputs

NAME = "train-gem"
RUN_FILES = {"tokens", "checkpoints", "log.jsonl", "history.json", "gem.json", "gem_params", "p_recall.png"}
HELP = "train the GeM exponent p (and an optional whitening) on GPS-defined positives"
DESCRIPTION = HELP + """

positives: references within the ground-truth tolerance of a query; negatives: references farther
than --neg-margin x tolerance (hard negatives re-mined from the current similarities every epoch).
Validation Recall@1/5/10 on --val-query every epoch; the best is kept; early stopping (--patience).
p is constrained to [1, --p-max]: it is projected back after every Adam step. Training stops at
the first step whose loss, gradient or updated parameters are not finite (the message names the
step and the values); the update is not applied, the best epoch so far is written to
RUN_DIR/gem.json, the log and checkpoints so far are kept, and the exit status is 2."""


def add_arguments(p) -> None:
    p.add_argument("--dataset", required=True, choices=("brisbane", "nsavp", "fast-slow", "generic"))
    p.add_argument("--data-root", default=None, help="dataset folder (not for generic)")
    p.add_argument("--reference", required=True, help="reference traverse name (generic: event file)")
    p.add_argument("--query", required=True, help="training query traverse name (generic: event file)")
    p.add_argument("--val-query", required=True, help="held-out validation query traverse (generic: event file)")
    p.add_argument("--reference-pose", default=None, help="generic: pose CSV of --reference")
    p.add_argument("--query-pose", default=None, help="generic: pose CSV of --query")
    p.add_argument("--val-query-pose", default=None, help="generic: pose CSV of --val-query")
    p.add_argument("--weights", required=True, metavar="DIR", help="converted weights root (needs DIR/ecdpt)")
    p.add_argument("--out", required=True, metavar="RUN_DIR", help="run directory (resumed if it holds a run)")
    p.add_argument("--loss", choices=("triplet", "contrastive", "ap"), default="triplet")
    p.add_argument("--whiten", action="store_true", help="also learn a whitening projection (init identity)")
    p.add_argument("--epochs", type=int, default=20)
    p.add_argument("--p-init", type=float, default=5.0, help="initial p (default 5, the paper's)")
    p.add_argument("--p-max", type=float, default=20.0,
                   help="p is kept in [1, P_MAX] by projection after every step (default 20)")
    p.add_argument("--lr", type=float, default=0.05, help="Adam learning rate (default 0.05)")
    p.add_argument("--batch-size", type=int, default=32, help="queries per step (default 32)")
    p.add_argument("--negatives", type=int, default=8, help="mined negatives per query (default 8)")
    p.add_argument("--margin", type=float, default=0.1, help="triplet/contrastive margin (default 0.1)")
    p.add_argument("--neg-margin", type=float, default=3.0,
                   help="negatives lie farther than this times the tolerance (default 3)")
    p.add_argument("--tolerance-m", type=float, default=None, help="default 70 outdoor, 3 indoor")
    p.add_argument("--gt-rule", choices=("eventlab", "radius"), default="eventlab")
    p.add_argument("--patience", type=int, default=5, help="early stopping after N epochs without a better R@1")
    p.add_argument("--save-every", type=int, default=50, help="checkpoint every N steps (default 50)")
    p.add_argument("--keep", type=int, default=3, help="keep the last K checkpoints (default 3)")
    p.add_argument("--window-ms", type=float, default=50.0)
    p.add_argument("--max-windows", type=int, default=None, help="use only the first N windows of each traverse")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--quiet", action="store_true", help="no progress bars")
    add_distributed_arguments(p)


def _open(args, name, pose):

    if args.dataset == "generic":
        if pose is None:
            raise EventGemError(f"--dataset generic needs a pose CSV for {name} (--reference-pose/--query-pose/"
                                f"--val-query-pose)")
        return generic_traverse(name, pose)
    if args.data_root is None:
        raise EventGemError(f"--dataset {args.dataset} needs --data-root")
    return open_traverse(args.dataset, args.data_root, name)


def run(args) -> int:
    cluster = join_run(args)  # several processes: data parallel; process 0 alone writes
    if args.max_windows is not None and args.max_windows <= 0:
        raise EventGemError(f"--max-windows must be positive, got {args.max_windows}")
    if args.neg_margin < 1.0:
        raise EventGemError(f"--neg-margin must be >= 1 (negatives outside the tolerance), got {args.neg_margin}")
    cfg = G.TrainConfig(loss=args.loss, whiten=args.whiten, p_init=args.p_init, p_max=args.p_max,
                        learning_rate=args.lr, epochs=args.epochs, batch_size=args.batch_size, n_neg=args.negatives, margin=args.margin,
                        patience=args.patience, seed=args.seed, save_every=args.save_every, keep=args.keep)
    wdir = weights_dirs(args.weights, ["ecdpt"])["ecdpt"]
    out = os.fspath(args.out)
    if cluster.writer:
        if os.path.exists(out) and not os.path.isdir(out):
            raise EventGemError(f"{out}: exists and is not a directory")
        if os.path.isdir(out) and not set(os.listdir(out)) <= RUN_FILES:
            raise EventGemError(f"{out}: exists and is not a train-gem run directory; choose a new --out")
        os.makedirs(out, exist_ok=True)
    quiet = args.quiet or not cluster.writer
    window_us = round(args.window_ms * 1000)
    trav = {"reference": _open(args, args.reference, args.reference_pose),
            "query": _open(args, args.query, args.query_pose),
            "val": _open(args, args.val_query, args.val_query_pose)}
    grids, data = {}, {}
    fingerprint = weights_fingerprint({"ecdpt": wdir})
    for side, t in trav.items():
        hp = t.hot_pixels() if t.hot_pixels_path is not None else None
        kw = {"window_us": window_us, "max_windows": args.max_windows, "hot_pixels": hp}
        data[side] = token_inputs(t, wdir, fingerprint=fingerprint, **kw)
        if not quiet:
            print(f"token grids: {side} {t.name}")
        grids[side] = token_grids(t, wdir, inputs=data[side], batch_size=16, progress=not quiet,
                                  cache_path=os.path.join(out, "tokens", f"{side}.npy"), write=cluster.writer, **kw)
    n_ref = len(grids["reference"])
    gkw = {"window_s": window_us * 1e-6, "rule": args.gt_rule}
    tol = trav["reference"].default_tolerance_m if args.tolerance_m is None else args.tolerance_m

    def gt(qside, t):
        g = dict(gkw, **({"radius_m": t} if args.gt_rule == "radius" else {"tol_m": t}))
        return ground_truth(trav["reference"], trav[qside], n_ref=n_ref, n_qry=len(grids[qside]), **g)[0]

    pos, near = gt("query", tol), gt("query", tol * args.neg_margin)
    near = near | pos
    val_gt = gt("val", tol)

    # the pairs beside the cached grids, so experiments (the p ablation) reuse this run's data
    if cluster.writer:
        save_npz_atomic(os.path.join(out, "tokens", "ground_truth.npz"), positives=pos, near=near, val=val_gt,
                        tolerance_m=np.float64(tol), neg_margin=np.float64(args.neg_margin))
    log_path = os.path.join(out, "log.jsonl")

    def log(rec):
        if not cluster.writer:
            return
        with open(log_path, "a", encoding="utf-8") as f:
            f.write(json.dumps(rec) + "\n")
        if not quiet:
            r = rec["val_recall"]
            print(f"epoch {rec['epoch']}: loss {rec['loss']:.4f}  p {rec['p']:.3f}  val R@1 {r['1']:.3f} "
                  f"R@5 {r['5']:.3f} R@10 {r['10']:.3f}{'  (best)' if rec['best'] else ''}")

    try:
        res = G.train(grids["reference"], grids["query"], pos, near, val_tokens=grids["val"], val_gt=val_gt,
                      cfg=cfg, run_dir=out, progress=not quiet, log=log, data=data)
    except G.TrainingDiverged as exc:
        if cluster.writer:
            _finish(out, exc.result, cfg)
        kept = (f"the best epoch so far (epoch {exc.result.best_epoch}, p {exc.result.p:.4f}) is in {out}/gem.json"
                if exc.result.best_epoch >= 0 else "no epoch finished, so there is no result")
        raise G.TrainingDiverged(f"{exc}. {kept}; log.jsonl and checkpoints/ hold the run up to the last finite "
                                 f"step. Try a lower --lr.", exc.result) from None
    distributed.barrier("train-gem: every process done")
    if not cluster.writer:
        return 0
    _finish(out, res, cfg)
    print(f"best p {res.p:.4f} (epoch {res.best_epoch}), val Recall@1/5/10 "
          f"{res.best_recall.get(1, float('nan')):.3f} / {res.best_recall.get(5, float('nan')):.3f} / "
          f"{res.best_recall.get(10, float('nan')):.3f}; {res.steps} steps; wrote {out}")
    return 0


def _finish(out, res, cfg) -> None:
    """The best-validation head (``gem.json``, ``gem_params``) and the p / R@1 plot, if any epoch finished."""
    if res.best_epoch >= 0:
        G.save_result(out, res, cfg=cfg)
    if res.history:
        G.plot_history(res.history, os.path.join(out, "p_recall.png"))
