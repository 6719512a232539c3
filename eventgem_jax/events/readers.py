"""Streaming event readers.

``open_events(path)`` returns an :class:`EventSource`; ``source.chunks()`` yields
:class:`~eventgem_jax.events.container.Events` chunks of bounded size in file order, so a multi-GB
recording is never held in memory whole. Supported formats:

=========  =====================================================  ===========================
format     files                                                  raw time unit (``auto``)
=========  =====================================================  ===========================
npz        ``.npz`` with fields x, y, t, p (aliases below)         us (s if float, ns if > 1e17)
npy        ``.npy`` structured array with fields x, y, t, p        as npz
hdf5       ``.h5``/``.hdf5``: an ``events`` group or the root,     ns (Brisbane-Event-VPR /
           datasets x, y, t, p (aliases below)                     Event-LAB); s if float
aedat4     AEDAT 4.0 (DV), decoded by the ``aedat`` package        us
evt2       Prophesee EVT 2.0 ``.raw`` (:mod:`.evt2`)               us
evt3       Prophesee EVT 3.0 ``.raw`` (:mod:`.evt3`)               us
rosbag     ROS 1 ``.bag``, ROS 2 bag folder / ``.db3`` / ``.mcap``  us (the events' own times)
           (:mod:`.bags`, read with ``rosbags``)
text       ``.txt``: one ``t x y p`` per line, ``#`` comments,     s if the column has a '.',
           optional first line ``width height``                    else us
=========  =====================================================  ===========================

Field aliases: x: x, xs; y: y, ys; t: t, ts, timestamp(s); p: p, ps, polarity, polarities.
Polarity is normalised to {0 = negative, 1 = positive} (bool, {0,1} and {-1,+1} accepted).

Corrupt, truncated or malformed files raise :class:`~eventgem_jax.errors.EventGemError`
with a one-line message naming the file.

A live stream, ``tcp://HOST:PORT``, is opened by :func:`eventgem_jax.events.live.open_network`;
it can be read once only, so :func:`open_events` refuses it.
"""

from __future__ import annotations

import importlib
import os
import re
import zipfile
from collections.abc import Iterator

import aedat
import h5py
import numpy as np

from eventgem_jax.errors import EventGemError
from eventgem_jax.events.container import TIME_UNITS, Events, detect_time_unit, make_events, to_microseconds

DEFAULT_CHUNK = 1_000_000
FORMATS = ("auto", "npz", "npy", "hdf5", "aedat4", "evt2", "evt3", "rosbag", "text")

FIELD_ALIASES = {
    "x": ("x", "xs", "x_coordinates"),   # x_coordinates / y_coordinates: NSAVP's layout
    "y": ("y", "ys", "y_coordinates"),
    "t": ("t", "ts", "timestamp", "timestamps"),
    "p": ("p", "ps", "polarity", "polarities", "pol"),
}

_EXTENSIONS = {".npz": "npz", ".npy": "npy", ".h5": "hdf5", ".hdf5": "hdf5", ".hdf": "hdf5", ".aedat4": "aedat4",
               ".raw": "evt2", ".txt": "text", ".bag": "rosbag", ".db3": "rosbag", ".mcap": "rosbag"}


def _fail(path, msg: str) -> EventGemError:
    return EventGemError(f"{os.fspath(path)}: {msg}")


def _raw_version(path) -> str:
    """``evt3`` for a Prophesee RAW whose header says EVT 3.0, else ``evt2`` (checked there)."""
    with open(path, "rb") as f:
        head = f.read(8192).decode("latin-1")
    return "evt3" if re.search(r"^% evt 3\.0\b|^% format EVT3\b", head, re.M | re.I) else "evt2"


