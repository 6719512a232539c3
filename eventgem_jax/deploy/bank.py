"""Reference banks: a reference traverse in, its places' features out.

A **bank** (``eventgem build-bank``) is a directory::

    BANK/bank.npz        descriptors (n, 384) float32 (superevent-gem, eventgem-se: (n, 128), the
                         SuperEvent GeM before whitening), t_start_us / t_end_us (n,) int64,
                         positions (n, D) float64 when a pose track was given, and as the
                         method needs keypoints (n, k, 2) / kp_descriptors (n, k, 256) / kp_valid
                         (n, k), depth (n, H, W), whiten_mean (1, 128) / whiten_components
                         (k, 128) / whiten_scale (k,) (the PCA whitening fitted on the bank)
    BANK/manifest.json   format, method, sensor (h, w), window settings, per model the weights
                         fingerprint, eventgem_jax and jax versions

written to a sibling temporary directory and renamed into place. :func:`bank_inputs` turns a
loaded bank into the query's bank inputs (:mod:`eventgem_jax.deploy.query`), the depth
thumbnails computed once.
"""

from __future__ import annotations

import dataclasses
import os

import numpy as np

from eventgem_jax.checkpoint import weights_fingerprint
from eventgem_jax.deploy.common import CHAINS, check_method, read_manifest, write_dir_atomic
from eventgem_jax.errors import EventGemError
from eventgem_jax.models import registry
from eventgem_jax.pipeline import runners as PL
from eventgem_jax.provenance import versions
from eventgem_jax.rerank.fusion import depth_thumbnails
from eventgem_jax.rerank.whitening import Whitening, fit_whitening, small_bank_warning
from eventgem_jax.rerank.whitening import whiten as whiten_descriptors

BANK_FORMAT = 1
BANK_FILE = "bank.npz"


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


def build_bank(source_factory, weights_root, *, method: str = "global", window_kw: dict, place=None,
               batch_size: int = 32, compat: str | None = "eventgem-0.1.0", whiten: bool = True) -> tuple[dict, dict]:
    """The reference traverse's features for ``method``; returns (arrays, manifest).

    ``window_kw``: :func:`eventgem_jax.frames.build.iter_frames` windowing options (``window_us``,
    ``offset_us``, ``max_windows``, ``hot_pixels``, ``max_capacity``); hot pixels apply to the
    global stage only, as in ``eventgem evaluate``. ``place``: ``(n_windows) -> ((n, D)
    positions, their record for the manifest)``, every window placed on a pose track (the
    command line places each centre time on a ``--pose`` CSV), or None. ``whiten``
    (superevent-gem, eventgem-se): fit the PCA whitening on the bank's GeM descriptors, as the
    authors do on the reference (False: store the identity transform, the authors' ``--gem-whiten``).
    """

    chain = check_method(method)
    dirs = PL.weights_dirs(weights_root, chain.models)
    timer = PL.Timed()
    src = source_factory()
    plain_kw = {**window_kw, "hot_pixels": None}
    window_us = window_kw.get("window_us") or 0
    whitening = None
    if chain.whitened:  # one SuperEvent forward: the GeM descriptors and the keypoints
        se = PL.superevent_sets(source_factory, dirs["superevent"], height=src.height, width=src.width,
                                window_kw=plain_kw, timer=timer)
        desc, starts, kps = se["gem"], se["t_start_us"], se["keypoints"]
        w, whitening = _whitening(desc, whiten)
    else:
        desc, starts = PL.global_descriptors(source_factory, dirs["ecdpt"], window_kw=window_kw, timer=timer,
                                             batch_size=batch_size)
    arrays = {"descriptors": desc.astype(np.float32), "t_start_us": starts.astype(np.int64),
              "t_end_us": (starts + window_us).astype(np.int64)}
    if chain.whitened:
        arrays.update(w.arrays())
        if chain.keypoints:
            arrays.update(keypoints=np.asarray(kps.keypoints), kp_descriptors=np.asarray(kps.descriptors),
                          kp_valid=np.asarray(kps.valid))
    elif chain.keypoints:
        kps, kstarts = PL.keypoint_sets(source_factory, dirs["superevent"], height=src.height, width=src.width,
                                        window_kw=plain_kw, timer=timer)
        if len(kstarts) != len(starts):
            raise EventGemError(f"{len(kstarts)} keypoint windows but {len(starts)} global windows")
        arrays.update(keypoints=np.asarray(kps.keypoints), kp_descriptors=np.asarray(kps.descriptors),
                      kp_valid=np.asarray(kps.valid))
    if chain.depth:
        depth = PL.depth_maps(source_factory, dirs["depthanyevent"], window_kw=plain_kw, timer=timer, compat=compat)
        if len(depth) != len(starts):
            raise EventGemError(f"{len(depth)} depth windows but {len(starts)} global windows")
        arrays["depth"] = depth.astype(np.float32)
    placed = None
    if place is not None:
        arrays["positions"], placed = place(len(starts))
    hp = window_kw.get("hot_pixels")
    manifest = {
        "kind": "bank", "format": BANK_FORMAT, "method": method,
        "sensor_hw": [int(src.height), int(src.width)], "size": len(starts),
        "descriptor_dim": int(desc.shape[1]),
        "window": {"window_us": window_us, "offset_us": window_kw.get("offset_us"),
                   "max_windows": window_kw.get("max_windows"),
                   "hot_pixels": 0 if hp is None else len(hp)},
        "depth_compat": compat if chain.depth else None, "whitening": whitening,
        "positions": placed,
        "weights": weights_fingerprint(dirs), "stage_seconds": timer.seconds, **versions(),
        "precision": registry.precision_record(),  # the networks' compute precision (eventgem_jax.precision)
    }
    return arrays, manifest


