"""ROS 1 / ROS 2 bags of event messages, written here with rosbags in the drivers' layouts."""

from __future__ import annotations

import numpy as np
import pytest
from bag_writers import mono_packets, split, write_array_bag, write_packet_bag
from test_evt3 import stream

from eventgem_jax.cli import main
from eventgem_jax.errors import EventGemError
from eventgem_jax.events.container import Events
from eventgem_jax.events.readers import open_events
from eventgem_jax.frames.windows import FilterReport, time_windows


def events(n=3000, seed=0, t0=1_587_452_582_350_000, span=2_000_000, hw=(260, 346)):
    rng = np.random.default_rng(seed)
    return dict(x=rng.integers(0, hw[1], n), y=rng.integers(0, hw[0], n),
                t=np.sort(rng.integers(t0, t0 + span, n)), p=rng.integers(0, 2, n))


def same(ev, ref):
    for k in "xytp":
        np.testing.assert_array_equal(getattr(ev, k), ref[k], err_msg=k)


def read(src, chunk):
    parts = list(src.chunks(chunk))
    assert all(len(c) <= chunk for c in parts)
    return Events.concatenate(parts, src.height, src.width)


@pytest.mark.parametrize("pkg", ["dvs_msgs", "prophesee_event_msgs"])
def test_ros1_event_arrays(tmp_path, pkg):
    ev = events()
    path = tmp_path / "rec.bag"
    write_array_bag(path, ev, pkg=pkg, topic="/dvs/events" if pkg == "dvs_msgs" else "/prophesee/camera/cd_events_buffer")
    src = open_events(path)
    assert (src.format, src.height, src.width, src.time_unit) == ("rosbag", 260, 346, "us")
    assert src.msgtype == f"{pkg}/msg/EventArray" and src.seekable
    for chunk in (1_000_000, 257):
        same(read(src, chunk), ev)  # the events' own ts (sub-us floored), not header.stamp nor receive time
    assert src.backward_steps == 0
    assert src.time_range() == (int(ev["t"][0]), int(ev["t"][-1]))


@pytest.mark.parametrize("storage", ["sqlite3", "mcap"])
def test_ros2_dvs_msgs(tmp_path, storage):
    ev = events(600, seed=2)
    write_array_bag(tmp_path / "bag", ev, ros=2, storage=storage)
    src = open_events(tmp_path / "bag")
    same(read(src, 100), ev)
    ext = ".db3" if storage == "sqlite3" else ".mcap"
    storage_file = next((tmp_path / "bag").glob(f"*{ext}"))
    same(open_events(storage_file).read_all(), ev)  # the storage file names its bag folder


