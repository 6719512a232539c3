"""The versions a result was made with, recorded in every results file, bank and artefact, and
the key of every on-disk cache (features, token grids, trained LENS models).

:func:`cache_record` is the one helper every cache keys itself with: the SHA-256 of a canonical
JSON of the cache's inputs plus :func:`code_version`, a SHA-256 over every ``.py`` file of the
whole ``eventgem_jax`` package (an edit to ``models/``, ``frames/``, ``stages/``, ``rerank/``,
``events/`` or anywhere else recomputes). The converter (``weights_convert``) is not hashed: what
it writes enters a key by content, the converted parameters' SHA-256
(:func:`eventgem_jax.checkpoint.weights_fingerprint`).
"""

from __future__ import annotations

import functools
import hashlib
import importlib
import json
import pathlib

import jax
import numpy as np

from eventgem_jax import __version__
from eventgem_jax.errors import EventGemError
from eventgem_jax.models import registry

# The package root: this module sits at its top.
PACKAGE_DIR = pathlib.Path(__file__).resolve().parent
# Bumped when a cache's on-disk layout changes.
CACHE_FORMAT = 1

# Libraries whose versions results.json records beside eventgem_jax and jax.
EVALUATION_LIBRARIES = ("numpy", "h5py", "cv2", "matplotlib", "pyarrow")


def versions(*libraries: str) -> dict:
    """``{"eventgem_jax": ..., "jax": ..., library: version or None}`` (None: not installed)."""
    out = {"eventgem_jax": __version__}
    for mod in ("jax",) + tuple(libraries):
        try:
            out[mod] = importlib.import_module(mod).__version__
        except Exception:  # noqa: BLE001 - optional packages fail to import in many ways
            out[mod] = None
    return out


@functools.lru_cache(maxsize=1)
def code_version() -> dict:
    """The code a cached result comes from: eventgem_jax's version, a SHA-256 over the relative
    path and bytes of every ``.py`` file of the package (all subpackages), jax's version and
    :data:`CACHE_FORMAT`."""
    h = hashlib.sha256()
    for p in sorted(PACKAGE_DIR.rglob("*.py")):
        h.update(p.relative_to(PACKAGE_DIR).as_posix().encode() + b"\0" + p.read_bytes())
    return {"eventgem_jax": __version__, "source_sha256": h.hexdigest(), "jax": jax.__version__,
            "format": CACHE_FORMAT}


def digest(doc) -> str:
    """SHA-256 of a canonical JSON (sorted keys, no spaces) of ``doc``."""
    return hashlib.sha256(json.dumps(doc, sort_keys=True, separators=(",", ":")).encode()).hexdigest()


def cache_record(kind: str, inputs: dict, *, networks: bool = True) -> tuple[str, dict]:
    """(key, full inputs) of a cache entry: ``inputs`` plus ``{"stage": kind, "code":
    code_version(), "precision": ...}``, keyed by :func:`digest`. Every cache of the package keys
    itself so. The networks' compute precision (:func:`eventgem_jax.precision.current`) is in
    the key of every entry the networks compute: a bfloat16 run never reads float32 features, nor
    the reverse. ``networks=False``: an entry no ``--precision`` network computes (a trained
    LENS model), which both precisions share."""
    full = {"stage": kind, "code": code_version(), **inputs}
    if networks:
        full["precision"] = registry.precision_record()
    return digest(full), full


def file_identity(path) -> dict:
    """Resolved path, size and mtime (ns) of a file: its identity in the key (content is not hashed)."""
    p = pathlib.Path(path).resolve()
    try:
        st = p.stat()
    except OSError as exc:
        raise EventGemError(f"{p}: cannot stat the events file ({exc.strerror})") from None
    return {"path": str(p), "size": int(st.st_size), "mtime_ns": int(st.st_mtime_ns)}


def array_sha256(a) -> str | None:
    """SHA-256 of an array's dtype, shape and bytes (None for None)."""
    if a is None:
        return None
    a = np.ascontiguousarray(a)
    return hashlib.sha256(f"{a.dtype.str}{a.shape}".encode() + a.tobytes()).hexdigest()
