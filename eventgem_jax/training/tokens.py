"""The frozen ECDPT backbone's token grids of a traverse, cached on disk for GeM training.

A traverse's grids are (n, h, w, c) channels-last float16 (14 x 14 x 384 for the real model),
one per window, written once as ``NAME.npy`` with ``NAME.json`` beside it and memory-mapped
on later calls. GeM is computed from them in float32, so training sees float16-rounded
features (relative error <= 2^-11).

The cache is keyed exactly as the evaluation feature cache
(:mod:`eventgem_jax.pipeline.feature_cache`) keys its entries: the code version, the
weights' SHA-256 (:func:`eventgem_jax.checkpoint.weights_fingerprint`, so a re-conversion
into the same weights folder invalidates it), the representation, the window length, offset
and count, the hot-pixel list's SHA-256 and the events file's identity (resolved path, size,
modification time). Any difference recomputes the grids.
"""

from __future__ import annotations

import functools
import json
import os
import pathlib

import jax
import jax.numpy as jnp
import numpy as np
from flax import nnx

from eventgem_jax.checkpoint import weights_fingerprint
from eventgem_jax.errors import EventGemError
from eventgem_jax.frames.build import GLOBAL_SPEC, iter_frames
from eventgem_jax.fsutil import atomic_write_file
from eventgem_jax.models import ecdpt
from eventgem_jax.provenance import array_sha256, cache_record, file_identity

STAGE = "train-gem-tokens"


def token_inputs(traverse, weights_dir, *, window_us: int, max_windows: int | None = None, hot_pixels=None,
                 fingerprint: dict | None = None) -> dict:
    """What a traverse's token grids depend on (the evaluation cache's stage inputs, minus code).

    Args:
      traverse: an :class:`eventgem_jax.evaluation.datasets.Traverse` with an event file.
      weights_dir: the converted ECDPT weights folder.
      window_us, max_windows: the windows; the offset is the traverse's.
      hot_pixels: the hot-pixel list removed before the histograms (None: none).
      fingerprint: ``weights_fingerprint({"ecdpt": weights_dir})`` if already computed.
    """
    if traverse.events_path is None:
        raise EventGemError(f"traverse {traverse.name!r} has no event file: train-gem needs event recordings")
    return {"weights": fingerprint or weights_fingerprint({"ecdpt": weights_dir}),
            "representation": GLOBAL_SPEC.describe(), "window_us": int(window_us),
            "offset_us": traverse.offset_us, "max_windows": max_windows,
            "hot_pixels_sha256": array_sha256(hot_pixels), "events": file_identity(traverse.events_path),
            "time_unit": traverse.time_unit,
            "sensor_hw": None if traverse.sensor_hw is None else list(traverse.sensor_hw),
            "features": "backbone token grids, float16"}


@functools.partial(jax.jit, static_argnums=0)
def _forward(graphdef, state, x):
    # one compiled function per backbone structure, shared by the traverses of a run
    return nnx.merge(graphdef, state)(x).astype(jnp.float16)


def _key_record(inputs: dict) -> dict:
    key, full = cache_record(STAGE, inputs)
    return {"key": key, "inputs": full}


def token_grids(traverse, weights_dir, *, window_us: int, max_windows: int | None = None, hot_pixels=None,
                cache_path=None, inputs: dict | None = None, batch_size: int = 16,
                progress: bool = False, write: bool = True) -> np.ndarray:
    """(n, h, w, c) float16 backbone token grids of every window of a traverse, cached.

    The backbone (``EcdptGeM.backbone``: the features before GeM) runs under one jit per
    batch of ``batch_size`` windows (the last batch zero-padded to the same shape).

    Args:
      traverse, weights_dir, window_us, max_windows, hot_pixels: see :func:`token_inputs`.
      cache_path: a ``.npy`` path, or None for no cache. Its ``.json`` sibling holds the key.
      inputs: :func:`token_inputs` of the same arguments, if the caller already has them.
      write: store computed grids at ``cache_path`` (False: read a hit only; the processes of a
        distributed run other than 0 never write).

    Returns:
      the grids; a memory map of ``cache_path`` on a cache hit.
    """
    if inputs is None:
        inputs = token_inputs(traverse, weights_dir, window_us=window_us, max_windows=max_windows,
                              hot_pixels=hot_pixels)
    record = _key_record(inputs)
    if cache_path is not None:
        cache_path = os.fspath(cache_path)
        key_path = (cache_path[:-4] if cache_path.endswith(".npy") else cache_path) + ".json"
        if os.path.isfile(cache_path) and os.path.isfile(key_path):
            try:
                with open(key_path, encoding="utf-8") as f:
                    found = json.load(f).get("key")
            except (OSError, json.JSONDecodeError, AttributeError):
                found = None
            if found == record["key"]:
                return np.load(cache_path, mmap_mode="r")
    model, _ = ecdpt.load(weights_dir)
    graphdef, state = nnx.split(model.backbone)
    out = []
    for b in iter_frames(traverse.open_events(), GLOBAL_SPEC, window_us=window_us, offset_us=traverse.offset_us,
                         max_windows=max_windows, hot_pixels=hot_pixels, batch_size=batch_size, progress=progress):
        x = np.asarray(b.frames)
        n = len(x)
        if n < batch_size:  # one compiled shape
            x = np.concatenate([x, np.zeros((batch_size - n, *x.shape[1:]), x.dtype)])
        out.append(np.asarray(_forward(graphdef, state, x))[:n])
    if not out:
        raise EventGemError(f"traverse {traverse.name!r} has no windows")
    grids = np.concatenate(out)
    if cache_path is not None and write:
        os.makedirs(os.path.dirname(os.path.abspath(cache_path)), exist_ok=True)
        if os.path.isfile(key_path):
            os.remove(key_path)  # never a new key beside old grids, nor new grids beside an old key
        atomic_write_file(cache_path, lambda tmp: np.save(tmp, grids), suffix=".npy")
        text = json.dumps(record, indent=1, sort_keys=True)
        atomic_write_file(key_path, lambda tmp: pathlib.Path(tmp).write_text(text, encoding="utf-8"))
    return grids
