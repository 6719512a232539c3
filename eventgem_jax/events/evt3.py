"""Prophesee EVT 3.0 RAW (Gen4 / IMX636 / EVK4 recordings), decoded here with numpy.

Written by hand, vectorised: the vendor SDK (OpenEB) is a C++ install, and no maintained,
MIT-compatible Python package decodes EVT 3.0 (expelliarmus is GPL-2.0 and its EVT 3.0 times
are wrong by multiples of 4096 us, see ../shared/data/README.md). The decoding rule is OpenEB's.

Words are 16-bit little-endian, type in bits 15..12, payload in bits 11..0:

====  ============  ==========================================================================
type  name          meaning
====  ============  ==========================================================================
0x0   EVT_ADDR_Y    y = bits 10..0 (bit 11 is the system type, not polarity)
0x2   EVT_ADDR_X    one event at x = bits 10..0, polarity bit 11, the current y and time
0x3   VECT_BASE_X   base x = bits 10..0 and the polarity of the vectors that follow (bit 11)
0x4   VECT_12       events at base x + i for each set bit i of bits 11..0; base x += 12
0x5   VECT_8        events at base x + i for each set bit i of bits 7..0; base x += 8
0x6   EVT_TIME_LOW  time = time base + bits 11..0
0x8   EVT_TIME_HIGH time base = bits 11..0 << 12 (and time = time base), 24-bit us, unwrapped
0xA   EXT_TRIGGER   value = bit 0, channel id = bits 11..8, at the current time
0xE   OTHERS        vendor words (followed by CONTINUED words): skipped
0x7   CONTINUED_4   skipped
0xF   CONTINUED_12  skipped
====  ============  ==========================================================================

Time unwrapping is OpenEB's: the 24-bit time base loops every 2^24 us (16.777216 s); a
TIME_HIGH whose base is below the previous one by at least ``(2^24 - 2^12) - 10 * 2^12`` starts
a new loop. Nothing else is corrected: a TIME_LOW that steps back a few us (real cameras do
this after a re-sent TIME_HIGH) gives that earlier time. Words before the first TIME_HIGH
carry no time and are skipped, as OpenEB does. Types 0x1, 0x9, 0xB, 0xC, 0xD are undefined:
such a word means the file is corrupt; what precedes it is decoded, then the reader fails
naming the byte offset. A file cut mid-word is decoded up to the cut, then fails likewise.

Decoder state (y, base x, vector polarity, time base and time, loop count, whether a
TIME_HIGH was seen) carries across chunks, so a chunk boundary may fall anywhere: inside a
vector group, between a TIME_HIGH and its TIME_LOW. :class:`Evt3Decoder` is used both by the
file reader and by the ROS 2 ``evt3`` packets (one stream across packets).

The sources are registered in :mod:`eventgem_jax.events.readers`' plugin table (``evt3``).
"""

from __future__ import annotations

import re

import numpy as np

from eventgem_jax.events.evt2 import raw_header_hw, read_raw_header
from eventgem_jax.events.readers import DEFAULT_CHUNK, EventSource, _fail

TIME_LOOP_US = 1 << 24
_MAX_TIME_BASE = ((1 << 12) - 1) << 12
_LOOP_THRESHOLD = 10 << 12
_UNDEFINED = np.zeros(16, bool)
_UNDEFINED[[0x1, 0x9, 0xB, 0xC, 0xD]] = True
_UNDEFINED_BITS = sum(1 << int(k) for k in np.flatnonzero(_UNDEFINED))
# _BITPOS[m * 12 + k]: the bit position of the k-th set bit of the 12-bit mask m
_BITS = (np.arange(4096)[:, None] >> np.arange(12)) & 1
_rows, _cols = np.nonzero(_BITS)
_BITPOS = np.zeros((4096, 12), np.int32)
_BITPOS[_rows, np.cumsum(_BITS, axis=1)[_rows, _cols] - 1] = _cols
_BITPOS = _BITPOS.ravel()
del _BITS, _rows, _cols
TRIGGER_DTYPE = np.dtype([("t", "<i8"), ("id", "u1"), ("value", "u1")])


