"""The EventGeM pipeline over whole traverses: global descriptors, keypoints, depth, re-ranking.

Each stage streams a traverse's windows through :func:`eventgem_jax.frames.build.iter_frames` with
the representation EventGeM 0.1.0 uses for it, batched under jit:

=========  ===========================================  ==================================
stage      representation                               network
=========  ===========================================  ==================================
global     histogram -> ECDPT input (224x224x2)         ECDPT ViT-S/16 + GeM -> 384-d
keypoints  MCTS, ``eventgem`` preset (240x320 crop)     SuperEvent -> k keypoints, 256-d, and
                                                       GeM of its FPN map -> 128-d (one forward)
depth      Tencode (240x346), 8-bit PNG round trip      Depth AnyEvent -> metres
=========  ===========================================  ==================================

:func:`eventgem_rank` then applies EventGeM's two re-ranks to the global shortlist: distance
= 1 - cosine similarity; top-k shortlist; ``distance - alpha * inliers``; then (EventGeM-D)
the depth SSIM rule. Entries outside the shortlist never change.

Each stage function takes an optional ``cache``
(:class:`eventgem_jax.pipeline.feature_cache.StageCache`): features are written chunk by chunk (one
compiled batch per chunk) as they are computed; a complete cache is returned without loading
a model, a partial one resumes at its first missing window (the finished windows are windowed
but their representations are not rebuilt). Recurrent depth models store their ConvLSTM state
with every chunk, so a resumed traverse continues exactly where it stopped. ``mesh`` shards
each batch's windows over devices (recurrent depth: one stream, one device). Timings go to a
:class:`Timed`, per stage and per window.

Weights are the directories ``python -m weights_convert MODEL SRC DIR`` writes;
:func:`weights_dirs` finds them under one root (``ROOT/ecdpt``, ``ROOT/superevent``,
``ROOT/depthanyevent``). :func:`eventgem_jax.models.registry.write_random_weights` writes
random-init directories in the same format, for demos and tests only.
"""

from __future__ import annotations

import dataclasses
import functools
import os
import time

import jax
import jax.numpy as jnp
import numpy as np

from eventgem_jax import distributed
from eventgem_jax.errors import EventGemError
from eventgem_jax.frames import representations as R
from eventgem_jax.frames.build import (
    EVENTVLAD_SPEC,
    GLOBAL_SPEC,
    KEYPOINT_SPEC,
    depth_spec,
)
from eventgem_jax.models import depthanyevent, ecdpt, eventvlad, eventvlad_denoiser, superevent
from eventgem_jax.models.gem import apply_gem, check_p, with_p
from eventgem_jax.pipeline.streaming import run_stage, state_from_leaves
from eventgem_jax.rerank import fusion as RR
from eventgem_jax.rerank.pairs import KeypointMatches, KeypointSet, keypoint_matches
from eventgem_jax.stages.depth import DepthPredictor, network_size
from eventgem_jax.stages.eventvlad import EventVLAD
from eventgem_jax.stages.retrieval import DescriptorExtractor
from eventgem_jax.stages.superevent_global import SuperEventGlobal

MODELS = ("ecdpt", "superevent", "depthanyevent")
EVENTVLAD_MODELS = ("eventvlad-denoiser", "eventvlad-netvlad")  # not in MODELS: written only when asked for
CONVERT_HINT = "python -m weights_convert {model} SRC {dir}"



def weights_dirs(root, needed) -> dict[str, str]:
    """``{model: dir}`` for the models in ``needed`` under ``root``; a clear error naming the
    converter command for any that is missing."""
    if root is None:
        raise EventGemError(f"these methods need converted weights for {', '.join(needed)}: pass --weights DIR "
                            f"holding {', '.join(f'DIR/{m}' for m in needed)} (make each with "
                            f"'{CONVERT_HINT.format(model='MODEL', dir='DIR/MODEL')}')")
    out = {}
    for m in needed:
        d = os.path.join(os.fspath(root), m)
        if not os.path.isdir(d):
            raise EventGemError(f"no {m} weights at {d}: convert the authors' checkpoint with "
                                f"'{CONVERT_HINT.format(model=m, dir=d)}'")
        out[m] = d
    return out


