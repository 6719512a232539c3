"""The versions a result was made with, recorded in every results file, bank and artefact."""

from __future__ import annotations

import importlib

from eventgem_jax import __version__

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