def _last(mask):
    """For each word, 1 + the index (in ``mask``'s selection) of the last selected word at or
    before it, 0 where none is: an index into ``concat([carried value], selected values)``."""
    return np.cumsum(mask, dtype=np.int32)


class Evt3Decoder:
    """Streaming EVT 3.0 decoder: :meth:`decode` takes 16-bit words (any cut) and returns the
    events they complete, keeping the state for the next call.

    Attributes after decoding: ``triggers`` (EXT_TRIGGER count), ``skipped`` (event words
    before the first TIME_HIGH), ``words`` (words decoded).
    """

    def __init__(self, keep_triggers: bool = False):
        self.seen_th = False
        self.raw_base = 0        # the last TIME_HIGH's 24-bit base, before unwrapping
        self.loops = 0
        self.time = 0            # the time in force (us, unwrapped)
        self.base = 0            # the unwrapped time base in force
        self.y = 0
        self.bx = 0              # base x of the next vector word
        self.vp = 0              # polarity of vector events
        self.triggers = 0
        self.skipped = 0
        self.words = 0
        self.events = 0
        self.keep_triggers = keep_triggers
        self._trig = []

    def take_triggers(self) -> np.ndarray:
        """The triggers decoded since the last call (``keep_triggers`` only): fields t, id, value."""
        out = np.concatenate(self._trig) if self._trig else np.zeros(0, TRIGGER_DTYPE)
        self._trig = []
        return out

    def decode(self, words: np.ndarray):
        """``((x, y, t, p), bad)``: the events of ``words`` (uint16) in stream order, and the
        index of the first undefined (corrupt) word or None. Words from a corrupt one on are
        not decoded; the state is that after the words before it."""
        words = np.asarray(words, dtype=np.uint16)
        typ = words >> 12
        bad_at = None
        # the set of word types present, one bit each: two passes instead of a histogram
        if words.size and int(np.bitwise_or.reduce(np.left_shift(np.uint16(1), typ))) & _UNDEFINED_BITS:
            bad_at = int(np.argmax(_UNDEFINED[typ]))
            words, typ = words[:bad_at], typ[:bad_at]
        out = self._decode(words, typ)
        self.words += words.size
        return out, bad_at

    def _times(self, d, typ, is_time):
        """The time in force after each time setter (TIME_HIGH sets the base, unwrapped, and the
        time to it; TIME_LOW the time to the base + its low bits), the carried time first."""
        ts_idx = np.flatnonzero(is_time)
        ts_th = typ[ts_idx] == 0x8
        raw_th = d[ts_idx[ts_th]].astype(np.int64) << 12
        first = self.raw_base if self.seen_th else (raw_th[0] if raw_th.size else 0)
        prev = np.concatenate([[first], raw_th[:-1]])
        loops = self.loops + np.cumsum((prev - raw_th) >= _MAX_TIME_BASE - _LOOP_THRESHOLD)
        th_base = np.concatenate([[self.base], raw_th + loops * TIME_LOOP_US])
        base_at = th_base[np.cumsum(ts_th)]
        ts_val = np.concatenate([[self.time], np.where(ts_th, base_at, base_at + d[ts_idx])])
        if raw_th.size:
            self.raw_base, self.loops, self.seen_th = int(raw_th[-1]), int(loops[-1]), True
            self.base = int(th_base[-1])
        self.time = int(ts_val[-1])
        return ts_val

    def _vectors(self, d, typ, is_vec):
        """Base x and polarity of each vector word: the last VECT_BASE_X's, its x advanced by the
        12s and 8s of the vector words since."""
        vb_pos = np.flatnonzero(typ == 0x3)
        vb_vals = d[vb_pos]
        vw = np.flatnonzero(is_vec)
        cum = np.concatenate([[0], np.cumsum(np.where(typ[vw] == 0x4, 12, 8))])  # increments before word j
        kv = np.searchsorted(vb_pos, vw, side="right")       # 1 + its VECT_BASE_X among vb_pos, 0: carried
        bx0 = np.concatenate([[self.bx], vb_vals & 0x7FF])
        vp_vals = np.concatenate([[self.vp], vb_vals >> 11])
        cum_at_vb = np.concatenate([[0], cum[np.searchsorted(vw, vb_pos)]])
        bx_v = bx0[kv] + cum[:-1] - cum_at_vb[kv]
        k = vb_pos.size
        self.bx, self.vp = int(bx0[k] + cum[-1] - cum_at_vb[k]), int(vp_vals[k])
        return bx_v, vp_vals[kv]

    def _decode(self, words, typ):
        # Every value in force at a word (y, time, base x, vector polarity) is the value of the
        # last word that set it: a cumulative count of the setters indexes their values, with the
        # state carried from the previous call in front. Only setters and event words are gathered.
        if not self.seen_th:
            th_idx = np.flatnonzero(typ == 0x8)
            cut = int(th_idx[0]) if th_idx.size else words.size
            head = typ[:cut]
            self.skipped += int(np.count_nonzero((head == 0x2) | (head == 0x4) | (head == 0x5)))
            words, typ = words[cut:], typ[cut:]
        if not words.size:
            return _empty()
        d = words & np.uint16(0x0FFF)
        is_time, is_y = (typ == 0x8) | (typ == 0x6), typ == 0x0
        is_vec = (typ - np.uint16(4)) < 2                    # VECT_12, VECT_8 (uint16 wraps below 4)
        ts_val = self._times(d, typ, is_time)
        bx_v, vp_v = self._vectors(d, typ, is_vec)
        y_vals = np.concatenate([[self.y], d[is_y] & 0x7FF]).astype(np.int32)
        self.y = int(y_vals[-1])
        k_time, k_y = _last(is_time), _last(is_y)
        is_trig = typ == 0xA
        if is_trig.any():
            ti = np.flatnonzero(is_trig)
            self.triggers += ti.size
            if self.keep_triggers:
                tr = np.zeros(ti.size, TRIGGER_DTYPE)
                tr["t"], tr["id"], tr["value"] = ts_val[k_time[ti]], (d[ti] >> 8) & 0xF, d[ti] & 1
                self._trig.append(tr)
        wi = np.flatnonzero((typ == 0x2) | is_vec)            # the words that carry events
        if not wi.size:
            return _empty()
        return self._events(d[wi], typ[wi] == 0x2, typ[wi] == 0x4, bx_v, vp_v, y_vals[k_y[wi]], ts_val[k_time[wi]])

    def _events(self, dw, single, v12, bx_v, vp_v, yw, tw):
        """One event per EVT_ADDR_X, one per set mask bit of a vector word (at base x + the
        bit), in stream order, from the event words' payloads and the values in force there."""
        xw = (dw & 0x7FF).astype(np.int32)
        pw = (dw >> 11).astype(np.uint8)
        mask = np.where(single, np.uint16(1), np.where(v12, dw, dw & np.uint16(0xFF)))
        vsel = ~single
        xw[vsel], pw[vsel] = bx_v, vp_v
        counts = np.bitwise_count(mask)
        if (counts == 1).all():                              # one event per word: no expansion
            self.events += counts.size
            return xw + _BITPOS[mask.astype(np.int32) * 12], yw, tw, pw  # a one-bit vector: its bit
        start = np.cumsum(counts, dtype=np.int32) - counts  # int32: a chunk is far below 2^31 events
        total = int(start[-1] + counts[-1])
        # the word of each event: +1 at each word's first event (words of empty masks share
        # their successor's start, so the count jumps over them)
        src = np.cumsum(np.bincount(start[1:], minlength=total + 1)[:total], dtype=np.int32)
        # the table row of each event's mask, plus its place among the set bits of its word
        row = (mask.astype(np.int32) * 12 - start)[src]
        row += np.arange(total, dtype=np.int32)
        x = xw[src] + _BITPOS[row]
        self.events += total
        return x, yw[src], tw[src], pw[src]


