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

How it is vectorised: every event comes from an EVT_ADDR_X word or a set mask bit of a
vector word, and takes the y and time of the last setter (EVT_ADDR_Y, TIME_*) before its
word. So the setters alone give the (y, t) after each (a forward fill over them, the time
unwrapped there); the event and vector words, picked out once, give each word's setter count
by subtraction; the vector words alone (a few per cent of a real recording) give their base
x, polarity and masks; and each event's word index is its own index less the vector words'
extra events before it, a step function built from the vector words only. Each field is then
one gather. The file is decoded in blocks of ``BLOCK_WORDS`` words and the block-long
intermediates are kept from block to block in reused arrays: both keep the work in the CPU
caches and off fresh memory, whose page faults cost numpy more than the arithmetic here.

The sources are registered in :mod:`eventgem_jax.events.readers`' plugin table (``evt3``).
"""

from __future__ import annotations

import re

import numpy as np

from eventgem_jax.events.evt2 import raw_header_hw, read_raw_header
from eventgem_jax.events.readers import DEFAULT_CHUNK, EventSource, _fail

TIME_LOOP_US = 1 << 24
# words the file reader decodes at a time: the decoder's arrays then stay in the CPU caches
BLOCK_WORDS = 1 << 17
_MAX_TIME_BASE = ((1 << 12) - 1) << 12
_LOOP_THRESHOLD = 10 << 12
_TYPE_BIT = [np.uint16(1 << k) for k in range(16)]  # word type k -> bit k: a set of types is one mask
_UNDEFINED_BITS = np.uint16(sum(1 << k for k in (0x1, 0x9, 0xB, 0xC, 0xD)))
_SETTER_BITS = np.uint16(sum(1 << k for k in (0x0, 0x6, 0x8)))          # EVT_ADDR_Y, TIME_LOW, TIME_HIGH
_EVENT_BITS = np.uint16(sum(1 << k for k in (0x2, 0x4, 0x5)))           # EVT_ADDR_X, VECT_12, VECT_8
_EVENT_VECTOR_BITS = np.uint16(sum(1 << k for k in (0x2, 0x3, 0x4, 0x5)))  # and VECT_BASE_X
# _BITPOS[m * 12 + k]: the position of the k-th set bit of the 12-bit mask m
_BITS = (np.arange(4096)[:, None] >> np.arange(12)) & 1
_rows, _cols = np.nonzero(_BITS)
_BITPOS = np.zeros((4096, 12), np.int32)
_BITPOS[_rows, np.cumsum(_BITS, axis=1)[_rows, _cols] - 1] = _cols
_BITPOS = _BITPOS.ravel()
del _BITS, _rows, _cols
TRIGGER_DTYPE = np.dtype([("t", "<i8"), ("id", "u1"), ("value", "u1")])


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
        self._ws = _Scratch()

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
        bit = np.right_shift(words, 12, out=self._ws.get("bit", words.size, np.uint16))
        np.left_shift(np.uint16(1), bit, out=bit)            # one bit per word type: a set is one test
        bad_at = None
        if words.size and int(np.bitwise_or.reduce(bit)) & _UNDEFINED_BITS:
            bad_at = int(np.argmax(bit & _UNDEFINED_BITS))
            words, bit = words[:bad_at], bit[:bad_at]
        out = self._decode(words, bit)
        self.words += words.size
        return out, bad_at

    def _times(self, tw):
        """The time in force after each time setter ``tw`` (TIME_HIGH sets the base, unwrapped,
        and the time to it; TIME_LOW the time to the base + its low bits), the carried time first."""
        d = (tw & 0x0FFF).astype(np.int64)
        ts_th = tw >= 0x8000                                 # TIME_HIGH (the others are TIME_LOW)
        raw_th = d[ts_th] << 12
        first = self.raw_base if self.seen_th else (raw_th[0] if raw_th.size else 0)
        prev = np.concatenate([[first], raw_th[:-1]])
        loops = self.loops + np.cumsum((prev - raw_th) >= _MAX_TIME_BASE - _LOOP_THRESHOLD)
        th_base = np.concatenate([[self.base], raw_th + loops * TIME_LOOP_US])
        base_at = th_base[np.cumsum(ts_th)]
        ts_val = np.concatenate([[self.time], np.where(ts_th, base_at, base_at + d)])
        if raw_th.size:
            self.raw_base, self.loops, self.seen_th = int(raw_th[-1]), int(loops[-1]), True
            self.base = int(th_base[-1])
        self.time = int(ts_val[-1])
        return ts_val

    def _states(self, sw):
        """(y, time) in force after each setter word ``sw`` (EVT_ADDR_Y, TIME_LOW, TIME_HIGH in
        stream order), the carried state first: each a forward fill of its own setters' values."""
        is_y = sw < 0x1000
        y_vals = np.concatenate([[self.y], np.compress(is_y, sw) & 0x7FF]).astype(np.int32)
        self.y = int(y_vals[-1])
        ts_val = self._times(np.compress(~is_y, sw))
        ky = _count_before(is_y)
        return y_vals[ky], ts_val[_arange(ky.size) - ky]        # every setter is a y or a time

    def _vectors(self, vw, vt):
        """(base x, polarity, event mask) at each VECT_BASE_X / VECT_12 / VECT_8 word ``vw`` (types
        ``vt``): the last VECT_BASE_X's x and polarity, the x advanced by the 12s and 8s of the
        vector words since; the mask's 12 or 8 bits (none for a VECT_BASE_X)."""
        v12, v8 = vt == 0x4, vt == 0x5
        inc = v12 * np.int32(12) + v8 * np.int32(8)
        before = np.cumsum(inc, dtype=np.int32)
        before -= inc                                        # the increments before each word
        is_vb = vt == 0x3
        vb = np.compress(is_vb, vw)
        # base x less the increments before it, which adding them back at each word undoes
        bx0 = np.concatenate([[self.bx], (vb & 0x7FF).astype(np.int32) - np.compress(is_vb, before)])
        vp_vals = np.concatenate([[self.vp], (vb >> 11) & 1]).astype(np.uint8)
        kv = _count_before(is_vb)[1:]                        # 1 + the last VECT_BASE_X at or before
        self.bx, self.vp = int(bx0[-1] + before[-1] + inc[-1]), int(vp_vals[-1])
        return bx0[kv] + before, vp_vals[kv], vw & (v12 * np.uint16(0xFFF) | v8 * np.uint16(0xFF))

    def _decode(self, words, bit):
        # The event and vector words (EVT_ADDR_X, VECT_BASE_X, VECT_12, VECT_8) in order, each
        # with 1 + the index of the last state setter (EVT_ADDR_Y, TIME_*) before it; the setters
        # give the (y, t) after each; the vector words are decoded apart (they are few).
        if not self.seen_th:
            th_idx = np.flatnonzero(bit == _TYPE_BIT[0x8])
            cut = int(th_idx[0]) if th_idx.size else words.size
            self.skipped += int(np.count_nonzero(bit[:cut] & _EVENT_BITS))
            words, bit = words[cut:], bit[cut:]
        if not words.size:
            return _empty()
        ws, n = self._ws, words.size
        tmp = ws.get("tmp", n, np.uint16)
        is_set = np.not_equal(np.bitwise_and(bit, _SETTER_BITS, out=tmp), 0, out=ws.get("set", n, bool))
        si = np.flatnonzero(is_set)
        y_st, t_st = self._states(words[si])
        ei = np.flatnonzero(np.not_equal(np.bitwise_and(bit, _EVENT_VECTOR_BITS, out=tmp), 0, out=ws.get("ev", n, bool)))
        k_e = None
        if si.size + ei.size != n:
            # other words (trigger, OTHERS, CONTINUED) among them: the setters before each word
            # counted; without, they are the words before it less the event words before it
            k_st = np.cumsum(is_set, dtype=np.int32).astype(np.intp)  # int32 cumsum, intp gathers: both fast
            k_e = k_st[ei]
            self._triggers(words, bit, k_st, t_st)
        return self._events(np.take(words, ei, out=ws.get("dw", ei.size, np.uint16)), ei, k_e, y_st, t_st)

    def _triggers(self, words, bit, k_st, t_st):
        """Counts the EXT_TRIGGER words and, with ``keep_triggers``, keeps them (t in force, id, value)."""
        is_trig = bit == _TYPE_BIT[0xA]
        if is_trig.any():
            ti = np.flatnonzero(is_trig)
            self.triggers += ti.size
            if self.keep_triggers:
                tr = np.zeros(ti.size, TRIGGER_DTYPE)
                tr["t"], tr["id"], tr["value"] = t_st[k_st[ti]], (words[ti] >> 8) & 0xF, words[ti] & 1
                self._trig.append(tr)

    def _events(self, dw, ei, k_e, y_st, t_st):
        """The events of the event and vector words ``dw`` (at ``ei`` among the words): one per
        EVT_ADDR_X, one per set mask bit of a vector word, in stream order, with the (y, t) of
        the state in force, ``k_e`` into ``y_st`` / ``t_st`` (None: ``ei`` less the words' order)."""
        if not dw.size:
            return _empty()
        ws = self._ws
        tmp = ws.get("tmp", dw.size, np.uint16)
        # the vector words among them
        vq = np.flatnonzero(np.not_equal(np.right_shift(dw, 12, out=tmp), 0x2, out=ws.get("ev", dw.size, bool)))
        if not vq.size:                                      # one event per word
            k = np.subtract(ei, _arange(ei.size), out=ei) if k_e is None else k_e
            self.events += dw.size
            return _x_of(dw), y_st[k], t_st[k], _p_of(dw, tmp)
        vw = dw[vq]
        bx, vp, vm = self._vectors(vw, vw >> 12)
        cnt = np.bitwise_count(vm).astype(np.intp)
        # the events before each vector word's first (or, for one without, before the next
        # event): its index among the words plus the vector words' events beyond one before it
        more = cnt - 1
        first = np.cumsum(more)
        total = dw.size + int(first[-1])
        if not total:
            return _empty()
        first -= more
        first += vq
        # each event's word: the event's index less the vector words' extra events before it,
        # a step of (its events - 1) at each vector word's first event (its own are set below)
        step = ws.get("step", total + 1, np.intp)
        step.fill(0)
        np.add.at(step, first, more)
        j = np.subtract(_arange(total), np.cumsum(step[:total], out=step[:total]), out=ws.get("j", total, np.intp))
        # the vector events: their word, place, x = base x + the bit, the vector polarity
        vi = np.flatnonzero(cnt != 0)
        c = cnt[vi]
        w = np.repeat(vi, c)                                 # the vector word of each, among vq
        ends = np.cumsum(c)
        rank = np.arange(w.size) - np.repeat(ends - c, c)
        at = first[w] + rank
        j[at] = vq[w]
        de = np.take(dw, j, out=ws.get("de", total, np.uint16))
        x, p = _x_of(de), _p_of(de, ws.get("etmp", total, np.uint16))
        x[at] = bx[w] + _BITPOS[vm[w].astype(np.intp) * 12 + rank]
        p[at] = vp[w]
        k = ws.get("k", total, np.intp)
        if k_e is None:
            np.subtract(np.take(ei, j, out=k), j, out=k)
        else:
            np.take(k_e, j, out=k)
        self.events += total
        return x, y_st[k], t_st[k], p


