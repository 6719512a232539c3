"""Prophesee EVT 2.0 RAW (Gen3 recordings), and the RAW header both EVT readers parse.

A RAW file starts with ``% `` header lines (ending at ``% end`` where present) that name the
format (``% evt 2.0``, ``% evt 3.0``, ``% format EVT3;height=..;width=..``) and the sensor
(``% geometry WxH``, ``height=``/``width=`` in ``% format``, or the HAL plugin name); the
binary words follow. The sources are registered in :mod:`eventgem_jax.events.readers`'
plugin table (``evt2``; ``evt3`` lives in :mod:`eventgem_jax.events.evt3`).
"""

from __future__ import annotations

import os
import re

import numpy as np

from eventgem_jax.events.readers import EventSource, _fail

# RAW headers often omit the geometry; the HAL plugin names the sensor.
PROPHESEE_PLUGIN_HW = {"gen3": (480, 640), "gen31": (480, 640), "gen4": (720, 1280), "gen41": (720, 1280),
                       "imx636": (720, 1280), "imx8": (320, 320), "genx320": (320, 320)}


def read_raw_header(path):
    """(the ``% `` header lines joined by newlines, the byte offset of the data after them)."""
    lines, pos = [], 0
    with open(path, "rb") as f:
        while True:
            line = f.readline()
            if not line.startswith(b"% "):
                break
            pos += len(line)
            lines.append(line.decode("latin-1").rstrip("\r\n"))
            if line.startswith(b"% end"):
                break
    if not lines:
        raise _fail(path, "no Prophesee RAW header ('% ...' lines)")
    return "\n".join(lines), pos


def raw_header_hw(header):
    """(height, width) from a RAW header, or None where it does not say."""
    m = re.search(r"^% geometry (\d+)x(\d+)", header, re.M)
    if m:
        return (int(m.group(2)), int(m.group(1)))
    m_h, m_w = re.search(r"height=(\d+)", header), re.search(r"width=(\d+)", header)
    if m_h and m_w:
        return (int(m_h.group(1)), int(m_w.group(1)))
    m = re.search(r"^% plugin_name hal_plugin_([a-z0-9]+?)(?:_|$)", header, re.M)
    if m and m.group(1) in PROPHESEE_PLUGIN_HW:
        return PROPHESEE_PLUGIN_HW[m.group(1)]
    return None


class Evt2Source(EventSource):
    """Prophesee EVT 2.0 RAW, decoded here with numpy.

    Written by hand because the only Python reader (expelliarmus, GPL-2.0, last release
    2023) cannot be a dependency of an MIT package; the tests check this decoder against
    it. Words are 32-bit little-endian: type = bits 31..28; CD_OFF (0x0) / CD_ON (0x1)
    carry timestamp bits 5..0 (27..22), x (21..11), y (10..0); EVT_TIME_HIGH (0x8)
    carries timestamp bits 33..6 (27..0); other types (triggers, vendor) are skipped.
    A decreasing time-high (34-bit wrap after ~4.8 h) adds 2^34 us.
    """

    format = "evt2"

    def __init__(self, path, **kw):
        super().__init__(path, **kw)
        header, self._data_start = read_raw_header(self.path)
        if not re.search(r"^% evt 2\.0\b|format EVT2", header, re.M | re.I):
            fmt = re.search(r"^% (?:evt|format) (\S+)", header, re.M)
            raise _fail(self.path, f"not an EVT 2.0 RAW file (header says {fmt.group(1) if fmt else 'nothing'})")
        nbytes = os.path.getsize(self.path) - self._data_start
        if nbytes % 4:
            raise _fail(self.path, f"EVT 2.0 data is {nbytes} bytes, not a whole number of 32-bit words: truncated")
        self._nwords = nbytes // 4
        self._resolve_time_unit(np.zeros(1, np.int64), "us")
        self._resolve_sensor(raw_header_hw(header))

    def _raw_chunks(self, chunk):
        time_high, wraps = 0, 0
        with open(self.path, "rb") as f:
            f.seek(self._data_start)
            while True:
                words = np.fromfile(f, dtype="<u4", count=chunk)
                if not words.size:
                    break
                kind = words >> 28
                is_th = kind == 0x8
                th = (words & 0x0FFFFFFF).astype(np.int64)
                # time-high in force at every word: the last TIME_HIGH at or before it.
                idx = np.where(is_th, np.arange(words.size), -1)
                np.maximum.accumulate(idx, out=idx)
                th_at = np.where(idx >= 0, th[np.maximum(idx, 0)], time_high)
                # wrap-around: each decrease of time-high adds 2^28 (of the high part).
                seq = np.concatenate([[time_high], th[is_th]])
                dec = np.cumsum(np.diff(seq) < 0)
                wrap_at = np.where(idx >= 0, dec[np.maximum(np.cumsum(is_th) - 1, 0)], 0) + wraps
                if is_th.any():
                    time_high, wraps = int(th[is_th][-1]), wraps + int(dec[-1])
                cd = (kind == 0x0) | (kind == 0x1)
                w = words[cd]
                t = ((th_at[cd] + (wrap_at[cd] << 28)) << 6) | ((w >> 22) & 0x3F).astype(np.int64)
                yield ((w >> 11) & 0x7FF).astype(np.int32), (w & 0x7FF).astype(np.int32), t, (kind[cd]).astype(np.uint8)