@dataclasses.dataclass
class Timed:
    """Seconds spent per stage, accumulated, and per-window samples where the caller says
    which windows a measurement covered.

    ``seconds[stage]``: total seconds. ``per_window[stage]``: a list, entry i = the seconds
    charged to window i: each timed call's duration divided evenly among the windows it
    computed (a compiled batch: batch seconds / windows in the batch). Stages timed for
    several representations of the same window (global, keypoints and depth each build one)
    add up per window.
    """

    seconds: dict = dataclasses.field(default_factory=dict)
    per_window: dict = dataclasses.field(default_factory=dict)

    def add(self, stage: str, dt: float, windows: tuple[int, int] | None = None) -> None:
        self.seconds[stage] = self.seconds.get(stage, 0.0) + dt
        if windows is not None and windows[1] > windows[0]:
            s, e = windows
            self._charge(stage, s, np.full(e - s, dt / (e - s)))

    def add_per_window(self, stage: str, start: int, seconds) -> None:
        """Adds per-window seconds (e.g. from the feature cache) for windows start, start+1, ..."""
        seconds = np.asarray(seconds, np.float64)
        self.seconds[stage] = self.seconds.get(stage, 0.0) + float(seconds.sum())
        self._charge(stage, start, seconds)

    def _charge(self, stage, start, seconds):
        row = self.per_window.setdefault(stage, [])
        if len(row) < start + len(seconds):
            row.extend([0.0] * (start + len(seconds) - len(row)))
        for i, v in enumerate(seconds.tolist()):
            row[start + i] += v

    def merge(self, other: Timed) -> None:
        for k, v in other.seconds.items():
            self.seconds[k] = self.seconds.get(k, 0.0) + v
        for k, row in other.per_window.items():
            self._charge(k, 0, np.asarray(row, np.float64))

    def to_arrays(self, start: int = 0) -> dict:
        """This timer as arrays (per-window rows from window ``start`` on), for
        :func:`eventgem_jax.distributed.gather_arrays`; :meth:`add_arrays` adds them back."""
        out = {f"s/{k}": np.float64(v) for k, v in self.seconds.items()}
        for k, row in self.per_window.items():
            out[f"w/{k}"], out[f"o/{k}"] = np.asarray(row[start:], np.float64), np.int64(start)
        return out

    def add_arrays(self, got: dict) -> None:
        """Adds a :meth:`to_arrays` of another timer (keys other than its own are ignored)."""
        for k, v in got.items():
            kind, _, name = k.partition("/")
            if kind != "s":
                continue
            row = got.get(f"w/{name}")
            if row is None:
                self.add(name, float(v))
            else:  # the per-window samples, then what had no window attached
                self.add_per_window(name, int(got[f"o/{name}"]), row)
                self.add(name, float(v) - float(np.sum(row)))

    def totals(self) -> dict:
        """Seconds per stage; for a stage with per-window samples, their sum (equal to the
        measured total up to float rounding), so features served from the cache report the
        very same totals as the run that computed them."""
        return {k: float(np.sum(self.per_window[k])) if self.per_window.get(k) else v for k, v in self.seconds.items()}

    def stats(self, stage: str) -> dict:
        return stage_stats(self.totals().get(stage, 0.0), self.per_window.get(stage))


def latency_stats(seconds) -> dict:
    """``samples`` and the mean / median / p95 / max in ms of per-window seconds (None without
    samples): the one summary of timings that ``evaluate`` and ``localize`` both report."""
    ms = np.asarray(seconds, np.float64) * 1e3
    if not len(ms):
        return {"samples": 0, "mean_ms": None, "median_ms": None, "p95_ms": None, "max_ms": None}
    return {"samples": len(ms), "mean_ms": float(ms.mean()), "median_ms": float(np.median(ms)),
            "p95_ms": float(np.percentile(ms, 95)), "max_ms": float(ms.max())}


def stage_stats(total_s: float, per_window=None) -> dict:
    """total_s, and :func:`latency_stats` of the per-window samples."""
    return {"total_s": total_s, **latency_stats([] if per_window is None else per_window)}


