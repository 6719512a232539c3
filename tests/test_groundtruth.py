"""Ground truth: Event-LAB route-percentage rule, radius rule, NMEA parsing (real Brisbane tracks)."""

import numpy as np
import pytest
from conftest import shared_path

from eventgem_jax.errors import EventGemError
from eventgem_jax.evaluation.groundtruth import (
    Pose,
    eventlab_ground_truth,
    nearest_resize_index,
    radius_ground_truth,
    read_nmea,
    resize_nearest,
    route_length_m,
    route_percentage,
)
from eventgem_jax.geodesy import haversine_m


def _line_pose(n=101, speed=1.0, t0=0.0):
    t = t0 + np.arange(n, dtype=float)
    return Pose(t=t, pos=np.column_stack([t * speed - t0 * speed, np.zeros(n)]), kind="xy")


def test_route_percentage_and_tolerance_on_a_straight_line():
    # Reference: 100 m at 1 m/s; query: the same route at 2.5 m/s (40 s). Windows 1 s.
    ref = _line_pose(101, 1.0)
    qry = Pose(t=np.arange(41.0), pos=np.column_stack([np.arange(41.0) * 2.5, np.zeros(41)]), kind="xy")
    gt, info = eventlab_ground_truth(ref, qry, n_ref=100, n_qry=40, window_s=1.0, tol_m=3.0)
    assert gt.shape == (100, 40) and info["reference_route_m"] == pytest.approx(100.0)
    # Query window j centre (j+0.5) s -> 2.5j+1.25 % ; reference i centre -> i+0.5 %: nearest
    # i = round(2.5j + 0.75) (never a tie).
    np.testing.assert_array_equal(info["nearest_reference"], np.floor(2.5 * np.arange(40) + 1.25))
    # +-3 m along the reference route: 3 m / (1 m per reference) -> rows best-3 .. best+3.
    for j in (0, 10, 39):
        b = info["nearest_reference"][j]
        np.testing.assert_array_equal(np.flatnonzero(gt[:, j]), np.arange(max(b - 3, 0), min(b + 3, 99) + 1))
    gt_p, _ = eventlab_ground_truth(ref, qry, n_ref=100, n_qry=40, window_s=1.0, tol_m=None, tol_places=2)
    assert gt_p[:, 10].sum() == 5


def test_percentage_clamped_and_monotone():
    ref = _line_pose(11)
    perc = route_percentage(ref, np.array([-5.0, 0.0, 5.0, 10.0, 50.0]))
    np.testing.assert_allclose(perc, [0, 0, 50, 100, 100])


def test_radius_ground_truth_flat_and_geo():
    ref, qry = _line_pose(101), _line_pose(101)
    gt, _ = radius_ground_truth(ref, qry, n_ref=100, n_qry=100, window_s=1.0, radius_m=2.0)
    assert gt[50].sum() == 5 and gt[50, 48:53].all()
    # 0.001 degree of latitude ~ 111.19 m (R = 6371 km).
    assert haversine_m(0.0, 0.0, 0.001, 0.0) == pytest.approx(111.19, abs=0.01)


