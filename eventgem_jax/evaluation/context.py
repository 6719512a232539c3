"""What a method sees during ``eventgem evaluate``: the options, the two traverses, and the
run's shared state (weights, device mesh, feature cache).

:class:`EvalConfig` holds every option of an evaluation (the command line builds one;
library users may too). :class:`RunContext` is the state one run shares between its methods:
the weights folders, the device mesh, the feature cache's root, and the features computed so
far, so that global descriptors computed for ``global`` serve ``eventgem`` too, and the reference's
serve every query. :func:`cached_features` computes one traverse's features for one stage at
most once per run (the memo is keyed by what the features depend on, not by the side they are
on) and keeps them in the on-disk feature cache (:mod:`eventgem_jax.pipeline.feature_cache`).
"""

from __future__ import annotations

import dataclasses
import pathlib
import time
from typing import Iterator

import numpy as np

from eventgem_jax import distributed
from eventgem_jax.checkpoint import weights_fingerprint
from eventgem_jax.errors import EventGemError
from eventgem_jax.frames.build import RepresentationSpec, iter_frames
from eventgem_jax.pipeline.feature_cache import StageCache, cache_key
from eventgem_jax.pipeline.runners import Timed
from eventgem_jax.provenance import array_sha256, file_identity


@dataclasses.dataclass(frozen=True, kw_only=True)
class EvalConfig:
    """Every option of an evaluation (``eventgem evaluate --help`` documents each)."""

    dataset: str
    reference: str
    query: tuple[str, ...]
    method: tuple[str, ...]
    out: str
    data_root: str | None = None
    reference_pose: str | None = None
    query_pose: tuple[str, ...] = ()
    window_ms: float = 50.0
    max_windows: int | None = None
    gt: str | None = None
    gt_rule: str = "eventgem-0.1.0"
    tolerance_m: float | None = None
    align: str = "pose-start"
    nsavp_distance: str = "event-lab"
    hot_pixels: str = "dataset"
    weights: str | None = None
    gem: str | None = None
    seed: int = 0
    batch_size: int = 64
    latency_windows: int = 10
    save_top: int = 10
    save_wrong_only: bool = False
    save_descriptors: bool = False
    summary_metric: str = "recall@1"
    devices: str = "all"
    cache: str | None = None
    no_cache: bool = False
    overwrite: bool = False
    quiet: bool = False
    # The methods' option groups: {group: Options instance} (a group not given keeps its
    # defaults), and per method {method: {group: Options}} overriding them for that method.
    # :func:`eventgem_jax.evaluation.methods.make_config` builds them from flat keywords.
    options: dict = dataclasses.field(default_factory=dict)
    method_options: dict = dataclasses.field(default_factory=dict)

    @classmethod
    def general_fields(cls, kw: dict) -> dict:
        """The entries of ``kw`` that are fields of this class (the options live elsewhere)."""
        names = {f.name for f in dataclasses.fields(cls)}
        return {k: v for k, v in kw.items() if k in names}

    def record(self) -> dict:
        """The config as results.json records it (the option groups as their settings)."""
        out = {k: (list(v) if isinstance(v, tuple) else v) for k, v in vars(self).items()
               if k not in ("options", "method_options")}
        out["options"] = {g: o.settings() for g, o in self.options.items()}
        out["method_options"] = {m: {g: o.settings() for g, o in d.items()} for m, d in self.method_options.items()}
        return out

    def options_for(self, method: str, cls):
        """Method ``method``'s settings of option group ``cls``: its per-method override, else the
        run's, else the defaults (what :meth:`EvalContext.options` returns inside the method)."""
        own = self.method_options.get(method, {})
        return own.get(cls.GROUP) or self.options.get(cls.GROUP) or cls()

    def __post_init__(self):
        for name in ("query", "method", "query_pose"):
            v = getattr(self, name)
            object.__setattr__(self, name, (v,) if isinstance(v, str) else tuple(v or ()))


@dataclasses.dataclass
class RunContext:
    """State shared by the methods of one evaluation run."""

    weights: dict = dataclasses.field(default_factory=dict)  # model -> converted weights folder
    mesh: object = None  # the device mesh of the network stages (None: no network stage)
    cache_root: pathlib.Path | None = None  # the feature cache (None: --no-cache)
    features: dict = dataclasses.field(default_factory=dict)  # (stage, inputs key) -> (features, Timed, report)
    results: dict = dataclasses.field(default_factory=dict)  # (method, traverses) -> (MethodResult, window counts)
    feature_report: dict = dataclasses.field(default_factory=dict)  # "side/stage" -> cache report
    fingerprints: dict = dataclasses.field(default_factory=dict)  # model -> weights fingerprint
    cluster: distributed.Cluster = dataclasses.field(default_factory=distributed.Cluster)  # the run's processes

    def fingerprint(self, models) -> dict:
        for m in models:
            if m not in self.fingerprints:
                self.fingerprints.update(weights_fingerprint({m: self.weights[m]}))
        return {m: self.fingerprints[m] for m in models}


