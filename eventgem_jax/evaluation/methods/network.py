"""What the EventGeM network methods share: each traverse's ECDPT + GeM descriptors, SuperEvent
keypoints and GeM (one forward) and Depth AnyEvent maps (computed once per run, through the
feature cache), the reference's whitening of the SuperEvent GeM, the re-rank, ECDPT GeM (``--gem-p``),
whitening and depth option groups, the compute of the global / eventgem / eventgem-d / global+depth /
superevent-gem / eventgem-se chains and their batch-1 path (the deploy query chain against the
run's bank).

The chains are the ones a reference bank and an exported artefact serve
(:data:`eventgem_jax.deploy.common.CHAINS`): a method module names its chain, and its models,
compute and latency path follow from it.
"""

from __future__ import annotations

import dataclasses
import sys
import time

import jax
import numpy as np

from eventgem_jax.checkpoint import sha256_tree
from eventgem_jax.deploy.artefact import QueryChain
from eventgem_jax.deploy.bank import Bank, bank_inputs
from eventgem_jax.deploy.common import CHAINS
from eventgem_jax.deploy.query import query_spec
from eventgem_jax.errors import EventGemError
from eventgem_jax.evaluation.context import EvalContext, MethodResult, cached_features, stage_inputs
from eventgem_jax.evaluation.latency_path import LatencyPath, sensor_hw
from eventgem_jax.evaluation.methods.options import Options, option
from eventgem_jax.frames.build import GLOBAL_SPEC, KEYPOINT_SPEC, depth_spec
from eventgem_jax.frames.representations import TENCODE_MODES, tencode_compat, tencode_compat_times
from eventgem_jax.frames.windows import pad_window
from eventgem_jax.models import ecdpt
from eventgem_jax.models.ecdpt import EcdptConfig
from eventgem_jax.models.gem import check_p
from eventgem_jax.pipeline.feature_cache import cache_key
from eventgem_jax.pipeline.runners import (
    RankConfig,
    Timed,
    depth_is_recurrent,
    depth_maps,
    eventgem_rank,
    global_descriptors,
    superevent_sets,
)
from eventgem_jax.rerank.matching import MATCH_FILTERS, crosscheck_distances
from eventgem_jax.rerank.whitening import Whitening, fit_whitening, small_bank_warning, whiten, whitened_similarity
from eventgem_jax.stages.superevent_global import GEM_P

# --ransac / --baseline-rerank-ransac -> RankConfig.refine_iters (least-squares refits with a
# recount): USAC_FAST's local optimisation, or none (cv2.RANSAC's mask is the best sample's).
RANSAC_MODES = ("usac-fast", "ransac")
RANSAC_REFINE_ITERS = {"usac-fast": 2, "ransac": 0}


@dataclasses.dataclass(frozen=True)
class RerankOptions(Options):
    """The keypoint re-rank of a shortlist (EventGeM's, and every ``+rerank`` row's)."""

    GROUP = "rerank"
    TITLE = "keypoint re-rank (eventgem, eventgem-d, eventgem-se, superevent-inliers; the NAME+rerank rows: --baseline-rerank-*)"

    top_k: int = option(50, "shortlist length for the re-ranks", positive=True)
    ransac_hypotheses: int = option(1000, "homography RANSAC samples per pair (the authors' OpenCV call uses 100)",
                                    positive=True)
    rerank_alpha: float = option(0.05, "keypoint re-rank weight: distance -= alpha * inliers (EventGeM's)",
                                 positive=True)
    ransac: str = option("usac-fast", "the homography RANSAC modelled: usac-fast (the best model refitted on its "
                                      "inliers and recounted, as OpenCV's USAC_FAST local optimisation; EventGeM's "
                                      "call) or ransac (plain cv2.RANSAC: the best sample's consensus set)",
                         choices=RANSAC_MODES)
    match_filter: str | None = option(None, "keypoint matches: ratio, Lowe's test 0.8 (EventGeM 0.1.0), or mutual, "
                                            "mutual nearest neighbours of the L2-normalised descriptors (EventGeM "
                                            "HEAD 0611d85); default: each method's own (eventgem-se mutual, every "
                                            "other ratio)", choices=MATCH_FILTERS)


