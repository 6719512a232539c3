"""The batch-1 paths :mod:`eventgem_jax.evaluation.latency` times, one per method (:data:`LATENCY`).

``LATENCY[name](ctx, res, cfg)`` returns ``(prepare, run)``: ``prepare(window, capacity)``
turns one query window (its events, or a frames traverse's frame / image) into the path's
inputs (untimed: the events are in memory), ``run(inputs)`` goes from them to the index of the
best reference (timed). Optional attributes of ``run``: ``scores(inputs)`` (the window's (R,)
similarity column, for the ``+rerank`` rows), ``reset()`` (a recurrent state back to its
start, after the warm-up), ``history`` and ``hold(prepared)`` (the path holds the ``history``
windows before the timed one, as a stream holds them from their own arrival: ``hold`` is
given them untimed first), ``describes`` (the offset of the window the path ranks from the
arriving one: EventVLAD's triplet describes its centre, -1), ``reads = "images"`` (a frames
traverse's images as read, not its count frames) and ``not_comparable`` (why the top-1 cannot
be compared with the evaluated similarity's).
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np

from eventgem_jax.deploy.artefact import QueryChain
from eventgem_jax.deploy.bank import Bank, bank_inputs
from eventgem_jax.deploy.common import DEPTH_METHODS, KEYPOINT_METHODS
from eventgem_jax.deploy.query import query_spec
from eventgem_jax.evaluation import baselines as B
from eventgem_jax.evaluation import methods as M
from eventgem_jax.evaluation.pipeline import weights_dirs
from eventgem_jax.evaluation.reconstruction import rgb8
from eventgem_jax.frames import representations as R
from eventgem_jax.frames import voxel as V
from eventgem_jax.frames.build import EVENTVLAD_SPEC, KEYPOINT_SPEC
from eventgem_jax.frames.lens_frames import frames_as_uint8, lens_frame, parse_origin
from eventgem_jax.frames.representations import tencode_compat_times
from eventgem_jax.frames.windows import pad_window, parse_size
from eventgem_jax.models import apgem, e2vid, eventvlad, eventvlad_denoiser, superevent
from eventgem_jax.models import lens as lens_model
from eventgem_jax.rerank import fusion as RR
from eventgem_jax.rerank.fusion import KeypointSet
from eventgem_jax.rerank.matching import crosscheck_distances
from eventgem_jax.stages import reconstruct as REC
from eventgem_jax.stages.eventvlad import EventVLAD
from eventgem_jax.stages.keypoints import KeypointExtractor

LATENCY = {}  # method name -> make(ctx, res, cfg) -> (prepare, run); see the module docstring


def _counts_fn(height: int, width: int):
    """One window's (H, W) event counts, both polarities summed, as the baselines' frames."""

    @jax.jit
    def counts(x, y, p, valid):
        return R.histogram(x[None], y[None], p[None], valid[None], height=height, width=width)[0].sum(-1)

    return counts


def _ranking(scores):
    """``run(inputs)``: the best reference by ``scores(inputs)`` (the window's (R,) similarity
    column), which it keeps as ``run.scores`` for the method's ``+rerank`` row."""

    def run(inputs):
        return int(np.argmax(scores(inputs)))

    run.scores = scores
    return run


def _sensor_hw(ctx) -> tuple[int, int]:
    src = ctx.query.traverse.open_events()
    return src.height, src.width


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
            counts = _counts_fn(*_sensor_hw(ctx))

            def scores(win):
                ev = win["events"]
                return score(np.asarray(counts(ev.x, ev.y, ev.p, ev.valid)))

            prepare = _event_inputs

        run = _ranking(scores)
        if name == "sparse-event-vpr" and res.info.get("seq_len", 1) > 1:
            run.not_comparable = "the path times the single-frame match; the evaluation's is sequence-matched"
        return prepare, run

    return make


def _network(name):
    def make(ctx, res, cfg):
        ref, _ = M.global_features(ctx, "reference")
        arrays = {"descriptors": np.asarray(ref, np.float32)}
        if name in KEYPOINT_METHODS:
            kr, _ = M.keypoint_features(ctx, "reference")
            arrays.update(keypoints=np.asarray(kr.keypoints), kp_descriptors=np.asarray(kr.descriptors),
                          kp_valid=np.asarray(kr.valid))
        if name in DEPTH_METHODS:
            arrays["depth"], _ = M.depth_features(ctx, "reference")
        n_ref = len(ref)
        bank = {k: jax.device_put(v) for k, v in bank_inputs(Bank({"method": name}, arrays), n_ref).items()}
        compat = None if cfg.tencode == "paper" else "eventgem-0.1.0"
        rank = dataclasses.replace(M.rank_config(ctx), top_k=min(cfg.top_k, n_ref))
        spec = query_spec(weights_dirs(cfg.weights, M.method_models(name)), method=name,
                          sensor_hw=_sensor_hw(ctx), top_k=rank.top_k, compat=compat, rank=rank)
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
    (h, w), cfg = _sensor_hw(ctx), KEYPOINT_SPEC.mcts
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
        base_prepare, base_run = LATENCY[base](ctx, base_res, cfg)
        if not hasattr(base_run, "scores"):
            raise KeyError(f"{base} has no similarity path")
        refs, keypoints = _reference_keypoints(ctx), _keypoints_fn(ctx)
        lag = -getattr(base_run, "describes", 0)  # EventVLAD ranks the window before the arriving one
        held = [None]

        def run(inputs):
            col = np.asarray(base_run.scores(inputs), np.float32)
            q = keypoints(inputs)  # the arriving window's: this window's re-rank, or (lag 1) the next one's
            if lag:
                q, held[0] = held[0], q
            return _rerank_top1(ctx, col, q, refs, cfg.top_k)

        for attr in ("not_comparable", "history", "describes", "reset"):
            if hasattr(base_run, attr):
                setattr(run, attr, getattr(base_run, attr))
        if hasattr(base_run, "hold"):
            def hold(prev):
                base_run.hold(prev)
                if lag:  # the window the base ranks, its keypoints computed when it arrived
                    held[0] = keypoints(prev[-1])
            run.hold = hold
        return base_prepare, run

    return make


