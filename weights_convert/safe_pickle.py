"""A restricted reader for torch checkpoints that pickle more than tensors (AP-GeM's sklearn PCA).

``torch.load(weights_only=True)`` refuses ``Resnet-101-AP-GeM.pt`` because its ``pca`` entry is
a pickled ``sklearn.decomposition.PCA``; a plain ``pickle.load`` (what the authors' loader
does) would run whatever the file names. This reader admits only the globals needed to
rebuild what such a file holds and builds nothing else:

* torch tensors (``torch._utils._rebuild_tensor_v2`` / ``_rebuild_tensor`` /
  ``_rebuild_parameter`` on ``torch.*Storage`` persistent ids), returned as numpy arrays;
* ``collections.OrderedDict`` and ``_codecs.encode`` (str -> latin-1 bytes only: how protocol 2
  spells a bytes object);
* numpy arrays and scalars (``_reconstruct``, ``ndarray``, ``dtype``, ``scalar``; object
  dtypes refused);
* ``sklearn.decomposition.{pca,_pca}.PCA``, rebuilt as a :class:`PCAFields` holding only the
  fields the whitening reads (``mean_``, ``components_``, ``explained_variance_``, ``whiten``
  and plain bookkeeping values); scikit-learn is not needed.

Any other global stops loading with a :class:`ConversionError` naming it, before anything it
names is called. Both torch formats are read: the zip archive (torch >= 1.6) and the legacy
sequence of pickles followed by raw storages. Torch itself is not needed either.
"""

from __future__ import annotations

import collections
import io
import os
import pickle
import struct
import zipfile

import numpy as np

from weights_convert.core import ConversionError

_STORAGE_DTYPES = {
    "FloatStorage": np.float32, "DoubleStorage": np.float64, "HalfStorage": np.float16,
    "LongStorage": np.int64, "IntStorage": np.int32, "ShortStorage": np.int16, "CharStorage": np.int8,
    "ByteStorage": np.uint8, "BoolStorage": np.bool_,
}
_LEGACY_MAGIC = 0x1950A86A20F9469CFC6C
_PCA_FIELDS = ("mean_", "components_", "explained_variance_", "explained_variance_ratio_", "singular_values_",
               "noise_variance_", "whiten", "n_components", "n_components_", "n_features_in_", "n_features_",
               "n_samples_", "copy", "svd_solver", "tol", "iterated_power", "random_state", "_sklearn_version",
               "power_iteration_normalizer", "n_oversamples", "_fit_svd_solver")


class _StorageType:
    def __init__(self, name):
        self.name, self.dtype = name, np.dtype(_STORAGE_DTYPES[name])


class PCAFields:
    """What a pickled sklearn PCA leaves after restricted loading: its plain fields, nothing callable."""

    def __setstate__(self, state):
        if not isinstance(state, dict):
            raise ConversionError(f"PCA state is a {type(state).__name__}, not a dict")
        for k, v in state.items():
            if k in _PCA_FIELDS and (v is None or isinstance(v, (np.ndarray, np.generic, int, float, str, bool))):
                self.__dict__[k] = v


def _reconstruct(subtype, shape, dtype):
    if subtype is not np.ndarray:
        raise ConversionError(f"refused: numpy _reconstruct of {subtype!r}")
    return np.ndarray.__new__(np.ndarray, shape, _safe_dtype(dtype))


def _safe_dtype(d, *args):
    dt = np.dtype(d)
    if dt.hasobject:
        raise ConversionError("refused: a numpy array of Python objects")
    return dt


def _numpy_dtype(*args):
    return _safe_dtype(np.dtype(*args))


def _scalar(dtype, data=None):
    dt = _safe_dtype(dtype)
    return np.frombuffer(data, dt, count=1)[0]


def _rebuild_tensor(storage, offset, size, stride, *_rest):
    size, stride = tuple(size), tuple(stride)
    if not isinstance(storage, np.ndarray):
        raise ConversionError("refused: a tensor without a storage")
    item = storage.dtype.itemsize
    if any(s < 0 for s in size + stride):
        raise ConversionError("refused: a tensor with a negative size or stride")
    need = offset + sum((n - 1) * s for n, s in zip(size, stride)) + 1 if all(size) else offset
    if need > storage.size:
        raise ConversionError(f"refused: a tensor view reaches past its storage ({need} > {storage.size})")
    return np.lib.stride_tricks.as_strided(storage[offset:], shape=size, strides=tuple(s * item for s in stride))


def _latin1_bytes(text, encoding="latin1"):
    """``_codecs.encode``, as protocol-2 pickles spell a bytes object; only str -> latin-1 bytes."""
    if not isinstance(text, str) or encoding not in ("latin1", "latin-1"):
        raise ConversionError("refused: _codecs.encode other than str -> latin1 bytes")
    return text.encode("latin1")


def _rebuild_parameter(data, *_rest):
    return data