@dataclasses.dataclass(frozen=True)
class GlobalOptions(Options):
    """The GeM exponent of the ECDPT global descriptor (global, eventgem, eventgem-d, global+depth;
    the paper's Table IV sweeps it). Not given, the converted weights' own p stands (as converted:
    the paper's and the authors' fixed p); a ``--gem RUN_DIR`` run carries its own, so the two
    are refused together (:func:`check_gem`)."""

    GROUP = "gem"
    TITLE = "ECDPT + GeM global descriptor (global, eventgem, eventgem-d, global+depth)"

    gem_p: float | None = option(None, f"a fixed GeM exponent p of the ECDPT descriptor (the paper's Table IV: 1, "
                                       f"2.5, 5, 7.5, 10); default: the converted weights' own, "
                                       f"{EcdptConfig().gem_p:g} (the paper's and the authors'); not with --gem "
                                       f"RUN_DIR, which carries its trained p", positive=True, metavar="P")

    def check(self) -> None:
        super().check()
        if self.gem_p is not None:
            check_p(self.gem_p, "--gem-p")


def check_gem(config, method: str) -> None:
    """Refuses ``--gem-p`` with ``--gem RUN_DIR`` for a method that reads both."""
    p = config.options_for(method, GlobalOptions).gem_p
    if p is not None and config.gem is not None:
        raise EventGemError(f"--method {method}: --gem-p {p:g} and --gem {config.gem}: a train-gem run carries its "
                            f"own p; give one of them")


def global_gem_p(ctx: EvalContext) -> float | None:
    """The GeM exponent of the ECDPT descriptor in this run: ``--gem-p``, else the weights' own;
    None with ``--gem RUN_DIR`` (the run's p, which its hash in the cache key stands for)."""
    if ctx.config.gem is not None:
        return None
    p = ctx.options(GlobalOptions).gem_p
    return float(p) if p is not None else float(ecdpt.SPEC.read_config(ctx.run.weights["ecdpt"]).gem_p)


@dataclasses.dataclass(frozen=True)
class WhiteningOptions(Options):
    """The PCA whitening of the SuperEvent GeM descriptors (superevent-gem, eventgem-se)."""

    GROUP = "whitening"
    TITLE = "SuperEvent GeM whitening (superevent-gem, eventgem-se)"

    no_whiten: bool = option(False, "cosine of the raw L2-normalised GeM descriptors, no PCA whitening (the "
                                    "authors' --gem-whiten flag; by default the whitening is fitted on the "
                                    "reference only and stored with the run)", flag="--no-whiten")


@dataclasses.dataclass(frozen=True)
class DepthOptions(Options):
    """The depth re-rank's input and recurrent state (eventgem-d, global+depth)."""

    GROUP = "depth"
    TITLE = "depth re-rank (eventgem-d, global+depth)"

    tencode: str = option("eventgem-0.1.0", "the Tencode EventGeM 0.1.0 feeds its depth model (G is constant) or "
                                            "the paper's equation", choices=tuple(TENCODE_MODES))
    depth_state: str = option("reference", "a recurrent depth model (RecDAv2): each query starts from the reference "
                                           "traverse's final state, as the authors' prev_states, or from zeros",
                              choices=("reference", "fresh"))


def rank_config(ctx: EvalContext, match_filter: str = "ratio") -> RankConfig:
    """The re-rank settings of the method's options and the run's seed; ``match_filter``: the
    method's own default, used unless ``--match-filter`` is given."""
    o = ctx.options(RerankOptions)
    return RankConfig(top_k=o.top_k, hypotheses=o.ransac_hypotheses, seed=ctx.config.seed, alpha=o.rerank_alpha,
                      match_filter=o.match_filter or match_filter, refine_iters=RANSAC_REFINE_ITERS[o.ransac])


# --------------------------------------------------------------------------- per-traverse features


