"""Convert any readable event source (file or bag) to ``.npz`` or the Event-LAB HDF5 layout.

Streams chunk by chunk with bounded memory and writes atomically: the output appears complete
or not at all (a failure mid-way, e.g. a truncated input, leaves nothing).

- ``.npz``: ``x``, ``y`` uint16, ``t`` int64 microseconds, ``p`` uint8 (1 = positive),
  ``sensor_hw`` [H, W] (the layout of ``../shared/data/events/*_events.npz``). Each member is an
  ``.npy`` written through ``zipfile`` from per-field spill files, since ``np.savez`` needs every
  array in memory.
- ``.h5`` / ``.hdf5``: ``events/{x,y,t,p}`` (x, y uint16, t uint64, p uint8) with the sensor
  size as ``height``/``width`` attributes and ``t``'s unit as its ``unit`` attribute. ``t`` is in
  nanoseconds by default, the unit Event-LAB's Brisbane-Event-VPR and NSAVP files use (read back
  by :class:`~eventgem_jax.events.readers.Hdf5Source` as ns), or microseconds (``t_unit="us"``,
  Event-LAB's Fast-and-Slow files).

Events outside the declared sensor are dropped and counted (as the windowing does);
``t_start_us`` / ``t_end_us`` keep ``t_start <= t < t_end`` (a seekable source starts reading at
``t_start``). Timestamps going backwards are kept in stream order and counted.
"""

from __future__ import annotations

import dataclasses
import os
import tempfile
import zipfile

import h5py
import numpy as np
from tqdm import tqdm

from eventgem_jax.errors import EventGemError
from eventgem_jax.events.readers import DEFAULT_CHUNK
from eventgem_jax.fsutil import atomic_write_file

OUTPUT_FORMATS = {".npz": "npz", ".h5": "hdf5", ".hdf5": "hdf5"}
_NPZ_DTYPES = {"x": np.uint16, "y": np.uint16, "t": np.int64, "p": np.uint8}


@dataclasses.dataclass
class ConvertReport:
    events_read: int = 0
    written: int = 0
    out_of_sensor: int = 0
    outside_time: int = 0
    backward_steps: int = 0
    t_first_us: int | None = None
    t_last_us: int | None = None


def _selected(source, chunk_size, t_start_us, t_end_us, report, bar):
    """The source's chunks, cut to the time range and the sensor, with counts in ``report``."""
    start = 0
    if t_start_us is not None and source.seekable and source.time_range() is not None:
        start = source.seek_time(int(t_start_us))
    last = None
    for c in (source.chunks(chunk_size, start=start) if start else source.chunks(chunk_size)):
        if not len(c):
            continue
        report.events_read += len(c)
        if bar is not None:
            bar.update(len(c))
        report.backward_steps += int(np.count_nonzero(np.diff(c.t) < 0)) + int(last is not None and c.t[0] < last)
        last = int(c.t[-1])
        keep = np.ones(len(c), bool)
        if t_start_us is not None:
            keep &= c.t >= t_start_us
        if t_end_us is not None:
            keep &= c.t < t_end_us
        report.outside_time += int(len(c) - np.count_nonzero(keep))
        inside = (c.x >= 0) & (c.x < c.width) & (c.y >= 0) & (c.y < c.height)
        report.out_of_sensor += int(np.count_nonzero(keep & ~inside))
        keep &= inside
        c = c if keep.all() else c[keep]
        if len(c):
            report.written += len(c)
            report.t_first_us = int(c.t[0]) if report.t_first_us is None else report.t_first_us
            report.t_last_us = int(c.t[-1])
            yield c
        if t_end_us is not None and last >= t_end_us and not report.backward_steps:
            break  # time-ordered so far: nothing later falls inside (a stream that steps back is read on)