def global_descriptors(source_factory, weights_dir, *, window_kw: dict, timer: Timed, batch_size: int = 32,
                       mesh=None, gem_dir=None, gem_p: float | None = None, cache=None,
                       progress: str | None = None) -> tuple[np.ndarray, np.ndarray]:
    """(descriptors (n, 384), t_start_us (n,)) for every window of a traverse; ``gem_dir``: a
    ``train-gem`` run whose p (and whitening) replace the weights' GeM; ``gem_p``: a fixed GeM
    exponent in place of the weights' (not with ``gem_dir``, which carries its own). ``cache`` /
    ``progress``: see :func:`~eventgem_jax.pipeline.streaming.run_stage`."""
    if gem_dir is not None and gem_p is not None:
        raise EventGemError(f"a fixed GeM p ({gem_p}) and a train-gem run ({gem_dir}), which carries its own p: "
                            f"give one of them")
    if gem_p is not None:
        check_p(gem_p)

    def make():

        model, _ = ecdpt.load(weights_dir)
        if gem_dir is not None:
            model = apply_gem(model, gem_dir)
        elif gem_p is not None:
            model = with_p(model, gem_p)
        ex = DescriptorExtractor(model, batch_size=batch_size, mesh=mesh)
        return (lambda frames, state: ({"descriptors": np.concatenate(list(ex.stream([frames])))}, None)), None

    out = run_stage("global", source_factory, GLOBAL_SPEC, window_kw, timer, batch_size, make, cache=cache,
                    progress=progress)
    return out["descriptors"], out["t_start_us"]


def eventvlad_descriptors(source_factory, denoiser_dir, netvlad_dir, *, window_kw: dict, timer: Timed,
                          batch_size: int = 16, cache=None, progress: str | None = None) -> dict:
    """EventVLAD descriptors of every window of a traverse (:mod:`eventgem_jax.stages.eventvlad`).

    Returns ``descriptors`` (n, D) float32, ``valid`` (n,) bool and ``t_start_us`` (n,): row j
    describes window j, from the triplet (j - 1, j, j + 1); the first and last window have no
    triplet (``valid`` False, zeros). The stage's state is the last two denoiser images, so a
    partial cache resumes exactly.
    """

    def make():
        ev = EventVLAD(eventvlad_denoiser.load(denoiser_dir)[0], eventvlad.load(netvlad_dir)[0], batch_size=batch_size)

        def compute(frames, state):
            imgs = ev.images(frames)
            held = imgs if state is None else jnp.concatenate([state, imgs])
            n = frames.shape[0]
            rows, valid = np.zeros((n, ev.dim), np.float32), np.zeros(n, bool)
            if held.shape[0] >= 3:  # row i: the triplet that ends at frame i
                desc = ev.describe_images(held)
                rows[n - len(desc):], valid[n - len(desc):] = desc, True
            return {"descriptors": rows, "valid": valid}, held[-2:]

        return compute, lambda leaves: jnp.asarray(leaves[0])

    out = run_stage("eventvlad", source_factory, EVENTVLAD_SPEC, window_kw, timer, batch_size, make, cache=cache,
                    progress=progress, split=False)
    # The triplet ending at frame i describes its centre, window i - 1.
    desc, valid = np.zeros_like(out["descriptors"]), np.zeros_like(out["valid"])
    desc[:-1], valid[:-1] = out["descriptors"][1:], out["valid"][1:]
    return {"descriptors": desc, "valid": valid, "t_start_us": out["t_start_us"]}