def global_features(ctx: EvalContext, side: str):
    """ECDPT + GeM descriptors of one side: (n, 384), :class:`Timed`."""
    td = getattr(ctx, side)
    w = ctx.run.weights["ecdpt"]
    gem = ctx.config.gem
    p = global_gem_p(ctx)  # in the key whether given or the weights' own: --gem-p 5 shares the default's entry
    given = ctx.options(GlobalOptions).gem_p
    inputs = stage_inputs(ctx, side, ("ecdpt",), GLOBAL_SPEC, hot_pixels=True,
                          gem_run_sha256=None if gem is None else sha256_tree(gem), gem_p=p)
    (desc, starts), timer = cached_features(ctx, side, "global", inputs, lambda timer, cache, progress: global_descriptors(
        td.traverse.open_events, w, window_kw=td.window_kw(hot_pixels=True), timer=timer,
        batch_size=ctx.config.batch_size, gem_dir=gem, gem_p=given, mesh=ctx.run.mesh, cache=cache,
        progress=progress))
    td.n, td.t_start_us = len(desc), starts
    return desc, timer


def superevent_features(ctx: EvalContext, side: str, *, spec=KEYPOINT_SPEC, k: int | None = None):
    """One SuperEvent forward per window of one side and both its outputs
    (:func:`~eventgem_jax.pipeline.runners.superevent_sets`: ``keypoints``, ``gem``), :class:`Timed`.
    The ``keypoints`` stage of the feature cache: eventgem's keypoints and superevent-gem's GeM
    come from the same forward, computed once per run. ``spec`` / ``k``: the MCTS and keypoints
    per window (default EventGeM's offline ones)."""
    td = getattr(ctx, side)
    w = ctx.run.weights["superevent"]
    src = td.traverse.open_events()
    extra = {} if k is None else {"top_k": int(k)}
    inputs = stage_inputs(ctx, side, ("superevent",), spec, hot_pixels=False,
                          source_hw=[src.height, src.width], **extra)
    out, timer = cached_features(ctx, side, "keypoints", inputs, lambda timer, cache, progress: superevent_sets(
        td.traverse.open_events, w, height=src.height, width=src.width,
        window_kw=td.window_kw(hot_pixels=False), timer=timer, mesh=ctx.run.mesh, cache=cache,
        progress=progress, spec=spec, k=k))
    td.n, td.t_start_us = len(out["gem"]), out["t_start_us"]
    return out, timer


def keypoint_features(ctx: EvalContext, side: str, *, spec=KEYPOINT_SPEC, k: int | None = None):
    """SuperEvent keypoint sets of one side: :class:`~eventgem_jax.rerank.pairs.KeypointSet`, :class:`Timed`
    (:func:`superevent_features`' keypoints, same ``spec`` / ``k``)."""
    out, timer = superevent_features(ctx, side, spec=spec, k=k)
    return out["keypoints"], timer


def superevent_whitening(ctx: EvalContext) -> Whitening | None:
    """The whitening of the reference's SuperEvent GeM descriptors (fitted on the reference only,
    never on queries; None with ``--no-whiten``), fitted once per run; warns on stderr (unless
    ``--quiet``) when the reference has <= 128 windows."""
    if ctx.options(WhiteningOptions).no_whiten:
        return None
    ref, _ = superevent_features(ctx, "reference")
    key = ("whitening", id(ref["gem"]))  # the run's feature memo keeps that array alive: its id names it
    if key not in ctx.run.results:
        ctx.run.results[key] = fit_whitening(ref["gem"], warn=False)
        msg = small_bank_warning(*ref["gem"].shape)
        if msg is not None and not ctx.config.quiet:
            print(f"eventgem: warning: --method {ctx.method}: {msg}", file=sys.stderr)
    return ctx.run.results[key]


def whitening_info(w: Whitening | None, n_ref: int) -> dict:
    """results.json's record of a whitening (its arrays are saved as ``arrays_METHOD.npz``)."""
    if w is None:
        return {"whitening": "off (--no-whiten): cosine of the L2-normalised GeM descriptors"}
    return {"whitening": {"fitted_on": "the reference traverse only", "windows": n_ref, "components": w.dim,
                          "warning": small_bank_warning(n_ref, w.mean.shape[1]),
                          "arrays": "arrays_METHOD.npz: whiten_mean, whiten_components, whiten_scale"}}


