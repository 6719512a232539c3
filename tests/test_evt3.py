"""EVT 3.0: the real Gen4.1 file against its OpenEB-rule decoding, an independent encoder's
long streams (time loops, vectors at every offset, triggers, vendor words) round-tripped at
many chunk sizes, OpenEB's time rule word by word, and the bad-input cases."""

from __future__ import annotations

import numpy as np
import pytest
from conftest import shared_path

from eventgem_jax.errors import EventGemError
from eventgem_jax.events.container import Events
from eventgem_jax.events.evt3 import Evt3Decoder
from eventgem_jax.events.readers import open_events
from eventgem_jax.frames.windows import FilterReport, time_windows

HEADER = b"% evt 3.0\n% format EVT3;height=480;width=640\n% end\n"


def read(src, chunk):
    return Events.concatenate(list(src.chunks(chunk)), src.height, src.width)


# --------------------------------------------------------------------------- the encoder


class Evt3Encoder:
    """Writes events as EVT 3.0 words from the format's public description (Prophesee's
    "EVT 3.0 format" page): a TIME_HIGH every 4096 us as a camera does (so the decoder can see
    each 2^24 us loop), re-sent at random; TIME_LOW when the low 12 bits differ; EVT_ADDR_Y with
    a random system-type bit 11; each group of events at one (t, y, p) as EVT_ADDR_X singles or
    as VECT_BASE_X + VECT_12 / VECT_8 masks starting at a random offset below the first x (empty
    masks included), singles mixed in where a mask would hold one event; EXT_TRIGGER, OTHERS +
    CONTINUED_4/12 words sprinkled in. ``triggers`` lists (t, id, value) as the stream has them."""

    def __init__(self, rng):
        self.rng, self.words, self.triggers = rng, [], []
        self.high = None      # unwrapped t >> 12 of the last TIME_HIGH
        self.time = None
        self.y = None

    def _time(self, t):
        hi = t >> 12
        if self.high is None:
            self.high = hi - 1
        while self.high < hi:  # one TIME_HIGH per 4096 us period, as the sensor sends them
            self.high += 1
            self.words.append(0x8000 | (self.high & 0xFFF))
            self.time = self.high << 12
        if self.rng.random() < 0.02:  # a re-sent TIME_HIGH: the time falls back to the base
            self.words.append(0x8000 | (hi & 0xFFF))
            self.time = hi << 12
        if self.time != t:
            self.words.append(0x6000 | (t & 0xFFF))
            self.time = t

    def _noise(self):
        r = self.rng.random()
        if r < 0.01:
            tid, val = int(self.rng.integers(0, 16)), int(self.rng.integers(0, 2))
            self.words.append(0xA000 | (tid << 8) | val)
            self.triggers.append((self.time, tid, val))
        elif r < 0.02:
            self.words.append(0xE000 | int(self.rng.integers(0, 4096)))
            for _ in range(int(self.rng.integers(0, 3))):
                self.words.append(int(self.rng.choice([0x7000, 0xF000])) | int(self.rng.integers(0, 4096)))

    def group(self, t, y, p, xs):
        """Events at x in ``xs`` (ascending), all at time t, row y, polarity p."""
        self._time(int(t))
        self._noise()
        if y != self.y or self.rng.random() < 0.05:
            self.words.append(0x0000 | (int(self.rng.integers(0, 2)) << 11) | y)
            self.y = y
        if len(xs) < 3 or self.rng.random() < 0.2:
            for x in xs:
                self.words.append(0x2000 | (p << 11) | int(x))
                self._noise()
            return
        base = max(0, int(xs[0]) - int(self.rng.integers(0, 12)))
        self.words.append(0x3000 | (p << 11) | base)
        xs = list(xs)
        while xs:
            width = 12 if self.rng.random() < 0.6 else 8
            inside = [x for x in xs if x < base + width]
            xs = xs[len(inside):]
            if len(inside) == 1 and self.rng.random() < 0.5:
                self.words.append(0x2000 | (p << 11) | int(inside[0]))  # a single: base x unchanged
                if xs and xs[0] < base + width:
                    continue
                inside = []
            mask = 0
            for x in inside:
                mask |= 1 << (int(x) - base)
            self.words.append((0x4000 if width == 12 else 0x5000) | mask)
            base += width
            self._noise()

    def data(self):
        return np.asarray(self.words, "<u2").tobytes()


