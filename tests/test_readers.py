"""Readers on real files and on small files written here in each real layout."""

from __future__ import annotations

import gc
import tracemalloc

import h5py
import numpy as np
import pytest
from conftest import shared_path

from eventgem_jax.errors import EventGemError
from eventgem_jax.events.readers import open_events
from eventgem_jax.frames.windows import FilterReport, time_windows


def synthetic(n=1000, seed=0, t0=1_587_452_582_350_000):
    rng = np.random.default_rng(seed)
    return dict(x=rng.integers(0, 346, n).astype(np.uint16), y=rng.integers(0, 260, n).astype(np.uint16),
                t=np.sort(rng.integers(t0, t0 + 200_000, n)).astype(np.int64), p=rng.integers(0, 2, n).astype(np.uint8))


def assert_same(ev, ref, t_us=None):
    np.testing.assert_array_equal(ev.x, ref["x"])
    np.testing.assert_array_equal(ev.y, ref["y"])
    np.testing.assert_array_equal(ev.t, ref["t"] if t_us is None else t_us)
    np.testing.assert_array_equal(ev.p, ref["p"])


def test_aedat4_real_file_matches_its_decoded_events():
    src = open_events(shared_path("data", "events", "davis346.aedat4"))
    assert (src.height, src.width, src.format) == (260, 346, "aedat4")
    ref = np.load(shared_path("data", "events", "davis346_events.npz"))
    ev = src.read_all()
    assert len(ev) == 117_667
    assert_same(ev, ref)
    # chunked streaming gives the same events
    parts = list(src.chunks(10_000))
    assert max(len(c) for c in parts) <= 10_000
    assert sum(len(c) for c in parts) == len(ev)


def test_npz_real_file():
    src = open_events(shared_path("data", "events", "davis346_events.npz"))
    assert (src.height, src.width, src.num_events, src.time_unit) == (260, 346, 117_667, "us")
    ev = src.read_all()
    assert ev.t.dtype == np.int64 and ev.p.dtype == np.uint8 and set(np.unique(ev.p)) == {0, 1}


def write_evt2(path, x, y, t, p, header=b"% evt 2.0\n% geometry 640x480\n"):
    """An independent EVT 2.0 encoder: TIME_HIGH whenever bits 33..6 change, then CD events."""
    words, th = [], None
    for xi, yi, ti, pi in zip(x, y, t, p):
        hi = int(ti) >> 6
        if hi != th:
            words.append((0x8 << 28) | (hi & 0x0FFFFFFF))
            th = hi
        words.append(((0x1 if pi else 0x0) << 28) | ((int(ti) & 0x3F) << 22) | (int(xi) << 11) | int(yi))
        if len(words) % 97 == 0:
            words.append(0xA << 28)  # an external-trigger word: must be skipped
    with open(path, "wb") as f:
        f.write(header)
        f.write(np.asarray(words, "<u4").tobytes())


def test_evt2_synthetic_roundtrip(tmp_path):
    rng = np.random.default_rng(3)
    n = 5000
    x, y = rng.integers(0, 640, n), rng.integers(0, 480, n)
    t, p = np.sort(rng.integers(10_000_000, 10_400_000, n)), rng.integers(0, 2, n)
    path = tmp_path / "rec.raw"
    write_evt2(path, x, y, t, p)
    src = open_events(path)
    assert (src.height, src.width) == (480, 640)
    for chunk in (100, 1_000_000):  # chunk boundaries must not lose the time-high state
        ev = src.read_all() if chunk > n else type(src.read_all()).concatenate(list(src.chunks(chunk)), 480, 640)
        np.testing.assert_array_equal(ev.x, x)
        np.testing.assert_array_equal(ev.y, y)
        np.testing.assert_array_equal(ev.t, t)
        np.testing.assert_array_equal(ev.p, p)