def superevent_sets(source_factory, weights_dir, *, height: int, width: int, window_kw: dict, timer: Timed,
                    batch_size: int = 16, mesh=None, cache=None, progress: str | None = None, spec=KEYPOINT_SPEC,
                    k: int | None = None) -> dict:
    """One SuperEvent forward per window and both of its outputs: ``keypoints`` (a
    :class:`~eventgem_jax.rerank.pairs.KeypointSet` of (n, k, ...) arrays), ``gem`` (n, 128)
    float32 (GeM p = 5, clamp 1e-6, over the FPN map both heads read: EventGeM HEAD 0611d85's
    global descriptor before whitening, :mod:`eventgem_jax.stages.superevent_global`) and
    ``t_start_us`` (n,). The ``keypoints`` stage of the feature cache stores both, so
    ``eventgem``'s keypoints and ``eventgem-se``'s global descriptors come from one compiled
    graph and one forward. ``mesh``: shard each batch's windows over it. ``spec`` / ``k``: the
    MCTS and the keypoints per window (default EventGeM's offline ones: rows >= 240 dropped,
    max(H, W) // 2; SuperEvent alone's stream mode crops from the data's height, k 170)."""

    def make():

        rows = R.mcts_rows(height, spec.mcts)
        top, left, _, _ = R.crop_offsets(rows, width, spec.mcts.crop_multiple)
        ex = SuperEventGlobal(superevent.load(weights_dir)[0], k=k, offset=(top, left), mesh=mesh)

        def compute(frames, state):
            r = ex(frames)
            return {k: r[k] for k in ("keypoints", "descriptors", "valid", "gem")}, None
        return compute, None

    out = run_stage("keypoints", source_factory, spec, window_kw, timer, batch_size, make, cache=cache,
                    progress=progress)
    return {"keypoints": KeypointSet(keypoints=out["keypoints"], descriptors=out["descriptors"], valid=out["valid"]),
            "gem": out["gem"], "t_start_us": out["t_start_us"]}


def keypoint_sets(source_factory, weights_dir, **kw):
    """(:class:`~eventgem_jax.rerank.pairs.KeypointSet` of (n, k, ...) arrays, t_start_us (n,)):
    :func:`superevent_sets`' keypoints (same arguments)."""
    out = superevent_sets(source_factory, weights_dir, **kw)
    return out["keypoints"], out["t_start_us"]


def depth_is_recurrent(weights_dir) -> bool:
    """Whether the converted Depth AnyEvent model in ``weights_dir`` is a recurrent RecDAv2."""
    return depthanyevent.SPEC.read_config(weights_dir).recurrent


def depth_maps(source_factory, weights_dir, *, window_kw: dict, timer: Timed, compat: str | None = "eventgem-0.1.0",
               batch_size: int = 8, mesh=None, cache=None, progress: str | None = None, initial_state=None,
               state_out: list | None = None) -> np.ndarray:
    """(n, H, W) metric depth for every window. Recurrent models carry their state across the
    traverse (one stream, so they run on one device; the cache stores the state after each
    chunk, so a resume continues exactly); feed-forward models shard each batch over ``mesh``.
    Recurrent models only: ``initial_state``, the state's leaves before the first window (e.g.
    another traverse's final state, as the authors' ``prev_states``; None: zeros), and
    ``state_out``, a list the leaves of the state after the last window are appended to."""

    def make():
        model, _ = depthanyevent.load(weights_dir)
        predictor = DepthPredictor(model, mesh=None if model.cfg.recurrent else mesh)

        def compute(frames, state):
            x = R.tencode_depth_input(frames)  # EventGeM's 8-bit PNG round trip, on the device
            if model.cfg.recurrent:
                d, state = predictor.sequence(x, state)
            else:
                d = predictor(x)
            return {"depth": np.asarray(d)}, state

        def restore(leaves):
            src = source_factory()
            h, w = depth_spec(compat).frame_hw(src.height, src.width)
            like = model.init_state(1, network_size(h, w, target_hw=(model.cfg.input_size_height,
                                                                     model.cfg.input_size_width)))
            return state_from_leaves(like, leaves, what="depth")
        return compute, restore

    recurrent = depth_is_recurrent(weights_dir)
    if not recurrent and initial_state is not None:
        raise EventGemError("an initial depth state needs a recurrent (RecDAv2) model")
    return run_stage("depth", source_factory, depth_spec(compat), window_kw, timer, batch_size, make, cache=cache,
                     progress=progress, split=not recurrent, initial_state=initial_state, state_out=state_out)["depth"]