def detect_format(path) -> str:
    """Format from the extension, else from the file's first bytes (a folder: a ROS 2 bag)."""
    if os.path.isdir(path):
        return "rosbag"
    ext = os.path.splitext(os.fspath(path))[1].lower()
    if ext in _EXTENSIONS:
        return _raw_version(path) if _EXTENSIONS[ext] == "evt2" else _EXTENSIONS[ext]
    with open(path, "rb") as f:
        head = f.read(16)
    if head.startswith(b"#ROSBAG V2.0"):
        return "rosbag"
    if head.startswith(b"\x89HDF\r\n\x1a\n"):
        return "hdf5"
    if head.startswith(b"#!AER-DAT4"):
        return "aedat4"
    if head.startswith(b"PK"):
        return "npz"
    if head.startswith(b"\x93NUMPY"):
        return "npy"
    if head.startswith(b"% "):
        return _raw_version(path)
    raise _fail(path, f"unknown event file format (extension {ext or 'none'!r}); supported: .npz .npy "
                f".h5/.hdf5 .aedat4 .raw (EVT 2.0 / 3.0) .txt .bag, a ROS 2 bag (folder, .db3, .mcap), "
                f"or pass format=")


def _pick(names, field, path) -> str:
    for alias in FIELD_ALIASES[field]:
        if alias in names:
            return alias
    raise _fail(path, f"no {field!r} field (looked for {', '.join(FIELD_ALIASES[field])}; "
                f"found {', '.join(sorted(names)) or 'nothing'})")


class EventSource:
    """An opened event file. ``chunks()`` streams it; nothing is read whole.

    Attributes: ``path``, ``format``, ``height``, ``width``, ``time_unit`` (the raw unit),
    ``num_events`` (None where the format cannot tell without decoding, e.g. AEDAT4).
    """

    format = "?"
    live = False  # a live stream (NetworkSource) is read once, as it arrives
    seekable = False  # events can be read from any index (HDF5, npy): :meth:`seek_time`, ``chunks(start=...)``

    def __init__(self, path, *, sensor_hw=None, time_unit="auto"):
        self.path = os.fspath(path)
        if time_unit not in TIME_UNITS:
            raise EventGemError(f"unknown time unit {time_unit!r}; expected one of {', '.join(TIME_UNITS)}")
        self._time_unit_arg = time_unit
        self._sensor_hw_arg = None if sensor_hw is None else (int(sensor_hw[0]), int(sensor_hw[1]))
        self.num_events = None
        self.height = self.width = None
        self.time_unit = None

    # Subclasses implement _raw_chunks(chunk, start) -> iterator of (x, y, t, p) raw arrays from
    # event ``start`` on (start > 0 only where seekable), and, where seekable, _t_us_at(i).
    def _raw_chunks(self, chunk: int, start: int = 0):
        raise NotImplementedError

    def _t_us_at(self, i: int) -> int:
        raise NotImplementedError

    def seek_time(self, t_us: int) -> int:
        """The index of the first event at or after ``t_us`` (us), by binary search over the
        file's timestamps (about log2(n) single reads); only where :attr:`seekable`. The
        windowing requires time-ordered files, and every event is still read, and its order
        checked, by whichever window share it falls in."""
        if not self.seekable:
            raise EventGemError(f"{self.path}: {self.format} files are read in order only (no seeking)")
        lo, hi = 0, int(self.num_events or 0)
        while lo < hi:
            mid = (lo + hi) // 2
            if self._t_us_at(mid) < t_us:
                lo = mid + 1
            else:
                hi = mid
        return lo

    def _resolve_sensor(self, from_file):
        hw = self._sensor_hw_arg or from_file
        if hw is None:
            hw = self._infer_sensor()
            self.sensor_inferred = True
        else:
            self.sensor_inferred = False
        self.height, self.width = int(hw[0]), int(hw[1])
        if self.height <= 0 or self.width <= 0:
            raise _fail(self.path, f"sensor size must be positive, got {self.height}x{self.width}")

    def _infer_sensor(self):
        # One streaming pass: the sensor is at least as large as the largest coordinate.
        xmax = ymax = -1
        for x, y, _, _ in self._raw_chunks(DEFAULT_CHUNK):
            if len(x):
                xmax = max(xmax, int(np.max(x)))
                ymax = max(ymax, int(np.max(y)))
        if xmax < 0:
            raise _fail(self.path, "cannot infer the sensor size of an empty file; pass sensor_hw=(H, W)")
        return (ymax + 1, xmax + 1)

    def _resolve_time_unit(self, sample: np.ndarray, default_int_unit: str):
        if self._time_unit_arg != "auto":
            self.time_unit = self._time_unit_arg
        else:
            self.time_unit = detect_time_unit(sample, default_int_unit)

    def chunks(self, chunk_size: int = DEFAULT_CHUNK, *, start: int = 0) -> Iterator[Events]:
        """Yields the file's events in order, at most ``chunk_size`` per chunk, from event
        ``start`` on (``start`` > 0 only where :attr:`seekable`)."""
        if chunk_size <= 0:
            raise EventGemError(f"chunk_size must be positive, got {chunk_size}")
        if start and not self.seekable:
            raise EventGemError(f"{self.path}: {self.format} files are read in order only (no seeking)")
        for x, y, t, p in (self._raw_chunks(chunk_size, start) if start else self._raw_chunks(chunk_size)):
            yield make_events(x, y, t, p, height=self.height, width=self.width, time_unit=self.time_unit)

    def time_range(self) -> tuple[int, int] | None:
        """(first, last) timestamp in us when the format can tell without decoding the
        whole file (the seekable ones: HDF5, npy), else None. Used for progress bars and seeks."""
        if not self.seekable or not self.num_events:
            return None
        return self._t_us_at(0), self._t_us_at(self.num_events - 1)

    def read_all(self) -> Events:
        """The whole file as one :class:`Events` (for small files and tests)."""
        return Events.concatenate(list(self.chunks()), self.height, self.width)

    def __repr__(self):
        return (f"{type(self).__name__}({self.path!r}, {self.height}x{self.width}, "
                f"time_unit={self.time_unit!r}, num_events={self.num_events})")


