"""Deployment: reference banks, ``jax.export`` artefacts, and the online localiser.

A **bank** (``eventgem build-bank``) is a directory::

    BANK/bank.npz        descriptors (n, 384) float32, t_start_us / t_end_us (n,) int64,
                         positions (n, D) float64 when a pose track was given, and as the
                         method needs keypoints (n, k, 2) / kp_descriptors (n, k, 256) / kp_valid
                         (n, k), depth (n, H, W)
    BANK/manifest.json   format, method, sensor (h, w), window settings, per model the weights
                         fingerprint, eventgem_jax and jax versions

An **artefact** (``eventgem export``, format 2) is a directory::

    ART/representations.jaxexport   one ``jax.export`` serialization per stage of the query
    ART/global.jaxexport            chain, the stage's weights folded in as constants:
    ART/keypoints.jaxexport         representations -> global [-> keypoints [-> depth]] -> rank
    ART/depth.jaxexport             (keypoints: eventgem, eventgem-d; depth: eventgem-d)
    ART/rank.jaxexport
    ART/query.jaxexport             with ``--fused`` only: the whole chain as one function
    ART/manifest.json               format, method, sensor, capacity, bank size, top-k, Tencode
                                    compat, platforms, the query's input signature and order,
                                    its outputs, the recurrent state's names, per stage its file,
                                    input order and input / output signature, the weights
                                    fingerprint, versions

The **query** maps one padded event window and a bank to the window's place ranking:

* window: ``x, y`` int16, ``t`` int32 us since the window start, ``p`` uint8, ``valid`` bool,
  each ``(capacity,)``; ``t_len`` int32 the window length in us; method eventgem-d with
  Tencode compat ``eventgem-0.1.0`` (the default) also ``t_norm`` (capacity,) float32, the
  events' absolute epoch nanoseconds cast to float32 on the host
  (:func:`eventgem_jax.frames.representations.tencode_compat_times`; 64-bit integers do not fit on
  every device).
* recurrent state (eventgem-d with a recurrent Depth AnyEvent, RecDAv2): ``depth_state_{i}_h``
  and ``depth_state_{i}_c``, i = 0..3 (level 4, the coarsest, first), each (1, h', w', 64)
  float32; zeros before the first window; the query returns the next state under the same
  names, and the localiser feeds it back window by window (manifest ``state`` lists them).
* bank: ``bank`` (N, 384) float32, ``bank_valid`` (N,) bool (rows past the real bank are
  padding and never win); eventgem and eventgem-d also ``bank_keypoints`` (N, k, 2),
  ``bank_kp_descriptors`` (N, k, 256), ``bank_kp_valid`` (N, k); eventgem-d also
  ``bank_depth_thumbs`` (N, 28, 28), the bank's depth maps INTER_AREA-resized
  (:func:`eventgem_jax.rerank.fusion.depth_thumbnails`), computed once by :func:`bank_inputs`.
* outputs: ``descriptor`` (384,), ``indices`` (top_k,) int32 and ``scores`` (top_k,)
  float32, best first: cosine similarity (``global``, ties to the lowest index as
  ``lax.top_k``) or 1 - the re-ranked distance (``eventgem``: keypoint inliers;
  ``eventgem-d``: then depth SSIM), as :func:`eventgem_jax.evaluation.pipeline.eventgem_rank` ranks one
  query; plus the next recurrent state.

The stages pass named arrays: ``representations`` (window -> ``ecdpt_input`` (1, 224, 224, 2),
``mcts`` (1, 240, 320, 10), ``depth_input`` (1, 240, 346, 3), the Tencode after EventGeM's
8-bit PNG round trip), ``global`` (-> ``descriptor``), ``keypoints`` (-> ``q_keypoints``,
``q_kp_descriptors``, ``q_kp_valid``), ``depth`` (-> ``depth`` (240, 346) metres, the next
state), ``rank`` (-> ``indices``, ``scores``). Each stage's outputs stay on the device as the
next stage's inputs; the localiser waits for and times each stage, and the ``--weights`` path
(:func:`live_query`) runs the same stage functions jit-compiled from the model code, so both
report the same stage names. Running an artefact needs jax (and flatbuffers, which
``jax.export`` serialization imports) only.

Both directories are written to a sibling temporary directory and renamed into place.
"""

from __future__ import annotations

import dataclasses
import json
import os
import statistics
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np
from flax import nnx

from eventgem_jax.checkpoint import read_json_record, weights_fingerprint
from eventgem_jax.errors import EventGemError
from eventgem_jax.evaluation import pipeline as PL
from eventgem_jax.evaluation.groundtruth import frame_times, positions_at
from eventgem_jax.evaluation.methods import method_models
from eventgem_jax.evaluation.pipeline import RankConfig
from eventgem_jax.frames import representations as R
from eventgem_jax.frames.build import KEYPOINT_SPEC, depth_spec
from eventgem_jax.frames.representations import tencode_compat_times
from eventgem_jax.frames.windows import MIN_CAPACITY, FilterReport, bucket_capacity, pad_window, time_windows
from eventgem_jax.fsutil import atomic_dir
from eventgem_jax.models import depthanyevent, ecdpt, superevent
from eventgem_jax.provenance import versions
from eventgem_jax.rerank import fusion as RR
from eventgem_jax.rerank.fusion import depth_thumbnails
from eventgem_jax.stages import depth as DE
from eventgem_jax.stages import keypoints as KP

BANK_FORMAT = 1
ARTEFACT_FORMAT = 2  # 1: one query.jaxexport (global, eventgem); 2: a chain of stage functions
BANK_FILE = "bank.npz"
MANIFEST = "manifest.json"
FUSED_FILE = "query.jaxexport"
METHODS = ("global", "eventgem", "eventgem-d")  # the methods a bank and an artefact can serve
PLATFORMS = ("cpu", "cuda", "tpu", "rocm")


def _check_method(method: str, allowed=METHODS) -> None:
    if method not in allowed:
        raise EventGemError(f"unknown or unsupported method {method!r}; expected one of {', '.join(allowed)}")


