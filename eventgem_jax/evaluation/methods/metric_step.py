"""Event-LAB's metric step (``EventBaselineLab.run_metrics``), as the paper scores its baseline
rows: the ground truth resized nearest-neighbour to the scored matrix's shape when it differs
(skimage ``resize(order=0)``), then dilated by ``ground_truth_tolerance`` rows
(``create_GTtol``). EventGeM sets that tolerance to its 70 m / 3 m, which Event-LAB reads as rows.

:class:`MetricStepOptions` (``--metric-gt``, ``--metric-gt-rows``) holds it for EventVLAD, LENS and
E2VID+AP-GeM; Sparse-Event-VPR has its own flags (``--sparse-gt``, ``--sparse-gt-rows``) with the
same rule (:func:`default_rows`).
"""

from __future__ import annotations

import dataclasses

import numpy as np

from eventgem_jax.evaluation.baselines import eventlab_metric_gt
from eventgem_jax.evaluation.context import EvalContext
from eventgem_jax.evaluation.methods.options import Options, option


@dataclasses.dataclass(frozen=True)
class MetricStepOptions(Options):
    """How the Event-LAB baselines (eventvlad, lens, e2vid-apgem) are scored."""

    GROUP, PREFIX = "metric_step", "metric-"
    TITLE = "Event-LAB's metric step (eventvlad, lens, e2vid-apgem)"

    gt: str = option("auto", "eventlab: score on Event-LAB's metric-step ground truth (resized nearest-neighbour "
                             "to the scored matrix, dilated by --metric-gt-rows rows), as the paper's baseline rows; "
                             "run: on the run's (LENS: its own run_model.py rule, --lens-tolerance); auto: eventlab "
                             "on event traverses, run on a frames dataset (which Event-LAB never scores)",
                     choices=("auto", "eventlab", "run"))
    gt_rows: int | None = option(None, "--metric-gt eventlab: dilation rows (default: the tolerance number, 70 "
                                       "outdoor / 3 indoor, as EventGeM sets Event-LAB's ground_truth_tolerance; 0 "
                                       "with a ground-truth file)", minimum=0)


def default_rows(ctx: EvalContext, rows: int | None) -> int:
    """``rows``, or the tolerance number in metres read as rows (EventGeM passes its 70 / 3 as
    Event-LAB's ``ground_truth_tolerance``); 0 where the ground truth comes from a file (a frames
    dataset or ``--gt``), which is already at its final tolerance."""
    if rows is not None:
        return int(rows)
    cfg = ctx.config
    if ctx.reference.traverse.frames is not None or cfg.gt is not None:
        return 0
    return int(cfg.tolerance_m if cfg.tolerance_m is not None else ctx.reference.traverse.default_tolerance_m)


def eventlab_scoring(shape, rows: int, *, full_shape=None):
    """A ``gt_fn`` for :attr:`MethodResult.recall_on`: the metric-step ground truth of a
    ``shape`` matrix (placed at the top left of a ``full_shape`` one when given, False
    elsewhere), with its description."""
    shape = tuple(int(s) for s in shape)

    def gt_fn(gt):
        g = eventlab_metric_gt(gt, shape, rows)
        if full_shape is not None:
            out = np.zeros(tuple(full_shape), bool)
            out[:shape[0], :shape[1]] = g
            g = out
        return g, {"rule": "eventlab", "dilation_rows": rows, "scored_shape": list(shape),
                   "num_matches": int(g.sum())}

    return gt_fn


def uses_eventlab(ctx: EvalContext) -> bool:
    """Whether the method scores by Event-LAB's metric step (``--metric-gt``; ``auto``: on event
    traverses)."""
    gt = ctx.options(MetricStepOptions).gt
    if gt == "auto":
        return ctx.reference.traverse.events_path is not None and ctx.query.traverse.events_path is not None
    return gt == "eventlab"


def recall_on(ctx: EvalContext, sim: np.ndarray):
    """The ``recall_on`` of a method scoring its own (R, Q) ``sim`` by :class:`MetricStepOptions`:
    None (the run's ground truth) unless :func:`uses_eventlab`."""
    if not uses_eventlab(ctx):
        return None
    return None, eventlab_scoring(np.shape(sim), default_rows(ctx, ctx.options(MetricStepOptions).gt_rows))
