"""Dataset adapters on small files written in the real on-disk layouts."""

import shutil

import cv2
import h5py
import numpy as np
import pytest
from conftest import shared_path

from eventgem_jax.errors import EventGemError
from eventgem_jax.evaluation.datasets import (
    BRISBANE_OFFSETS_S,
    generic_traverse,
    ground_truth,
    load_frames_traverse_pair,
    open_traverse,
    read_pose_csv,
    read_pose_parquet,
    seconds_from,
)


def _events(n, t0, scale, hw, seed=0):
    rng = np.random.default_rng(seed)
    t = (t0 + np.sort(rng.integers(0, 2_000_000, n))).astype(np.int64)  # 2 s of events, us
    return (rng.integers(0, hw[1], n).astype(np.uint16), rng.integers(0, hw[0], n).astype(np.uint16),
            (t * scale).astype(np.uint64), rng.integers(0, 2, n).astype(np.uint8))


def test_brisbane_eventlab_layout(tmp_path):
    name = "sunset1"
    d = tmp_path / name
    d.mkdir()
    t0_us = int(BRISBANE_OFFSETS_S[name] * 1e6)
    x, y, t, p = _events(5000, t0_us, 1000, (260, 346))  # ns
    with h5py.File(d / f"{name}.hdf5", "w") as h5:
        g = h5.create_group("events")
        for k, v in dict(x=x, y=y, t=t, p=p).items():
            g[k] = v
    shutil.copy(shared_path("data", "brisbane_gps", "sunset1.nmea"), d / f"{name}_ground_truth.nmea")
    (d / f"{name}_hot_pixels.txt").write_text("10, 20\n30, 40\n")
    tr = open_traverse("brisbane", tmp_path, name)
    assert tr.offset_s == 1587452582.35 and tr.time_unit == "ns" and tr.environment == "outdoor"
    ev = tr.open_events().read_all()
    assert len(ev.t) == 5000 and int(np.asarray(ev.t)[0]) == int(t[0]) // 1000  # ns -> us
    np.testing.assert_array_equal(tr.hot_pixels(), [[10, 20], [30, 40]])
    assert len(tr.pose.t) == 578 and tr.default_tolerance_m == 70.0


def test_brisbane_release_names(tmp_path):
    x, y, t, p = _events(100, 0, 1000, (260, 346))
    with h5py.File(tmp_path / "dvs_vpr_2020-04-22-17-24-21.hdf5", "w") as h5:
        for k, v in dict(x=x, y=y, t=t, p=p).items():
            h5[f"events/{k}"] = v
    shutil.copy(shared_path("data", "brisbane_gps", "sunset2.nmea"), tmp_path / "20200422_172431-sunset2_concat.nmea")
    tr = open_traverse("brisbane", tmp_path, "sunset2")
    assert tr.events_path.name.startswith("dvs_vpr") and tr.hot_pixels_path is None and len(tr.pose.t) == 566
    with pytest.raises(EventGemError, match="not found"):
        open_traverse("brisbane", tmp_path, "morning")


def test_nsavp_layout(tmp_path):
    name = "R0_FA0"
    x, y, t, p = _events(3000, 1_600_000_000_000_000, 1000, (480, 640))
    with h5py.File(tmp_path / f"{name}_dvxplorer_left.h5", "w") as h5:
        g = h5.create_group("events")
        g.attrs["height"], g.attrs["width"] = 480, 640
        g["x_coordinates"], g["y_coordinates"], g["timestamps"], g["polarities"] = x, y, t, p
        g["timestamps"].attrs["units"] = "nanoseconds"
    n = 50
    ts = (1_600_000_000_000_000_000 + np.arange(n) * 100_000_000).astype(np.uint64)  # 10 Hz, ns
    ecef = np.column_stack([-1.0e6 + np.arange(n) * 1.0, 4.0e6 + np.arange(n) * 2.0, 4.5e6 + np.zeros(n)])
    with h5py.File(tmp_path / f"{name}_applanix.h5", "w") as h5:
        h5["pose_base_link/positions"] = ecef
        h5["pose_base_link/quaternions"] = np.tile([0, 0, 0, 1.0], (n, 1))
        h5["pose_base_link/timestamps"] = ts
    tr = open_traverse("nsavp", tmp_path, name)
    assert tr.open_events().read_all().t.shape == (3000,)
    assert tr.pose.kind == "xy" and tr.pose.absolute  # Event-LAB's ECEF x, y (the default)
    assert tr.pose.duration_s == pytest.approx(4.9)
    from eventgem_jax.evaluation.groundtruth import route_length_m
    assert route_length_m(tr.pose) == pytest.approx(49 * np.sqrt(5.0))