@dataclasses.dataclass
class TraverseData:
    """One side of the evaluation as a method sees it.

    ``count_batches()`` yields (n, H, W) float32 event-count frames (both polarities summed) in
    window order, re-reading the events each call (frames datasets: slices of
    :meth:`~eventgem_jax.evaluation.datasets.Traverse.count_frames`); it adds the time it spends
    to ``stage_seconds["representations"]``.
    """

    traverse: object
    window_us: int
    max_windows: int | None
    hot_pixels: np.ndarray | None
    batch_size: int = 64
    n: int | None = None
    t_start_us: np.ndarray | None = None
    stage_seconds: dict = dataclasses.field(default_factory=dict)

    def count_batches(self) -> Iterator[np.ndarray]:
        t0 = time.perf_counter()
        if self.traverse.events_path is None:
            frames = self.traverse.count_frames()
            stop = len(frames) if self.max_windows is None else min(len(frames), self.max_windows)
            self.n = stop
            for i in range(0, stop, self.batch_size):
                self._add(time.perf_counter() - t0)
                yield frames[i:min(i + self.batch_size, stop)]
                t0 = time.perf_counter()
            return
        spec = RepresentationSpec(kind="histogram")
        n, starts = 0, []
        for b in iter_frames(self.traverse.open_events(), spec, window_us=self.window_us,
                             offset_us=self.traverse.offset_us, max_windows=self.max_windows,
                             hot_pixels=self.hot_pixels, batch_size=self.batch_size):
            counts = b.frames.sum(axis=-1)
            n += len(counts)
            starts.append(b.t_start_us)
            self._add(time.perf_counter() - t0)
            yield counts
            t0 = time.perf_counter()
        self.n = n
        self.t_start_us = np.concatenate(starts) if starts else np.zeros(0, np.int64)
        self._add(time.perf_counter() - t0)

    def window_kw(self, *, hot_pixels: bool) -> dict:
        """:func:`~eventgem_jax.frames.build.iter_frames` windowing options of this side. Hot
        pixels are removed on the histogram path only, as Event-LAB / EventGeM do."""
        return dict(window_us=self.window_us, offset_us=self.traverse.offset_us, max_windows=self.max_windows,
                    hot_pixels=self.hot_pixels if hot_pixels else None)

    def _add(self, dt):
        self.stage_seconds["representations"] = self.stage_seconds.get("representations", 0.0) + dt


@dataclasses.dataclass
class EvalContext:
    """What a method receives: both traverses, the options and the run's shared state."""

    reference: TraverseData
    query: TraverseData
    config: EvalConfig
    run: RunContext
    method: str = ""

    def options(self, cls):
        """The method's settings of option group ``cls`` (an
        :class:`~eventgem_jax.evaluation.methods.options.Options` subclass): its per-method
        override, else the run's, else the defaults."""
        return self.config.options_for(self.method, cls)


_TIMING_NOTE = {
    "hit": "seconds measured when the features were computed (stored in the cache), not the cache read",
    "computed": "seconds measured in this run",
    "disabled": "seconds measured in this run (--no-cache)",
}


def stage_inputs(ctx: EvalContext, side: str, models, spec, *, hot_pixels: bool, **extra) -> dict:
    """What a stage's features depend on: the feature cache key's inputs."""
    td = getattr(ctx, side)
    t = td.traverse
    return {"weights": ctx.run.fingerprint(models), "representation": spec.describe(), "window_us": td.window_us,
            "offset_us": t.offset_us, "max_windows": td.max_windows,
            "hot_pixels_sha256": array_sha256(td.hot_pixels) if hot_pixels else None,
            "events": file_identity(t.events_path), "time_unit": t.time_unit,
            "sensor_hw": None if t.sensor_hw is None else list(t.sensor_hw), **extra}