@pytest.mark.parametrize("storage", ["sqlite3", "mcap"])
def test_ros2_evt3_packets_carry_decoder_state(tmp_path, storage):
    """One EVT 3.0 stream over 20 s (a time loop) cut into packets at random word boundaries:
    the events are those encoded, as if the stream were one file."""
    ev_in, enc = stream(4, 20_000_000, 10_000_000, n_groups=3000)
    data = enc.data()
    rng = np.random.default_rng(1)
    cuts = split(len(data) // 2, rng, mean=150) * 2
    write_packet_bag(tmp_path / "bag", [data[a:b] for a, b in zip(cuts[:-1], cuts[1:])], encoding="evt3",
                     storage=storage)
    src = open_events(tmp_path / "bag")
    assert (src.encoding, src.height, src.width, src.seekable) == ("evt3", 480, 640, False)
    for chunk in (1_000_000, 333):
        same(read(src, chunk), ev_in)
    with pytest.raises(EventGemError, match="read in order only"):
        src.seek_time(int(ev_in["t"][100]))


def test_ros2_mono_packets(tmp_path):
    ev = events(2000, seed=3, hw=(480, 640))
    packets, bases = mono_packets(ev, split(2000, np.random.default_rng(0), mean=90))
    write_packet_bag(tmp_path / "bag", packets, encoding="mono", time_bases=bases)
    src = open_events(tmp_path / "bag")
    assert src.encoding == "mono" and src.seekable
    same(read(src, 500), ev)


def test_seek_matches_event_index_and_shares_window_as_npz(tmp_path):
    from eventgem_jax.frames.build import RepresentationSpec, iter_frames

    ev = events(4000, seed=5, span=1_000_000)
    write_array_bag(tmp_path / "a.bag", ev)
    np.savez(tmp_path / "a.npz", **ev, sensor_hw=np.array([260, 346]))
    src, ref = open_events(tmp_path / "a.bag"), open_events(tmp_path / "a.npz")
    t = ev["t"]
    for target in (t[0] - 1, t[0], t[1] + 1, t[1500], t[2000] + 3, t[-1], t[-1] + 1):
        got = Events.concatenate(list(src.chunks(700, start=src.seek_time(int(target)))), 260, 346) \
            if src.seek_time(int(target)) else src.read_all()
        assert len(got) == len(t) - int(np.searchsorted(t, target)), target
        if len(got):
            assert int(got.t[0]) == int(t[np.searchsorted(t, target)])
    spec = RepresentationSpec(kind="histogram")
    for skip in (0, 3, 7):
        kw = dict(window_us=100_000, batch_size=2, skip_windows=skip)
        a, b = list(iter_frames(src, spec, **kw)), list(iter_frames(ref, spec, **kw))
        assert [x.t_start_us.tolist() for x in a] == [x.t_start_us.tolist() for x in b]
        for x, y in zip(a, b):
            np.testing.assert_array_equal(x.frames, y.frames)


# --------------------------------------------------------------------------- bad input


def test_bad_bags_give_one_line_errors(tmp_path, capsys):
    ev = events(300)
    two = tmp_path / "two.bag"
    write_array_bag(two, ev, extra_topics=[("/dvs_right/events", "dvs_msgs")])
    cases = []
    with pytest.raises(EventGemError, match=r"several event topics \(/dvs/events, /dvs_right/events\).*--topic") as e:
        open_events(two)
    cases.append(e)
    same(open_events(two, topic="/dvs_right/events").read_all(), ev)
    with pytest.raises(EventGemError, match="topic /rosout_like has message type std_msgs/msg/String, not an event") as e:
        open_events(two, topic="/rosout_like")
    cases.append(e)
    with pytest.raises(EventGemError, match="no topic '/nope'; topics: /dvs/events") as e:
        open_events(two, topic="/nope")
    cases.append(e)
    # a bag with no event topic
    from bag_writers import TS1
    from rosbags.rosbag1 import Writer

    none = tmp_path / "none.bag"
    with Writer(none) as w:
        c = w.add_connection("/chatter", "std_msgs/msg/String", typestore=TS1)
        w.write(c, 1, TS1.serialize_ros1(TS1.types["std_msgs/msg/String"](data="x"), "std_msgs/msg/String"))
    with pytest.raises(EventGemError, match=r"no event topic .*topics: /chatter \(std_msgs/msg/String\)") as e:
        open_events(none)
    cases.append(e)
    # an unknown packet encoding
    write_packet_bag(tmp_path / "enc", [b"\x00" * 16], encoding="evt21")
    with pytest.raises(EventGemError, match="unknown event encoding 'evt21'") as e:
        open_events(tmp_path / "enc")
    cases.append(e)
    # corrupt: garbage after a bag's magic, and a bag cut in half
    (tmp_path / "junk.bag").write_bytes(b"#ROSBAG V2.0\n" + b"\x07" * 500)
    with pytest.raises(EventGemError, match="not a readable ROS bag") as e:
        open_events(tmp_path / "junk.bag")
    cases.append(e)
    big = tmp_path / "big.bag"
    write_array_bag(big, events(3000))
    (tmp_path / "cut.bag").write_bytes(big.read_bytes()[: big.stat().st_size // 2])
    with pytest.raises(EventGemError, match="ROS bag") as e:
        for _ in open_events(tmp_path / "cut.bag").chunks():
            pass
    cases.append(e)
    for e in cases:
        assert "\n" not in str(e.value) and ".bag" in str(e.value) or "enc" in str(e.value)
    # on the command line: one line, status 2, no traceback
    assert main(["info", str(tmp_path / "junk.bag")]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "Traceback" not in err


def test_bad_packets_give_one_line_errors(tmp_path):
    """An evt3 packet with an undefined word type (the events before it are read), a mono
    packet that is not whole 64-bit words, and a message that does not deserialise."""
    from bag_writers import TS2
    from rosbags.rosbag2 import Writer

    good = np.array([0x8001, 0x0010, 0x2005, 0x2006], "<u2").tobytes()
    write_packet_bag(tmp_path / "e3", [good, np.array([0x2007, 0x9123, 0x2008], "<u2").tobytes()], encoding="evt3")
    got = []
    with pytest.raises(EventGemError, match=r"topic /event_camera/events: corrupt EVT 3\.0 packet \(undefined word "
                       r"type 0x9; the 3 events before it were read\)") as e1:
        for c in open_events(tmp_path / "e3").chunks(1):
            got.append(int(c.x[0]))
    assert got == [5, 6, 7]
    write_packet_bag(tmp_path / "mono", [b"\x00" * 12], encoding="mono")
    with pytest.raises(EventGemError, match="a mono packet of 12 bytes") as e2:
        open_events(tmp_path / "mono")
    with Writer(tmp_path / "junk", version=9) as w:
        conn = w.add_connection("/event_camera/events", "event_camera_msgs/msg/EventPacket", typestore=TS2)
        w.write(conn, 1, b"\x00\x01\x00\x00" + b"\xff" * 9)
    with pytest.raises(EventGemError, match="corrupt event_camera_msgs/msg/EventPacket message") as e3:
        open_events(tmp_path / "junk")
    for e, name in ((e1, "e3"), (e2, "mono"), (e3, "junk")):
        assert "\n" not in str(e.value) and str(e.value).startswith(str(tmp_path / name))


def test_backward_timestamps_are_counted_and_rejected_by_windowing(tmp_path):
    ev = events(1000, seed=7)
    ev["t"][[100, 500, 501]] -= 50_000  # three steps back (events 100, 500)
    write_array_bag(tmp_path / "b.bag", ev)
    src = open_events(tmp_path / "b.bag")
    same(src.read_all(), ev)  # read as they are, never reordered
    assert src.backward_steps == 2
    with pytest.raises(EventGemError, match="timestamps decrease at event 100"):
        list(time_windows(src.chunks(), report=FilterReport()))


def test_info_lists_a_bags_topics(tmp_path, capsys):
    ev = events(500)
    write_array_bag(tmp_path / "i.bag", ev, extra_topics=[("/dvs_right/events", "dvs_msgs")])
    assert main(["info", str(tmp_path / "i.bag")]) == 0
    out = capsys.readouterr().out
    n_msgs = len(split(500, np.random.default_rng(0))) - 1
    assert f"/dvs/events  dvs_msgs/msg/EventArray  {n_msgs} messages  500 events  sensor 346x260" in out
    assert f"time {ev['t'][0] / 1e6:.6f} s .. {ev['t'][-1] / 1e6:.6f} s" in out
    assert "/rosout_like  std_msgs/msg/String" in out and "/dvs_right/events" in out


@pytest.mark.slow
def test_brisbane_release_bags_give_the_same_similarity_as_their_hdf5_conversion(tmp_path, capsys):
    """--dataset brisbane on the release as published (dvs_vpr_<date>.bag with dvs_msgs on
    /dvs/events, the release's NMEA names) against the Event-LAB layout written by `eventgem
    convert` from those bags: the same windows, ground truth and similarity."""
    import json
    import shutil

    from conftest import shared_path

    from eventgem_jax.evaluation.datasets import BRISBANE_OFFSETS_S, BRISBANE_STEMS, open_traverse

    release, eventlab = tmp_path / "release", tmp_path / "eventlab"
    nmea = {"sunset1": "20200421_170039-sunset1_concat.nmea", "sunset2": "20200422_172431-sunset2_concat.nmea"}
    for i, name in enumerate(("sunset1", "sunset2")):
        ev = events(4000, seed=20 + i, t0=int(BRISBANE_OFFSETS_S[name] * 1e6) + 1000, span=1_000_000)
        release.mkdir(exist_ok=True)
        bag = release / f"{BRISBANE_STEMS[name]}.bag"
        write_array_bag(bag, ev, seed=i)
        shutil.copy(shared_path("data", "brisbane_gps", f"{name}.nmea"), release / nmea[name])
        (eventlab / name).mkdir(parents=True)
        assert main(["convert", str(bag), str(eventlab / name / f"{name}.hdf5"), "--quiet"]) == 0
        shutil.copy(shared_path("data", "brisbane_gps", f"{name}.nmea"), eventlab / name / f"{name}_ground_truth.nmea")
    tr = open_traverse("brisbane", release, "sunset1")
    assert tr.events_path.suffix == ".bag" and tr.time_unit == "us" and tr.offset_s == BRISBANE_OFFSETS_S["sunset1"]
    assert open_traverse("brisbane", eventlab, "sunset1").time_unit == "ns"

    def evaluate(root):
        out = tmp_path / f"out_{root.name}"
        argv = ["evaluate", "--dataset", "brisbane", "--data-root", str(root), "--reference", "sunset2", "--query",
                "sunset1", "--method", "sad", "--window-ms", "100", "--out", str(out), "--quiet"]
        assert main(argv) == 0, capsys.readouterr().err
        doc = json.loads((out / "results.json").read_text())
        return doc, np.load(out / "sunset1" / "similarity_sad.npy"), np.load(out / "sunset1" / "gt.npy")

    (doc_b, sim_b, gt_b), (doc_h, sim_h, gt_h) = evaluate(release), evaluate(eventlab)
    # events over [offset + 1 ms, offset + 1.001 s): floor(span / 100 ms) windows from the offset
    n = doc_b["reference"]["windows"]
    assert n == doc_h["reference"]["windows"] == doc_b["queries"]["sunset1"]["traverse"]["windows"] in (9, 10)
    assert sim_b.shape == (n, n) and np.ptp(sim_b) > 0
    np.testing.assert_array_equal(sim_b, sim_h)
    np.testing.assert_array_equal(gt_b, gt_h)
    assert doc_b["queries"]["sunset1"]["ground_truth"] == doc_h["queries"]["sunset1"]["ground_truth"]