def _empty():
    return np.zeros(0, np.int32), np.zeros(0, np.int32), np.zeros(0, np.int64), np.zeros(0, np.uint8)


# --------------------------------------------------------------------------- the file reader


def is_evt3_header(header: str) -> bool:
    return bool(re.search(r"^% evt 3\.0\b|^% format EVT3\b", header, re.M | re.I))


class Evt3Source(EventSource):
    """Prophesee EVT 3.0 RAW. The sensor size comes from ``% format EVT3;height=..;width=..``,
    ``% geometry WxH`` or the HAL plugin name; else ``--sensor`` is required. A full pass of
    :meth:`chunks` sets ``triggers`` (the EXT_TRIGGER count), ``skipped_words`` (event words
    before the first TIME_HIGH) and ``backward_steps`` (events earlier than the one before them,
    which the windowing rejects); :meth:`read_triggers` returns the triggers themselves."""

    format = "evt3"
    def __init__(self, path, **kw):
        super().__init__(path, **kw)
        header, self._data_start = read_raw_header(self.path)
        if not is_evt3_header(header):
            fmt = re.search(r"^% (?:evt|format) (\S+)", header, re.M)
            raise _fail(self.path, f"not an EVT 3.0 RAW file (header says {fmt.group(1) if fmt else 'nothing'})")
        self.triggers = self.backward_steps = self.skipped_words = None
        self._resolve_time_unit(np.zeros(1, np.int64), "us")
        hw = raw_header_hw(header)
        if hw is None and self._sensor_hw_arg is None:
            raise _fail(self.path, "the EVT 3.0 header gives no sensor size (no '% format ...;height=;width=', "
                        "'% geometry' or known plugin name); pass --sensor WxH")
        self._resolve_sensor(hw)

    def _decoded(self, chunk, keep_triggers=False):
        """(events, decoder) per ``chunk`` words read; fails, after yielding what precedes it,
        at a corrupt word or a cut mid-word."""
        dec = Evt3Decoder(keep_triggers=keep_triggers)
        last_t, backward = None, 0
        with open(self.path, "rb") as f:
            f.seek(self._data_start)
            while True:
                buf = f.read(2 * chunk)
                if not buf:
                    break
                whole = len(buf) // 2 * 2
                words = np.frombuffer(buf[:whole], "<u2")
                (x, y, t, p), bad = dec.decode(words)
                if len(t):
                    backward += int(np.count_nonzero(np.diff(t) < 0)) + int(last_t is not None and t[0] < last_t)
                    last_t = int(t[-1])
                yield (x, y, t, p), dec
                offset = self._data_start + 2 * dec.words
                if bad is not None:
                    raise _fail(self.path, f"corrupt EVT 3.0 data: undefined word type 0x{int(words[bad]) >> 12:X} "
                                f"at byte {offset:,} (the {dec.events:,} events before it were read)")
                if whole != len(buf):
                    raise _fail(self.path, f"EVT 3.0 data is truncated mid-word at byte {offset:,} "
                                f"(the {dec.events:,} events before the cut were read)")
        self.triggers, self.backward_steps, self.skipped_words = dec.triggers, backward, dec.skipped

    def _raw_chunks(self, chunk):
        for (x, y, t, p), _ in self._decoded(chunk):
            # a word may complete up to 12 events: cut to at most ``chunk`` per chunk
            for i in range(0, len(t), chunk):
                yield x[i:i + chunk], y[i:i + chunk], t[i:i + chunk], p[i:i + chunk]

    def read_triggers(self, chunk: int = DEFAULT_CHUNK) -> np.ndarray:
        """Every EXT_TRIGGER of the file (one streaming pass): fields t (us), id, value."""
        parts = [dec.take_triggers() for _, dec in self._decoded(chunk, keep_triggers=True)]
        return np.concatenate(parts) if parts else np.zeros(0, TRIGGER_DTYPE)
