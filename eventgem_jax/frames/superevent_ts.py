"""Reader for SuperEvent's own sparse MCTS files (``time_surfaces/*.npz``), without trusting pickle.

Layout (SuperEvent ``data_preparation/util/data_io.py::save_ts_sparse``): an .npz of four
object arrays ``data``, ``indices``, ``indptr``, ``shapes``; entry i is channel i as a CSR
matrix (rows = sensor rows). SuperEvent reads it with ``allow_pickle=True``, which would run
any code a crafted file carries. Here each object array is unpickled by an unpickler that
can build numpy arrays and dtypes and nothing else, and the result is checked to hold only
plain numeric arrays and integers.

Decoded as SuperEvent's ``load_ts_sparse`` does: per channel
``csr_matrix(...).astype(float).toarray()`` (duplicates summed in float64), channels stacked
last, then float32: (H, W, 10) NHWC, channels [neg x5, pos x5] at tau = 1, 3, 10, 30, 100 ms.
"""

from __future__ import annotations

import importlib
import os
import pickle
import zipfile

import numpy as np

from eventgem_jax.errors import EventGemError

TS_KEYS = ("data", "indices", "indptr", "shapes")

_ALLOWED = {
    ("numpy.core.multiarray", "_reconstruct"),
    ("numpy._core.multiarray", "_reconstruct"),
    ("numpy", "ndarray"),
    ("numpy", "dtype"),
    ("numpy.core.multiarray", "scalar"),
    ("numpy._core.multiarray", "scalar"),
}


class _ArrayOnlyUnpickler(pickle.Unpickler):
    def find_class(self, module, name):
        if (module, name) not in _ALLOWED:
            raise pickle.UnpicklingError(f"refusing to load {module}.{name}")

        return getattr(importlib.import_module(module), name)


def _read_member(z: zipfile.ZipFile, name: str, path: str):
    with z.open(name) as f:
        version = np.lib.format.read_magic(f)
        if version == (1, 0):
            _, _, dtype = np.lib.format.read_array_header_1_0(f)
        elif version == (2, 0):
            _, _, dtype = np.lib.format.read_array_header_2_0(f)
        else:
            raise EventGemError(f"{path}: {name} has unsupported .npy version {version}")
        if dtype.hasobject:
            try:
                arr = _ArrayOnlyUnpickler(f).load()
            except (pickle.UnpicklingError, EOFError, AttributeError, TypeError, ValueError) as exc:
                raise EventGemError(f"{path}: {name} refused: not plain numpy arrays ({exc})") from None
        else:
            arr = None
    if arr is None:
        with z.open(name) as f:
            arr = np.lib.format.read_array(f, allow_pickle=False)
    if not isinstance(arr, np.ndarray):
        raise EventGemError(f"{path}: {name} is a {type(arr).__name__}, not an array")
    return arr


def _plain(obj, path, what):
    if isinstance(obj, (int, np.integer)):
        return obj
    if isinstance(obj, np.ndarray) and obj.dtype.kind in "biuf":
        return obj
    raise EventGemError(f"{path}: {what} holds a {type(obj).__name__}"
                        f"{'' if not isinstance(obj, np.ndarray) else ' of ' + str(obj.dtype)}, not a numeric array")


def is_time_surface_file(path) -> bool:
    """True if ``path`` is an .npz with exactly SuperEvent's sparse time-surface members."""
    try:
        with zipfile.ZipFile(path) as z:
            return sorted(n.removesuffix(".npy") for n in z.namelist()) == sorted(TS_KEYS)
    except (OSError, zipfile.BadZipFile):
        return False


def load_time_surface(path) -> np.ndarray:
    """One SuperEvent time-surface file -> (H, W, C) float32 NHWC."""
    path = os.fspath(path)
    try:
        z = zipfile.ZipFile(path)
    except (OSError, zipfile.BadZipFile) as exc:
        raise EventGemError(f"{path}: not a readable .npz ({exc})") from None
    with z:
        names = {n.removesuffix(".npy"): n for n in z.namelist()}
        missing = [k for k in TS_KEYS if k not in names]
        if missing:
            raise EventGemError(f"{path}: not a SuperEvent time-surface file (missing {', '.join(missing)})")
        raw = {k: _read_member(z, names[k], path) for k in TS_KEYS}
    n = len(raw["data"])
    if not (len(raw["indices"]) == len(raw["indptr"]) == len(raw["shapes"]) == n) or n == 0:
        raise EventGemError(f"{path}: data/indices/indptr/shapes disagree on the channel count")
    channels = []
    for i in range(n):
        data = np.asarray(_plain(raw["data"][i], path, f"data[{i}]"), np.float64).ravel()
        indices = np.asarray(_plain(raw["indices"][i], path, f"indices[{i}]")).astype(np.int64).ravel()
        indptr = np.asarray([_plain(v, path, f"indptr[{i}]") for v in np.ravel(raw["indptr"][i])], np.int64)
        shape = tuple(int(_plain(v, path, f"shapes[{i}]")) for v in np.ravel(raw["shapes"][i]))
        if len(shape) != 2 or len(indptr) != shape[0] + 1 or indptr[0] != 0 or indptr[-1] != len(data) \
                or len(indices) != len(data) or np.any(np.diff(indptr) < 0) \
                or (len(indices) and (indices.min() < 0 or indices.max() >= shape[1])):
            raise EventGemError(f"{path}: channel {i} is not a valid CSR matrix")
        rows = np.repeat(np.arange(shape[0]), np.diff(indptr))
        dense = np.zeros(shape, np.float64)
        np.add.at(dense, (rows, indices), data)  # toarray() sums duplicate entries
        channels.append(dense)
    if len({c.shape for c in channels}) != 1:
        raise EventGemError(f"{path}: channels have different shapes")
    return np.stack(channels, axis=2).astype(np.float32)