def _nsavp_pose_file(path, steps, n=11):
    """An applanix file in NSAVP's documented layout (nsavp_tools data_format.md 2.5), 10 Hz."""
    ts = (1_600_000_000_000_000_000 + np.arange(n) * 100_000_000).astype(np.uint64)
    ecef = np.array([-1.0e6, 4.0e6, 4.5e6]) + np.arange(n)[:, None] * np.asarray(steps, float)
    with h5py.File(path, "w") as h5:
        g = h5.create_group("pose_base_link")
        g["positions"], g["quaternions"], g["timestamps"] = ecef, np.tile([0, 0, 0, 1.0], (n, 1)), ts


def test_nsavp_route_distance_as_event_lab(tmp_path):
    # Steps of (3, 4, 12) m in ECEF: Event-LAB's loader measures hypot(3, 4) = 5 m a step (x and
    # y of `positions`, the first N x 3 dataset it visits), the vehicle drives sqrt(9+16+144) = 13.
    from eventgem_jax.evaluation import datasets as D
    from eventgem_jax.evaluation.groundtruth import route_length_m
    from eventgem_jax.evaluation.methods import make_config
    from eventgem_jax.evaluation.run import check_config, open_traverses

    for name in ("R0_FA0", "R0_FS0"):
        _nsavp_pose_file(tmp_path / f"{name}_applanix.h5", (3.0, 4.0, 12.0))
        x, y, t, p = _events(100, 1_600_000_000_000_000, 1000, (480, 640))
        with h5py.File(tmp_path / f"{name}_dvxplorer_left.h5", "w") as h5:
            g = h5.create_group("events")
            g["x_coordinates"], g["y_coordinates"], g["timestamps"], g["polarities"] = x, y, t, p
    planar = D.read_nsavp_pose(tmp_path / "R0_FA0_applanix.h5")
    assert planar.kind == "xy" and route_length_m(planar) == pytest.approx(50.0, abs=1e-6)
    # Times as Event-LAB's _to_seconds: float64 ns / 1e9, from the first sample (bit for bit).
    with h5py.File(tmp_path / "R0_FA0_applanix.h5", "r") as h5:
        ts = h5["pose_base_link/timestamps"][...].astype(np.float64) / 1e9
    np.testing.assert_array_equal(planar.t_rel, ts - ts[0])
    np.testing.assert_allclose(planar.t_rel, np.arange(11) * 0.1, atol=1e-6)
    full = D.read_nsavp_pose(tmp_path / "R0_FA0_applanix.h5", distance="ecef")
    assert full.kind == "xyz" and route_length_m(full) == pytest.approx(130.0, abs=1e-6)
    with pytest.raises(EventGemError, match="route distance must be one of"):
        D.read_nsavp_pose(tmp_path / "R0_FA0_applanix.h5", distance="enu")
    # evaluate's setting reaches the adapter and is recorded in the config.
    base = dict(dataset="nsavp", data_root=str(tmp_path), reference="R0_FA0", query="R0_FS0", method=("sad",),
                out=str(tmp_path / "o"))
    for value, kind, length in (("event-lab", "xy", 50.0), ("ecef", "xyz", 130.0)):
        cfg = make_config(**base, nsavp_distance=value)
        ref, (qry,), _ = open_traverses(cfg)
        assert (ref.pose.kind, qry.pose.kind) == (kind, kind) and route_length_m(ref.pose) == pytest.approx(length)
        assert cfg.record()["nsavp_distance"] == value
    assert make_config(**base).nsavp_distance == "event-lab"
    with pytest.raises(EventGemError, match="--nsavp-distance must be one of"):
        check_config(make_config(**base, nsavp_distance="enu"))


