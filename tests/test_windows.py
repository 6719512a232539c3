"""Windowing (Event-LAB convention), filtering reports, padding and capacity buckets."""

from __future__ import annotations

import numpy as np
import pytest

from eventgem_jax.errors import EventGemError
from eventgem_jax.events.container import Events, make_events
from eventgem_jax.frames.windows import (
    MIN_CAPACITY,
    FilterReport,
    bucket_capacity,
    count_windows,
    load_hot_pixels,
    pad_windows,
    time_windows,
)


def ev_from(t, x=None, y=None, p=None, h=10, w=10):
    t = np.asarray(t, np.int64)
    n = len(t)
    return Events(np.zeros(n, np.int32) if x is None else np.asarray(x, np.int32),
                  np.zeros(n, np.int32) if y is None else np.asarray(y, np.int32), t,
                  np.ones(n, np.uint8) if p is None else np.asarray(p, np.uint8), h, w)


def chunked(ev, size):
    return [ev[i:i + size] for i in range(0, len(ev), size)]


@pytest.mark.parametrize("chunk", [1, 3, 1000])
def test_window_count_and_bounds_follow_event_lab(chunk):
    t = [100, 120, 149, 150, 199, 260, 400, 449]
    ev = ev_from(t)
    rep = FilterReport()
    ws = list(time_windows(chunked(ev, chunk), window_us=50, report=rep))
    # start = first event = 100; count = floor((449 - 100) / 50) = 6; the partial [400, 450) is dropped
    assert [w.t_start_us for w in ws] == [100, 150, 200, 250, 300, 350]
    assert [len(w.events) for w in ws] == [3, 2, 0, 1, 0, 0]
    assert rep.after_last_window == 2 and rep.windows == 6
    assert all(w.t_end_us - w.t_start_us == 50 for w in ws)


def test_events_at_the_first_tick_are_kept():
    ws = list(time_windows([ev_from([0, 0, 10, 60])], window_us=50))
    assert len(ws[0].events) == 3  # Event-LAB's builder would lose the two at t == start


def test_offset_drops_and_counts_earlier_events():
    rep = FilterReport()
    ws = list(time_windows([ev_from([5, 10, 20, 30, 80, 131])], window_us=50, offset_us=15, report=rep))
    assert [(w.t_start_us, len(w.events)) for w in ws] == [(15, 2), (65, 1)]
    assert rep.before_start == 2


def test_max_windows_and_bad_arguments():
    ev = ev_from(np.arange(0, 1000, 7))
    assert len(list(time_windows([ev], window_us=50, max_windows=3))) == 3
    with pytest.raises(EventGemError, match="window length must be positive"):
        list(time_windows([ev], window_us=0))
    with pytest.raises(EventGemError, match="max_windows must be positive"):
        list(time_windows([ev], window_us=50, max_windows=0))
    with pytest.raises(EventGemError, match="events_per_window must be positive"):
        list(count_windows([ev], events_per_window=0))


def test_out_of_sensor_and_hot_pixels_are_dropped_and_counted(tmp_path):
    (tmp_path / "hot.txt").write_text("# x, y\n3, 4\n\n7,1\n999, 999\n")
    hot = load_hot_pixels(tmp_path / "hot.txt")
    np.testing.assert_array_equal(hot, [[3, 4], [7, 1], [999, 999]])
    ev = ev_from([0, 1, 2, 3, 4, 100], x=[3, 3, 11, -1, 7, 0], y=[4, 5, 0, 0, 1, 0])
    rep = FilterReport()
    ws = list(time_windows([ev], window_us=50, hot_pixels=hot, report=rep))
    assert rep.out_of_sensor == 2 and rep.hot_pixel == 2
    np.testing.assert_array_equal(ws[0].events.y, [5])
    assert "2 outside the sensor" in rep.summary() and "2 on hot pixels" in rep.summary()


def test_a_reader_failing_mid_stream_leaves_a_counted_partial_window():
    def chunks():
        yield ev_from([100, 120, 160, 170])
        raise EventGemError("cut.aedat4: truncated")

    rep, ws = FilterReport(), []
    with pytest.raises(EventGemError, match="truncated"):
        for w in time_windows(chunks(), window_us=50, report=rep):
            ws.append(w)  # noqa: PERF402 - the windows before the failure
    # [100, 150) was complete; 160 and 170 wait in [150, 200) when the reader fails
    assert [len(w.events) for w in ws] == [2] and rep.after_last_window == 2 and rep.start_us == 100


def test_unsorted_timestamps_are_rejected_with_position():
    with pytest.raises(EventGemError, match="timestamps decrease at event 3"):
        list(time_windows([ev_from([0, 5, 9]), ev_from([8, 12])], window_us=50))
    with pytest.raises(EventGemError, match="timestamps decrease at event 2"):
        list(time_windows([ev_from([0, 5, 4, 6])], window_us=50))


def test_nan_timestamps_and_time_units():
    with pytest.raises(EventGemError, match="NaN"):
        make_events([0], [0], [np.nan], [1], height=2, width=2, time_unit="s")
    e = make_events([0, 1], [0, 1], [1_500, 2_999], [1, -1], height=2, width=2, time_unit="ns")
    np.testing.assert_array_equal(e.t, [1, 2])
    np.testing.assert_array_equal(e.p, [1, 0])
    e = make_events([0], [0], [1.25], [True], height=2, width=2, time_unit="s")
    assert e.t[0] == 1_250_000


def test_count_windows():
    rep = FilterReport()
    ws = list(count_windows([ev_from(np.arange(10) * 3)], events_per_window=4, report=rep))
    assert [len(w.events) for w in ws] == [4, 4] and rep.after_last_window == 2
    assert (ws[1].t_start_us, ws[1].t_end_us) == (12, 22)


def test_padding_and_capacity_buckets():
    assert bucket_capacity(0) == MIN_CAPACITY
    assert bucket_capacity(MIN_CAPACITY + 1) == 3 * MIN_CAPACITY // 2
    assert bucket_capacity(3 * MIN_CAPACITY // 2 + 1) == 2 * MIN_CAPACITY
    assert bucket_capacity(49_106) == 49_152  # the real W0: a third less padding than 65,536
    with pytest.raises(EventGemError, match="capacity limit"):
        bucket_capacity(5000, max_capacity=4096)
    ws = list(time_windows([ev_from([100, 101, 160, 170, 171, 240])], window_us=50))
    pe = pad_windows(ws)
    assert pe.x.shape == (2, MIN_CAPACITY) and pe.valid.sum(1).tolist() == [2, 3]
    np.testing.assert_array_equal(pe.t[1, :3], [10, 20, 21])  # us since the window start
    assert pe.t.dtype == np.int32 and not pe.t[:, 3:].any()
    assert pe.x.dtype == np.int16 and pe.p.dtype == np.uint8  # compact on the way to the device