def check_new_output(out, *, overwrite: bool) -> None:
    """Refuses an existing output before any work is done (unless ``overwrite``)."""
    if os.path.exists(os.fspath(out)) and not overwrite:
        raise EventGemError(f"{os.path.abspath(os.fspath(out))}: already exists; choose a new path or pass --overwrite")


def _write_dir_atomic(out, files: dict, *, overwrite: bool) -> None:
    """Writes ``{name: bytes | callable(path)}`` into directory ``out`` via a temporary sibling."""
    check_new_output(out, overwrite=overwrite)
    out = os.path.abspath(os.fspath(out))
    parent = os.path.dirname(out)
    try:
        os.makedirs(parent, exist_ok=True)
    except OSError as exc:
        raise EventGemError(f"{out}: cannot create the output folder ({exc.strerror})") from None
    with atomic_dir(out) as tmp:
        for name, content in files.items():
            path = os.path.join(tmp, name)
            if callable(content):
                content(path)
            else:
                with open(path, "wb") as f:
                    f.write(content)


def _read_manifest(directory, kind: str, fmt: int) -> dict:

    return read_json_record(directory, MANIFEST, label=kind, fmt=fmt, kind=kind)


# --------------------------------------------------------------------------- bank


@dataclasses.dataclass(frozen=True)
class Bank:
    """A loaded reference bank: its manifest and arrays (see the module docstring)."""

    manifest: dict
    arrays: dict

    @property
    def size(self) -> int:
        return int(self.arrays["descriptors"].shape[0])

    @property
    def method(self) -> str:
        return self.manifest["method"]


def build_bank(source_factory, weights_root, *, method: str = "global", window_kw: dict, pose=None,
               align: str = "pose-start", origin_s: float | None = None, batch_size: int = 32,
               compat: str | None = "eventgem-0.1.0") -> tuple[dict, dict]:
    """The reference traverse's features for ``method``; returns (arrays, manifest).

    ``window_kw``: :func:`eventgem_jax.frames.build.iter_frames` windowing options (``window_us``,
    ``offset_us``, ``max_windows``, ``hot_pixels``, ``max_capacity``); hot pixels apply to the
    global stage only, as in ``eventgem evaluate``. ``pose``: a
    :class:`~eventgem_jax.evaluation.groundtruth.Pose` to place every window (centre time) on.
    """

    _check_method(method)
    dirs = PL.weights_dirs(weights_root, method_models(method))
    timer = PL.Timed()
    src = source_factory()
    desc, starts = PL.global_descriptors(source_factory, dirs["ecdpt"], window_kw=window_kw, timer=timer,
                                         batch_size=batch_size)
    window_us = window_kw.get("window_us") or 0
    arrays = {"descriptors": desc.astype(np.float32), "t_start_us": starts.astype(np.int64),
              "t_end_us": (starts + window_us).astype(np.int64)}
    plain_kw = {**window_kw, "hot_pixels": None}
    if method in ("eventgem", "eventgem-d"):
        kps, kstarts = PL.keypoint_sets(source_factory, dirs["superevent"], height=src.height, width=src.width,
                                        window_kw=plain_kw, timer=timer)
        if len(kstarts) != len(starts):
            raise EventGemError(f"{len(kstarts)} keypoint windows but {len(starts)} global windows")
        arrays.update(keypoints=np.asarray(kps.keypoints), kp_descriptors=np.asarray(kps.descriptors),
                      kp_valid=np.asarray(kps.valid))
    if method == "eventgem-d":
        depth = PL.depth_maps(source_factory, dirs["depthanyevent"], window_kw=plain_kw, timer=timer, compat=compat)
        if len(depth) != len(starts):
            raise EventGemError(f"{len(depth)} depth windows but {len(starts)} global windows")
        arrays["depth"] = depth.astype(np.float32)
    if pose is not None:

        centres = frame_times(pose, len(starts), window_us / 1e6, align=align, origin_s=origin_s)
        arrays["positions"] = positions_at(pose, centres)
    hp = window_kw.get("hot_pixels")
    manifest = {
        "kind": "bank", "format": BANK_FORMAT, "method": method,
        "sensor_hw": [int(src.height), int(src.width)], "size": len(starts),
        "descriptor_dim": int(desc.shape[1]),
        "window": {"window_us": window_us, "offset_us": window_kw.get("offset_us"),
                   "max_windows": window_kw.get("max_windows"),
                   "hot_pixels": 0 if hp is None else len(hp)},
        "depth_compat": compat if method == "eventgem-d" else None,
        "positions": None if pose is None else {"kind": pose.kind, "align": align, "source": pose.source},
        "weights": weights_fingerprint(dirs), "stage_seconds": timer.seconds, **versions(),
    }
    return arrays, manifest


def save_bank(out, arrays: dict, manifest: dict, *, overwrite: bool = False) -> None:
    _write_dir_atomic(out, {BANK_FILE: lambda p: np.savez(p, **arrays),
                            MANIFEST: json.dumps(manifest, indent=2, sort_keys=True).encode()}, overwrite=overwrite)


def load_bank(directory) -> Bank:
    man = _read_manifest(directory, "bank", BANK_FORMAT)
    path = os.path.join(os.fspath(directory), BANK_FILE)
    try:
        with np.load(path, allow_pickle=False) as d:
            arrays = {k: d[k] for k in d.files}
    except (OSError, ValueError) as exc:
        raise EventGemError(f"{path}: unreadable bank ({exc})") from None
    if "descriptors" not in arrays or arrays["descriptors"].shape != (man["size"], man["descriptor_dim"]):
        raise EventGemError(f"{path}: descriptors do not match the manifest ({man['size']} x {man['descriptor_dim']})")
    return Bank(man, arrays)


# --------------------------------------------------------------------------- the query function

WINDOW_INPUTS = ("x", "y", "t", "p", "valid", "t_len")
BANK_INPUTS = {"global": ("bank", "bank_valid"),
               "eventgem": ("bank", "bank_valid", "bank_keypoints", "bank_kp_descriptors", "bank_kp_valid"),
               "eventgem-d": ("bank", "bank_valid", "bank_keypoints", "bank_kp_descriptors", "bank_kp_valid",
                              "bank_depth_thumbs")}