def test_evt2_real_file():
    path = shared_path("data", "events", "prophesee_evt2.raw")
    src = open_events(path)
    assert (src.height, src.width) == (480, 640)  # Gen3 plugin: the header has no geometry
    ev = src.read_all()
    assert len(ev) == 539_481
    assert int(ev.t[-1] - ev.t[0]) == 50_000 and np.all(np.diff(ev.t) >= 0)
    assert ev.x.max() < 640 and ev.y.max() < 480
    try:
        from expelliarmus import Wizard
    except ImportError:
        pytest.skip("expelliarmus (independent EVT2 reader) not installed")
    ref = Wizard(encoding="evt2").read(str(path))
    for k in "txyp":
        np.testing.assert_array_equal(getattr(ev, k), ref[k])


def test_hdf5_brisbane_layout_ns(tmp_path):
    d = synthetic()
    t_ns = d["t"] * 1000 + 123  # sub-us digits are floored to us
    path = tmp_path / "sunset1.h5"
    with h5py.File(path, "w") as f:
        g = f.create_group("events")
        for k in "xyp":
            g.create_dataset(k, data=d[k])
        g.create_dataset("t", data=t_ns)
    src = open_events(path, sensor_hw=(260, 346))
    assert src.time_unit == "ns"
    assert_same(src.read_all(), d)
    assert src.time_range() == (int(d["t"][0]), int(d["t"][-1]))  # read without decoding the file
    assert sum(len(c) for c in src.chunks(333)) == 1000


def test_hdf5_root_layout_with_aliases_and_attrs(tmp_path):
    d = synthetic()
    path = tmp_path / "rec.hdf5"
    with h5py.File(path, "w") as f:
        f.attrs["height"], f.attrs["width"] = 260, 346
        f.create_dataset("xs", data=d["x"])
        f.create_dataset("ys", data=d["y"])
        ts = f.create_dataset("ts", data=d["t"])
        ts.attrs["unit"] = "us"
        f.create_dataset("ps", data=np.where(d["p"] > 0, 1, -1).astype(np.int8))  # {-1, +1}
    src = open_events(path)
    assert (src.height, src.width, src.time_unit) == (260, 346, "us")
    assert_same(src.read_all(), d)


def test_npz_aliases_float_seconds_and_npy(tmp_path):
    d = synthetic()
    t_s = (d["t"] - d["t"][0]) / 1e6
    np.savez_compressed(tmp_path / "a.npz", xs=d["x"], ys=d["y"], timestamps=t_s, polarity=d["p"].astype(bool),
                        sensor_hw=np.array([260, 346]))
    src = open_events(tmp_path / "a.npz")
    assert src.time_unit == "s"
    assert_same(src.read_all(), d, t_us=d["t"] - d["t"][0])
    rec = np.zeros(1000, dtype=[("t", "<i8"), ("x", "<u2"), ("y", "<u2"), ("p", "u1")])
    for k in "txyp":
        rec[k] = d[k]
    np.save(tmp_path / "b.npy", rec)
    src = open_events(tmp_path / "b.npy", sensor_hw=(260, 346))
    assert_same(src.read_all(), d)
    assert src.time_range() == (int(d["t"][0]), int(d["t"][-1]))
    from eventgem_jax.frames.build import expected_windows

    assert expected_windows(src, window_us=50_000) == (d["t"][-1] - d["t"][0]) // 50_000


def test_text_with_header_and_comments(tmp_path):
    d = synthetic(50)
    t_s = (d["t"] - d["t"][0]) / 1e6
    lines = ["# t x y p", "346 260"] + [f"{t:.6f} {x} {y} {p}" for t, x, y, p in zip(t_s, d["x"], d["y"], d["p"])]
    (tmp_path / "e.txt").write_text("\n".join(lines) + "\n")
    src = open_events(tmp_path / "e.txt")
    assert (src.height, src.width, src.time_unit) == (260, 346, "s")
    assert_same(src.read_all(), d, t_us=d["t"] - d["t"][0])
    assert [len(c) for c in src.chunks(20)] == [20, 20, 10]


def test_sensor_size_inferred_when_absent(tmp_path):
    d = synthetic()
    np.savez(tmp_path / "c.npz", **d)
    src = open_events(tmp_path / "c.npz")
    assert src.sensor_inferred and (src.height, src.width) == (d["y"].max() + 1, d["x"].max() + 1)