@dataclasses.dataclass(frozen=True, kw_only=True)
class RankConfig:
    """EventGeM's re-ranking settings (paper: k = 50, alpha = 0.05, eps = 5 px); ``match_filter``:
    "ratio" (0.1.0's Lowe test) or "mutual" (HEAD 0611d85's mutual nearest neighbours).
    ``refine_iters``: least-squares refits of the best homography on its inliers, each with a
    recount (2: the model of OpenCV's USAC_FAST local optimisation; 0: plain ``cv2.RANSAC``, whose
    mask is the best sample's consensus set)."""

    top_k: int = 50
    alpha: float = 0.05
    match_filter: str = "ratio"
    ratio: float = 0.8
    hypotheses: int = 1000
    threshold_px: float = 5.0
    seed: int = 0
    query_batch: int = 16
    refine_iters: int = 2

    def keypoint_config(self, k: int) -> RR.KeypointRerankConfig:
        """The keypoint re-rank's settings for a shortlist of ``k``."""
        return RR.KeypointRerankConfig(match_filter=self.match_filter, ratio=self.ratio,
                                       num_hypotheses=self.hypotheses, threshold=self.threshold_px, alpha=self.alpha,
                                       top_k=k, refine_iters=self.refine_iters)

    def batch_key(self, start: int) -> jax.Array:
        """The RANSAC key of the query batch starting at query ``start`` in :func:`eventgem_rank`
        (a batch-1 path re-ranking one query uses ``batch_key(0)``)."""
        return jax.random.fold_in(jax.random.key(self.seed), start)


def _write_back(sim: np.ndarray, idx: np.ndarray, dist: np.ndarray) -> np.ndarray:
    """Similarity (R, Q) with the shortlist entries replaced by 1 - fused distance."""
    out = sim.copy()
    q = np.broadcast_to(np.arange(idx.shape[0])[:, None], idx.shape)
    out[idx, q] = 1.0 - dist
    return out