def depth_features(ctx: EvalContext, side: str):
    """Depth AnyEvent depth maps of one side: (n, H, W) metres, :class:`Timed`.

    A recurrent model (RecDAv2) runs each traverse as one stream. With ``--depth-state
    reference`` (the default, the authors' ``prev_states``, set once) a query starts from the
    reference traverse's final state, so its cache entry is keyed by the reference's too;
    ``fresh`` starts every traverse from zeros."""
    maps, timer = _depth_stream(ctx, side)
    return maps[0], timer


def _depth_stream(ctx: EvalContext, side: str):
    """((depth maps, final state leaves or None), Timed) of one side."""
    td = getattr(ctx, side)
    w = ctx.run.weights["depthanyevent"]
    opts = ctx.options(DepthOptions)
    compat = tencode_compat(opts.tencode)
    initial, extra = None, {}
    if side == "query" and opts.depth_state == "reference" and depth_is_recurrent(w):
        (_, initial), _ = _depth_stream(ctx, "reference")
        extra = {"initial_state": "the reference's final state",
                 "reference_depth": cache_key({"stage": "depth", **_depth_inputs(ctx, "reference", compat, {})})}
    inputs = _depth_inputs(ctx, side, compat, extra)

    def compute(timer, cache, progress):
        final = []
        maps = depth_maps(td.traverse.open_events, w, window_kw=td.window_kw(hot_pixels=False), timer=timer,
                          compat=compat, mesh=ctx.run.mesh, cache=cache, progress=progress, initial_state=initial,
                          state_out=final)
        return maps, final[0]

    return cached_features(ctx, side, "depth", inputs, compute)


def _depth_inputs(ctx, side, compat, extra) -> dict:
    return stage_inputs(ctx, side, ("depthanyevent",), depth_spec(compat), hot_pixels=False, **extra)


def check_same_count(name, a, b, what):
    if len(a) != len(b):
        raise EventGemError(f"--method {name}: {len(a)} {what} windows but {len(b)} global windows; "
                            f"the representations disagree on the window count")


def bf_distance_matrix(kp_ref, kp_qry, *, timer: Timed | None = None, empty: float = 1.0) -> np.ndarray:
    """(R, Q) SuperEvent-alone distances: :func:`~eventgem_jax.rerank.matching.crosscheck_distances`
    of every query against every reference (the references on the device once); each query's
    seconds go to ``timer``'s ``matching`` stage."""
    t0 = time.perf_counter()
    dr, vr = jax.device_put(kp_ref.descriptors), jax.device_put(kp_ref.valid)
    jax.block_until_ready((dr, vr))
    n_q = len(kp_qry.valid)
    if timer is not None:
        timer.add("matching", time.perf_counter() - t0, (0, n_q))
    out = np.empty((len(kp_ref.valid), n_q), np.float32)
    for j in range(n_q):
        t0 = time.perf_counter()
        out[:, j] = np.asarray(crosscheck_distances(kp_qry.descriptors[j], kp_qry.valid[j], dr, vr, empty=empty)[0])
        if timer is not None:
            timer.add("matching", time.perf_counter() - t0, (j, j + 1))
    return out


class QueryTimer:
    """The query side's stage seconds of a method (what Hz and the stage statistics measure),
    and the feature-cache reports of the stages it used."""

    def __init__(self, ctx: EvalContext):
        self.ctx, self.timer, self.used = ctx, Timed(), []

    def add(self, timer: Timed, stage: str) -> None:
        self.timer.merge(timer)
        self.used.append(stage)

    def result(self, sim, **kw) -> MethodResult:
        report = self.ctx.run.feature_report
        feats = {k: report[k] for s in dict.fromkeys(self.used) for k in (f"reference/{s}", f"query/{s}")}
        return MethodResult(sim, self.timer.totals(), per_window=dict(self.timer.per_window), features=feats, **kw)


# --------------------------------------------------------------------------- the chains


