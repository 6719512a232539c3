"""Small ROS 1 / ROS 2 bags written with rosbags' writers and serialisers (the reader parses ROS 1
EventArrays itself, so these are its independent reference), in the drivers' message layouts."""

from __future__ import annotations

import numpy as np
from rosbags.rosbag1 import Writer as Writer1
from rosbags.rosbag2 import StoragePlugin
from rosbags.rosbag2 import Writer as Writer2
from rosbags.typesys import Stores

from eventgem_jax.events.bags import _typestore

TS1 = _typestore(Stores.ROS1_NOETIC)
TS2 = _typestore(Stores.ROS2_HUMBLE)


def split(n, rng, mean=200):
    """Cut points of n events into messages of random sizes (some empty)."""
    cuts = np.sort(rng.integers(0, n + 1, max(1, n // mean)))
    return np.concatenate([[0], cuts, [n]])


def _array_msg(ts, pkg, x, y, t_us, p, hw, seq):
    T = ts.types
    Time, Header = T["builtin_interfaces/msg/Time"], T["std_msgs/msg/Header"]
    Ev, Arr = T[f"{pkg}/msg/Event"], T[f"{pkg}/msg/EventArray"]
    evs = [Ev(x=int(a), y=int(b), ts=Time(sec=int(c) // 1_000_000, nanosec=int(c) % 1_000_000 * 1000 + 321),
              polarity=bool(d)) for a, b, c, d in zip(x, y, t_us, p)]
    # header.stamp is deliberately not an event time (the reader must ignore it)
    hdr = (Header(seq=seq, stamp=Time(sec=7, nanosec=0), frame_id="dvs") if "seq" in Header.__dataclass_fields__
           else Header(stamp=Time(sec=7, nanosec=0), frame_id="dvs"))
    return Arr(header=hdr, height=hw[0], width=hw[1], events=evs)


def write_array_bag(path, ev, *, topic="/dvs/events", pkg="dvs_msgs", hw=(260, 346), ros=1, seed=0,
                    extra_topics=(), storage="sqlite3"):
    """ev: dict x, y, t (us), p. Messages received a little after their last event (receive
    time is not event time). ``extra_topics``: (topic, pkg) event topics with the same events."""
    rng = np.random.default_rng(seed)
    cuts = split(len(ev["t"]), rng)
    ts = TS1 if ros == 1 else TS2
    mtype = f"{pkg}/msg/EventArray"
    w = Writer1(path) if ros == 1 else Writer2(path, version=9, storage_plugin=_plugin(storage))
    with w:
        conns = [(w.add_connection(tp, f"{pk}/msg/EventArray", typestore=ts), pk)
                 for tp, pk in [(topic, pkg), *extra_topics]]
        std = w.add_connection("/rosout_like", "std_msgs/msg/String", typestore=ts)
        last = 0
        for i, (a, b) in enumerate(zip(cuts[:-1], cuts[1:])):
            sl = slice(a, b)
            recv = max(last + 1, (int(ev["t"][b - 1]) if b > a else int(ev["t"][max(a - 1, 0)])) * 1000 + 5_000_000)
            last = recv
            for conn, pk in conns:
                msg = _array_msg(ts, pk, ev["x"][sl], ev["y"][sl], ev["t"][sl], ev["p"][sl], hw, i)
                mt = f"{pk}/msg/EventArray"
                data = ts.serialize_ros1(msg, mt) if ros == 1 else ts.serialize_cdr(msg, mt)
                w.write(conn, recv, data)
            if i % 10 == 0:
                s = ts.types["std_msgs/msg/String"](data="hello")
                w.write(std, recv, ts.serialize_ros1(s, "std_msgs/msg/String") if ros == 1
                        else ts.serialize_cdr(s, "std_msgs/msg/String"))
    return mtype


def _plugin(storage):
    return StoragePlugin.MCAP if storage == "mcap" else StoragePlugin.SQLITE3


def write_packet_bag(path, packets, *, encoding, hw=(480, 640), topic="/event_camera/events", storage="sqlite3",
                     time_bases=None):
    """ROS 2 event_camera_msgs/EventPacket messages, one per bytes object in ``packets``."""
    T = TS2.types
    Time, Header, Pkt = T["builtin_interfaces/msg/Time"], T["std_msgs/msg/Header"], T[
        "event_camera_msgs/msg/EventPacket"]
    with Writer2(path, version=9, storage_plugin=_plugin(storage)) as w:
        conn = w.add_connection(topic, "event_camera_msgs/msg/EventPacket", typestore=TS2)
        for i, data in enumerate(packets):
            msg = Pkt(header=Header(stamp=Time(sec=100 + i, nanosec=0), frame_id="cam"), height=hw[0], width=hw[1],
                      seq=i, time_base=0 if time_bases is None else int(time_bases[i]), encoding=encoding,
                      is_bigendian=False, events=np.frombuffer(data, np.uint8).copy())
            w.write(conn, (100 + i) * 1_000_000_000, TS2.serialize_cdr(msg, "event_camera_msgs/msg/EventPacket"))


def mono_packets(ev, cuts):
    """event_camera_codecs' mono encoding: per packet a time_base (ns) and 64-bit words."""
    packets, bases = [], []
    for a, b in zip(cuts[:-1], cuts[1:]):
        t_ns = ev["t"][a:b].astype(np.uint64) * 1000 + 999  # sub-us digits: floored by the reader
        base = int(t_ns[0]) - 17 if b > a else 0
        dt = t_ns - np.uint64(base)
        w = ((ev["p"][a:b].astype(np.uint64) << np.uint64(63)) | (ev["y"][a:b].astype(np.uint64) << np.uint64(48))
             | (ev["x"][a:b].astype(np.uint64) << np.uint64(32)) | dt)
        packets.append(w.astype("<u8").tobytes())
        bases.append(base)
    return packets, bases
