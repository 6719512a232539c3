"""Hz as the paper measures it: one query window at a time, end to end, compiled once.

The authors time their stream mode (EventGeM 0.1.0 ``inference.py`` 286-490): a window's
events are read once and shared by the stages, and the clock runs from the events in memory
to the final ranking (the file read excluded). :func:`measure_latency` does the same per
method on a sample of query windows (``--latency-windows`` per query, evenly spaced over the
query, every query of the run): the sampled windows are read into memory first, padded to one
capacity (the largest sample's bucket) so each path compiles once, one untimed warm-up
window, then each window timed from its events to the ranking's top index.

The batch-1 paths (:data:`LATENCY`, one per method that has one):

* ``global``, ``eventgem``, ``eventgem-d``: the deploy query chain
  (:func:`eventgem_jax.deploy.query.query_spec`: representations -> ECDPT + GeM [-> SuperEvent
  keypoints [-> Depth AnyEvent]] -> rank and re-ranks) against the reference bank this run
  computed, with the run's top-k, RANSAC hypotheses, re-rank alpha and Tencode setting; the recurrent depth
  state is carried from window to window, starting from zeros.
* ``sad``, ``sparse-event-vpr``: the window's count frame (the same histogram, jit-compiled),
  its features, the distances to every reference and the best one, on the host as the offline
  method computes them (sparse-event-vpr: the single-frame match; its sequence matching over the
  last windows, O(R L) additions, is not timed).
* ``superevent``, ``superevent-inliers``: the window's MCTS -> SuperEvent keypoints (the offline
  stage's extractor, batch 1), then cross-checked brute-force distances to every reference's
  keypoints (``superevent``) or the homography re-rank of every reference (``-inliers``).
* ``sad+rerank``, ``sparse-event-vpr+rerank``: the base's path to its similarity column, the
  window's keypoints, the keypoint re-rank of its top-k, the best.

Each path's best reference is compared with the evaluated similarity's on the same windows
(``top1_as_offline``). A method without a path reports ``hz`` None and why.
"""

from __future__ import annotations

import dataclasses
import time

import jax
import numpy as np

from eventgem_jax.deploy.artefact import QueryChain
from eventgem_jax.deploy.bank import Bank, bank_inputs
from eventgem_jax.deploy.query import query_spec
from eventgem_jax.evaluation import baselines as B
from eventgem_jax.evaluation import methods as M
from eventgem_jax.evaluation.pipeline import weights_dirs
from eventgem_jax.frames import representations as R
from eventgem_jax.frames.build import KEYPOINT_SPEC
from eventgem_jax.frames.representations import tencode_compat_times
from eventgem_jax.frames.windows import bucket_capacity, pad_window, parse_size, time_windows
from eventgem_jax.models import superevent
from eventgem_jax.rerank import fusion as RR
from eventgem_jax.rerank.fusion import KeypointSet
from eventgem_jax.rerank.matching import crosscheck_distances
from eventgem_jax.stages.keypoints import KeypointExtractor

LATENCY = {}  # method name -> make(ctx, res, cfg) -> (prepare(window) -> inputs, run(inputs) -> top-1)


def sample_indices(n: int, k: int) -> np.ndarray:
    """``min(k, n)`` window indices evenly spaced over ``[0, n)`` (first and last included)."""
    if n <= 0 or k <= 0:
        return np.zeros(0, np.int64)
    return np.unique(np.round(np.linspace(0, n - 1, min(k, n))).astype(np.int64))


def read_windows(td, indices) -> list:
    """The windows ``indices`` of a traverse, read into memory (the evaluation's windowing,
    hot pixels removed as on its histogram path); for a frames traverse, the frames."""
    if td.traverse.frames is not None:
        return [td.traverse.frames[i] for i in indices]
    kw = td.window_kw(hot_pixels=True)
    want, last, out = set(int(i) for i in indices), int(max(indices)), {}
    for w in time_windows(td.traverse.open_events().chunks(), window_us=kw["window_us"], offset_us=kw["offset_us"],
                          max_windows=last + 1, hot_pixels=kw["hot_pixels"]):
        if w.index in want:
            out[w.index] = w
    return [out[i] for i in indices if i in out]


def _counts_fn(height: int, width: int):
    """One window's (H, W) event counts, both polarities summed, as the baselines' frames."""

    @jax.jit
    def counts(x, y, p, valid):
        return R.histogram(x[None], y[None], p[None], valid[None], height=height, width=width)[0].sum(-1)

    return counts