def stream(seed, duration_us, t0, n_groups=20_000, width=640, height=480):
    """Random groups of events over ``duration_us`` from ``t0``; returns (events dict, encoder)."""
    rng = np.random.default_rng(seed)
    times = np.sort(rng.integers(t0, t0 + duration_us, n_groups))
    enc = Evt3Encoder(rng)
    out = {k: [] for k in "xytp"}
    for t in times:
        y, p = int(rng.integers(0, height)), int(rng.integers(0, 2))
        n = int(rng.choice([1, 2, 5, 12, 30]))
        x0 = int(rng.integers(0, width - 40))
        xs = np.unique(rng.integers(x0, x0 + 40, n))
        enc.group(int(t), y, p, xs)
        out["x"] += xs.tolist()
        out["y"] += [y] * len(xs)
        out["t"] += [int(t)] * len(xs)
        out["p"] += [p] * len(xs)
    return {k: np.asarray(v) for k, v in out.items()}, enc


# --------------------------------------------------------------------------- the real file


def test_real_gen41_file_matches_openeb_rule_decoding():
    """prophesee_evt3_events.npz is the file decoded by OpenEB's rule (see data/README.md):
    equal in every field, whatever the chunking (boundaries fall inside vector groups and
    between TIME_HIGH and TIME_LOW)."""
    src = open_events(shared_path("data", "events", "prophesee_evt3.raw"))
    assert (src.format, src.height, src.width, src.time_unit) == ("evt3", 720, 1280, "us")  # gen41 plugin
    ref = np.load(shared_path("data", "events", "prophesee_evt3_events.npz"))
    for chunk in (1_000_000, 4096, 997):
        ev = read(src, chunk)
        assert len(ev) == 219_596
        for k in "xytp":
            np.testing.assert_array_equal(getattr(ev, k), ref[k], err_msg=f"{k}, chunk {chunk}")
        assert (src.triggers, src.backward_steps, src.skipped_words) == (0, 0, 0)
    assert max(len(c) for c in src.chunks(997)) <= 997


# --------------------------------------------------------------------------- round trip


@pytest.mark.slow
@pytest.mark.parametrize("seed,t0", [(0, 16_000_000), (1, 3_000)])
def test_encoded_streams_over_40_s_round_trip_exactly(tmp_path, seed, t0):
    """45 s streams (two or three 2^24 us time loops) decode to exactly the encoded events and
    triggers at chunk sizes that cut vector groups and time pairs everywhere."""
    ev_in, enc = stream(seed, 45_000_000, t0)
    assert ev_in["t"][-1] - ev_in["t"][0] > 40_000_000 and ev_in["t"][-1] > 2 * (1 << 24)
    path = tmp_path / "long.raw"
    path.write_bytes(HEADER + enc.data())
    src = open_events(path)
    assert (src.format, src.height, src.width) == ("evt3", 480, 640)
    for chunk in (1_000_000, 4099, 61):
        ev = read(src, chunk)
        for k in "xytp":
            np.testing.assert_array_equal(getattr(ev, k), ev_in[k], err_msg=f"{k}, chunk {chunk}")
        assert src.triggers == len(enc.triggers) and src.backward_steps == 0
    tr = src.read_triggers(chunk=777)
    np.testing.assert_array_equal(np.stack([tr["t"], tr["id"], tr["value"]], 1), np.asarray(enc.triggers))


def test_words_cut_one_at_a_time_keep_the_state():
    """Every split of a short stream with all word types into single-word calls gives the
    events of decoding it whole."""
    ev_in, enc = stream(5, 40_000, 16_770_000, n_groups=60)
    words = np.frombuffer(enc.data(), "<u2")
    whole, bad = Evt3Decoder().decode(words)
    assert bad is None
    dec = Evt3Decoder()
    parts = [dec.decode(words[i:i + 1])[0] for i in range(words.size)]
    for j, k in enumerate("xytp"):
        np.testing.assert_array_equal(whole[j], ev_in[k])
        np.testing.assert_array_equal(np.concatenate([q[j] for q in parts]), ev_in[k])


def W(*words):
    return np.asarray(words, np.uint16)