def cached_features(ctx: EvalContext, side: str, stage: str, inputs: dict, fn):
    """Features of one traverse and stage, computed once per run and shared by the methods and
    the queries that need them (the memo's key is the stage and ``inputs``, so a reference's
    features serve every query, and a traverse evaluated against itself is computed once),
    and kept in the on-disk feature cache under a key of ``inputs``. ``fn(timer, cache,
    progress)`` computes them. Returns (features, :class:`Timed`); the cache report lands in
    ``ctx.run.feature_report["SIDE/STAGE"]``."""
    memo = ctx.run.features
    key = (stage, cache_key({"stage": stage, **inputs}))
    if key not in memo:
        timer = Timed()
        sc = None if ctx.run.cache_root is None else StageCache(ctx.run.cache_root, stage, inputs)
        td = getattr(ctx, side)
        progress = None if ctx.config.quiet else f"{side} {td.traverse.name}: {stage}"
        feats = fn(timer, sc, progress)
        rep = {"cache": "disabled"} if sc is None else sc.report()
        status = rep["cache"]
        rep["timing"] = _TIMING_NOTE.get(status) or (
            f"windows before {status.split()[-1]}: seconds measured when they were computed (stored in the "
            f"cache); the rest: measured in this run")
        memo[key] = (feats, timer, rep)
    feats, timer, rep = memo[key]
    ctx.run.feature_report[f"{side}/{stage}"] = rep
    return feats, timer


@dataclasses.dataclass
class MethodResult:
    """A method's output.

    similarity: (R, Q) float32 refs x queries, higher = more similar.
    stages: seconds per stage (e.g. {"representations": ..., "features": ..., "matching": ...}).
    query_stages: the stages whose time scales with the queries (used for Hz); default all.
    matrices: extra (R, Q) matrices to save, e.g. {"before_rerank": ...}.
    info: JSON-serialisable details recorded in results.json.
    examples: what the example figures need, not saved (``keypoints`` / ``depth``, see
      :func:`eventgem_jax.evaluation.plots.write_example_figures`); empty: no example figures.
    per_window: optional ``{stage: per-query-window seconds}`` samples for the stage
      statistics (:class:`~eventgem_jax.pipeline.runners.Timed`); stages without them report totals only.
    features: where each traverse's features came from (the feature cache's report).
    recall_on: optional ``(similarity or None, gt_fn)``: the method's own evaluation protocol;
      Recall@K is computed on ``similarity`` (None: the method's ``similarity``) against
      ``gt_fn(gt)``, which returns the derived ground truth or (it, a description recorded in
      results.json). LENS: its sequence-matched matrix against the sliced, dilated ground truth;
      sparse-event-vpr: its own matrix against Event-LAB's metrics-step ground truth.
    arrays: named arrays of any shape the method's result depends on (superevent-gem / eventgem-se:
      the whitening fitted on the reference), saved as ``QUERY/arrays_METHOD.npz``.
    metric_shape: the shape of the matrix the method scores inside its (R, Q) similarity, at its
      top left (sparse-event-vpr: its (R-L+1, Q-L+1) sequence matrix), to which a ``+rerank`` row
      resizes the ground truth; None: (R, Q).
    latency: what the method's batch-1 latency path (:class:`eventgem_jax.evaluation.latency_path.LatencyPath`)
      needs that the feature cache does not hold (e.g. the reference descriptors, a trained LENS
      model); not saved.
    descriptors: optional global descriptors of both sides, for ``--save-descriptors``:
      ``{"kind": a name shared by the methods computing the same ones (e.g. "ecdpt-gem"),
      "reference": (R, D), "query": (Q, D), optionally "reference_valid" / "query_valid" (n,)
      bool}`` (:mod:`eventgem_jax.evaluation.predictions` normalises and saves them); empty:
      the method has no global descriptor.
    """

    similarity: np.ndarray
    stages: dict
    query_stages: tuple | None = None
    matrices: dict = dataclasses.field(default_factory=dict)
    info: dict = dataclasses.field(default_factory=dict)
    examples: dict = dataclasses.field(default_factory=dict)
    per_window: dict = dataclasses.field(default_factory=dict)
    features: dict = dataclasses.field(default_factory=dict)
    excluded_queries: tuple = ()
    recall_on: tuple | None = None
    metric_shape: tuple | None = None
    latency: dict = dataclasses.field(default_factory=dict)
    descriptors: dict = dataclasses.field(default_factory=dict)
    arrays: dict = dataclasses.field(default_factory=dict)


def needs_events(ctx, name):
    """Refuses frames datasets for a method that builds its representations from events."""
    if ctx.reference.traverse.events_path is None or ctx.query.traverse.events_path is None:
        raise EventGemError(f"--method {name} needs event traverses: a frames dataset holds images, not the "
                            f"events its representations are built from (on image folders use --method apgem, "
                            f"sad or sparse-event-vpr)")
