"""``eventgem evaluate``: parses the options and runs :func:`eventgem_jax.evaluation.run.evaluate`."""

from __future__ import annotations

import sys

from eventgem_jax.commands import add_distributed_arguments, add_precision_argument, join_run
from eventgem_jax.evaluation.methods import METHODS, add_option_arguments, config_from_namespace
from eventgem_jax.evaluation.reports import OUTPUTS, results_markdown
from eventgem_jax.evaluation.run import evaluate
from eventgem_jax.metrics import SUMMARY_METRICS

NAME = "evaluate"
HELP = ("evaluate place recognition: a reference vs one or more query traverses, Recall@1/5/10, AUC-PR, "
        "Hz, plots")
DESCRIPTION = HELP + """

precision-recall (results.json notes.precision_recall; queries without a true reference left out):
  each query's best reference (ties to the lower index, as Recall@K) is its prediction, its
  similarity the confidence; a threshold swept over the distinct confidences gives precision =
  correct / predicted and recall = correct / queries with a true reference. auc_pr = sum of
  (R_n - R_n-1) * P_n from R_0 = 0; recall_at_100_precision = the largest recall at precision 1
  (0 if the most confident prediction is wrong); extended_precision = (P at the lowest recall +
  R at 100 % precision) / 2 (VPR-Bench). The summary averages each over the queries.

datasets (--dataset):
  brisbane   Brisbane-Event-VPR (ROOT/NAME/NAME.hdf5 + NAME_ground_truth.nmea + NAME_hot_pixels.txt,
             or the release file names); window offsets from the dataset table
  nsavp      NSAVP (ROOT/NAME_dvxplorer_left.h5 + NAME_applanix.h5)
  fast-slow  QCR Fast-and-Slow (ROOT/NAME/NAME.hdf5 in us + NAME_ground_truth.parquet), 3 m tolerance
  generic    --reference / --query are event files; --reference-pose / --query-pose CSVs
  frames     ROOT/NAME/*.png sorted by name; ground truth ROOT/GT.npy (refs x queries) or --gt

feature cache (every network method, and lens's trained model):
  features are stored per traverse and stage under --cache (default $EVENTGEM_CACHE, else
  ~/.cache/eventgem-jax/features), one file per compiled batch, keyed by the SHA-256 of: the
  stage, the code (package version + a hash of every source file of the package, jax version), the weights' SHA-256,
  the --gem run, the representation settings, window length / offset / --max-windows, the
  hot-pixel list and the events file's path, size and mtime (its content is not hashed: that
  would cost a full read of the recording). Any change recomputes; a rerun of an interrupted
  evaluation resumes at the first missing window; a damaged chunk is recomputed. --batch-size
  and --devices are not in the key: features do not depend on them (measured on CPU: bit for
  bit, except feed-forward depth sharded over devices, within 5e-7 m).

runtime: two rates per method, each named as such.
  Hz (latency, batch 1), results.json latency.NAME: the paper's measure -- one query window at a
    time, its events in memory read once and shared by the stages, timed end to end to the
    final ranking (the file read excluded), compiled once, on --latency-windows windows per query
    (evenly spaced; the sample is stated); global / eventgem / eventgem-d / global+depth run the
    deploy query chain against the reference bank, every other method its own one-window path
    (eventvlad: the arriving window completes the triplet of the one before it, which it ranks).
  Hz (batched), queries.QUERY.methods.NAME.hz_batched: offline throughput, query windows / seconds
    of the query-side stages computed in compiled batches (the reference bank is built offline);
    per stage total_s and mean / median / p95 ms over per-window samples (each window's share of
    the compiled batch or query batch that computed it).

methods (--method, repeatable): """