def eventgem_rank(sim: np.ndarray, kp_ref=None, kp_qry=None, depth_ref=None, depth_qry=None, *,
                  config: RankConfig = RankConfig(), timer: Timed | None = None,
                  cluster: distributed.Cluster | None = None) -> dict:
    """Applies EventGeM's re-ranks to a (R, Q) similarity. Returns a dict of (R, Q) matrices:
    ``global``, and ``keypoints`` / ``depth`` after each re-rank that ran. ``cluster``: the
    processes of a distributed run that share the query batches and gather the shortlists
    (None: this process alone re-ranks every query)."""

    timer = timer or Timed()
    n_ref, n_q = sim.shape
    k = min(config.top_k, n_ref)
    out = {"global": sim}
    dist = 1.0 - sim.T  # (Q, R)
    idx, d = RR.shortlist(dist, k)
    idx, d = np.asarray(idx), np.asarray(d)
    # A distributed run re-ranks each process's share of the query batches (the same batches,
    # and so the same RANSAC keys, as one process) and gathers the shortlists.
    cl = cluster or distributed.Cluster()
    n_batches = -(-n_q // config.query_batch)
    b0, b1 = cl.share(n_batches)
    lo, hi = b0 * config.query_batch, n_q if b1 is None else min(b1 * config.query_batch, n_q)
    local = Timed() if cl.count > 1 else timer
    got = {}
    # Each query batch's seconds are charged to its queries; one-off set-up (the reference
    # keypoints to the device, the reference thumbnails) is spread over all queries.
    if kp_ref is not None:
        cfg = config.keypoint_config(k)
        t0 = time.perf_counter()
        # On the device once: converting the whole reference set per query batch costs
        # seconds at Brisbane size (13k x 160 x 256 float32 = 2 GiB).
        kp_ref = KeypointSet(*(jax.device_put(a) for a in kp_ref))
        jax.block_until_ready(kp_ref)
        local.add("rerank", time.perf_counter() - t0, (0, n_q))
        new_i, new_d = [idx[:0]], [d[:0]]
        for s in range(lo, hi, config.query_batch):
            t0 = time.perf_counter()
            e = min(s + config.query_batch, n_q)
            q = KeypointSet(*(a[s:e] for a in kp_qry))
            i2, d2 = RR.rerank_keypoints(config.batch_key(s), idx[s:e], d[s:e], q, kp_ref, config=cfg)
            new_i.append(np.asarray(i2))
            new_d.append(np.asarray(d2))
            local.add("rerank", time.perf_counter() - t0, (s, e))
        got["keypoints"] = (np.concatenate(new_i), np.concatenate(new_d))
    if depth_ref is not None:
        t0 = time.perf_counter()
        thumbs_r = jax.block_until_ready(RR.depth_thumbnails(depth_ref))  # once, not per query batch
        local.add("depth_rerank", time.perf_counter() - t0, (0, n_q))
        i1, d1 = got.get("keypoints", (idx[lo:hi], d[lo:hi]))
        new_i, new_d = [idx[:0]], [d[:0]]
        for s in range(lo, hi, config.query_batch):
            t0 = time.perf_counter()
            e = min(s + config.query_batch, n_q)
            i2, d2 = RR.rerank_depth_thumbs(i1[s - lo:e - lo], d1[s - lo:e - lo],
                                            RR.depth_thumbnails(depth_qry[s:e]), thumbs_r)
            new_i.append(np.asarray(i2))
            new_d.append(np.asarray(d2))
            local.add("depth_rerank", time.perf_counter() - t0, (s, e))
        got["depth"] = (np.concatenate(new_i), np.concatenate(new_d))
    if cl.count > 1:
        payload = {f"{st}/{j}": a for st, pair in got.items() for j, a in enumerate(pair)}
        shares = distributed.gather_arrays({**payload, **local.to_arrays(lo)}, what="re-rank")
        for g in shares:
            timer.add_arrays(g)
        got = {st: tuple(np.concatenate([g[f"{st}/{j}"] for g in shares]) for j in (0, 1)) for st in got}
    if "keypoints" in got:
        out["keypoints"] = _write_back(sim, *got["keypoints"])
    if "depth" in got:
        out["depth"] = _write_back(out.get("keypoints", sim), *got["depth"])
    return out


@functools.cache
def _pair_matches_jit():

    return jax.jit(keypoint_matches, static_argnames=("ratio", "threshold", "num_hypotheses", "refine_iters",
                                                      "mutual", "min_keypoints", "min_matches", "match_filter"))


def _pair_matches(*args, **kw):
    return _pair_matches_jit()(*args, **kw)


def keypoint_pair(sim: np.ndarray, kp_ref, kp_qry, query: int, ref: int, *, config: RankConfig = RankConfig()):
    """The keypoint evidence :func:`eventgem_rank` scored for one (query, reference) pair.

    Recomputes the pair with the key the re-rank gave it, so the inlier count equals the
    one fused into the re-ranked similarity.

    Args:
      sim: the (R, Q) similarity passed to :func:`eventgem_rank`.
      kp_ref, kp_qry: the :class:`~eventgem_jax.rerank.pairs.KeypointSet` of references / queries.
      query, ref: the pair.
      config: the :class:`RankConfig` of that call.

    Returns:
      :class:`~eventgem_jax.rerank.pairs.KeypointMatches` (numpy arrays), or None when ``ref`` is
      not in the query's top-k shortlist (the re-rank never scored the pair).
    """

    n_ref, n_q = np.shape(sim)
    if not (0 <= query < n_q and 0 <= ref < n_ref):
        raise EventGemError(f"pair (query {query}, reference {ref}) lies outside the {n_ref} x {n_q} similarity")
    k = min(config.top_k, n_ref)
    # One row of the shortlist eventgem_rank builds (top_k is row by row).
    idx, _ = RR.shortlist(1.0 - np.asarray(sim)[:, query][None, :], k)
    where = np.flatnonzero(np.asarray(idx)[0] == ref)
    if not len(where):
        return None
    start = query - query % config.query_batch
    batch = min(start + config.query_batch, n_q) - start
    key = RR.shortlist_pair_key(config.batch_key(start), batch, k, query - start, int(where[0]))
    c = config.keypoint_config(k)
    out = _pair_matches(key, *(jnp.asarray(a[query]) for a in kp_qry), *(jnp.asarray(a[ref]) for a in kp_ref),
                        ratio=c.ratio, threshold=c.threshold, num_hypotheses=c.num_hypotheses,
                        refine_iters=c.refine_iters, mutual=c.mutual, min_keypoints=c.min_keypoints,
                        min_matches=c.min_matches, match_filter=c.match_filter)
    return KeypointMatches(*(np.asarray(a) for a in out))
