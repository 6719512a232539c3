"""The EventGeM pipeline over whole traverses: global descriptors, keypoints, depth, re-ranking.

Each stage streams a traverse's windows through :func:`eventgem_jax.build.iter_frames` with
the representation EventGeM 0.1.0 uses for it, batched under jit:

=========  ===========================================  ==================================
stage      representation                               network
=========  ===========================================  ==================================
global     histogram -> ECDPT input (224x224x2)         ECDPT ViT-S/16 + GeM -> 384-d
keypoints  MCTS, ``eventgem`` preset (240x320 crop)     SuperEvent -> k keypoints, 256-d
depth      Tencode (240x346), 8-bit PNG round trip      Depth AnyEvent -> metres
=========  ===========================================  ==================================

:func:`eventgem_rank` then applies EventGeM's two re-ranks to the global shortlist: distance
= 1 - cosine similarity; top-k shortlist; ``distance - alpha * inliers``; then (EventGeM-D)
the depth SSIM rule. Entries outside the shortlist never change.

Weights are the directories ``python -m weights_convert MODEL SRC DIR`` writes;
:func:`weights_dirs` finds them under one root (``ROOT/ecdpt``, ``ROOT/superevent``,
``ROOT/depthanyevent``). :func:`write_random_weights` writes random-init directories in
the same format, for demos and tests only.
"""

from __future__ import annotations

import dataclasses
import os
import time

import jax
import numpy as np

from eventgem_jax import representations as R
from eventgem_jax.build import RepresentationSpec, iter_frames
from eventgem_jax.errors import EventGemError

MODELS = ("ecdpt", "superevent", "depthanyevent")
CONVERT_HINT = "python -m weights_convert {model} SRC {dir}"

GLOBAL_SPEC = RepresentationSpec(kind="ecdpt-input")
KEYPOINT_SPEC = RepresentationSpec(kind="mcts", mcts=R.MCTS_PRESETS["eventgem"])


def depth_spec(compat: str | None) -> RepresentationSpec:
    return RepresentationSpec(kind="tencode", compat=compat)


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
    """Seconds spent per stage, accumulated."""

    seconds: dict = dataclasses.field(default_factory=dict)

    def add(self, stage: str, dt: float) -> None:
        self.seconds[stage] = self.seconds.get(stage, 0.0) + dt


def _frames(source_factory, spec, window_kw, timer, batch_size):
    """Yields frame batches, timing the representation stage."""
    it = iter_frames(source_factory(), spec, batch_size=batch_size, **window_kw)
    while True:
        t0 = time.perf_counter()
        try:
            b = next(it)
        except StopIteration:
            timer.add("representations", time.perf_counter() - t0)
            return
        timer.add("representations", time.perf_counter() - t0)
        yield b


def global_descriptors(source_factory, weights_dir, *, window_kw: dict, timer: Timed, batch_size: int = 32,
                       mesh=None, gem_dir=None) -> tuple[np.ndarray, np.ndarray]:
    """(descriptors (n, 384), t_start_us (n,)) for every window of a traverse; ``gem_dir``: a
    ``train-gem`` run whose p (and whitening) replace the weights' GeM."""
    from eventgem_jax.models.ecdpt import load_model
    from eventgem_jax.retrieval import DescriptorExtractor

    model, _ = load_model(weights_dir)
    if gem_dir is not None:
        from eventgem_jax.gem_training import apply_gem

        model = apply_gem(model, gem_dir)
    ex = DescriptorExtractor(model, batch_size=batch_size, mesh=mesh)
    out, starts = [], []
    for b in _frames(source_factory, GLOBAL_SPEC, window_kw, timer, batch_size):
        t0 = time.perf_counter()
        out.extend(ex.stream([b.frames]))
        timer.add("global", time.perf_counter() - t0)
        starts.append(b.t_start_us)
    if not out:
        raise EventGemError("the traverse has no windows")
    return np.concatenate(out), np.concatenate(starts)


