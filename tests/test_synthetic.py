"""The synthetic two-traverse generator: ground truth, event statistics, the camera model, determinism."""

import dataclasses
import functools
import json

import numpy as np
import pytest

from eventgem_jax.evaluation.datasets import ground_truth, open_traverse
from eventgem_jax.evaluation.groundtruth import haversine_m, route_length_m
from eventgem_jax.events import synthetic as S


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    root = tmp_path_factory.mktemp("synth")
    summaries = S.generate_dataset(root, route_seconds=10.0, seed=3)
    return root, summaries


def _meta(root, name):
    return json.loads((root / name / f"{name}_meta.json").read_text())


@pytest.mark.slow
def test_layout_and_nmea(dataset):
    root, summaries = dataset
    for s in summaries:
        name = s["name"]
        tr = open_traverse("brisbane", root, name)
        # Not a Brisbane release name: no table offset, windows start at the first event.
        assert tr.offset_s is None and tr.sensor_hw == (260, 346) and tr.pose.kind == "geo" and tr.pose.absolute
        np.testing.assert_array_equal(tr.hot_pixels(), s["hot_pixels"])
        lines = (root / name / f"{name}_ground_truth.nmea").read_text().splitlines()
        assert len(lines) == 2 * s["gps_fixes"]
        for line in lines:  # every sentence RMC or GGA with a correct checksum
            body, cs = line[1:].split("*")
            assert body[:5] in ("GPRMC", "GPGGA")
            assert functools.reduce(lambda a, c: a ^ ord(c), body, 0) == int(cs, 16)
        # The pose track starts at the first event (same second), as pose-start alignment needs.
        t_first = tr.open_events().time_range()[0] / 1e6
        assert abs(tr.pose.t[0] - t_first) < 0.01 and tr.pose.t[0] == pytest.approx(s["start_epoch_s"])


@pytest.mark.slow
def test_ground_truth_consistent_with_path(dataset):
    root, summaries = dataset
    scene = S.SceneConfig(**{k: tuple(v) if isinstance(v, list) else v for k, v in summaries[0]["scene"].items()})
    for s in summaries:
        tr = open_traverse("brisbane", root, s["name"])
        path = _meta(root, s["name"])["path"]
        # GPS fixes against the true (laterally offset) path at their times: within the GPS noise (5 sigma).
        t_rel = tr.pose.t - s["start_epoch_s"]
        true = S.route_latlon(scene, np.interp(t_rel, path["t_s"], path["s_m"]),
                              np.interp(t_rel, path["t_s"], path["lateral_m"]))
        err = haversine_m(tr.pose.pos[:, 0], tr.pose.pos[:, 1], true[:, 0], true[:, 1])
        assert err.max() < 5 * scene.gps_noise_m * np.sqrt(2) + 0.05
        # Event-LAB keeps fixes > 1e-4 deg apart: the kept track spans the route less at most two steps.
        assert scene.route_m - 30 < route_length_m(tr.pose) < scene.route_m + 5
    ref, qry = (open_traverse("brisbane", root, s["name"]) for s in summaries)
    window_s = 0.5
    n_ref, n_qry = int(summaries[0]["duration_s"] / window_s), int(summaries[1]["duration_s"] / window_s)
    gt, info = ground_truth(ref, qry, n_ref=n_ref, n_qry=n_qry, window_s=window_s, tol_m=5.0, rule="per-window")
    # Independent: the true route distance at each window centre; the nearest reference the
    # ground truth picks is within one reference window's travel of the query's true position.
    pr, pq = (_meta(root, s["name"])["path"] for s in summaries)
    s_ref = np.interp((np.arange(n_ref) + 0.5) * window_s, pr["t_s"], pr["s_m"])
    s_qry = np.interp((np.arange(n_qry) + 0.5) * window_s, pq["t_s"], pq["s_m"])
    best = info["nearest_reference"]
    spacing = np.diff(s_ref).max()
    # Past the last kept fix Event-LAB clamps the position (as on the real data): compare where
    # both tracks are covered.
    covered = min(np.interp(p.t[-1] - s["start_epoch_s"], m["t_s"], m["s_m"])
                  for p, m, s in ((ref.pose, pr, summaries[0]), (qry.pose, pq, summaries[1])))
    ok = s_qry <= covered
    assert ok.sum() >= n_qry // 2
    assert np.abs(s_ref[best] - s_qry)[ok].max() < spacing + 2.0
    assert gt[best, np.arange(n_qry)].all() and gt.sum(0).min() >= 1
    # The query is faster: it covers the route in fewer windows, and its matches run diagonally.
    assert n_qry < n_ref and np.all(np.diff(best) >= 0)