def chain_compute(name: str):
    """The compute of the network method ``name`` (one of :data:`~eventgem_jax.deploy.common.CHAINS`):
    cosine of the GeM descriptors, then the keypoint re-rank and / or the depth re-rank of the
    top-k that its chain holds."""
    chain = CHAINS[name]

    def compute(ctx: EvalContext) -> MethodResult:
        q = QueryTimer(ctx)
        cfg = rank_config(ctx, chain.match_filter)
        if chain.whitened:
            sim, whitening, descriptors = _superevent_similarity(ctx, q)
        else:
            ref, _ = global_features(ctx, "reference")
            qry, qt = global_features(ctx, "query")
            q.add(qt, "global")
            sim = (ref @ qry.T).astype(np.float32)
            descriptors = {"kind": "ecdpt-gem", "reference": ref, "query": qry}
        kp = dict(kp_ref=None, kp_qry=None)
        if chain.keypoints:
            kr, _ = keypoint_features(ctx, "reference")
            kq, qt = keypoint_features(ctx, "query")
            if not chain.whitened:  # superevent-gem's forward gave these keypoints (charged once)
                check_same_count(name, kr.valid, ref, "keypoint")
                check_same_count(name, kq.valid, qry, "keypoint")
                q.add(qt, "keypoints")
            kp = dict(kp_ref=kr, kp_qry=kq)
        dp = dict(depth_ref=None, depth_qry=None)
        if chain.depth:
            dr, _ = depth_features(ctx, "reference")
            dq, qt = depth_features(ctx, "query")
            check_same_count(name, dr, ref, "depth")
            check_same_count(name, dq, qry, "depth")
            q.add(qt, "depth")
            dp = dict(depth_ref=dr, depth_qry=dq)
        out = eventgem_rank(sim, **kp, **dp, config=cfg, timer=q.timer, cluster=ctx.run.cluster)
        final = out.get("depth", out.get("keypoints", out["global"]))
        extra = {k: v for k, v in (("before_rerank", out["global"]),
                                   ("after_keypoint_rerank", out.get("keypoints"))) if v is not None and v is not final}
        info = {"top_k": cfg.top_k, "alpha": cfg.alpha, "ransac_hypotheses": cfg.hypotheses,
                "similarity": "cosine of GeM descriptors; shortlist entries 1 - fused distance",
                "stages_are": "query side only (the reference bank is built once, offline)"}
        if chain.keypoints:
            info["match_filter"] = cfg.match_filter
        if not chain.whitened:
            p = global_gem_p(ctx)
            info["gem_p"] = p if p is not None else f"the --gem run's ({ctx.config.gem})"
        extra_res = {}
        if chain.whitened:
            info.update(_SE_INFO, **whitening_info(whitening, sim.shape[0]))
            if not chain.keypoints:
                info = {k: v for k, v in info.items() if k not in ("top_k", "alpha", "ransac_hypotheses")}
            extra_res = dict(arrays={} if whitening is None else whitening.arrays())
        examples = {}
        if chain.depth:
            rec = depth_is_recurrent(ctx.run.weights["depthanyevent"])
            opts = ctx.options(DepthOptions)
            info["depth_initial_state"] = ("feed-forward model: none" if not rec else
                                           "the reference's final state" if opts.depth_state == "reference"
                                           else "zeros")
            info["tencode"] = opts.tencode
            examples = {"depth": dp}
        elif chain.keypoints:
            examples = {"keypoints": dict(sim=sim, **kp, config=cfg)}
        return q.result(final, matrices=extra, info=info, examples=examples, descriptors=descriptors, **extra_res)

    return compute


_SE_INFO = {"similarity": f"cosine of SuperEvent GeM (p {GEM_P:g}, clamp 1e-6, over the FPN map) descriptors, "
                          f"PCA-whitened (fitted on the reference) and L2-normalised; shortlist entries 1 - fused "
                          f"distance",
            "stages_are": "query side only; 'keypoints' is the one SuperEvent forward (GeM and keypoints), "
                          "'global' the queries' whitening and the cosine"}