def keypoint_sets(source_factory, weights_dir, *, height: int, width: int, window_kw: dict, timer: Timed,
                  batch_size: int = 16):
    """(:class:`~eventgem_jax.rerank.KeypointSet` of (n, k, ...) arrays, t_start_us (n,))."""
    from eventgem_jax.keypoints import KeypointExtractor
    from eventgem_jax.models.superevent import load
    from eventgem_jax.rerank import KeypointSet

    rows = R.mcts_rows(height, KEYPOINT_SPEC.mcts)
    top, left, _, _ = R.crop_offsets(rows, width, KEYPOINT_SPEC.mcts.crop_multiple)
    ex = KeypointExtractor(load(weights_dir), offset=(top, left))
    parts, starts = [], []
    for b in _frames(source_factory, KEYPOINT_SPEC, window_kw, timer, batch_size):
        t0 = time.perf_counter()
        parts.append(ex(b.frames))
        starts.append(b.t_start_us)
        timer.add("keypoints", time.perf_counter() - t0)
    if not parts:
        raise EventGemError("the traverse has no windows")
    cat = {k: np.concatenate([p[k] for p in parts]) for k in parts[0]}
    return (KeypointSet(keypoints=cat["keypoints"], descriptors=cat["descriptors"], valid=cat["valid"]),
            np.concatenate(starts))


def depth_maps(source_factory, weights_dir, *, window_kw: dict, timer: Timed, compat: str | None = "eventgem-0.1.0",
               batch_size: int = 8) -> np.ndarray:
    """(n, H, W) metric depth for every window (recurrent models carry state across the traverse)."""
    from eventgem_jax.depth import load_model, predict_depth, predict_depth_sequence

    model = load_model(weights_dir)
    state, out = None, []
    for b in _frames(source_factory, depth_spec(compat), window_kw, timer, batch_size):
        t0 = time.perf_counter()
        x = R.tencode_depth_input(b.frames)  # EventGeM's 8-bit PNG round trip
        if model.cfg.recurrent:
            d, state = predict_depth_sequence(model, x, state)
        else:
            d = predict_depth(model, x)
        out.append(np.asarray(d))
        timer.add("depth", time.perf_counter() - t0)
    if not out:
        raise EventGemError("the traverse has no windows")
    return np.concatenate(out)


@dataclasses.dataclass(frozen=True, kw_only=True)
class RankConfig:
    """EventGeM's re-ranking settings (paper: k = 50, alpha = 0.05, eps = 5 px)."""

    top_k: int = 50
    alpha: float = 0.05
    ratio: float = 0.8
    hypotheses: int = 1000
    threshold_px: float = 5.0
    seed: int = 0
    query_batch: int = 16


def _write_back(sim: np.ndarray, idx: np.ndarray, dist: np.ndarray) -> np.ndarray:
    """Similarity (R, Q) with the shortlist entries replaced by 1 - fused distance."""
    out = sim.copy()
    q = np.broadcast_to(np.arange(idx.shape[0])[:, None], idx.shape)
    out[idx, q] = 1.0 - dist
    return out