def add_arguments(p) -> None:
    p.description = DESCRIPTION + "\n" + "\n".join(f"  {m.name:<24} {m.help}" for m in METHODS.values())
    p.epilog = OUTPUTS
    p.add_argument("--dataset", required=True, choices=("brisbane", "nsavp", "fast-slow", "generic", "frames"))
    p.add_argument("--data-root", default=None, help="dataset folder (not for generic)")
    p.add_argument("--reference", required=True, help="reference traverse name (generic: event file)")
    p.add_argument("--query", action="append", required=True,
                   help="query traverse name (generic: event file); repeatable: every method runs on every query "
                        "against the one reference, whose features are computed once")
    p.add_argument("--reference-pose", default=None, help="generic: reference pose CSV")
    p.add_argument("--query-pose", action="append", default=None,
                   help="generic: query pose CSV (repeatable, one per --query, in the same order)")
    p.add_argument("--method", action="append", choices=tuple(METHODS), required=True,
                   help="method to run (repeatable)")
    p.add_argument("--window-ms", type=float, default=50.0, help="window length in ms (default 50)")
    p.add_argument("--max-windows", type=int, default=None, help="evaluate only the first N windows of each traverse")
    p.add_argument("--gt", default=None, help="ground-truth .npy (refs x queries) instead of the dataset's")
    p.add_argument("--gt-rule", choices=("eventgem-0.1.0", "per-window", "eventlab", "radius"), default="eventgem-0.1.0",
                   help="eventgem-0.1.0 (default, the rule behind the paper's numbers): Event-LAB's pose-only ground "
                        "truth on virtual 50 ms frames timed from each track's first NMEA sentence, +-tolerance "
                        "along the reference route, resized nearest-neighbour to the windows, as EventGeM 0.1.0 "
                        "does; per-window (alias eventlab): the same route-percentage rule at each evaluated "
                        "window's centre (windows past the track clamped to its ends and counted in "
                        "results.json); radius: within --tolerance-m of the query position")
    p.add_argument("--tolerance-m", type=float, default=None, help="default 70 outdoor, 3 indoor")
    p.add_argument("--align", choices=("pose-start", "absolute"), default="pose-start",
                   help="per-window / radius rules: place windows on the pose clock from its time origin (the "
                        "first NMEA sentence, as Event-LAB; default) or at their absolute times")
    p.add_argument("--nsavp-distance", choices=("event-lab", "ecef"), default="event-lab",
                   help="NSAVP route distance: event-lab (default, the paper's): the planar distance of ECEF x and "
                        "y, the columns Event-LAB's HDF5 pose loader picks; ecef: all three ECEF axes; recorded")
    p.add_argument("--hot-pixels", choices=("dataset", "none"), default="dataset",
                   help="remove the dataset's hot-pixel list (default) or nothing; recorded in results.json")
    p.add_argument("--weights", default=None, metavar="DIR",
                   help="converted weights: DIR/MODEL for each model the methods need (as written by "
                        "'python -m weights_convert MODEL SRC DIR/MODEL')")
    p.add_argument("--gem", default=None, metavar="RUN_DIR",
                   help="global stage: use the p (and whitening) trained by train-gem in RUN_DIR (not with --gem-p)")
    p.add_argument("--seed", type=int, default=0,
                   help="seed of the sparse-event-vpr pixel draw (Event-LAB's draw is unseeded) and of the "
                        "keypoint re-ranks' RANSAC (default 0)")
    p.add_argument("--batch-size", type=int, default=64,
                   help="windows per compiled call of the global stage (default 64; keypoints use 16, depth 8)")
    p.add_argument("--latency-windows", type=int, default=10, metavar="N",
                   help="windows per query, evenly spaced, on which the batch-1 latency Hz is measured "
                        "(default 10; 0: not measured)")
    p.add_argument("--devices", default="all", metavar="all|N",
                   help="shard each batch's windows over all (default) or the first N devices (a 1-D mesh); "
                        "a recurrent depth model runs on one device")
    g = p.add_argument_group("per-query outputs")
    g.add_argument("--save-top", type=int, default=10, metavar="N",
                   help="QUERY/predictions_METHOD.csv lists each query's N best references (default 10)")
    g.add_argument("--save-wrong-only", action="store_true",
                   help="predictions_METHOD.csv keeps only the evaluated queries whose top-1 is wrong")
    g.add_argument("--save-descriptors", action="store_true",
                   help="save each traverse's global descriptors (float32, L2-normalised, one row per window, with "
                        "the window times) as .npz beside the results; methods without one say so in results.json")
    g.add_argument("--summary-metric", choices=tuple(SUMMARY_METRICS), default="recall@1",
                   help="the mean over the queries that runtime_vs_recall.png plots and results.md's mean column "
                        "shows (default recall@1; auc_pr for AUC-PR)")
    p.add_argument("--cache", default=None, metavar="DIR",
                   help="feature cache folder (default $EVENTGEM_CACHE, else ~/.cache/eventgem-jax/features)")
    p.add_argument("--no-cache", action="store_true", help="neither read nor write the feature cache")
    p.add_argument("--out", required=True, help="output folder (refused if it exists, unless --overwrite)")
    p.add_argument("--overwrite", action="store_true", help="replace an existing --out folder")
    p.add_argument("--quiet", action="store_true", help="no summary or progress bars on stderr")
    add_option_arguments(p)  # every method's option groups, from their declarations
    add_precision_argument(p)
    add_distributed_arguments(p)


def run(args) -> int:
    cluster = join_run(args)
    cfg = config_from_namespace(args)
    doc = evaluate(cfg)
    if not cfg.quiet and cluster.writer:
        print(results_markdown(doc), file=sys.stderr)
        print(f"wrote {cfg.out}", file=sys.stderr)
    return 0