_ALLOWED = {
    ("collections", "OrderedDict"): collections.OrderedDict,
    ("_codecs", "encode"): _latin1_bytes,
    ("torch._utils", "_rebuild_tensor_v2"): _rebuild_tensor,
    ("torch._utils", "_rebuild_tensor"): _rebuild_tensor,
    ("torch._utils", "_rebuild_parameter"): _rebuild_parameter,
    ("numpy.core.multiarray", "_reconstruct"): _reconstruct,
    ("numpy._core.multiarray", "_reconstruct"): _reconstruct,
    ("numpy.core.multiarray", "scalar"): _scalar,
    ("numpy._core.multiarray", "scalar"): _scalar,
    ("numpy", "ndarray"): np.ndarray,
    ("numpy", "dtype"): _numpy_dtype,
    ("sklearn.decomposition.pca", "PCA"): PCAFields,
    ("sklearn.decomposition._pca", "PCA"): PCAFields,
}
_ALLOWED.update({("torch", name): _StorageType(name) for name in _STORAGE_DTYPES})


class _Unpickler(pickle.Unpickler):
    def __init__(self, f, storage_loader):
        super().__init__(f)
        self._load_storage = storage_loader

    def find_class(self, module, name):
        try:
            return _ALLOWED[(module, name)]
        except KeyError:
            raise ConversionError(f"refused: the checkpoint's pickle names {module}.{name}, which is not a tensor, "
                                  f"array or PCA field (it may try to run code); nothing was executed") from None

    def persistent_load(self, pid):
        if not (isinstance(pid, tuple) and pid and pid[0] == "storage" and isinstance(pid[1], _StorageType)):
            raise ConversionError(f"refused: unknown persistent id {str(pid)[:60]}")
        return self._load_storage(pid)


def _load_zip(path, zf: zipfile.ZipFile):
    names = zf.namelist()
    pkl = [n for n in names if n.endswith("data.pkl")]
    if len(pkl) != 1:
        raise ConversionError(f"{path}: not a torch checkpoint archive (no single data.pkl)")
    prefix = pkl[0][: -len("data.pkl")]
    byteorder = prefix + "byteorder"
    if byteorder in names and zf.read(byteorder).strip() not in (b"little", b""):
        raise ConversionError(f"{path}: a big-endian checkpoint is not supported")
    cache = {}

    def storage(pid):
        _, st, key, _location, numel = pid[:5]
        if key not in cache:
            try:
                raw = zf.read(f"{prefix}data/{key}")
            except KeyError:
                raise ConversionError(f"{path}: storage {key} is missing from the archive") from None
            arr = np.frombuffer(raw, st.dtype)
            if arr.size < int(numel):
                raise ConversionError(f"{path}: storage {key} is truncated")
            cache[key] = arr
        return cache[key]

    return _Unpickler(io.BytesIO(zf.read(pkl[0])), storage).load()


def _load_legacy(path, f):
    def plain(pid):
        raise ConversionError(f"{path}: unexpected storage in a legacy header")

    if _Unpickler(f, plain).load() != _LEGACY_MAGIC:
        raise ConversionError(f"{path}: not a torch checkpoint (bad magic number)")
    _Unpickler(f, plain).load()  # protocol version
    info = _Unpickler(f, plain).load()
    if isinstance(info, dict) and not info.get("little_endian", True):
        raise ConversionError(f"{path}: a big-endian checkpoint is not supported")
    storages = {}

    def storage(pid):
        _, st, key, _location, size, view = pid[:6]
        if key not in storages:
            storages[key] = np.empty(int(size), st.dtype)
        base = storages[key]
        if view is not None:
            _view_key, off, vsize = view
            return base[off:off + vsize]
        return base

    result = _Unpickler(f, storage).load()
    keys = _Unpickler(f, plain).load()
    for key in keys:
        if key not in storages:
            raise ConversionError(f"{path}: storage {key} listed but never used")
        buf = storages[key]
        head = f.read(8)
        if len(head) != 8:
            raise ConversionError(f"{path}: truncated storage {key}")
        (n,) = struct.unpack("<q", head)
        if n != buf.size:
            raise ConversionError(f"{path}: storage {key} holds {n} elements, expected {buf.size}")
        got = f.readinto(memoryview(buf).cast("B"))
        if got != buf.nbytes:
            raise ConversionError(f"{path}: truncated storage {key}")
    return result


def _materialise(obj):
    """Copies every array view out of its storage (so storages can be freed and views are writeable)."""
    if isinstance(obj, dict):
        return type(obj)((k, _materialise(v)) for k, v in obj.items()) if isinstance(obj, collections.OrderedDict) \
            else {k: _materialise(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return type(obj)(_materialise(v) for v in obj)
    if isinstance(obj, np.ndarray):
        return np.array(obj)
    if isinstance(obj, PCAFields):
        for k, v in list(obj.__dict__.items()):
            obj.__dict__[k] = _materialise(v)
    return obj


def load(path):
    """Loads a torch checkpoint with the restricted unpickler; tensors come back as numpy arrays."""
    path = os.fspath(path)
    if not os.path.isfile(path):
        raise ConversionError(f"{path}: no such checkpoint file")
    try:
        if zipfile.is_zipfile(path):
            with zipfile.ZipFile(path) as zf:
                return _materialise(_load_zip(path, zf))
        with open(path, "rb") as f:
            return _materialise(_load_legacy(path, f))
    except ConversionError:
        raise
    except (pickle.UnpicklingError, EOFError, ValueError, TypeError, AttributeError, IndexError, KeyError,
            struct.error, zipfile.BadZipFile, OSError) as exc:
        first = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        raise ConversionError(f"{path}: unreadable or truncated checkpoint ({first})") from None