class _Scratch:
    """Arrays kept from one decode call to the next and overwritten (``out=``), for the
    intermediates as long as the words: fresh memory for them each block costs page faults,
    which cost more than the arithmetic. Nothing returned to a caller is one of them."""

    def __init__(self):
        self._arrays = {}

    def get(self, name, n, dtype):
        a = self._arrays.get(name)
        if a is None or a.size < n:
            a = self._arrays[name] = np.empty(n, dtype)
        return a[:n]


def _arange(n):
    """``np.arange(n)`` (intp) as a read-only view of one cached array, grown as needed."""
    global _ARANGE
    if _ARANGE.size < n:
        _ARANGE = np.arange(max(n, 2 * _ARANGE.size))
        _ARANGE.flags.writeable = False
    return _ARANGE[:n]


_ARANGE = np.arange(0)


def _x_of(w):
    """x of EVT_ADDR_X words: bits 10..0, as int32 (one pass, no uint16 temporary)."""
    return np.bitwise_and(w, np.uint16(0x7FF), out=np.empty(w.size, np.int32))


def _p_of(w, tmp):
    """Polarity of EVT_ADDR_X words: bit 11, as uint8 (``tmp``: a scratch array as long as ``w``)."""
    return np.bitwise_and(np.right_shift(w, 11, out=tmp), np.uint16(1), out=np.empty(w.size, np.uint8),
                          casting="unsafe")