def _baseline(name):
    def make(ctx, res, cfg):
        frames = ctx.query.traverse.frames is not None
        if name == "sad":
            size = parse_size(cfg.sad_size, what="--sad-size")
            ref = np.concatenate([B.sad_features(b, size=size) for b in ctx.reference.count_batches()])

            def score(counts):
                return B.pairwise_neg_l1(ref, B.sad_features(counts[None], size=size), mean=True)[:, 0]
        else:
            pix, clip = np.asarray(res.info["pixels_yx"]), res.info["clip"]
            ref = np.concatenate([np.minimum(b, clip)[:, pix[:, 0], pix[:, 1]] for b in ctx.reference.count_batches()])

            def score(counts):
                return B.pairwise_neg_l1(ref, np.minimum(counts, clip)[pix[:, 0], pix[:, 1]][None])[:, 0]

        if frames:
            scores = lambda f: score(f)  # noqa: E731
            prepare = lambda w, cap: np.asarray(w, np.float32)  # noqa: E731
        else:
            src = ctx.query.traverse.open_events()
            counts = _counts_fn(src.height, src.width)

            def scores(win):
                ev = win["events"]
                return score(np.asarray(counts(ev.x, ev.y, ev.p, ev.valid)))

            prepare = _event_inputs

        def run(inputs):
            return int(np.argmax(scores(inputs)))

        run.scores = scores  # the (R,) similarity, for the +rerank row's path
        if name == "sparse-event-vpr" and res.info.get("seq_len", 1) > 1:
            run.not_comparable = "the path times the single-frame match; the evaluation's is sequence-matched"
        return prepare, run

    return make


def _network(name):
    def make(ctx, res, cfg):
        ref, _ = M.global_features(ctx, "reference")
        arrays = {"descriptors": np.asarray(ref, np.float32)}
        if name in ("eventgem", "eventgem-d"):
            kr, _ = M.keypoint_features(ctx, "reference")
            arrays.update(keypoints=np.asarray(kr.keypoints), kp_descriptors=np.asarray(kr.descriptors),
                          kp_valid=np.asarray(kr.valid))
        if name == "eventgem-d":
            arrays["depth"], _ = M.depth_features(ctx, "reference")
        n_ref = len(ref)
        bank = {k: jax.device_put(v) for k, v in bank_inputs(Bank({"method": name}, arrays), n_ref).items()}
        src = ctx.query.traverse.open_events()
        compat = None if cfg.tencode == "paper" else "eventgem-0.1.0"
        rank = dataclasses.replace(M.rank_config(ctx), top_k=min(cfg.top_k, n_ref))
        spec = query_spec(weights_dirs(cfg.weights, M.method_models(name)), method=name,
                          sensor_hw=(src.height, src.width), top_k=rank.top_k, compat=compat, rank=rank)
        state_sig = {k: (tuple(s), "float32")
                     for k, s in zip(spec.state_inputs, (s for s in spec.state_shapes for _ in "hc"))}
        chain = QueryChain([(s.name, jax.jit(s.fn), s.inputs) for s in spec.stages], method=name,
                           output_names=spec.output_names, state_signature=state_sig, what="latency",
                           depth_compat=spec.depth_compat)
        state = [chain.initial_state()]

        def prepare(w, cap):
            ev = pad_window(w, cap)
            win = {"x": ev.x, "y": ev.y, "t": ev.t, "p": ev.p, "valid": ev.valid,
                   "t_len": np.int32(w.t_end_us - w.t_start_us)}
            if chain.needs_t_norm:  # Tencode compat: float32 epoch ns, formed on the host as the localiser does
                win["t_norm"] = np.zeros(cap, np.float32)
                win["t_norm"][:len(w.events)] = tencode_compat_times(w.events.t)
            return win

        def run(win):
            out = chain(**win, **state[0], **bank)
            state[0] = {k: out[k] for k in state[0]}
            return int(out["indices"][0])

        run.reset = lambda: state.__setitem__(0, chain.initial_state())
        return prepare, run

    return make


def _event_inputs(w, cap) -> dict:
    """One window's padded events and its length: what the event-based paths read."""
    ev = pad_window(w, cap)
    return {"events": ev, "t_len": np.int32(w.t_end_us - w.t_start_us)}


def _keypoints_fn(ctx):
    """``fn(inputs) -> KeypointSet`` of (1, k, ...) arrays: one window's SuperEvent keypoints as
    the offline stage computes them (the KEYPOINT_SPEC MCTS, cropped, -> SuperEvent -> top-k)."""
    src = ctx.query.traverse.open_events()
    h, w, cfg = src.height, src.width, KEYPOINT_SPEC.mcts
    top, left, _, _ = R.crop_offsets(R.mcts_rows(h, cfg), w, cfg.crop_multiple)
    ex = KeypointExtractor(superevent.load(ctx.run.weights["superevent"])[0], offset=(top, left))
    mcts = jax.jit(lambda x, y, t, p, valid, t_len: R.mcts(x, y, t, p, valid, t_end=t_len, height=h, width=w,
                                                            cfg=cfg)[None])

    def keypoints(inputs):
        ev = inputs["events"]
        out = ex(mcts(ev.x, ev.y, ev.t, ev.p, ev.valid, inputs["t_len"]))
        return KeypointSet(out["keypoints"], out["descriptors"], out["valid"])

    return keypoints


def _reference_keypoints(ctx) -> KeypointSet:
    kr, _ = M.keypoint_features(ctx, "reference")
    return KeypointSet(*(jax.device_put(a) for a in kr))