def test_real_brisbane_nmea_tracks():
    s1 = read_nmea(shared_path("data", "brisbane_gps", "sunset1.nmea"))
    s2 = read_nmea(shared_path("data", "brisbane_gps", "sunset2.nmea"))
    # Kept fixes, durations and route lengths of the two official tracks (figures in the report).
    assert (len(s1.t), len(s2.t)) == (578, 566)
    assert s1.absolute and s1.t[0] == pytest.approx(1587452583.0)   # 2020-04-21 07:03:03 UTC
    assert s2.t[0] == pytest.approx(1587540274.0)
    assert s1.duration_s == pytest.approx(714.0) and s2.duration_s == pytest.approx(630.0)
    assert route_length_m(s1) == pytest.approx(8569.39, abs=0.05)
    assert route_length_m(s2) == pytest.approx(8534.45, abs=0.05)
    # 1 s windows to keep the test small: sunset2 reference x sunset1 query, +-70 m.
    gt, info = eventlab_ground_truth(s2, s1, n_ref=630, n_qry=714, window_s=1.0, tol_m=70.0)
    assert gt.shape == (630, 714) and gt.any(axis=0).all()
    best = info["nearest_reference"]
    assert (np.diff(best) >= 0).all() and best[0] == 0 and best[-1] == 629
    # Independent check: the matched reference is near the query in space for most queries
    # (route percentage is only a proxy for position: allow 3x the tolerance, 95 % of queries).
    from eventgem_jax.evaluation.groundtruth import frame_times, positions_at
    pr = positions_at(s2, frame_times(s2, 630, 1.0))[best]
    pq = positions_at(s1, frame_times(s1, 714, 1.0))
    d = haversine_m(pr[:, 0], pr[:, 1], pq[:, 0], pq[:, 1])
    assert np.mean(d < 210.0) > 0.95, np.percentile(d, [50, 90, 99])
    # Absolute alignment with the dataset offsets also works (windows start before the GPS).
    gt_abs, _ = eventlab_ground_truth(s2, s1, n_ref=600, n_qry=700, window_s=1.0, align="absolute",
                                      ref_origin_s=1587540271.65, qry_origin_s=1587452582.35)
    assert gt_abs.shape == (600, 700)


def test_bad_input(tmp_path):
    ref = _line_pose(11)
    with pytest.raises(EventGemError, match="exactly one"):
        eventlab_ground_truth(ref, ref, n_ref=5, n_qry=5, window_s=1.0, tol_m=None)
    with pytest.raises(EventGemError, match="nothing to evaluate"):
        eventlab_ground_truth(ref, ref, n_ref=0, n_qry=10, window_s=1.0)
    with pytest.raises(EventGemError, match="at least 2"):
        Pose(t=np.zeros(1), pos=np.zeros((1, 2)), kind="xy")
    bad = tmp_path / "x.nmea"
    bad.write_text("$GPGSV,4,1,15*78\nnot nmea\n")
    with pytest.raises(EventGemError, match="usable GPS fixes"):
        read_nmea(bad)
    with pytest.raises(EventGemError, match="cannot read"):
        read_nmea(tmp_path / "missing.nmea")


def test_nearest_resize_matches_skimage():
    skimage = pytest.importorskip("skimage.transform")
    for g, shape in [(g, s) for g in (np.random.default_rng(0).random((37, 53)) < 0.3,)
                     for s in ((20, 30), (37, 53), (50, 71), (36, 106))] + [
            (np.random.default_rng(1).random((40, 60)) < 0.5, (20, 30))]:  # exact halves: 2 -> 1
        want = skimage.resize(g.astype(np.uint8), shape, order=0, preserve_range=True, anti_aliasing=False)
        np.testing.assert_array_equal(resize_nearest(g, shape), want.astype(bool))
    # the index every cell reads, for every pair of sizes up to 64 (exact halves, thirds, ...)
    for n_in in range(1, 65):
        cells = np.arange(n_in, dtype=float)[:, None]
        for n_out in range(1, 65):
            want = skimage.resize(cells, (n_out, 1), order=0, preserve_range=True, anti_aliasing=False)[:, 0]
            np.testing.assert_array_equal(nearest_resize_index(n_in, n_out), want.astype(np.int64))
    with pytest.raises(EventGemError, match="cannot resize"):
        nearest_resize_index(0, 3)


def test_per_window_rule_clamps_windows_past_the_track():
    # 10 s track, 15 windows of 1 s: the last 5 centres (10.5 .. 14.5 s) lie past the last sample.
    ref = _line_pose(11)
    gt, info = eventlab_ground_truth(ref, ref, n_ref=15, n_qry=15, window_s=1.0, tol_m=0.0)
    assert info["clamped"]["query"] == {"before_track": 0, "after_track": 5}
    # Clamped windows sit at the track's end (100 %): the left binary search finds the first
    # reference at 100 %, the first clamped one (tol 0: no dilation).
    np.testing.assert_array_equal(info["nearest_reference"], [*range(10), 10, 10, 10, 10, 10])
    assert gt[10, 10:].all() and gt.sum() == 15
