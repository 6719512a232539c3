"""Deployment: reference banks, ``jax.export`` artefacts, and the online localiser.

A **bank** (``eventgem build-bank``) is a directory::

    BANK/bank.npz        descriptors (n, 384) float32, t_start_us / t_end_us (n,) int64,
                         positions (n, D) float64 when a pose track was given, and as the
                         method needs keypoints (n, k, 2) / kp_descriptors (n, k, 256) / kp_valid
                         (n, k), depth (n, H, W)
    BANK/manifest.json   format, method, sensor (h, w), window settings, per model the weights
                         fingerprint, eventgem_jax and jax versions

An **artefact** (``eventgem export``) is a directory::

    ART/query.jaxexport  ``jax.export`` serialization of the per-window query function, with the
                         weights folded in as constants
    ART/manifest.json    format, method, sensor, capacity, bank size, top-k, platforms, the input
                         and output signature, the weights fingerprint

The query function maps one padded event window (``x, y`` int16, ``t`` int32 us since the
window start, ``p`` uint8, ``valid`` bool, each ``(capacity,)``; ``t_len`` int32 the window length
in us) and a bank (``bank`` (N, 384) float32, ``bank_valid`` (N,) bool, rows past the real bank
are padding; method ``eventgem`` also ``bank_keypoints`` (N, k, 2), ``bank_kp_descriptors``
(N, k, 256), ``bank_kp_valid`` (N, k)) to ``descriptor`` (384,), ``indices`` (top_k,) int32 and
``scores`` (top_k,) float32, best first: cosine similarity (``global``, ties to the lowest index
as ``lax.top_k``) or 1 - the keypoint-fused distance (``eventgem``). Running an artefact needs jax
(and flatbuffers, which ``jax.export`` serialization imports) only.

Both directories are written to a sibling temporary directory and renamed into place.
"""

from __future__ import annotations

import dataclasses
import json
import os
import shutil
import statistics
import sys
import tempfile
import time

import numpy as np

from eventgem_jax.errors import EventGemError

BANK_FORMAT = 1
ARTEFACT_FORMAT = 1
BANK_FILE = "bank.npz"
MANIFEST = "manifest.json"
FUNCTION_FILE = "query.jaxexport"
METHOD_MODELS = {"global": ("ecdpt",), "eventgem": ("ecdpt", "superevent"),
                 "eventgem-d": ("ecdpt", "superevent", "depthanyevent")}
EXPORT_METHODS = ("global", "eventgem")  # the methods `eventgem export` lowers so far
PLATFORMS = ("cpu", "cuda", "tpu", "rocm")


def _versions() -> dict:
    import jax

    from eventgem_jax import __version__

    return {"eventgem_jax": __version__, "jax": jax.__version__}


def weights_fingerprint(dirs: dict) -> dict:
    """``{model: {"source_sha256", "params_sha256"}}``: the converter's record of the source
    checkpoint (None for random-init weights) and a SHA-256 over the parameter files, so two
    different conversions never pass for the same weights."""
    from eventgem_jax.checkpoint import read_meta, sha256_tree

    out = {}
    for model, d in sorted(dirs.items()):
        meta = read_meta(d)
        out[model] = {"source_sha256": meta.get("source_sha256"),
                      "params_sha256": sha256_tree(os.path.join(os.fspath(d), "params"))}
    return out


def _check_method(method: str, allowed=tuple(METHOD_MODELS)) -> None:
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
    tmp = tempfile.mkdtemp(prefix=f".{os.path.basename(out)}.", dir=parent)
    try:
        for name, content in files.items():
            path = os.path.join(tmp, name)
            if callable(content):
                content(path)
            else:
                with open(path, "wb") as f:
                    f.write(content)
        if os.path.exists(out):
            shutil.rmtree(out)
        os.replace(tmp, out)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise


def _read_manifest(directory, kind: str, fmt: int) -> dict:
    path = os.path.join(os.fspath(directory), MANIFEST)
    if not os.path.isfile(path):
        raise EventGemError(f"{directory}: not an eventgem {kind} (no {MANIFEST})")
    try:
        with open(path, encoding="utf-8") as f:
            man = json.load(f)
    except (OSError, json.JSONDecodeError) as exc:
        raise EventGemError(f"{path}: unreadable manifest ({exc})") from None
    if man.get("kind") != kind:
        raise EventGemError(f"{directory}: holds an eventgem {man.get('kind')!r}, not a {kind}")
    if man.get("format") != fmt:
        raise EventGemError(f"{directory}: {kind} format {man.get('format')!r}, this version reads {fmt}")
    return man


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

    ``window_kw``: :func:`eventgem_jax.build.iter_frames` windowing options (``window_us``,
    ``offset_us``, ``max_windows``, ``hot_pixels``, ``max_capacity``); hot pixels apply to the
    global stage only, as in ``eventgem evaluate``. ``pose``: a
    :class:`~eventgem_jax.groundtruth.Pose` to place every window (centre time) on.
    """
    from eventgem_jax import pipeline as PL

    _check_method(method)
    dirs = PL.weights_dirs(weights_root, METHOD_MODELS[method])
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
        from eventgem_jax.groundtruth import frame_times, positions_at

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
        "weights": weights_fingerprint(dirs), "stage_seconds": timer.seconds, **_versions(),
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


def global_query_fn(model, *, height: int, width: int, top_k: int):
    """The pure per-window function of method ``global`` (see the module docstring), weights
    closed over. Shapes are those of its arguments; ``top_k`` <= the bank rows."""
    import jax
    import jax.numpy as jnp
    from flax import nnx

    from eventgem_jax import representations as R

    graphdef, state = nnx.split(model)

    def fn(x, y, t, p, valid, t_len, bank, bank_valid):
        del t, t_len  # the histogram ignores time; kept so every method shares one window signature
        h = R.histogram(x[None], y[None], p[None], valid[None], height=height, width=width)  # as iter_frames
        d = nnx.merge(graphdef, state)(jax.vmap(R.ecdpt_input)(h))[0]
        sim = jnp.einsum("rd,d->r", bank, d, precision=jax.lax.Precision.HIGHEST)
        sim = jnp.where(bank_valid, sim, -jnp.inf)  # padded bank rows never win
        scores, idx = jax.lax.top_k(sim, top_k)
        return {"descriptor": d, "indices": idx.astype(jnp.int32), "scores": scores}

    return fn


WINDOW_INPUTS = ("x", "y", "t", "p", "valid", "t_len")
BANK_INPUTS = {"global": ("bank", "bank_valid"),
               "eventgem": ("bank", "bank_valid", "bank_keypoints", "bank_kp_descriptors", "bank_kp_valid")}


def input_names(method: str) -> tuple[str, ...]:
    return WINDOW_INPUTS + BANK_INPUTS[method]


def input_signature(*, method: str = "global", capacity: int, bank_size: int, dim: int = 384,
                    kp: tuple[int, int] = (0, 0)) -> dict:
    """``{name: (shape, dtype)}`` of the query function's inputs (``kp``: keypoints per
    window and descriptor width, method eventgem)."""
    sig = {"x": ((capacity,), "int16"), "y": ((capacity,), "int16"), "t": ((capacity,), "int32"),
           "p": ((capacity,), "uint8"), "valid": ((capacity,), "bool"), "t_len": ((), "int32"),
           "bank": ((bank_size, dim), "float32"), "bank_valid": ((bank_size,), "bool")}
    if method == "eventgem":
        k, d = kp
        sig.update(bank_keypoints=((bank_size, k, 2), "float32"), bank_kp_descriptors=((bank_size, k, d), "float32"),
                   bank_kp_valid=((bank_size, k), "bool"))
    return sig


def eventgem_query_fn(ecdpt, superevent, *, height: int, width: int, top_k: int, rank=None):
    """Method ``eventgem``'s per-window function: the global shortlist of ``top_k`` re-ranked by
    SuperEvent keypoint inliers (``distance - alpha * inliers``), as
    :func:`eventgem_jax.pipeline.eventgem_rank` does for one query in a batch of one (same
    PRNG key). ``scores`` are 1 - fused distance, best first."""
    import jax
    from flax import nnx

    from eventgem_jax import keypoints as KP
    from eventgem_jax import representations as R
    from eventgem_jax import rerank as RR
    from eventgem_jax.pipeline import KEYPOINT_SPEC, RankConfig

    rank = rank or RankConfig()
    cfg = KEYPOINT_SPEC.mcts
    top, left, _, _ = R.crop_offsets(R.mcts_rows(height, cfg), width, cfg.crop_multiple)
    k_kp = KP.default_top_k(*R.mcts_output_hw(height, width, cfg))
    rcfg = RR.KeypointRerankConfig(ratio=rank.ratio, num_hypotheses=rank.hypotheses, threshold=rank.threshold_px,
                                   alpha=rank.alpha, top_k=top_k)
    g = global_query_fn(ecdpt, height=height, width=width, top_k=top_k)
    se_def, se_state = nnx.split(superevent)
    se_cfg = superevent.cfg

    def fn(x, y, t, p, valid, t_len, bank, bank_valid, bank_keypoints, bank_kp_descriptors, bank_kp_valid):
        glob = g(x, y, t, p, valid, t_len, bank, bank_valid)
        frame = R.mcts(x, y, t, p, valid, t_end=t_len, height=height, width=width, cfg=cfg)  # as iter_frames
        out = nnx.merge(se_def, se_state)(frame[None])
        q = KP.extract(out["prob"][0], out["descriptors_raw"][0], k=k_kp, offset=(top, left),
                       grid=se_cfg.grid_size, eps=se_cfg.descriptor_eps)
        dist = 1.0 - glob["scores"]  # the shortlist: top_k of the global similarity
        key = jax.random.fold_in(jax.random.key(rank.seed), 0)
        qset = RR.KeypointSet(q["keypoints"][None], q["descriptors"][None], q["valid"][None])
        refs = RR.KeypointSet(bank_keypoints, bank_kp_descriptors, bank_kp_valid)
        idx, d, _ = RR._rerank_keypoints(key, glob["indices"][None], dist[None], qset, refs, rcfg)
        return {"descriptor": glob["descriptor"], "indices": idx[0], "scores": 1.0 - d[0]}

    return fn, k_kp


def check_inputs(inputs: dict, signature: dict, *, what: str = "artefact") -> None:
    """Raises one line naming every input whose shape or dtype differs from ``signature``."""
    missing = [k for k in signature if k not in inputs]
    if missing:
        raise EventGemError(f"{what}: missing inputs {', '.join(missing)}")
    bad = []
    for k, (shape, dtype) in signature.items():
        a = inputs[k]
        if tuple(np.shape(a)) != tuple(shape) or np.dtype(a.dtype) != np.dtype(dtype):
            bad.append(f"{k} {tuple(np.shape(a))} {np.dtype(a.dtype)} (expected {tuple(shape)} {dtype})")
    if bad:
        raise EventGemError(f"{what}: inputs of another shape or dtype than it was exported for: {'; '.join(bad)} "
                            f"(re-export with --capacity / --bank-size to match)")


def _query_fn(dirs, *, method, sensor_hw, top_k, capacity, bank_size):
    """(pure query function, input signature) for ``method`` with the weights in ``dirs``."""
    from eventgem_jax.models.ecdpt import load_model

    h, w = sensor_hw
    ecdpt, _ = load_model(dirs["ecdpt"])
    dim = int(ecdpt.cfg.embed_dim)
    if method == "global":
        return (global_query_fn(ecdpt, height=h, width=w, top_k=top_k),
                input_signature(capacity=capacity, bank_size=bank_size, dim=dim))
    from eventgem_jax.models.superevent import load

    se = load(dirs["superevent"])
    fn, k_kp = eventgem_query_fn(ecdpt, se, height=h, width=w, top_k=top_k)
    return fn, input_signature(method=method, capacity=capacity, bank_size=bank_size, dim=dim,
                               kp=(k_kp, int(se.cfg.descriptor_size)))


def export_query(weights_root, *, method: str = "global", sensor_hw: tuple[int, int], capacity: int,
                 bank_size: int, top_k: int = 50, platforms=("cpu",)) -> tuple[bytes, dict]:
    """``jax.export`` of the per-window query function; returns (serialized bytes, manifest)."""
    import jax

    from eventgem_jax import pipeline as PL

    _check_method(method, EXPORT_METHODS)
    platforms = tuple(platforms)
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
    dirs = PL.weights_dirs(weights_root, METHOD_MODELS[method])
    fn, sig = _query_fn(dirs, method=method, sensor_hw=(h, w), top_k=top_k, capacity=capacity, bank_size=bank_size)
    args = [jax.ShapeDtypeStruct(s, np.dtype(d)) for s, d in sig.values()]
    try:
        exp = jax.export.export(jax.jit(fn), platforms=platforms)(*args)
    except Exception as exc:  # noqa: BLE001 - lowering errors come in many types
        raise EventGemError(f"cannot lower the {method} query for {', '.join(platforms)}: {exc}") from None
    dim = sig["bank"][0][1]
    outs = {k: [list(v.shape), str(v.dtype)] for k, v in
            zip(("descriptor", "indices", "scores"), jax.tree.leaves(exp.out_avals))}
    manifest = {
        "kind": "artefact", "format": ARTEFACT_FORMAT, "method": method, "sensor_hw": [int(h), int(w)],
        "capacity": int(capacity), "bank_size": int(bank_size), "top_k": int(top_k), "descriptor_dim": dim,
        "platforms": list(exp.platforms), "inputs": {k: [list(s), d] for k, (s, d) in sig.items()},
        "input_order": list(input_names(method)), "outputs": outs, "weights": weights_fingerprint(dirs), **_versions(),
    }
    return bytes(_flatbuffers(exp.serialize)), manifest


def save_artefact(out, blob: bytes, manifest: dict, *, overwrite: bool = False) -> None:
    _write_dir_atomic(out, {FUNCTION_FILE: blob, MANIFEST: json.dumps(manifest, indent=2, sort_keys=True).encode()},
                      overwrite=overwrite)


class Artefact:
    """A loaded artefact: ``artefact(**inputs)`` checks every shape and dtype against the
    manifest, then runs the deserialized function. Needs jax only."""

    def __init__(self, directory):
        import jax

        self.manifest = _read_manifest(directory, "artefact", ARTEFACT_FORMAT)
        self.directory = os.fspath(directory)
        path = os.path.join(self.directory, FUNCTION_FILE)
        try:
            with open(path, "rb") as f:
                self.exported = _flatbuffers(jax.export.deserialize, bytearray(f.read()))
        except EventGemError:
            raise
        except Exception as exc:  # noqa: BLE001 - a damaged blob fails deep inside jax
            raise EventGemError(f"{path}: unreadable exported function ({exc})") from None
        backend = jax.default_backend()
        if backend not in self.exported.platforms:
            raise EventGemError(f"{self.directory}: exported for {', '.join(self.exported.platforms)}, "
                                f"not this {backend} backend (re-export with --platforms {backend})")
        self.signature = {k: (tuple(s), d) for k, (s, d) in self.manifest["inputs"].items()}
        self._call = jax.jit(self.exported.call)

    def __call__(self, **inputs) -> dict:
        check_inputs(inputs, self.signature, what=self.directory)
        out = self._call(*(inputs[k] for k in self.manifest["input_order"]))
        return {k: np.asarray(v) for k, v in out.items()}


def live_query(weights_root, *, sensor_hw: tuple[int, int], top_k: int, method: str = "global"):
    """The same query function, jit-compiled from the Python model code (``--weights``);
    recompiles per event-capacity bucket. Returns (call, weights fingerprint)."""
    import jax

    from eventgem_jax import pipeline as PL

    _check_method(method, EXPORT_METHODS)
    dirs = PL.weights_dirs(weights_root, METHOD_MODELS[method])
    fn, _ = _query_fn(dirs, method=method, sensor_hw=sensor_hw, top_k=top_k, capacity=1, bank_size=top_k)
    fn = jax.jit(fn)
    names = input_names(method)

    def call(**inputs):
        out = fn(*(inputs[k] for k in names))
        return {k: np.asarray(v) for k, v in out.items()}

    return call, weights_fingerprint(dirs)


# --------------------------------------------------------------------------- the localiser


def check_compatible(bank: Bank, *, weights: dict, method: str, sensor_hw, what: str) -> None:
    """Refuses a bank built with other weights, another method or another sensor size."""
    m = bank.manifest
    if m["method"] != method:
        raise EventGemError(f"the bank was built for method {m['method']!r} but {what} runs {method!r}")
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
      source: an :class:`~eventgem_jax.readers.EventSource`, a file or a live
        :class:`~eventgem_jax.readers.NetworkSource`.
      bank: the reference :class:`Bank` (method ``global`` or ``eventgem``).
      query: ``query(**inputs) -> {"indices", "scores", ...}`` (an :class:`Artefact` or
        :func:`live_query`'s function).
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
      the latency summary (:func:`latency_summary`) plus ``end`` ("end of file",
      "disconnected", "stall abort", "max windows", "error", "interrupted"), ``error`` (the
      message, or None), ``ended_mid_window``, ``partial_window_events``, ``stalls`` and
      ``malformed_dropped`` ({"backwards"}; {"out_of_sensor"} counted, dropped by the
      windowing as for files, also in ``filter``). Windows the capacity cannot hold are
      reported through ``emit`` as ``{"window": i, "error": ...}`` and skipped; timestamps
      that go backwards as ``{"event": "malformed", ...}`` and dropped; a reader error as
      ``{"event": "error", "message"}``, ending the stream; a trailing partial window (not a
      window, as in Event-LAB) as ``{"event": "ended_mid_window", ...}``; Ctrl-C as
      ``{"event": "interrupted", "window"}`` (the window in progress, not localised). For a
      live source the read stage runs from when the localiser takes the packet that completes
      the window (the wait for the sender excluded).
    """
    from eventgem_jax.windows import (
        MIN_CAPACITY,
        FilterReport,
        bucket_capacity,
        pad_window,
        time_windows,
    )

    emit = emit or _print_json
    size = bank.size if bank_size is None else bank_size
    bank_in = bank_inputs(bank, size)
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

    secs = {"read": [], "pad": [], "query": [], "end_to_end": []}
    # Compile before the stream starts, so the first window's latency is a steady-state one.
    tw = clock()
    c = capacity if capacity is not None else MIN_CAPACITY
    empty = {"x": np.zeros(c, np.int16), "y": np.zeros(c, np.int16), "t": np.zeros(c, np.int32), "p": np.zeros(c, np.uint8),
                 "valid": np.zeros(c, bool), "t_len": np.int32(window_us)}
    query(**empty, **bank_in)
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
            t2 = clock()
            out = query(x=ev.x, y=ev.y, t=ev.t, p=ev.p, valid=ev.valid, t_len=np.int32(w.t_end_us - w.t_start_us),
                        **bank_in)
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
    "bank_inputs",
    "build_bank",
    "check_compatible",
    "check_inputs",
    "eventgem_query_fn",
    "export_query",
    "global_query_fn",
    "input_signature",
    "latency_summary",
    "live_query",
    "load_bank",
    "localize",
    "save_artefact",
    "save_bank",
    "weights_fingerprint",
]