def test_openeb_time_rule_word_by_word():
    ev = lambda x: 0x2000 | x  # noqa: E731 - an EVT_ADDR_X at x, polarity 0
    cases = [
        # a re-sent TIME_HIGH sets the time back to its base; a TIME_LOW stepping back is kept
        (W(0x8005, 0x6064, ev(1), 0x8005, ev(2), 0x6062, ev(3)), [5 * 4096 + 100, 5 * 4096, 5 * 4096 + 98]),
        # 4095 -> 0: a new loop (+2^24)
        (W(0x8FFF, 0x6005, ev(1), 0x8000, ev(2)), [4095 * 4096 + 5, 1 << 24]),
        # a small step back of TIME_HIGH is no loop
        (W(0x8064, ev(1), 0x805F, ev(2)), [100 * 4096, 95 * 4096]),
        # the threshold: a drop of 4085 * 4096 loops, 4084 * 4096 does not
        (W(0x8FFA, ev(1), 0x8005, ev(2)), [4090 * 4096, (1 << 24) + 5 * 4096]),
        (W(0x8FF9, ev(1), 0x8005, ev(2)), [4089 * 4096, 5 * 4096]),
        # words before the first TIME_HIGH carry no time: skipped
        (W(0x0007, ev(1), 0x3000, 0x4FFF, 0x8001, ev(2)), [4096]),
    ]
    for words, want in cases:
        dec = Evt3Decoder()
        (x, y, t, p), bad = dec.decode(words)
        assert bad is None and t.tolist() == want, (words, t.tolist())
    assert dec.skipped == 2  # the ADDR_X and the VECT_12 before the first TIME_HIGH
    (x, y, t, p), _ = Evt3Decoder().decode(W(0x8001, 0x0805, 0x3803, 0x4801, 0x5003, 0x2004))
    # y 5 (bit 11 is the system type), vector polarity 1 from VECT_BASE_X, base 3: x 3, 14, then 15, 16
    assert (x.tolist(), y.tolist(), p.tolist()) == ([3, 14, 15, 16, 4], [5] * 5, [1, 1, 1, 1, 0])


# --------------------------------------------------------------------------- bad input


def test_outside_sensor_events_are_dropped_and_counted(tmp_path):
    path = tmp_path / "o.raw"
    path.write_bytes(b"% evt 3.0\n% geometry 640x480\n" + W(0x8001, 0x0010, 0x2005, 0x6100, 0x2290, 0x2006,
                                                          0x8002, 0x01F0, 0x2007, 0x8040).tobytes())
    src = open_events(path)
    report = FilterReport()
    windows = list(time_windows(src.chunks(), window_us=1000, report=report))
    assert report.events_read == 4 and report.out_of_sensor == 2  # x = 656; y = 496
    assert sum(len(w.events) for w in windows) == 2  # x 5 and 6 at 4096, 4352 us


@pytest.mark.parametrize("case", ["truncated", "corrupt", "no_geometry", "not_evt3"])
def test_bad_evt3_files_give_one_line_errors(tmp_path, case):
    words = W(0x8001, 0x0010, 0x2005, 0x2006, 0x6100, 0x2007)
    path = tmp_path / "bad.raw"
    kw = {}
    if case == "truncated":
        path.write_bytes(HEADER + words.tobytes() + b"\x01")
        match = r"truncated mid-word at byte 63 \(the 3 events before the cut were read\)"
    elif case == "corrupt":
        path.write_bytes(HEADER + W(*words[:4], 0x9123, *words[4:]).tobytes())
        match = r"undefined word type 0x9 at byte 59 \(the 2 events before it were read\)"
    elif case == "no_geometry":
        path.write_bytes(b"% evt 3.0\n% plugin_name hal_plugin_unknown\n" + words.tobytes())
        match = "no sensor size.*--sensor"
    else:
        path.write_bytes(HEADER + words.tobytes())
        kw, match = dict(format="evt2"), "not an EVT 2.0"
    got = []
    with pytest.raises(EventGemError, match=match) as exc:
        for c in open_events(path, **kw).chunks(100):
            got.append(c)
    msg = str(exc.value)
    assert "\n" not in msg and str(path) in msg
    if case in ("truncated", "corrupt"):  # what precedes the cut is read
        assert sum(len(c) for c in got) == (3 if case == "truncated" else 2)
    if case == "no_geometry":
        assert open_events(path, sensor_hw=(480, 640)).read_all().x.tolist() == [5, 6, 7]