# --------------------------------------------------------------------------- bad input


@pytest.mark.parametrize("case", ["missing", "unknown", "truncated_npz", "truncated_aedat", "truncated_h5",
                                  "truncated_evt2", "wrong_fields", "nan_t", "bad_text", "evt4_header"])
def test_bad_files_give_one_line_errors(tmp_path, case):
    d = synthetic()
    if case == "missing":
        path, match = tmp_path / "nope.npz", "no such file"
    elif case == "unknown":
        path, match = tmp_path / "x.bin", "unknown event file format"
        path.write_bytes(b"\x00\x01garbage")
    elif case == "truncated_npz":
        np.savez(tmp_path / "full.npz", **d)
        path, match = tmp_path / "t.npz", "npz"
        path.write_bytes((tmp_path / "full.npz").read_bytes()[:3000])
    elif case == "truncated_aedat":
        path, match = tmp_path / "t.aedat4", "AEDAT"
        path.write_bytes(shared_path("data", "events", "davis346.aedat4").read_bytes()[:700_000])
    elif case == "truncated_h5":
        with h5py.File(tmp_path / "full.h5", "w") as f:
            for k in "xytp":
                f.create_dataset(f"events/{k}", data=d[k])
        path, match = tmp_path / "t.h5", "HDF5|truncated"
        path.write_bytes((tmp_path / "full.h5").read_bytes()[:4000])
    elif case == "truncated_evt2":
        write_evt2(tmp_path / "full.raw", d["x"], d["y"], d["t"] - d["t"][0], d["p"])
        path, match = tmp_path / "t.raw", "truncated"
        path.write_bytes((tmp_path / "full.raw").read_bytes()[:-2])
    elif case == "wrong_fields":
        path, match = tmp_path / "w.npz", "no 't' field"
        np.savez(path, x=d["x"], y=d["y"], time=d["t"], p=d["p"])
    elif case == "nan_t":
        path, match = tmp_path / "n.npz", "NaN"
        np.savez(path, x=d["x"], y=d["y"], t=np.where(np.arange(1000) == 500, np.nan, 1.0), p=d["p"],
                 sensor_hw=np.array([260, 346]))
    elif case == "bad_text":
        path, match = tmp_path / "b.txt", "line 3: expected 4 columns"
        path.write_text("346 260\n0.1 1 2 1\n0.2 1 2\n")
    else:
        path, match = tmp_path / "e4.raw", "not an EVT 2.0 RAW file \\(header says 4.0\\)"  # EVT 3.0: test_evt3
        path.write_bytes(b"% evt 4.0\n% geometry 640x480\n" + b"\x00" * 16)
    with pytest.raises(EventGemError, match=match) as exc:
        src = open_events(path)
        for _ in src.chunks(100):
            pass
    assert "\n" not in str(exc.value)


# --------------------------------------------------------------------------- streaming


@pytest.mark.slow
def test_streaming_holds_one_window_not_the_file(tmp_path):
    """A 4M-event recording (52 MB of fields) windowed with bounded memory: tracemalloc
    (numpy reports its buffers to it) must stay far below the file's size."""
    n = 4_000_000
    rng = np.random.default_rng(0)
    t = np.sort(rng.integers(0, 20_000_000, n)).astype(np.int64)  # 20 s, ~10k events per 50 ms
    np.savez(tmp_path / "big.npz", x=rng.integers(0, 346, n).astype(np.uint16),
             y=rng.integers(0, 260, n).astype(np.uint16), t=t, p=rng.integers(0, 2, n).astype(np.uint8),
             sensor_hw=np.array([260, 346]))
    file_bytes = n * (2 + 2 + 8 + 1)
    del t
    gc.collect()
    src = open_events(tmp_path / "big.npz")
    report = FilterReport()
    tracemalloc.start()
    count, held = 0, 0
    for w in time_windows(src.chunks(100_000), report=report):
        count += 1
        held = max(held, len(w.events))
    _, peak = tracemalloc.get_traced_memory()
    tracemalloc.stop()
    assert count == report.windows == 399  # floor((t_last - t_first) / 50 ms)
    assert report.events_read == n
    assert peak < file_bytes / 4, f"peak {peak / 1e6:.1f} MB for a {file_bytes / 1e6:.0f} MB stream"
    assert held < 12_000