STAGES = {"global": ("representations", "global", "rank"),
          "eventgem": ("representations", "global", "keypoints", "rank"),
          "eventgem-d": ("representations", "global", "keypoints", "depth", "rank")}
QUERY_OUTPUTS = ("descriptor", "indices", "scores")
TIMINGS = ("stages", "fused")


def state_names(n_levels: int = 4) -> tuple[str, ...]:
    """The recurrent depth state's input (and output) names, level 4 (coarsest) first as
    :class:`~eventgem_jax.models.depthanyevent.DepthAnyEvent` orders it: ConvLSTM hidden
    ``h`` and cell ``c`` maps, each (1, h', w', features) float32."""
    return tuple(f"depth_state_{i}_{hc}" for i in range(n_levels) for hc in ("h", "c"))


@dataclasses.dataclass(frozen=True)
class Stage:
    """One stage of the query chain: ``fn(*inputs) -> {output: array}``, pure, weights closed over."""

    name: str
    fn: object
    inputs: tuple[str, ...]


@dataclasses.dataclass(frozen=True)
class QuerySpec:
    """The per-window query of one method as a chain of :class:`Stage`\\ s, with the names of
    the chain's inputs (window, then recurrent state, then bank) and of its outputs."""

    method: str
    stages: tuple[Stage, ...]
    window_inputs: tuple[str, ...]
    state_inputs: tuple[str, ...]
    bank_inputs: tuple[str, ...]
    kp: tuple[int, int]  # keypoints per window, descriptor width (eventgem, eventgem-d)
    dim: int
    depth_compat: str | None
    state_shapes: tuple = ()

    @property
    def input_names(self) -> tuple[str, ...]:
        return self.window_inputs + self.state_inputs + self.bank_inputs

    @property
    def output_names(self) -> tuple[str, ...]:
        return QUERY_OUTPUTS + self.state_inputs

    def fused(self):
        """All stages composed into one function of :attr:`input_names` -> :attr:`output_names`."""
        stages, names, outs = self.stages, self.input_names, self.output_names

        def fn(*args):
            env = dict(zip(names, args))
            for st in stages:
                env.update(st.fn(*(env[k] for k in st.inputs)))
            return {k: env[k] for k in outs}

        return fn

    def signature(self, *, capacity: int, bank_size: int) -> dict:
        """``{name: (shape, dtype)}`` of the chain's inputs."""
        sig = {"x": ((capacity,), "int16"), "y": ((capacity,), "int16"), "t": ((capacity,), "int32"),
               "p": ((capacity,), "uint8"), "valid": ((capacity,), "bool"), "t_len": ((), "int32")}
        if "t_norm" in self.window_inputs:
            sig["t_norm"] = ((capacity,), "float32")
        for name, shape in zip(self.state_inputs, (s for s in self.state_shapes for _ in "hc")):
            sig[name] = (tuple(shape), "float32")
        sig.update(bank=((bank_size, self.dim), "float32"), bank_valid=((bank_size,), "bool"))
        if self.method in ("eventgem", "eventgem-d"):
            k, d = self.kp
            sig.update(bank_keypoints=((bank_size, k, 2), "float32"),
                       bank_kp_descriptors=((bank_size, k, d), "float32"), bank_kp_valid=((bank_size, k), "bool"))
        if self.method == "eventgem-d":
            s = DEPTH_THUMB
            sig["bank_depth_thumbs"] = ((bank_size, s, s), "float32")
        return sig

    def stage_signatures(self, signature: dict) -> list[tuple[dict, dict]]:
        """Per stage (input signature, output signature), traced abstractly from ``signature``."""

        env = {k: jax.ShapeDtypeStruct(s, np.dtype(d)) for k, (s, d) in signature.items()}
        out = []
        for st in self.stages:
            res = jax.eval_shape(st.fn, *(env[k] for k in st.inputs))
            out.append(({k: (tuple(env[k].shape), str(env[k].dtype)) for k in st.inputs},
                        {k: (tuple(v.shape), str(v.dtype)) for k, v in res.items()}))
            env.update(res)
        return out


DEPTH_THUMB = 28  # rerank.DepthRerankConfig().size