# --------------------------------------------------------------------------- npz / npy


class _NpyStream:
    """Reads a .npy stream (e.g. a zip member) sequentially, ``n`` elements at a time."""

    def __init__(self, fobj, label):
        try:
            version = np.lib.format.read_magic(fobj)
            read_header = {(1, 0): np.lib.format.read_array_header_1_0}.get(
                version, np.lib.format.read_array_header_2_0)
            shape, fortran, dtype = read_header(fobj)
        except Exception as exc:  # noqa: BLE001 - numpy raises several types for bad headers
            raise EventGemError(f"{label}: not a valid .npy array ({exc})") from None
        if dtype.hasobject:
            raise EventGemError(f"{label}: holds Python objects; only plain numeric arrays are read")
        if len(shape) != 1:
            raise EventGemError(f"{label}: expected a 1-D array, got shape {shape}")
        self.f, self.dtype, self.size, self.label = fobj, dtype, shape[0], label
        self.pos = 0

    def read(self, n):
        n = min(n, self.size - self.pos)
        nbytes = n * self.dtype.itemsize
        buf = self.f.read(nbytes)
        if len(buf) != nbytes:
            raise EventGemError(f"{self.label}: file is truncated")
        self.pos += n
        return np.frombuffer(buf, self.dtype)


class NpzSource(EventSource):
    format = "npz"

    def __init__(self, path, **kw):
        super().__init__(path, **kw)
        try:
            self._zip = zipfile.ZipFile(self.path)
            names = {n[:-4] for n in self._zip.namelist() if n.endswith(".npy")}
        except (zipfile.BadZipFile, OSError) as exc:
            raise _fail(self.path, f"not a readable .npz archive ({exc})") from None
        self._fields = {f: _pick(names, f, self.path) for f in FIELD_ALIASES}
        streams = self._open()
        sizes = {s.size for s in streams}
        if len(sizes) != 1:
            raise _fail(self.path, f"fields x, y, t, p have different lengths {[s.size for s in streams]}")
        self.num_events = sizes.pop()
        t_stream = streams[2]
        self._resolve_time_unit(t_stream.read(min(t_stream.size, 1)), "us")
        file_hw = None
        for key in ("sensor_hw", "sensor_size", "resolution"):
            if key in names:
                hw = np.load(self._zip.open(key + ".npy"), allow_pickle=False).astype(int).ravel()
                file_hw = (hw[0], hw[1])
        if file_hw is None and {"height", "width"} <= names:
            file_hw = tuple(int(np.load(self._zip.open(k + ".npy"), allow_pickle=False)) for k in ("height", "width"))
        self._resolve_sensor(file_hw)

    def _open(self):
        try:
            return [_NpyStream(self._zip.open(self._fields[f] + ".npy"), f"{self.path}[{self._fields[f]}]")
                    for f in ("x", "y", "t", "p")]
        except (zipfile.BadZipFile, OSError, EOFError) as exc:
            raise _fail(self.path, f"corrupt .npz archive ({exc})") from None

    def _raw_chunks(self, chunk):
        streams = self._open()
        try:
            while streams[0].pos < streams[0].size:
                yield tuple(s.read(chunk) for s in streams)
        except (zipfile.BadZipFile, OSError, EOFError) as exc:
            raise _fail(self.path, f"corrupt .npz archive ({exc})") from None