def eventgem_rank(sim: np.ndarray, kp_ref=None, kp_qry=None, depth_ref=None, depth_qry=None, *,
                  config: RankConfig = RankConfig(), timer: Timed | None = None) -> dict:
    """Applies EventGeM's re-ranks to a (R, Q) similarity. Returns a dict of (R, Q) matrices:
    ``global``, and ``keypoints`` / ``depth`` after each re-rank that ran."""
    from eventgem_jax import rerank as RR

    timer = timer or Timed()
    n_ref, n_q = sim.shape
    k = min(config.top_k, n_ref)
    out = {"global": sim}
    dist = 1.0 - sim.T  # (Q, R)
    idx, d = RR.shortlist(dist, k)
    idx, d = np.asarray(idx), np.asarray(d)
    cfg = RR.KeypointRerankConfig(ratio=config.ratio, num_hypotheses=config.hypotheses,
                                  threshold=config.threshold_px, alpha=config.alpha, top_k=k) \
        if kp_ref is not None else None
    if kp_ref is not None:
        t0 = time.perf_counter()
        key = jax.random.key(config.seed)
        new_i, new_d = [], []
        for s in range(0, n_q, config.query_batch):
            e = min(s + config.query_batch, n_q)
            q = RR.KeypointSet(*(a[s:e] for a in kp_qry))
            i2, d2 = RR.rerank_keypoints(jax.random.fold_in(key, s), idx[s:e], d[s:e], q, kp_ref, config=cfg)
            new_i.append(np.asarray(i2))
            new_d.append(np.asarray(d2))
        idx, d = np.concatenate(new_i), np.concatenate(new_d)
        timer.add("rerank", time.perf_counter() - t0)
        out["keypoints"] = _write_back(sim, idx, d)
    if depth_ref is not None:
        t0 = time.perf_counter()
        thumbs_r = RR.depth_thumbnails(depth_ref)
        new_i, new_d = [], []
        for s in range(0, n_q, config.query_batch):
            e = min(s + config.query_batch, n_q)
            i2, d2 = RR.rerank_depth(idx[s:e], d[s:e], RR.depth_thumbnails(depth_qry[s:e]), thumbs_r)
            new_i.append(np.asarray(i2))
            new_d.append(np.asarray(d2))
        idx, d = np.concatenate(new_i), np.concatenate(new_d)
        timer.add("depth_rerank", time.perf_counter() - t0)
        out["depth"] = _write_back(out.get("keypoints", sim), idx, d)
    return out


# --------------------------------------------------------------------------- random weights


def write_random_weights(root, *, seed: int = 0, models=MODELS, small: bool = False, overwrite: bool = False,
                         depth_config: dict | None = None) -> dict:
    """Random-init weight directories in the converted format (for demos and tests only:
    they carry no knowledge of places). ``small`` shrinks the ECDPT ViT to 2 blocks so
    tests compile quickly. ``depth_config``: fields of
    :class:`~eventgem_jax.models.depthanyevent.DepthAnyEventConfig` to override (e.g.
    ``{"recurrent": True}`` for a RecDAv2, or a small ``input_size_height`` /
    ``input_size_width`` so the depth network runs on few tokens). Returns ``{model: dir}``."""
    from flax import nnx

    from eventgem_jax.checkpoint import save_weights

    def pure(make):
        # Initialise under jit: op-by-op random init of these models takes tens of seconds on CPU.
        tree = jax.jit(lambda: nnx.to_pure_dict(nnx.state(make())))()

        def s(t):
            return {str(k): s(v) for k, v in t.items()} if isinstance(t, dict) else np.asarray(t)
        return s(tree)

    out = {}
    for m in models:
        d = os.path.join(os.fspath(root), m)
        if m == "ecdpt":
            from eventgem_jax.models.ecdpt import MODEL_NAME, EcdptConfig, EcdptGeM

            cfg = EcdptConfig(depth=2) if small else EcdptConfig()
            params, conf = pure(lambda: EcdptGeM(cfg, rngs=nnx.Rngs(seed))), cfg.to_dict()
        elif m == "superevent":
            from eventgem_jax.models.superevent import MODEL_NAME, SuperEvent, SuperEventConfig

            cfg = SuperEventConfig()
            params, conf = pure(lambda: SuperEvent(cfg, rngs=nnx.Rngs(seed))), cfg.to_dict()
        elif m == "depthanyevent":
            from eventgem_jax.depth import MODEL_NAME
            from eventgem_jax.models.depthanyevent import DepthAnyEvent, DepthAnyEventConfig

            cfg = DepthAnyEventConfig(**(depth_config or {}))
            params, conf = pure(lambda: DepthAnyEvent(cfg, rngs=nnx.Rngs(seed))), cfg.to_json()
        else:
            raise EventGemError(f"unknown model {m!r}; expected one of {MODELS}")
        save_weights(d, params, model=MODEL_NAME, config=conf, source="random-init (no trained weights)",
                     overwrite=overwrite)
        out[m] = d
    return out