def test_fast_slow_layout(tmp_path):
    pa = pytest.importorskip("pyarrow")
    import pyarrow.parquet as pq

    name = "default_1"
    d = tmp_path / name
    d.mkdir()
    x, y, t, p = _events(1000, 1_700_000_000_000_000, 1, (260, 346))  # us
    with h5py.File(d / f"{name}.hdf5", "w") as h5:
        for k, v in dict(x=x, y=y, t=t, p=p).items():
            h5[f"events/{k}"] = v
    tt = 1_700_000_000.0 + np.arange(21) * 0.1
    pq.write_table(pa.table({"t": tt, "x": np.arange(21) * 0.05, "y": np.zeros(21)}), d / f"{name}_ground_truth.parquet")
    tr = open_traverse("fast-slow", tmp_path, name)
    assert tr.time_unit == "us" and tr.environment == "indoor" and tr.default_tolerance_m == 3.0
    ev = tr.open_events().read_all()
    assert int(np.asarray(ev.t)[0]) == int(t[0])
    assert tr.pose.kind == "xy" and tr.pose.t[0] == pytest.approx(1_700_000_000.0)
    gt, info = ground_truth(tr, tr, n_ref=40, n_qry=40, window_s=0.05)
    assert info["tolerance_m"] == 3.0 and gt.shape == (40, 40) and gt.diagonal().all()
    # Also a folder of parquet files, concatenated in name order.
    pq.write_table(pa.table({"time": tt[:10], "x": np.zeros(10), "y": np.arange(10.0)}), d / "a.parquet")
    pq.write_table(pa.table({"time": tt[10:], "x": np.zeros(11), "y": np.arange(10.0, 21)}), d / "b.parquet")
    (d / f"{name}_ground_truth.parquet").unlink()
    assert len(read_pose_parquet(d).t) == 21


def test_generic_csv(tmp_path):
    np.savez(tmp_path / "ev.npz", x=np.zeros(10, np.uint16), y=np.zeros(10, np.uint16),
             t=np.arange(10, dtype=np.int64) * 1000, p=np.ones(10, np.uint8))
    (tmp_path / "pose.csv").write_text("timestamp,lat,lon\n0,-27.5,152.9\n1,-27.5001,152.9\n2,-27.5002,152.9\n")
    tr = generic_traverse(tmp_path / "ev.npz", tmp_path / "pose.csv")
    assert tr.pose.kind == "geo" and len(tr.pose.t) == 3
    (tmp_path / "xy.csv").write_text("t,x,y\n0,0,0\n1000000,1,0\n")
    assert read_pose_csv(tmp_path / "xy.csv", time_unit="us").t[-1] == pytest.approx(1.0)
    (tmp_path / "bad.csv").write_text("when,a,b\n0,1,2\n1,2,3\n")
    with pytest.raises(EventGemError, match="no time column"):
        read_pose_csv(tmp_path / "bad.csv")
    np.testing.assert_allclose(seconds_from([2e15]), [2e6])  # Event-LAB magnitude rule: ns


def test_frames_layout_and_bad_input(tmp_path):
    for name, n in (("ref", 3), ("qry", 2)):
        (tmp_path / name).mkdir()
        for i in range(n):
            cv2.imwrite(str(tmp_path / name / f"img_{i:03d}.png"), np.full((8, 10), i * 10, np.uint8))
    np.save(tmp_path / "GT.npy", np.eye(3, 2))
    pair = load_frames_traverse_pair(tmp_path, reference="ref", query="qry")
    assert pair.reference.frames.shape == (3, 8, 10) and pair.gt.dtype == bool
    assert pair.reference.frames[2, 0, 0] == 20.0
    np.save(tmp_path / "GT.npy", np.eye(2, 3))
    with pytest.raises(EventGemError, match="refs x queries"):
        load_frames_traverse_pair(tmp_path, reference="ref", query="qry")
    with pytest.raises(EventGemError, match="not found"):
        load_frames_traverse_pair(tmp_path, reference="nope", query="qry")
    (tmp_path / "empty").mkdir()
    with pytest.raises(EventGemError, match="empty"):
        load_frames_traverse_pair(tmp_path, reference="empty", query="qry")
    with pytest.raises(EventGemError, match="unknown dataset"):
        open_traverse("kitti", tmp_path, "x")