class NpySource(EventSource):
    format = "npy"

    def __init__(self, path, **kw):
        super().__init__(path, **kw)
        try:
            self._arr = np.load(self.path, mmap_mode="r", allow_pickle=False)
        except (ValueError, OSError) as exc:
            raise _fail(self.path, f"not a readable .npy file ({exc})") from None
        names = self._arr.dtype.names or ()
        if not names:
            raise _fail(self.path, "a .npy event file must be a structured array with fields x, y, t, p")
        self._fields = {f: _pick(names, f, self.path) for f in FIELD_ALIASES}
        self.num_events = len(self._arr)
        self._resolve_time_unit(np.asarray(self._arr[self._fields["t"]][:1]), "us")
        self._resolve_sensor(None)

    seekable = True

    def _t_us_at(self, i):
        return int(to_microseconds(np.asarray(self._arr[self._fields["t"]][i:i + 1]), self.time_unit)[0])

    def _raw_chunks(self, chunk, start=0):
        for i in range(start, len(self._arr), chunk):
            part = self._arr[i:i + chunk]
            yield tuple(np.asarray(part[self._fields[f]]) for f in ("x", "y", "t", "p"))


# --------------------------------------------------------------------------- HDF5


class Hdf5Source(EventSource):
    """HDF5 in the Brisbane-Event-VPR / Event-LAB layout: ``events/{x,y,t,p}`` (or the
    same datasets at the root); integer timestamps are nanoseconds unless the ``t``
    dataset carries a ``unit``/``units`` attribute or ``time_unit`` is given."""

    format = "hdf5"

    def __init__(self, path, **kw):
        super().__init__(path, **kw)

        try:
            self._h5 = h5py.File(self.path, "r")
        except OSError as exc:
            raise _fail(self.path, f"not a readable HDF5 file ({exc})") from None
        group = self._h5["events"] if "events" in self._h5 and isinstance(self._h5["events"], h5py.Group) else self._h5
        names = [k for k in group.keys() if isinstance(group[k], h5py.Dataset)]
        self._ds = {f: group[_pick(names, f, self.path)] for f in FIELD_ALIASES}
        sizes = {len(d) for d in self._ds.values()}
        if len(sizes) != 1:
            raise _fail(self.path, f"datasets x, y, t, p have different lengths {[len(d) for d in self._ds.values()]}")
        self.num_events = sizes.pop()
        unit_attr = None
        for key in ("unit", "units", "time_unit"):
            if key in self._ds["t"].attrs:
                unit_attr = str(np.asarray(self._ds["t"].attrs[key]).astype(str)).strip().lower()
        default = unit_attr if unit_attr in ("ns", "us", "ms", "s") else "ns"
        self._resolve_time_unit(self._read(self._ds["t"], 0, 1), default)
        file_hw = None
        for obj in (group, self._h5):
            if file_hw is None and "height" in obj.attrs and "width" in obj.attrs:
                file_hw = (int(obj.attrs["height"]), int(obj.attrs["width"]))
            for key in ("sensor_hw", "sensor_resolution", "sensor_size"):
                if file_hw is None and key in obj.attrs:
                    hw = np.asarray(obj.attrs[key]).astype(int).ravel()
                    file_hw = (hw[0], hw[1])
        self._resolve_sensor(file_hw)

    def _read(self, ds, i, j):
        try:
            return ds[i:j]
        except (OSError, RuntimeError, ValueError) as exc:
            raise _fail(self.path, f"cannot read dataset {ds.name} ({exc}); the file may be truncated") from None

    seekable = True

    def _t_us_at(self, i):
        return int(to_microseconds(self._read(self._ds["t"], i, i + 1), self.time_unit)[0])

    def _raw_chunks(self, chunk, start=0):
        for i in range(start, self.num_events, chunk):
            j = min(i + chunk, self.num_events)
            yield tuple(self._read(self._ds[f], i, j) for f in ("x", "y", "t", "p"))