def _gappy(n=6000, seed=1, t0=1_587_452_582_350_000):
    """Events over 10 windows of 50 ms with no events in windows 3 and 4 (a gap at a share's start)."""
    d = synthetic(n, seed, t0)
    d["t"] = np.sort(np.random.default_rng(seed).integers(t0, t0 + 500_000, n)).astype(np.int64)
    keep = (d["t"] < t0 + 150_000) | (d["t"] >= t0 + 250_000)
    return {k: v[keep] for k, v in d.items()}


@pytest.mark.parametrize("fmt", ["hdf5", "npy"])
def test_skipped_windows_are_not_read_from_a_seekable_file(tmp_path, fmt):
    from eventgem_jax.frames.build import RepresentationSpec, iter_frames

    d = _gappy()
    t_ns = d["t"] * 1000 + 417  # sub-us digits: the seek compares floored microseconds, as the windowing
    if fmt == "hdf5":
        path = tmp_path / "a.h5"
        with h5py.File(path, "w") as f:
            for k in "xyp":
                f.create_dataset(f"events/{k}", data=d[k])
            f.create_dataset("events/t", data=t_ns)
    else:
        path = tmp_path / "a.npy"
        rec = np.zeros(len(d["t"]), dtype=[("t", "<i8"), ("x", "<u2"), ("y", "<u2"), ("p", "u1")])
        for k in "xyp":
            rec[k] = d[k]
        rec["t"] = d["t"]  # npy: microseconds
        np.save(path, rec)
    # the reference: the same events in an npz, which is read in order only (cut, not seeked)
    np.savez(tmp_path / "a.npz", x=d["x"], y=d["y"], t=d["t"], p=d["p"], sensor_hw=np.array([260, 346]))
    src = open_events(path, sensor_hw=(260, 346))
    ref = open_events(tmp_path / "a.npz")
    assert src.seekable and not ref.seekable
    t_us = d["t"]
    for target in (t_us[0] - 1, t_us[0], t_us[1000] + 1, d["t"][0] + 200_000, t_us[-1], t_us[-1] + 1):
        assert src.seek_time(int(target)) == int(np.searchsorted(t_us, target, side="left")), target
    spec = RepresentationSpec(kind="histogram")
    hot = np.array([[int(d["x"][0]), int(d["y"][0])]])
    for skip, max_windows, offset in ((0, None, None), (1, None, None), (3, None, None), (4, 6, None), (5, None, None),
                                      (6, 6, None), (2, None, int(t_us[0]) - 20_000), (9, None, None), (12, None, None)):
        kw = dict(window_us=50_000, offset_us=offset, max_windows=max_windows, hot_pixels=hot, batch_size=2,
                  skip_windows=skip)
        starts = []
        orig = src.chunks
        src.chunks = lambda *a, **k: (starts.append(k.get("start", 0)), orig(*a, **k))[1]
        try:
            got = list(iter_frames(src, spec, **kw))
        finally:
            src.chunks = orig
        want = list(iter_frames(ref, spec, **kw))
        assert [b.t_start_us.tolist() for b in got] == [b.t_start_us.tolist() for b in want], (skip, max_windows)
        n = 9 if offset is None else 10  # 500 ms of events, the partial last window dropped
        assert sum(len(b.t_start_us) for b in got) == max(0, min(n, max_windows or n) - skip), (skip, max_windows)
        for a, b in zip(got, want):
            np.testing.assert_array_equal(a.frames, b.frames)
            np.testing.assert_array_equal(a.t_end_us, b.t_end_us)
        if skip and (max_windows is None or skip < max_windows):
            origin = t_us[0] if offset is None else offset
            assert starts == [int(np.searchsorted(t_us, origin + skip * 50_000))], (skip, starts)
    with pytest.raises(EventGemError, match="read in order only"):
        next(ref.chunks(100, start=5))