def _superevent_similarity(ctx: EvalContext, q: QueryTimer):
    """(similarity (R, Q) of the whitened SuperEvent GeM descriptors, the whitening or None, the
    descriptors as ``--save-descriptors`` saves them: the raw GeM, whitened when the run whitens);
    the query side's SuperEvent forward and its whitening + cosine charged to ``q``."""
    ref, _ = superevent_features(ctx, "reference")
    qry, qt = superevent_features(ctx, "query")
    q.add(qt, "keypoints")
    w = superevent_whitening(ctx)  # fitted on the reference: offline, no query-side cost
    t0 = time.perf_counter()
    sim = whitened_similarity(ref["gem"], qry["gem"], w)
    q.timer.add("global", time.perf_counter() - t0, (0, sim.shape[1]))
    r, s = (ref["gem"], qry["gem"]) if w is None else (whiten(ref["gem"], w), whiten(qry["gem"], w))
    kind = "superevent-gem" + ("-whitened" if w is not None else "")
    return sim, w, {"kind": kind, "reference": np.asarray(r, np.float32), "query": np.asarray(s, np.float32)}


def chain_latency(name: str):
    """The batch-1 path of the network method ``name``: the deploy query chain
    (:func:`eventgem_jax.deploy.query.query_spec`) against the reference bank this run computed."""
    chain = CHAINS[name]

    def make(ctx: EvalContext, res: MethodResult) -> LatencyPath:
        if chain.whitened:  # the bank as build-bank stores it: the raw GeM and the run's whitening
            ref = superevent_features(ctx, "reference")[0]["gem"]
            w = superevent_whitening(ctx) or Whitening.identity(ref.shape[1])
            arrays = {"descriptors": np.asarray(ref, np.float32), **w.arrays()}
        else:
            ref, _ = global_features(ctx, "reference")
            arrays = {"descriptors": np.asarray(ref, np.float32)}
        if chain.keypoints:
            kr, _ = keypoint_features(ctx, "reference")
            arrays.update(keypoints=np.asarray(kr.keypoints), kp_descriptors=np.asarray(kr.descriptors),
                          kp_valid=np.asarray(kr.valid))
        if chain.depth:
            arrays["depth"], _ = depth_features(ctx, "reference")
        n_ref = len(ref)
        bank = {k: jax.device_put(v) for k, v in bank_inputs(Bank({"method": name}, arrays), n_ref).items()}
        compat = tencode_compat(ctx.options(DepthOptions).tencode)
        rank = rank_config(ctx, chain.match_filter)
        rank = dataclasses.replace(rank, top_k=min(rank.top_k, n_ref))
        spec = query_spec({m: ctx.run.weights[m] for m in chain.models}, method=name, sensor_hw=sensor_hw(ctx),
                          top_k=rank.top_k, compat=compat, rank=rank,
                          gem_p=None if chain.whitened else ctx.options(GlobalOptions).gem_p)
        state_sig = {k: (tuple(s), "float32")
                     for k, s in zip(spec.state_inputs, (s for s in spec.state_shapes for _ in "hc"))}
        qc = QueryChain([(s.name, jax.jit(s.fn), s.inputs) for s in spec.stages], method=name,
                        output_names=spec.output_names, state_signature=state_sig, what="latency",
                        depth_compat=spec.depth_compat)
        state = [qc.initial_state()]

        def prepare(w, cap):
            ev = pad_window(w, cap)
            win = {"x": ev.x, "y": ev.y, "t": ev.t, "p": ev.p, "valid": ev.valid,
                   "t_len": np.int32(w.t_end_us - w.t_start_us)}
            if qc.needs_t_norm:  # Tencode compat: float32 epoch ns, formed on the host as the localiser does
                win["t_norm"] = np.zeros(cap, np.float32)
                win["t_norm"][:len(w.events)] = tencode_compat_times(w.events.t)
            return win

        def rank_one(win):
            out = qc(**win, **state[0], **bank)
            state[0] = {k: out[k] for k in state[0]}
            return int(out["indices"][0])

        return LatencyPath(prepare=prepare, rank=rank_one, reset=lambda: state.__setitem__(0, qc.initial_state()),
                           hot_pixels=not chain.whitened)  # SuperEvent alone reads the events as offline

    return make


def chain_options(name: str) -> tuple:
    """The option groups the chain ``name`` reads."""
    chain = CHAINS[name]
    return (((WhiteningOptions,) if chain.whitened else (GlobalOptions,))
            + ((RerankOptions,) if chain.keypoints or chain.depth else ()) + ((DepthOptions,) if chain.depth else ()))