# --------------------------------------------------------------------------- AEDAT 4


class Aedat4Source(EventSource):
    """AEDAT 4.0 through the maintained ``aedat`` decoder; uses the first event stream."""

    format = "aedat4"

    def __init__(self, path, **kw):
        super().__init__(path, **kw)
        streams = self._decoder().id_to_stream()
        ev = [(sid, s) for sid, s in sorted(streams.items()) if s.get("type") == "events"]
        if not ev:
            raise _fail(self.path, "AEDAT4 file has no event stream")
        self._stream_id, info = ev[0]
        self._resolve_time_unit(np.zeros(1, np.int64), "us")
        self._resolve_sensor((info["height"], info["width"]))

    def _decoder(self):

        try:
            return aedat.Decoder(self.path)
        except Exception as exc:  # noqa: BLE001 - the Rust decoder raises RuntimeError/OSError
            raise _fail(self.path, f"not a readable AEDAT 4.0 file ({exc})") from None

    def _raw_chunks(self, chunk):
        buf, n = [], 0
        it = iter(self._decoder())
        while True:
            try:
                packet = next(it)
            except StopIteration:
                break
            except Exception as exc:  # noqa: BLE001
                raise _fail(self.path, f"corrupt or truncated AEDAT4 file ({exc})") from None
            if packet.get("stream_id") != self._stream_id or "events" not in packet:
                continue
            buf.append(packet["events"])
            n += len(packet["events"])
            while n >= chunk:
                allev = np.concatenate(buf)
                head, rest = allev[:chunk], allev[chunk:]
                yield head["x"], head["y"], head["t"], head["on"]
                buf, n = [rest], len(rest)
        if n:
            allev = np.concatenate(buf)
            yield allev["x"], allev["y"], allev["t"], allev["on"]


# --------------------------------------------------------------------------- text