def _whitening(desc, whiten: bool):
    """(the bank's :class:`~eventgem_jax.rerank.whitening.Whitening`, its manifest record): fitted
    on the bank's own descriptors, or the identity (``whiten`` False)."""
    if not whiten:
        return Whitening.identity(desc.shape[1]), {"fitted": False, "components": int(desc.shape[1]),
                                                    "note": "off: cosine of the L2-normalised GeM descriptors"}
    w = fit_whitening(desc, warn=False)
    return w, {"fitted": True, "fitted_on": "this bank's descriptors", "windows": int(desc.shape[0]),
               "components": w.dim, "warning": small_bank_warning(*desc.shape)}


def save_bank(out, arrays: dict, manifest: dict, *, overwrite: bool = False) -> None:
    write_dir_atomic(out, {BANK_FILE: lambda p: np.savez(p, **arrays)}, manifest, overwrite=overwrite)


def load_bank(directory) -> Bank:
    man = read_manifest(directory, "bank", BANK_FORMAT)
    path = os.path.join(os.fspath(directory), BANK_FILE)
    try:
        with np.load(path, allow_pickle=False) as d:
            arrays = {k: d[k] for k in d.files}
    except (OSError, ValueError) as exc:
        raise EventGemError(f"{path}: unreadable bank ({exc})") from None
    if "descriptors" not in arrays or arrays["descriptors"].shape != (man["size"], man["descriptor_dim"]):
        raise EventGemError(f"{path}: descriptors do not match the manifest ({man['size']} x {man['descriptor_dim']})")
    return Bank(man, arrays)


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
    if CHAINS[bank.method].whitened:  # the bank whitened once, the transform padded to one shape
        w = Whitening.from_arrays(a, what=f"the {bank.method} bank")
        dim = a["descriptors"].shape[1]
        white = np.zeros((n, dim), np.float32)
        white[:, :w.dim] = np.asarray(whiten_descriptors(a["descriptors"], w))
        out = {"bank": pad(white, np.float32), "bank_valid": np.arange(size) < n, **w.padded(dim)}
    else:
        out = {"bank": pad(a["descriptors"], np.float32), "bank_valid": np.arange(size) < n}
    if CHAINS[bank.method].keypoints:
        out.update(bank_keypoints=pad(a["keypoints"], np.float32), bank_kp_descriptors=pad(a["kp_descriptors"], np.float32),
                   bank_kp_valid=pad(a["kp_valid"], bool))
    if CHAINS[bank.method].depth:  # the depth re-rank's reference thumbnails, computed once

        out["bank_depth_thumbs"] = pad(np.asarray(depth_thumbnails(a["depth"])), np.float32)
    return out


def bank_precision(bank: Bank) -> str:
    """The compute precision the bank's features were made at (a bank from before it was recorded: float32)."""
    return (bank.manifest.get("precision") or {}).get("name", "float32")


def check_compatible(bank: Bank, *, weights: dict, method: str, sensor_hw, what: str,
                     depth_compat: str | None = None, precision_name: str | None = None) -> None:
    """Refuses a bank built with other weights, another method, another sensor size, (the
    depth methods) another Tencode convention or (``precision_name`` given) another compute precision."""
    m = bank.manifest
    if precision_name is not None and bank_precision(bank) != precision_name:
        raise EventGemError(f"the bank was built at precision {bank_precision(bank)} but {what} computes at "
                            f"{precision_name}; build the bank and run the query with the same --precision")
    if m["method"] != method:
        raise EventGemError(f"the bank was built for method {m['method']!r} but {what} runs {method!r}")
    if CHAINS[method].depth and m.get("depth_compat") != depth_compat:
        raise EventGemError(f"the bank's depth maps use Tencode compat {m.get('depth_compat')!r} but {what} uses "
                            f"{depth_compat!r}; build both with the same --tencode setting")
    if list(m["sensor_hw"]) != list(sensor_hw):
        raise EventGemError(f"the bank's sensor is {m['sensor_hw'][1]}x{m['sensor_hw'][0]} but {what} expects "
                            f"{sensor_hw[1]}x{sensor_hw[0]}")
    mine = {k: v for k, v in m["weights"].items() if k in weights}
    if mine != {k: weights[k] for k in mine} or set(mine) != set(weights):
        raise EventGemError(f"the bank was built with other weights than {what} (weights SHA-256 differ: "
                            f"bank {m['weights']}, {what} {weights}); rebuild the bank with the same --weights")


__all__ = ["BANK_FILE", "BANK_FORMAT", "Bank", "bank_inputs", "build_bank", "check_compatible", "load_bank", "save_bank"]