def _eventvlad(ctx, res, cfg):
    """The arriving window's polarity frame and denoiser input, the triplet it completes (the
    two before it held from their own arrival) through the denoiser, VGG16 and NetVLAD, the dot
    with every reference (those without a descriptor below every real one, as offline), the best.
    The triplet describes its centre, the window before the arriving one."""
    ref, ref_valid = res.latency["reference"], res.latency["reference_valid"]
    w = ctx.run.weights
    ev = EventVLAD(eventvlad_denoiser.load(w["eventvlad-denoiser"])[0], eventvlad.load(w["eventvlad-netvlad"])[0],
                   batch_size=1)
    h, w = _sensor_hw(ctx)
    hist = jax.jit(lambda x, y, p, valid: R.histogram(x[None], y[None], p[None], valid[None], height=h, width=w,
                                                       order=EVENTVLAD_SPEC.order))
    held = [None]

    def image(inputs):
        e = inputs["events"]
        return ev.images(hist(e.x, e.y, e.p, e.valid))

    def hold(prev):
        held[0] = jnp.concatenate([image(p) for p in prev])

    def scores(inputs):
        col = ref @ ev.describe_images(jnp.concatenate([held[0], image(inputs)]))[0]
        col[~ref_valid] = col[ref_valid].min() - 1.0
        return col

    run = _ranking(scores)
    run.hold, run.history, run.describes = hold, 2, -1
    return _event_inputs, run


def _e2vid_apgem(ctx, res, cfg):
    """The window's voxel grid, one E2VID step (its recurrent state carried from sampled window
    to sampled window, from zeros), the frame's AP-GeM descriptor, the dot with every reference."""
    ref = res.latency["reference"]
    model, _ = e2vid.load(ctx.run.weights["e2vid"])
    net, _ = apgem.load(ctx.run.weights["apgem"])
    h, w = _sensor_hw(ctx)
    vox = jax.jit(lambda e: V.voxel_grid(e, height=h, width=w)[None])
    state = [REC.initial_state(model, h, w)]

    def scores(inputs):
        out, state[0] = REC.reconstruct_voxels(model, vox(inputs["events"]), state[0])
        return ref @ apgem.describe(net, REC.frames_from_outputs(out))[0]

    run = _ranking(scores)
    run.reset = lambda: state.__setitem__(0, REC.initial_state(model, h, w))
    return _event_inputs, run


def _apgem(ctx, res, cfg):
    """A frames traverse's image (at its own size, as offline), its AP-GeM descriptor, the dot
    with every reference."""
    ref = res.latency["reference"]
    net, _ = apgem.load(ctx.run.weights["apgem"])

    def run(image):
        return int(np.argmax(ref @ apgem.describe(net, image[None])[0]))

    run.reads = "images"
    return lambda image, cap: rgb8(np.asarray(image), "a query image"), run


def _lens(ctx, res, cfg):
    """The window's LENS frame (an event traverse's count image of the region of interest, or a
    frames traverse's frame), the network over its time bins with the membranes carried from
    sampled window to sampled window (from zeros; reset per frame with --lens-reset-state), the
    output spike counts (the similarity column). The sequence matching over the last windows,
    O(R L) additions, is not timed."""
    model = res.latency["model"]
    mcfg = model.cfg
    w1, w2 = model.weights()
    frames = ctx.query.traverse.frames is not None
    roi = ctx.query.traverse.frames.shape[1] if frames else cfg.lens_frame_size
    noise = jnp.asarray(lens_model.noise_matrix(mcfg.timebin, roi, mcfg.dims, mcfg.noise_seed))
    state = [lens_model.zero_state(mcfg)]
    if frames:
        def frame(f):
            return frames_as_uint8(np.asarray(f)[None], what="a query frame")

        prepare = lambda f, cap: f  # noqa: E731
    else:
        counts = _counts_fn(*_sensor_hw(ctx))
        origin = parse_origin(cfg.lens_origin)

        def frame(inputs):
            e = inputs["events"]
            return np.asarray(lens_frame(counts(e.x, e.y, e.p, e.valid), roi=roi, origin=origin))[None]

        prepare = _event_inputs

    def scores(inputs):
        x = lens_model.input_intensity(frame(inputs), mcfg.dims)
        out = lens_model.spike_counts(w1, w2, jnp.asarray(x), noise, state[0], reset_state=mcfg.reset_state)
        state[0] = out["state"]
        return np.asarray(out["counts"])[0]

    run = _ranking(scores)
    run.reset = lambda: state.__setitem__(0, lens_model.zero_state(mcfg))
    return prepare, run


for _name in ("sad", "sparse-event-vpr"):
    LATENCY[_name] = _baseline(_name)
for _name in ("global", "eventgem", "eventgem-d", "global+depth"):
    LATENCY[_name] = _network(_name)
for _name in ("superevent", "superevent-inliers"):
    LATENCY[_name] = _superevent(_name)
LATENCY.update({"eventvlad": _eventvlad, "e2vid-apgem": _e2vid_apgem, "apgem": _apgem, "lens": _lens})
for _name in ("sad", "sparse-event-vpr", "eventvlad", "e2vid-apgem", "lens"):
    LATENCY[_name + "+rerank"] = _rerank(_name)