def query_spec(dirs, *, method: str, sensor_hw: tuple[int, int], top_k: int,
               compat: str | None = "eventgem-0.1.0", rank=None) -> QuerySpec:
    """The query chain of ``method`` with the weights in ``dirs`` (see the module docstring).

    Every stage does what the offline pipeline (:mod:`eventgem_jax.evaluation.pipeline`) does for one
    window in a batch of one: histogram -> ECDPT input -> ECDPT + GeM; the ``eventgem`` MCTS
    -> SuperEvent -> keypoints; Tencode (``compat``; the 8-bit PNG round trip) -> Depth
    AnyEvent (the state carried in and out for a recurrent model) -> metres in [0, 80]; then
    :func:`~eventgem_jax.evaluation.pipeline.eventgem_rank`'s re-ranks of the global top ``top_k``
    (keypoint PRNG key ``fold_in(key(seed), 0)``, as a query batch of one starting at 0).
    """


    _check_method(method)
    rank = rank or RankConfig()
    h, w = sensor_hw
    e_model, _ = ecdpt.load(dirs["ecdpt"])
    dim = int(e_model.cfg.embed_dim)
    e_def, e_state = nnx.split(e_model)
    window = WINDOW_INPUTS
    needs_kp = method in ("eventgem", "eventgem-d")
    needs_depth = method == "eventgem-d"
    dspec = depth_spec(compat) if needs_depth else None
    if needs_depth and compat is not None:
        window = window + ("t_norm",)
    cfg = KEYPOINT_SPEC.mcts

    def representations(x, y, t, p, valid, t_len, t_norm=None):
        out = {}
        hist = R.histogram(x[None], y[None], p[None], valid[None], height=h, width=w)  # as iter_frames
        out["ecdpt_input"] = jax.vmap(R.ecdpt_input)(hist)
        if needs_kp:
            out["mcts"] = R.mcts(x, y, t, p, valid, t_end=t_len, height=h, width=w, cfg=cfg)[None]
        if needs_depth:
            frame = R.tencode(x, y, t, p, valid, height=h, width=w, max_rows=dspec.tencode_max_rows,
                              t_norm=t_norm, time_ordered=True)
            out["depth_input"] = R.tencode_depth_input(frame)[None]  # EventGeM's 8-bit PNG round trip
        return out

    def global_stage(ecdpt_input):
        return {"descriptor": nnx.merge(e_def, e_state)(ecdpt_input)[0]}

    stages = [Stage("representations", representations, window), Stage("global", global_stage, ("ecdpt_input",))]
    kp = (0, 0)
    if needs_kp:

        se, _ = superevent.load(dirs["superevent"])
        se_def, se_state = nnx.split(se)
        se_cfg = se.cfg
        top, left, _, _ = R.crop_offsets(R.mcts_rows(h, cfg), w, cfg.crop_multiple)
        k_kp = KP.default_top_k(*R.mcts_output_hw(h, w, cfg))
        kp = (k_kp, int(se_cfg.descriptor_size))

        def keypoints(mcts):
            out = nnx.merge(se_def, se_state)(mcts)
            q = KP.extract(out["prob"][0], out["descriptors_raw"][0], k=k_kp, offset=(top, left),
                           grid=se_cfg.grid_size, eps=se_cfg.descriptor_eps)
            return {"q_keypoints": q["keypoints"], "q_kp_descriptors": q["descriptors"], "q_kp_valid": q["valid"]}

        stages.append(Stage("keypoints", keypoints, ("mcts",)))
    states, shapes = (), ()
    if needs_depth:

        dmodel, _ = depthanyevent.load(dirs["depthanyevent"])
        d_def, d_state = nnx.split(dmodel)
        frame_hw = dspec.frame_hw(h, w)
        net_hw = DE.network_size(*frame_hw, target_hw=(dmodel.cfg.input_size_height, dmodel.cfg.input_size_width))
        recurrent = dmodel.cfg.recurrent
        if recurrent:
            shapes = tuple(dmodel.state_shapes(1, net_hw))
            states = state_names(len(shapes))

        def depth(depth_input, *state):
            x = DE.preprocess(depth_input, net_hw)
            pairs = tuple((state[2 * i], state[2 * i + 1]) for i in range(len(state) // 2)) if recurrent else None
            d, new = nnx.merge(d_def, d_state)(x, pairs)
            out = {"depth": DE.postprocess(d, frame_hw)[0]}
            if recurrent:
                out.update(zip(states, (a for pair in new for a in pair)))
            return out

        stages.append(Stage("depth", depth, ("depth_input",) + states))

    rcfg = RR.KeypointRerankConfig(ratio=rank.ratio, num_hypotheses=rank.hypotheses, threshold=rank.threshold_px,
                                   alpha=rank.alpha, top_k=top_k)
    dcfg = RR.DepthRerankConfig()
    if dcfg.size != DEPTH_THUMB:
        raise EventGemError(f"depth thumbnails are {dcfg.size} px, the artefact layout expects {DEPTH_THUMB}")

    def rank_stage(descriptor, bank, bank_valid, *rest):
        sim = jnp.einsum("rd,d->r", bank, descriptor, precision=jax.lax.Precision.HIGHEST)
        sim = jnp.where(bank_valid, sim, -jnp.inf)  # padded bank rows never win
        scores, idx = jax.lax.top_k(sim, top_k)  # the shortlist; ties to the lowest index
        idx = idx.astype(jnp.int32)
        if not needs_kp:
            return {"indices": idx, "scores": scores}
        qk, qd, qv, bk, bd, bv = rest[:6]
        key = jax.random.fold_in(jax.random.key(rank.seed), 0)
        i2, d2, _ = RR._rerank_keypoints(key, idx[None], (1.0 - scores)[None], RR.KeypointSet(qk[None], qd[None], qv[None]),
                                         RR.KeypointSet(bk, bd, bv), rcfg)
        if needs_depth:
            dq, thumbs = rest[6:]
            i2, d2, _ = RR._rerank_depth(i2, d2, RR.depth_thumbnails(dq[None], config=dcfg), thumbs, dcfg)
        return {"indices": i2[0], "scores": 1.0 - d2[0]}

    rank_in = ("descriptor", "bank", "bank_valid")
    if needs_kp:
        rank_in += ("q_keypoints", "q_kp_descriptors", "q_kp_valid", "bank_keypoints", "bank_kp_descriptors",
                    "bank_kp_valid")
    if needs_depth:
        rank_in += ("depth", "bank_depth_thumbs")
    stages.append(Stage("rank", rank_stage, rank_in))
    assert tuple(s.name for s in stages) == STAGES[method]
    return QuerySpec(method=method, stages=tuple(stages), window_inputs=window, state_inputs=states,
                     bank_inputs=BANK_INPUTS[method], kp=kp, dim=dim, depth_compat=compat if needs_depth else None,
                     state_shapes=shapes)


def check_inputs(inputs: dict, signature: dict, *, what: str = "artefact") -> None:
    """Raises one line naming every input whose shape or dtype differs from ``signature``."""
    missing = [k for k in signature if k not in inputs]
    if missing:
        raise EventGemError(f"{what}: missing inputs {', '.join(missing)}")
    unknown = [k for k in inputs if k not in signature]
    if unknown:
        raise EventGemError(f"{what}: unknown inputs {', '.join(unknown)} (it takes {', '.join(signature)})")
    bad = []
    for k, (shape, dtype) in signature.items():
        a = inputs[k]
        if tuple(np.shape(a)) != tuple(shape) or np.dtype(a.dtype) != np.dtype(dtype):
            bad.append(f"{k} {tuple(np.shape(a))} {np.dtype(a.dtype)} (expected {tuple(shape)} {dtype})")
    if bad:
        raise EventGemError(f"{what}: inputs of another shape or dtype than it was exported for: {'; '.join(bad)} "
                            f"(re-export with --capacity / --bank-size to match)")


def _check_export_settings(method, platforms, capacity, bank_size, top_k, sensor_hw):
    _check_method(method)
    unknown = [p for p in platforms if p not in PLATFORMS]
    if not platforms or unknown:
        raise EventGemError(f"--platforms: unknown {', '.join(unknown) or '(none given)'}; "
                            f"expected some of {', '.join(PLATFORMS)}")
    for name, v in (("capacity", capacity), ("bank size", bank_size), ("top-k", top_k)):
        if v <= 0:
            raise EventGemError(f"{name} must be positive, got {v}")
    if top_k > bank_size:
        raise EventGemError(f"top-k {top_k} exceeds the bank size {bank_size}")
    h, w = sensor_hw
    if max(h, w) >= 2**15:
        raise EventGemError(f"sensor {w}x{h} exceeds the int16 event coordinates")


def _export(fn, args, platforms, what):

    try:
        exp = jax.export.export(jax.jit(fn), platforms=platforms)(*args)
    except Exception as exc:  # noqa: BLE001 - lowering errors come in many types
        raise EventGemError(f"cannot lower {what} for {', '.join(platforms)}: {exc}") from None
    return exp, bytes(_flatbuffers(exp.serialize))


def _sig_json(sig: dict) -> dict:
    return {k: [list(s), str(d)] for k, (s, d) in sig.items()}


def export_query(weights_root, *, method: str = "global", sensor_hw: tuple[int, int], capacity: int,
                 bank_size: int, top_k: int = 50, platforms=("cpu",), fused: bool = False,
                 compat: str | None = "eventgem-0.1.0") -> tuple[dict, dict]:
    """``jax.export`` of the per-window query as a chain of stage functions (and, with
    ``fused``, also as one function); returns ({file name: serialized bytes}, manifest)."""


    platforms = tuple(platforms)
    _check_export_settings(method, platforms, capacity, bank_size, top_k, sensor_hw)
    h, w = sensor_hw
    dirs = PL.weights_dirs(weights_root, method_models(method))
    spec = query_spec(dirs, method=method, sensor_hw=(h, w), top_k=top_k, compat=compat)
    sig = spec.signature(capacity=capacity, bank_size=bank_size)
    files, stages, exported = {}, [], []
    for st, (ins, outs) in zip(spec.stages, spec.stage_signatures(sig)):
        exp, blob = _export(st.fn, [jax.ShapeDtypeStruct(s, np.dtype(d)) for s, d in ins.values()], platforms,
                            f"the {method} {st.name} stage")
        name = f"{st.name}.jaxexport"
        files[name] = blob
        exported.append(exp)
        stages.append({"name": st.name, "file": name, "input_order": list(st.inputs), "inputs": _sig_json(ins),
                       "outputs": _sig_json(outs)})
    out_sig = {}
    for s in stages:
        out_sig.update(s["outputs"])
    fused_file = None
    if fused:
        exp, blob = _export(spec.fused(), [jax.ShapeDtypeStruct(s, np.dtype(d)) for s, d in sig.values()],
                            platforms, f"the fused {method} query")
        fused_file = FUSED_FILE
        files[FUSED_FILE] = blob
    manifest = {
        "kind": "artefact", "format": ARTEFACT_FORMAT, "method": method, "sensor_hw": [int(h), int(w)],
        "capacity": int(capacity), "bank_size": int(bank_size), "top_k": int(top_k), "descriptor_dim": spec.dim,
        "depth_compat": spec.depth_compat, "platforms": list(exported[0].platforms),
        "inputs": _sig_json(sig), "input_order": list(spec.input_names),
        "outputs": {k: out_sig[k] for k in spec.output_names}, "state": list(spec.state_inputs),
        "stages": stages, "fused": fused_file, "weights": weights_fingerprint(dirs), **versions(),
    }
    return files, manifest


def save_artefact(out, files: dict, manifest: dict, *, overwrite: bool = False) -> None:
    _write_dir_atomic(out, {**files, MANIFEST: json.dumps(manifest, indent=2, sort_keys=True).encode()},
                      overwrite=overwrite)


class QueryChain:
    """A runnable query: ``chain(**inputs)`` runs the stages in order, each stage's outputs
    staying on the device as the next stage's inputs, and returns :attr:`output_names` (the
    recurrent state as device arrays, to feed back; the rest as numpy). With ``timings``
    (``{stage: [seconds]}``) each stage is waited for (``block_until_ready``) and timed.

    ``stages``: ``(name, call, input names)``, ``call(*arrays) -> {name: array}``.
    ``signature``: checked on every call when given (artefacts: fixed shapes).
    """

    def __init__(self, stages, *, method: str, output_names, state_signature: dict, signature: dict | None = None,
                 what: str = "query", depth_compat: str | None = None):
        self.stages = tuple(stages)
        self.method = method
        self.output_names = tuple(output_names)
        self.state_signature = dict(state_signature)
        self.signature = signature
        self.what = what
        self.depth_compat = depth_compat

    @property
    def stage_names(self) -> tuple[str, ...]:
        return tuple(s[0] for s in self.stages)

    @property
    def needs_t_norm(self) -> bool:
        return self.depth_compat is not None

    def initial_state(self) -> dict:
        """The recurrent depth state before the first window: zeros, as the reference starts
        (on the device, as every later state is, so the first window compiles nothing new)."""

        return {k: jax.device_put(np.zeros(s, d)) for k, (s, d) in self.state_signature.items()}

    def __call__(self, *, timings: dict | None = None, clock=time.perf_counter, **inputs) -> dict:

        if self.signature is not None:
            check_inputs(inputs, self.signature, what=self.what)
        env = dict(inputs)
        for name, call, names in self.stages:
            t0 = clock()
            out = call(*(env[k] for k in names))
            if timings is not None:
                jax.block_until_ready(out)
                timings.setdefault(name, []).append(clock() - t0)
            env.update(out)
        return {k: (env[k] if k in self.state_signature else np.asarray(env[k])) for k in self.output_names}


class Artefact(QueryChain):
    """A loaded artefact (see the module docstring); ``timing``: ``"stages"`` runs the chain
    of stage functions, ``"fused"`` the one fused function (exported with ``--fused``).
    Every call checks each input's shape and dtype against the manifest. Needs jax only."""

    def __init__(self, directory, *, timing: str = "stages"):

        if timing not in TIMINGS:
            raise EventGemError(f"unknown timing {timing!r}; expected one of {', '.join(TIMINGS)}")
        man = _read_manifest(directory, "artefact", ARTEFACT_FORMAT)
        self.manifest = man
        self.directory = os.fspath(directory)
        backend = jax.default_backend()
        if backend not in man["platforms"]:
            raise EventGemError(f"{self.directory}: exported for {', '.join(man['platforms'])}, "
                                f"not this {backend} backend (re-export with --platforms {backend})")
        if timing == "fused":
            if not man.get("fused"):
                raise EventGemError(f"{self.directory}: holds no fused function (export it with --fused), "
                                    f"or use --timing stages")
            parts = [("query", man["fused"], man["input_order"])]
        else:
            parts = [(s["name"], s["file"], s["input_order"]) for s in man["stages"]]
        stages = []
        for name, file, ins in parts:
            exp = self._load(file)
            stages.append((name, jax.jit(exp.call), tuple(ins)))
        sig = {k: (tuple(s), d) for k, (s, d) in man["inputs"].items()}
        super().__init__(stages, method=man["method"], output_names=list(man["outputs"]),
                         state_signature={k: sig[k] for k in man["state"]}, signature=sig, what=self.directory,
                         depth_compat=man["depth_compat"])

    def _load(self, file):

        path = os.path.join(self.directory, file)
        try:
            with open(path, "rb") as f:
                return _flatbuffers(jax.export.deserialize, bytearray(f.read()))
        except EventGemError:
            raise
        except Exception as exc:  # noqa: BLE001 - a missing or damaged blob fails deep inside jax
            raise EventGemError(f"{path}: unreadable exported function ({exc})") from None


def live_query(weights_root, *, sensor_hw: tuple[int, int], top_k: int, method: str = "global",
               timing: str = "stages", compat: str | None = "eventgem-0.1.0"):
    """The same query chain, jit-compiled from the Python model code (``--weights``), stage
    by stage (``timing="stages"``) or fused; the representation stage recompiles per
    event-capacity bucket. Returns (:class:`QueryChain`, weights fingerprint)."""


    _check_method(method)
    if timing not in TIMINGS:
        raise EventGemError(f"unknown timing {timing!r}; expected one of {', '.join(TIMINGS)}")
    dirs = PL.weights_dirs(weights_root, method_models(method))
    spec = query_spec(dirs, method=method, sensor_hw=sensor_hw, top_k=top_k, compat=compat)
    if timing == "fused":
        stages = [("query", jax.jit(spec.fused()), spec.input_names)]
    else:
        stages = [(s.name, jax.jit(s.fn), s.inputs) for s in spec.stages]
    state = {k: (tuple(s), "float32") for k, s in zip(spec.state_inputs, (s for s in spec.state_shapes for _ in "hc"))}
    chain = QueryChain(stages, method=method, output_names=spec.output_names, state_signature=state,
                       what="--weights", depth_compat=spec.depth_compat)
    return chain, weights_fingerprint(dirs)


# --------------------------------------------------------------------------- the localiser


def check_compatible(bank: Bank, *, weights: dict, method: str, sensor_hw, what: str,
                     depth_compat: str | None = None) -> None:
    """Refuses a bank built with other weights, another method, another sensor size or (method
    eventgem-d) another Tencode convention."""
    m = bank.manifest
    if m["method"] != method:
        raise EventGemError(f"the bank was built for method {m['method']!r} but {what} runs {method!r}")
    if method == "eventgem-d" and m.get("depth_compat") != depth_compat:
        raise EventGemError(f"the bank's depth maps use Tencode compat {m.get('depth_compat')!r} but {what} uses "
                            f"{depth_compat!r}; build both with the same --tencode setting")
    if list(m["sensor_hw"]) != list(sensor_hw):
        raise EventGemError(f"the bank's sensor is {m['sensor_hw'][1]}x{m['sensor_hw'][0]} but {what} expects "
                            f"{sensor_hw[1]}x{sensor_hw[0]}")
    mine = {k: v for k, v in m["weights"].items() if k in weights}
    if mine != {k: weights[k] for k in mine} or set(mine) != set(weights):
        raise EventGemError(f"the bank was built with other weights than {what} (weights SHA-256 differ: "
                            f"bank {m['weights']}, {what} {weights}); rebuild the bank with the same --weights")


def latency_summary(seconds: dict, *, budget_s: float) -> dict:
    """Per stage: mean / median / p95 / max in ms; plus windows whose end-to-end time exceeds
    ``budget_s`` (the window length)."""
    out = {}
    for stage, v in seconds.items():
        if not v:
            continue
        a = np.asarray(v) * 1e3
        out[stage] = {"mean_ms": float(a.mean()), "median_ms": float(statistics.median(a)),
                      "p95_ms": float(np.percentile(a, 95)), "max_ms": float(a.max())}
    e2e = np.asarray(seconds.get("end_to_end", []))
    return {"windows": len(e2e), "window_budget_ms": budget_s * 1e3,
            "over_budget": int((e2e > budget_s).sum()), "hz": float(len(e2e) / e2e.sum()) if e2e.sum() else None,
            "stages": out}


def bank_inputs(bank: Bank, size: int) -> dict:
    """The bank as the query function takes it, padded to ``size`` rows (``bank_valid`` False)."""
    n = bank.size
    if n > size:
        raise EventGemError(f"the bank holds {n} places, more than the {size} the artefact was exported for")

    def pad(a, dtype):
        out = np.zeros((size,) + a.shape[1:], dtype)
        out[:n] = a
        return out

    a = bank.arrays
    out = {"bank": pad(a["descriptors"], np.float32), "bank_valid": np.arange(size) < n}
    if bank.method in ("eventgem", "eventgem-d"):
        out.update(bank_keypoints=pad(a["keypoints"], np.float32), bank_kp_descriptors=pad(a["kp_descriptors"], np.float32),
                   bank_kp_valid=pad(a["kp_valid"], bool))
    if bank.method == "eventgem-d":  # the depth re-rank's reference thumbnails, computed once

        out["bank_depth_thumbs"] = pad(np.asarray(depth_thumbnails(a["depth"])), np.float32)
    return out


class _Stream:
    """The localiser's side of its source: reports stalls, and drops (reporting and counting)
    events whose timestamps go backwards; counts events outside the sensor (the windowing
    drops those, as for any file). Window state lives downstream and is never touched."""

    def __init__(self, source, emit, *, window_us, report, stall_timeout_s, stall_abort_s, chunk_size, clock):
        self.source, self.emit, self.window_us, self.report = source, emit, window_us, report
        self.stall_timeout_s, self.stall_abort_s, self.chunk_size, self.clock = (stall_timeout_s, stall_abort_s,
                                                                                 chunk_size, clock)
        self.live = bool(source.live)
        self.stalls = self.backwards = self.out_of_sensor = 0
        self.last_t = None      # the latest timestamp read (the stream's clock)
        self.arrival = None     # clock() when the latest chunk arrived
        self.stalled = False

    def _window_at(self, t):
        start = self.report.start_us
        return None if start is None or t is None else int((t - start) // self.window_us)

    def on_stall(self, idle_s: float) -> bool:
        if not self.stalled:
            self.stalls += 1
            self.stalled = True
        abort = self.stall_abort_s is not None and idle_s >= self.stall_abort_s
        self.emit({"event": "stall", "idle_s": round(idle_s, 3), "last_t_us": self.last_t,
                   "window": self._window_at(self.last_t), "action": "end" if abort else "waiting"})
        return not abort

    def chunks(self):
        if self.live:
            it = self.source.chunks(self.chunk_size, stall_timeout_s=self.stall_timeout_s, on_stall=self.on_stall)
        else:
            it = self.source.chunks(self.chunk_size)
        for ev in it:
            self.arrival = self.clock()
            if self.stalled:
                self.stalled = False
                self.emit({"event": "resumed", "last_t_us": self.last_t})
            yield self._check(ev)

    def _check(self, ev):
        if not len(ev):
            return ev
        t = ev.t
        prev = np.maximum.accumulate(t)
        prev = np.concatenate([[t[0] if self.last_t is None else self.last_t], prev[:-1]])
        if self.last_t is not None:
            np.maximum(prev, self.last_t, out=prev)
        back = t < prev
        nb = int(np.count_nonzero(back))
        if nb:
            first = int(np.argmax(back))
            self.emit({"event": "malformed", "count": nb, "reason": "timestamps go backwards", "dropped": True,
                       "t_us": int(t[first]), "after_t_us": int(prev[first]), "window": self._window_at(int(prev[first]))})
            self.backwards += nb
            ev = ev[~back]
            if not len(ev):
                return ev
        self.last_t = max(int(ev.t[-1]), self.last_t if self.last_t is not None else int(ev.t[-1]))
        outside = int(len(ev) - np.count_nonzero((ev.x >= 0) & (ev.x < ev.width) & (ev.y >= 0) & (ev.y < ev.height)))
        if outside:
            self.emit({"event": "malformed", "count": outside, "dropped": True,
                       "reason": f"coordinates outside the {ev.width}x{ev.height} sensor",
                       "window": self._window_at(int(ev.t[0]))})
            self.out_of_sensor += outside
        return ev


def localize(source, bank: Bank, query, *, capacity: int | None, window_kw: dict, realtime: bool = False,
             emit=None, bank_size: int | None = None, clock=time.perf_counter, sleep=time.sleep,
             stall_timeout_s: float | None = 2.0, stall_abort_s: float | None = None,
             chunk_size: int = 1 << 16) -> dict:
    """Streams ``source`` window by window and emits one place estimate per window.

    Args:
      source: an :class:`~eventgem_jax.events.readers.EventSource`, a file or a live
        :class:`~eventgem_jax.events.live.NetworkSource`.
      bank: the reference :class:`Bank` (any method; the query's).
      query: a :class:`QueryChain` (an :class:`Artefact` or :func:`live_query`'s chain): each
        of its stages is timed; a recurrent depth state is threaded from window to window.
      capacity: the artefact's fixed event capacity; None buckets per window (live model).
      window_kw: ``window_us``, ``offset_us``, ``max_windows``, ``hot_pixels``, ``max_capacity``.
      realtime: pace windows at the recorded rate (window i is processed no earlier than
        (i + 1) window lengths after the start); recordings only.
      emit: called with each result dict (default: a JSON line on stdout, flushed).
      bank_size: pad the bank to this many rows (the artefact's); None: the bank's size.
      stall_timeout_s: live sources: report a stall (``{"event": "stall", ...}``) when no
        packet arrived for this long, and again after each further period; None: never.
      stall_abort_s: live sources: end the stream after this long without a packet; None:
        keep waiting.
      chunk_size: most events read at a time.

    Returns:
      the latency summary (:func:`latency_summary`): stages ``read``, ``pad``, then the
      query's own stages (``representations``, ``global``, [``keypoints``, [``depth``,]]
      ``rank``; ``query`` alone for a fused function), ``query`` (all of them) and
      ``end_to_end``; plus ``end`` ("end of file", "disconnected", "stall abort", "max
      windows", "error", "interrupted"), ``error`` (the message, or None),
      ``ended_mid_window``, ``partial_window_events``, ``stalls`` and ``malformed_dropped``
      ({"backwards"}; {"out_of_sensor"} counted, dropped by the windowing as for files, also
      in ``filter``). Windows the capacity cannot hold are reported through ``emit`` as
      ``{"window": i, "error": ...}`` and skipped (the depth state skips them too);
      timestamps that go backwards as ``{"event": "malformed", ...}`` and dropped; a reader
      error as ``{"event": "error", "message"}``, ending the stream; a trailing partial window
      (not a window, as in Event-LAB) as ``{"event": "ended_mid_window", ...}``; Ctrl-C as
      ``{"event": "interrupted", "window"}`` (the window in progress, not localised). For a
      live source the read stage runs from when the localiser takes the packet that completes
      the window (the wait for the sender excluded).
    """


    emit = emit or _print_json
    size = bank.size if bank_size is None else bank_size
    bank_in = {k: jax.device_put(v) for k, v in bank_inputs(bank, size).items()}  # on the device once
    state = query.initial_state()
    positions = bank.arrays.get("positions")
    t_ref = bank.arrays["t_start_us"]
    window_us = window_kw["window_us"]
    max_cap = window_kw.get("max_capacity", 1 << 24)
    max_windows = window_kw.get("max_windows")
    for name, v in (("stall timeout", stall_timeout_s), ("stall abort", stall_abort_s)):
        if v is not None and not v > 0:
            raise EventGemError(f"{name} must be positive seconds, got {v}")
    report = FilterReport()
    stream = _Stream(source, emit, window_us=window_us, report=report, stall_timeout_s=stall_timeout_s,
                     stall_abort_s=stall_abort_s, chunk_size=chunk_size, clock=clock)
    if realtime and stream.live:
        raise EventGemError("--realtime paces a recording; a live source is paced by its sender")
    windows = time_windows(stream.chunks(), window_us=window_us, offset_us=window_kw.get("offset_us"),
                           max_windows=max_windows, hot_pixels=window_kw.get("hot_pixels"), report=report)

    stage_names = [s for s in query.stage_names if s != "query"]
    secs = {"read": [], "pad": [], **{s: [] for s in stage_names}, "query": [], "end_to_end": []}
    # Compile before the stream starts, so the first window's latency is a steady-state one.
    tw = clock()
    c = capacity if capacity is not None else MIN_CAPACITY
    empty = {"x": np.zeros(c, np.int16), "y": np.zeros(c, np.int16), "t": np.zeros(c, np.int32), "p": np.zeros(c, np.uint8),
             "valid": np.zeros(c, bool), "t_len": np.int32(window_us)}
    if query.needs_t_norm:
        empty["t_norm"] = np.zeros(c, np.float32)
    query(**empty, **state, **bank_in)  # its state output is discarded: the stream starts from zeros
    warmup_s = clock() - tw
    start_wall = clock()
    it = iter(windows)
    i, end, error, busy = 0, None, None, False
    try:
        while True:
            t0 = clock()
            busy = False
            try:
                w = next(it)
                busy = True  # a window taken and not yet reported
            except StopIteration:
                break
            except EventGemError as exc:  # a reader failing mid-stream: keep what was emitted
                end, error = "error", str(exc)
                emit({"event": "error", "message": error, "windows_done": i})
                break
            if stream.live and stream.arrival is not None:
                t0 = max(t0, stream.arrival)  # the wait for the sender is no part of the latency
            read_s = clock() - t0
            if realtime:
                due = start_wall + (i + 1) * window_us / 1e6  # the window is complete only at its end
                if due > clock():
                    sleep(due - clock())
            t0 = clock() - read_s  # end to end = read + pad + query, the pacing wait excluded
            t1 = clock()
            try:
                cap = capacity if capacity is not None else bucket_capacity(len(w.events), max_capacity=max_cap)
                ev = pad_window(w, cap)
            except EventGemError as exc:
                emit({"window": w.index, "t_start_us": int(w.t_start_us), "error": str(exc)})
                i, busy = i + 1, False
                continue
            win = {"x": ev.x, "y": ev.y, "t": ev.t, "p": ev.p, "valid": ev.valid,
                   "t_len": np.int32(w.t_end_us - w.t_start_us)}
            if query.needs_t_norm:  # Tencode compat eventgem-0.1.0: float32 epoch ns, formed on the host
                win["t_norm"] = np.zeros(cap, np.float32)
                win["t_norm"][:len(w.events)] = tencode_compat_times(w.events.t)
            t2 = clock()
            timings = {}
            out = query(**win, **state, **bank_in, timings=timings, clock=clock)
            state = {k: out[k] for k in state}
            t3 = clock()
            best = int(out["indices"][0])
            rec = {"window": w.index, "t_start_us": int(w.t_start_us), "place": best,
                   "place_t_start_us": int(t_ref[best]), "score": float(out["scores"][0]),
                   "position": None if positions is None else [float(v) for v in positions[best]],
                   "latency_ms": (t3 - t0) * 1e3}
            emit(rec)
            busy = False
            secs["read"].append(read_s)
            secs["pad"].append(t2 - t1)
            for s in stage_names:
                secs[s].extend(timings[s])
            secs["query"].append(t3 - t2)
            secs["end_to_end"].append(t3 - t0)
            i += 1
    except KeyboardInterrupt:  # Ctrl-C ends a live run: report the window it was on, then the summary
        end = "interrupted"
        emit({"event": "interrupted", "window": w.index if busy else report.windows})
    if end is None:
        if max_windows is not None and report.windows >= max_windows:
            end = "max windows"
        else:
            end = getattr(source, "end_reason", None) or "end of file"
    mid = False
    if end not in ("max windows", "interrupted") and stream.last_t is not None and report.start_us is not None:
        part = report.start_us + report.windows * window_us
        mid = stream.last_t >= part
        if mid:
            emit({"event": "ended_mid_window", "window": report.windows, "t_start_us": int(part),
                  "last_t_us": int(stream.last_t), "events": report.after_last_window, "end": end,
                  "note": "a partial window is not a window (Event-LAB): not localised"})
    summary = latency_summary(secs, budget_s=window_us / 1e6)
    summary["filter"] = report.summary()
    summary["warmup_ms"] = warmup_s * 1e3
    summary.update(end=end, error=error, ended_mid_window=mid, partial_window_events=report.after_last_window if mid else 0,
                   stalls=stream.stalls, malformed_dropped={"backwards": stream.backwards,
                                                            "out_of_sensor": stream.out_of_sensor})
    return summary


def _flatbuffers(fn, *args):
    try:
        return fn(*args)
    except ImportError as exc:
        raise EventGemError(f"jax.export (de)serialization needs flatbuffers: pip install flatbuffers (a dependency of"
                            f" eventgem-jax; {exc})") from None


def _print_json(rec: dict) -> None:
    sys.stdout.write(json.dumps(rec) + "\n")
    sys.stdout.flush()


__all__ = [
    "Artefact",
    "Bank",
    "QueryChain",
    "QuerySpec",
    "Stage",
    "bank_inputs",
    "build_bank",
    "check_compatible",
    "check_inputs",
    "export_query",
    "latency_summary",
    "live_query",
    "load_bank",
    "localize",
    "query_spec",
    "save_artefact",
    "save_bank",
    "state_names",
]