def _rerank_top1(ctx, sim_col, q, refs, top_k) -> int:
    """The offline keypoint re-rank of one query's column: shortlist, inliers, write-back, best."""
    rank = M.rank_config(ctx)
    k = min(top_k, len(sim_col))
    idx, d = RR.shortlist(1.0 - sim_col[None], k)
    cfg = RR.KeypointRerankConfig(ratio=rank.ratio, num_hypotheses=rank.hypotheses, threshold=rank.threshold_px,
                                  alpha=rank.alpha, top_k=k)
    i2, d2 = RR.rerank_keypoints(jax.random.fold_in(jax.random.key(rank.seed), 0), idx, d, q, refs, config=cfg)
    col = np.array(sim_col, np.float32)
    col[np.asarray(i2)[0]] = 1.0 - np.asarray(d2)[0]
    return int(np.argmax(col))


def _superevent(name):
    def make(ctx, res, cfg):
        refs, keypoints = _reference_keypoints(ctx), _keypoints_fn(ctx)
        n_ref = int(refs.valid.shape[0])

        def run(inputs):
            q = keypoints(inputs)
            if name == "superevent":  # OpenCV-style cross-checked brute force against every reference
                d, _ = crosscheck_distances(q.descriptors[0], q.valid[0], refs.descriptors, refs.valid, empty=1.0)
                return int(np.argmax(-np.asarray(d)))
            return _rerank_top1(ctx, np.zeros(n_ref, np.float32), q, refs, n_ref)  # inliers, every reference

        return _event_inputs, run

    return make


def _rerank(base):
    def make(ctx, res, cfg):
        base_res = dataclasses.replace(res, info=res.info.get("base_info") or {})
        _, base_run = LATENCY[base](ctx, base_res, cfg)
        if not hasattr(base_run, "scores"):
            raise KeyError(f"{base} has no similarity path")
        refs, keypoints = _reference_keypoints(ctx), _keypoints_fn(ctx)

        def run(inputs):
            return _rerank_top1(ctx, np.asarray(base_run.scores(inputs), np.float32), keypoints(inputs), refs,
                                cfg.top_k)

        if hasattr(base_run, "not_comparable"):
            run.not_comparable = base_run.not_comparable
        return _event_inputs, run

    return make


for _name in ("sad", "sparse-event-vpr"):
    LATENCY[_name] = _baseline(_name)
    LATENCY[_name + "+rerank"] = _rerank(_name)
for _name in ("global", "eventgem", "eventgem-d"):
    LATENCY[_name] = _network(_name)
for _name in ("superevent", "superevent-inliers"):
    LATENCY[_name] = _superevent(_name)


def _stats(seconds: np.ndarray) -> dict:
    ms = seconds * 1e3
    return {"mean_ms": float(ms.mean()), "median_ms": float(np.median(ms)), "p95_ms": float(np.percentile(ms, 95)),
            "max_ms": float(ms.max())}


def measure_one(name: str, runs: list, cfg, *, clock=time.perf_counter) -> dict:
    """Latency of method ``name`` over its (ctx, MethodResult) per query (see the module docstring)."""
    k = cfg.latency_windows
    if k == 0:
        return {"hz": None, "reason": "--latency-windows 0"}
    if name not in LATENCY:
        return {"hz": None, "reason": "no batch-1 path for this method yet"}
    ctx0, res0 = runs[0]
    try:
        prepare, run = LATENCY[name](ctx0, res0, cfg)
    except KeyError as exc:  # a method whose definition no longer records what its path needs
        return {"hz": None, "reason": f"the batch-1 path does not fit this method's output ({exc})"}
    windows, offline = [], []
    for ctx, res in runs:
        idx = sample_indices(ctx.query.n or 0, k)
        got = read_windows(ctx.query, idx)
        windows += got
        sim = np.asarray(res.similarity)
        offline += [int(np.argmax(sim[:, i])) for i in idx[:len(got)]]
    if not windows:
        return {"hz": None, "reason": "no query windows"}
    frames = not hasattr(windows[0], "events")
    cap = None if frames else bucket_capacity(max(len(w.events) for w in windows))
    run(prepare(windows[0], cap))  # compile once, untimed
    if hasattr(run, "reset"):
        run.reset()
    e2e, top1 = [], []
    for w in windows:
        t0 = clock()
        top1.append(run(prepare(w, cap)))
        e2e.append(clock() - t0)
    e2e = np.asarray(e2e)
    return {"hz": float(len(e2e) / e2e.sum()), "windows": len(e2e),
            "sample": f"{k} per query, evenly spaced, over {len(runs)} queries; batch 1, one compile"
                      + ("" if cap is None else f" at capacity {cap} events"),
            "end_to_end": _stats(e2e),
            # a check of the path: its best reference against the evaluated similarity's (RANSAC
            # keys and a recurrent state started elsewhere can make a few differ)
            "top1_as_offline": getattr(run, "not_comparable", None)
            or f"{sum(a == b for a, b in zip(top1, offline))} of {len(top1)}"}


def measure_latency(cfg, contexts: dict) -> dict:
    """``{method: measure_one(...)}`` for every method of the run; ``contexts``: per method the
    ``(EvalContext, MethodResult)`` of each query."""
    return {name: measure_one(name, runs, cfg) for name, runs in contexts.items()}