def _count_before(mask):
    """For each item and one past the last, the count of ``mask`` items before it: 0, then the
    running count, an index into ``[carried value, values of the masked items]``."""
    out = np.zeros(mask.size + 1, np.intp)
    np.cumsum(mask, out=out[1:])
    return out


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
        """(events, decoder) per block of ``min(chunk, BLOCK_WORDS)`` words read; fails, after
        yielding what precedes it, at a corrupt word or a cut mid-word."""
        dec = Evt3Decoder(keep_triggers=keep_triggers)
        last_t, backward = None, 0
        # one buffer, refilled block by block (the decoder keeps nothing of it): no fresh pages
        # per block; blocks of BLOCK_WORDS keep the decoder's arrays in the CPU caches
        buf = np.empty(min(chunk, BLOCK_WORDS), "<u2")
        raw = memoryview(buf).cast("B")
        with open(self.path, "rb") as f:
            f.seek(self._data_start)
            while True:
                got = f.readinto(raw)
                if not got:
                    break
                words = buf[:got // 2]
                (x, y, t, p), bad = dec.decode(words)
                if len(t):
                    backward += int(np.count_nonzero(t[1:] < t[:-1])) + int(last_t is not None and t[0] < last_t)
                    last_t = int(t[-1])
                yield (x, y, t, p), dec
                offset = self._data_start + 2 * dec.words
                if bad is not None:
                    raise _fail(self.path, f"corrupt EVT 3.0 data: undefined word type 0x{int(words[bad]) >> 12:X} "
                                f"at byte {offset:,} (the {dec.events:,} events before it were read)")
                if got % 2:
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