@pytest.mark.slow
def test_event_statistics(dataset):
    root, summaries = dataset
    for s in summaries:
        ev = open_traverse("brisbane", root, s["name"]).open_events().read_all()
        t, x, y, p = (np.asarray(a) for a in (ev.t, ev.x, ev.y, ev.p))
        assert np.all(np.diff(t) >= 0) and x.max() < 346 and y.max() < 260
        t0 = s["start_epoch_s"] * 1e6
        assert t[0] >= t0 and t[-1] <= t0 + s["duration_s"] * 1e6 + 1
        rate = len(t) / s["duration_s"]
        assert 1e5 < rate < 8e5, rate  # a DAVIS346 driving past a street: hundreds of kev/s
        assert 0.4 < p.mean() < 0.6  # polarity balance: a scrolling scene brightens as much as it darkens
        # Hot pixels fire at about hot_pixel_hz each (Poisson, 6 sigma) on top of the scene.
        cam = S.CameraConfig()
        lin = y.astype(np.int64) * 346 + x
        for hx, hy in s["hot_pixels"]:
            n = np.count_nonzero(lin == hy * 346 + hx)
            expect = cam.hot_pixel_hz * s["duration_s"]
            assert expect - 6 * np.sqrt(expect) < n < expect + 6 * np.sqrt(expect) + 60
    # The query's background noise is configured higher: 2x per pixel.
    assert summaries[1]["traverse"]["noise_scale"] == 2.0 and summaries[1]["traverse"]["gain"] < 1


def _edge_scene(route_m, *, threshold=0.35, refractory_us=0):
    """One vertical edge (bright left, dark right) in the far layer; the other layers empty."""
    h, w = S.SENSOR_HW
    cfg = S.SceneConfig(route_m=route_m, depth_m=(10.0, 10.0, 10.0), fps=120.0)
    rate = cfg.focal_px / 10.0
    width = int(route_m * rate) + 2 * w
    far = np.full((h + 32, width), 0.1, np.float32)
    edge = w + int(route_m * rate / 2)
    far[:, :edge] = 0.5
    zeros = np.zeros_like(far)
    scene = S.Scene((far, zeros, zeros), (np.ones_like(far), zeros, zeros), (rate,) * 3, w, cfg)
    cam = S.CameraConfig(threshold=threshold, threshold_sigma=0.0, refractory_us=refractory_us, noise_hz=0.0,
                         hot_pixels=0)
    trav = S.TraverseConfig(name="edge", start_utc="2024-01-01T00:00:00", bump_px=0.0, lateral_m=0.0, seed=1)
    return scene, cam, trav, edge, rate


def test_contrast_threshold_and_timestamps():
    """An edge of log contrast log(0.51 / 0.11) sweeping every pixel: floor(1.53 / 0.35) = 4 OFF
    events per pixel, each when the edge is at that pixel."""
    h, w = S.SENSOR_HW
    scene, cam, trav, edge, rate = _edge_scene(40.0)
    drive = S.plan_drive(scene.config, trav)
    t, x, _y, p, hot = S.simulate_events(scene, drive, trav, cam)
    per = int(np.floor(np.log(0.51 / 0.11) / 0.35))
    assert per == 4 and len(t) == per * h * w and not p.any() and len(hot) == 0
    assert np.all(np.diff(t) >= 0)
    # The edge sits at screen column u = edge - (margin + s * rate - w / 2); the pixel centre
    # (x + 0.5 under OpenCV's bilinear sampling) crosses log-midway at about s = (edge - margin + w/2 - x) / rate.
    s_evt = np.interp(t / 1e6, drive.t, drive.s)
    s_expect = (edge - scene.margin + w / 2 - x) / rate
    assert np.abs(s_evt - s_expect).max() < 1.5 / rate  # within 1.5 px of travel


def test_refractory_period():
    # A steeper edge (10 events per pixel over about 1 frame interval) with a 4 ms refractory period.
    scene, cam, trav, _, _ = _edge_scene(20.0, threshold=0.15, refractory_us=4000)
    drive = S.plan_drive(scene.config, trav)
    t, x, y, _, _ = S.simulate_events(scene, drive, trav, cam)
    lin = y.astype(np.int64) * 346 + x
    o = np.lexsort((t, lin))
    same = np.diff(lin[o]) == 0
    gaps = np.diff(t[o])[same]
    assert gaps.min() >= 4000 - 1  # timestamps are floored to 1 us
    full = dataclasses.replace(cam, refractory_us=0)
    assert len(S.simulate_events(scene, drive, trav, full)[0]) > len(t)  # some crossings were suppressed


@pytest.mark.slow
def test_same_seed_same_bytes(tmp_path):
    for d, seed in (("a", 5), ("b", 5), ("c", 6)):
        S.generate_dataset(tmp_path / d, route_seconds=2.0, seed=seed)
    files = sorted(p.relative_to(tmp_path / "a") for p in (tmp_path / "a").rglob("*") if p.is_file())
    assert len(files) == 8
    for f in files:
        assert (tmp_path / "a" / f).read_bytes() == (tmp_path / "b" / f).read_bytes(), f
    h5 = files[[f.suffix for f in files].index(".hdf5")]
    assert (tmp_path / "a" / h5).read_bytes() != (tmp_path / "c" / h5).read_bytes()


def test_bad_input(tmp_path):
    from eventgem_jax.errors import EventGemError

    with pytest.raises(EventGemError, match="route_seconds"):
        S.generate_dataset(tmp_path, route_seconds=0)
    with pytest.raises(EventGemError, match="ISO time"):
        S.start_epoch_s("yesterday")