def _write_npz(chunks, tmp, hw, spill_dir):
    names = ("x", "y", "t", "p")
    spills = {k: open(os.path.join(spill_dir, k), "wb") for k in names}
    n = 0
    try:
        for c in chunks:
            for k in names:
                spills[k].write(np.ascontiguousarray(getattr(c, k), _NPZ_DTYPES[k]).tobytes())
            n += len(c)
    finally:
        for f in spills.values():
            f.close()
    with zipfile.ZipFile(tmp, "w", zipfile.ZIP_STORED, allowZip64=True) as zf:
        for k in names:
            with zf.open(f"{k}.npy", "w", force_zip64=True) as out, open(os.path.join(spill_dir, k), "rb") as src:
                np.lib.format.write_array_header_2_0(
                    out, {"descr": np.dtype(_NPZ_DTYPES[k]).str, "fortran_order": False, "shape": (n,)})
                while block := src.read(1 << 24):
                    out.write(block)
        with zf.open("sensor_hw.npy", "w") as out:
            np.lib.format.write_array(out, np.asarray(hw, np.int64))


def _write_hdf5(chunks, tmp, hw, t_unit, label):
    with h5py.File(tmp, "w") as h5:
        g = h5.create_group("events")
        g.attrs["height"], g.attrs["width"] = int(hw[0]), int(hw[1])
        ds = {k: g.create_dataset(k, shape=(0,), maxshape=(None,), chunks=(1 << 16,),
                                  dtype=np.uint64 if k == "t" else (np.uint8 if k == "p" else np.uint16))
              for k in ("x", "y", "t", "p")}
        ds["t"].attrs["unit"] = t_unit
        n = 0
        for c in chunks:
            if (c.t < 0).any():
                raise EventGemError(f"{label}: negative timestamps cannot be written as HDF5 uint64 times "
                                    f"(write .npz, whose t is int64)")
            m = n + len(c)
            for k in ("x", "y", "t", "p"):
                ds[k].resize((m,))
            ds["x"][n:m], ds["y"][n:m], ds["p"][n:m] = c.x, c.y, c.p
            ds["t"][n:m] = c.t * 1000 if t_unit == "ns" else c.t
            n = m


def convert(source, out_path, *, t_start_us=None, t_end_us=None, t_unit="ns", chunk_size=DEFAULT_CHUNK,
            progress=True) -> ConvertReport:
    """Writes ``source``'s events to ``out_path`` (format from its extension); returns the counts."""
    out_path = os.fspath(out_path)
    ext = os.path.splitext(out_path)[1].lower()
    if ext not in OUTPUT_FORMATS:
        raise EventGemError(f"{out_path}: output must be .npz, .h5 or .hdf5 (got {ext or 'no extension'})")
    if t_unit not in ("ns", "us"):
        raise EventGemError(f"HDF5 time unit must be ns or us, got {t_unit!r}")
    if t_start_us is not None and t_end_us is not None and t_end_us <= t_start_us:
        raise EventGemError(f"--t-end must be after --t-start ({t_end_us / 1e6} <= {t_start_us / 1e6} s)")
    if os.path.abspath(out_path) == os.path.abspath(source.path):
        raise EventGemError(f"{out_path}: the output would overwrite the input")
    if max(source.height, source.width) > 65535:
        raise EventGemError(f"{source.path}: a {source.width}x{source.height} sensor does not fit uint16 coordinates")
    report = ConvertReport()
    bar = tqdm(total=source.num_events, unit="ev", unit_scale=True, desc="convert", leave=False,
               dynamic_ncols=True, disable=not progress)
    hw = (source.height, source.width)
    parent = os.path.dirname(os.path.abspath(out_path))
    os.makedirs(parent, exist_ok=True)
    try:
        chunks = _selected(source, chunk_size, t_start_us, t_end_us, report, bar)
        if OUTPUT_FORMATS[ext] == "npz":
            with tempfile.TemporaryDirectory(prefix=".convert.", dir=parent) as spill:
                atomic_write_file(out_path, lambda tmp: _write_npz(chunks, tmp, hw, spill), suffix=".npz")
        else:
            atomic_write_file(out_path, lambda tmp: _write_hdf5(chunks, tmp, hw, t_unit, out_path), suffix=ext)
    except OSError as exc:
        raise EventGemError(f"{out_path}: cannot write ({exc.strerror or exc})") from None
    finally:
        bar.close()
    return report