class TextSource(EventSource):
    """Plain text, one ``t x y p`` per line (the RPG / ESIM convention). A first line of
    exactly two integers is the sensor size ``width height``. ``#`` starts a comment."""

    format = "text"

    def __init__(self, path, **kw):
        super().__init__(path, **kw)
        file_hw, first = None, None
        try:
            with open(self.path, "r", encoding="utf-8") as f:
                for line in f:
                    s = line.split("#", 1)[0].split()
                    if not s:
                        continue
                    if len(s) == 2 and file_hw is None and first is None:
                        try:
                            file_hw = (int(s[1]), int(s[0]))
                            continue
                        except ValueError:
                            pass
                    first = s
                    break
        except UnicodeDecodeError:
            raise _fail(self.path, "not a text file") from None
        self._has_header = file_hw is not None
        sample = np.array([float(first[0])]) if first and any(c in first[0] for c in ".eE") else np.zeros(1, np.int64)
        self._float_t = sample.dtype.kind == "f"
        self._resolve_time_unit(sample, "us")
        self._resolve_sensor(file_hw)

    def _raw_chunks(self, chunk):
        def convert(rows, lineno):
            try:
                a = np.array(rows, dtype=np.float64 if self._float_t else np.int64)
            except ValueError:
                raise _fail(self.path, f"non-numeric value in lines up to {lineno}") from None
            return a[:, 1], a[:, 2], a[:, 0], a[:, 3]

        with open(self.path, "r", encoding="utf-8") as f:
            header_pending = self._has_header
            rows, lineno = [], 0
            for line in f:
                lineno += 1
                s = line.split("#", 1)[0].split()
                if not s:
                    continue
                if header_pending:
                    header_pending = False
                    continue
                if len(s) != 4:
                    raise _fail(self.path, f"line {lineno}: expected 4 columns 't x y p', got {len(s)}")
                rows.append(s)
                if len(rows) == chunk:
                    yield convert(rows, lineno)
                    rows = []
            if rows:
                yield convert(rows, lineno)


# The plugin table: a format's source class, or "module:Class" for the sources that live in
# their own modules (they subclass EventSource, so they are imported when first opened).
_SOURCES = {
    "npz": NpzSource,
    "npy": NpySource,
    "hdf5": Hdf5Source,
    "aedat4": Aedat4Source,
    "evt2": "eventgem_jax.events.evt2:Evt2Source",
    "evt3": "eventgem_jax.events.evt3:Evt3Source",
    "rosbag": "eventgem_jax.events.bags:BagSource",
    "text": TextSource,
}


def source_class(fmt: str) -> type:
    cls = _SOURCES[fmt]
    if isinstance(cls, str):
        module, name = cls.split(":")
        cls = getattr(importlib.import_module(module), name)
    return cls


def open_events(path, *, format: str = "auto", sensor_hw=None, time_unit: str = "auto",
                topic: str | None = None) -> EventSource:
    """Opens an event recording for streaming.

    Args:
      path: the file.
      format: one of ``FORMATS``; ``auto`` picks by extension, then by magic bytes.
      sensor_hw: (height, width) to use instead of what the file declares; when neither
        gives it, one streaming pass infers it from the largest coordinates.
      time_unit: the raw timestamp unit (``auto``, ``ns``, ``us``, ``ms``, ``s``).
      topic: the event topic of a bag (default: its one event topic).
    """
    path = os.fspath(path)
    if path.startswith("tcp://"):
        raise EventGemError(f"{path}: a live stream can be read once only; eventgem localize reads tcp:// sources "
                            f"(other commands need a recording file)")
    if not os.path.exists(path):
        raise EventGemError(f"{path}: no such file")
    if not os.path.isfile(path) and not (os.path.isdir(path) and format in ("auto", "rosbag")):
        raise EventGemError(f"{path}: not a file")
    if not os.access(path, os.R_OK):
        raise EventGemError(f"{path}: permission denied")
    if format not in FORMATS:
        raise EventGemError(f"unknown format {format!r}; expected one of {', '.join(FORMATS)}")
    fmt = detect_format(path) if format == "auto" else format
    if fmt == "rosbag":
        return source_class(fmt)(path, sensor_hw=sensor_hw, time_unit=time_unit, topic=topic)
    if topic is not None:
        raise EventGemError(f"{path}: --topic applies to ROS bags only, not to {fmt} files")
    return source_class(fmt)(path, sensor_hw=sensor_hw, time_unit=time_unit)
