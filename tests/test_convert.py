"""``eventgem convert``: the real EVT 3.0 file and small bags to .npz and the Event-LAB HDF5
layout, read back and compared field by field with the references; time cuts, the sensor cut,
atomicity on failure, and the command line."""

from __future__ import annotations

import os

import h5py
import numpy as np
import pytest
from bag_writers import write_array_bag
from conftest import shared_path
from test_bags import events, same

from eventgem_jax.cli import main
from eventgem_jax.errors import EventGemError
from eventgem_jax.events.convert import convert
from eventgem_jax.events.readers import open_events

HEADER = b"% evt 3.0\n% format EVT3;height=480;width=640\n% end\n"


def _ref(name):
    with np.load(shared_path("data", "events", name)) as z:
        return {k: z[k] for k in ("x", "y", "t", "p", "sensor_hw")}


def test_real_evt3_to_npz_and_hdf5_equal_in_every_field(tmp_path):
    ref = _ref("prophesee_evt3_events.npz")
    src = open_events(shared_path("data", "events", "prophesee_evt3.raw"))
    r = convert(src, tmp_path / "a.npz", chunk_size=7_777, progress=False)
    assert (r.events_read, r.written, r.out_of_sensor, r.backward_steps) == (219_596, 219_596, 0, 0)
    with np.load(tmp_path / "a.npz") as z:
        assert {k: z[k].dtype for k in "xytp"} == dict(x=np.uint16, y=np.uint16, t=np.int64, p=np.uint8)
        for k in ("x", "y", "t", "p", "sensor_hw"):
            np.testing.assert_array_equal(z[k], ref[k], err_msg=k)
    for unit, scale in (("ns", 1000), ("us", 1)):
        out = tmp_path / f"a_{unit}.hdf5"
        convert(src, out, t_unit=unit, chunk_size=50_000, progress=False)
        with h5py.File(out) as h5:
            g = h5["events"]
            assert (g.attrs["height"], g.attrs["width"], g["t"].attrs["unit"]) == (720, 1280, unit)
            assert g["t"].dtype == np.uint64
            np.testing.assert_array_equal(g["t"][:], ref["t"].astype(np.uint64) * scale)
        back = open_events(out).read_all()  # the HDF5 reader takes the unit attribute
        same(back, ref)
        assert (back.height, back.width) == (720, 1280)


@pytest.mark.parametrize("kind", ["bag", "evt3"])
def test_time_cut_keeps_t_start_to_t_end(tmp_path, kind):
    """A seekable bag starts reading at --t-start (seek), an EVT 3.0 file is read from the
    start; both keep exactly t_start <= t < t_end."""
    if kind == "bag":
        ev = events(3000, seed=11)
        write_array_bag(tmp_path / "in.bag", ev)
        src = open_events(tmp_path / "in.bag")
    else:
        ev = _ref("prophesee_evt3_events.npz")
        src = open_events(shared_path("data", "events", "prophesee_evt3.raw"))
    t = ev["t"]
    t0, t1 = int(t[len(t) // 4]) + 1, int(t[3 * len(t) // 4])
    r = convert(src, tmp_path / "cut.npz", t_start_us=t0, t_end_us=t1, chunk_size=500, progress=False)
    keep = (t >= t0) & (t < t1)
    same(open_events(tmp_path / "cut.npz").read_all(), {k: ev[k][keep] for k in "xytp"})
    assert r.written == keep.sum() and (r.t_first_us, r.t_last_us) == (int(t[keep][0]), int(t[keep][-1]))
    # the read stops within a chunk of t_end; a bag's seek starts it at t_start (its message's
    # earlier events are cut before counting), an EVT 3.0 file is read from its first event
    assert r.events_read <= np.count_nonzero(t < t1) - (np.count_nonzero(t < t0) if kind == "bag" else 0) + 500
    assert r.events_read >= (keep.sum() if kind == "bag" else np.count_nonzero(t < t1))
    assert r.events_read - r.written == r.outside_time


def test_out_of_sensor_events_are_dropped_and_counted(tmp_path):
    ev = events(1000, seed=4)
    ev["x"][[3, 50, 700]] = [346, 400, 1000]  # outside the declared 346 x 260
    write_array_bag(tmp_path / "o.bag", ev)
    r = convert(open_events(tmp_path / "o.bag"), tmp_path / "o.h5", progress=False)
    assert (r.events_read, r.out_of_sensor, r.written) == (1000, 3, 997)
    inside = ev["x"] < 346
    same(open_events(tmp_path / "o.h5").read_all(), {k: ev[k][inside] for k in "xytp"})


@pytest.mark.parametrize("ext", [".npz", ".h5"])
def test_a_failure_leaves_nothing(tmp_path, ext):
    """A truncated EVT 3.0 file: the read fails at the cut after streaming what precedes it
    into the output's temporary file; the output never appears and nothing is left behind."""
    words = np.tile(np.array([0x8001, 0x0010, 0x2005, 0x2006, 0x6100, 0x2007], "<u2"), 5000)
    (tmp_path / "in").mkdir()
    (tmp_path / "in" / "cut.raw").write_bytes(HEADER + words.tobytes() + b"\x01")
    out_dir = tmp_path / "out"
    with pytest.raises(EventGemError, match=r"cut\.raw: EVT 3\.0 data is truncated mid-word") as e:
        convert(open_events(tmp_path / "in" / "cut.raw"), out_dir / f"x{ext}", chunk_size=1000, progress=False)
    assert "\n" not in str(e.value)
    assert os.listdir(out_dir) == []  # no output, no temporary or spill file


def test_convert_command_line(tmp_path, capsys):
    ev = events(2000, seed=8)
    write_array_bag(tmp_path / "two.bag", ev, extra_topics=[("/dvs_right/events", "dvs_msgs")])
    out = tmp_path / "r.npz"
    argv = ["convert", str(tmp_path / "two.bag"), str(out)]
    assert main(argv) == 2  # two event topics
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "several event topics (/dvs/events, /dvs_right/events)" in err
    assert not out.exists()
    t0 = ev["t"][500] / 1e6
    assert main([*argv, "--topic", "/dvs_right/events", "--t-start", f"{t0:.6f}"]) == 0
    err = capsys.readouterr().err
    keep = ev["t"] >= round(t0 * 1e6)
    assert f"wrote {out}: {keep.sum():,} events" in err and "346x260 (W x H)" in err
    assert "convert" in err  # the progress bar (tqdm, on stderr)
    same(open_events(out).read_all(), {k: ev[k][keep] for k in "xytp"})
    # an existing output is kept unless --force; a bad extension; --topic on a file
    assert main([*argv, "--topic", "/dvs/events"]) == 2 and "exists (pass --force" in capsys.readouterr().err
    assert main([*argv, "--topic", "/dvs/events", "--force", "--quiet"]) == 0
    assert capsys.readouterr().err == ""
    same(open_events(out).read_all(), ev)
    assert main(["convert", str(out), str(tmp_path / "x.csv")]) == 2
    assert "output must be .npz, .h5 or .hdf5" in capsys.readouterr().err
    assert main(["convert", str(out), str(tmp_path / "y.h5"), "--topic", "/a"]) == 2
    assert "--topic applies to ROS bags only" in capsys.readouterr().err
    assert main(["convert", str(out), str(out), "--force"]) == 2
    assert "would overwrite the input" in capsys.readouterr().err
