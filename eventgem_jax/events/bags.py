"""ROS 1 and ROS 2 bags of event messages, read with ``rosbags`` (pure Python, no ROS install).

A ROS 1 ``.bag``, or a ROS 2 bag: its folder (``metadata.yaml`` + ``.db3`` / ``.mcap``) or one
of its storage files. Message types (registered here from their message definitions, so a ROS 2
bag that does not embed them still reads):

==================================  ==================================  ==========================
type                                from                                event time
==================================  ==================================  ==========================
``dvs_msgs/EventArray``             rpg_dvs_ros (Brisbane-Event-VPR)    each event's ``ts``
``prophesee_event_msgs/EventArray``  prophesee_ros_wrapper               each event's ``ts``
``event_camera_msgs/EventPacket``   metavision_driver, libcaer_driver   ``evt3``: the sensor's us
                                                                        decoded from the stream;
                                                                        ``mono``: time_base + dt
==================================  ==================================  ==========================

The bag's receive time and ``header.stamp`` are never event times. ``ts`` is (sec, nsec): the
events are floored to microseconds as the HDF5 conversions' nanoseconds are. ``mono`` words are
64-bit: bit 63 polarity, bits 62..48 y, 47..32 x, 31..0 dt; ``time_base`` and dt are nanoseconds
(event_camera_codecs). ``evt3`` packets are one EVT 3.0 stream: the decoder's state carries
across packets (``time_base`` is undefined for evt3). The sensor size is the messages' ``width``
x ``height``.

Chunks stream message by message (at most one message beyond ``chunk_size`` is held).
``seek_time`` binary-searches the bag's time index (receive times) on the first event of the
message found, so it reads a few dozen messages; it assumes, as the window builder requires,
that event times follow message order. An evt3 topic is read in order only (a packet mid-stream
lacks the decoder state).
"""

from __future__ import annotations

import os
import pathlib

import numpy as np
from rosbags.highlevel import AnyReader
from rosbags.typesys import Stores, get_types_from_msg, get_typestore

from eventgem_jax.errors import EventGemError
from eventgem_jax.events.evt3 import Evt3Decoder
from eventgem_jax.events.readers import DEFAULT_CHUNK, EventSource, _fail

_EVENT_MSG = "uint16 x\nuint16 y\n{time} ts\nbool polarity\n"
_ARRAY_MSG = "{header} header\nuint32 height\nuint32 width\n{pkg}/Event[] events\n"
_PACKET_MSG = ("std_msgs/Header header\nuint32 height\nuint32 width\nuint64 seq\nuint64 time_base\n"
               "string encoding\nbool is_bigendian\nuint8[] events\n")
ARRAY_TYPES = ("dvs_msgs/msg/EventArray", "prophesee_event_msgs/msg/EventArray")
PACKET_TYPE = "event_camera_msgs/msg/EventPacket"
EVENT_TYPES = ARRAY_TYPES + (PACKET_TYPE,)
ENCODINGS = ("evt3", "mono")

# ROS 1 serialisation of an EventArray (dvs_msgs and prophesee_event_msgs alike): packed,
# little-endian; after the header (seq, stamp, frame_id) come height, width, the event count
# and 13-byte events. Parsed with one numpy view per message because rosbags' generic
# deserialiser builds a Python object per event (a Brisbane traverse has ~10^8 of them).
_ROS1_EVENT = np.dtype([("x", "<u2"), ("y", "<u2"), ("sec", "<u4"), ("nsec", "<u4"), ("p", "u1")])


def _typestore(store):
    ts = get_typestore(store)
    types = {}
    time = "time" if store == Stores.ROS1_NOETIC else "builtin_interfaces/Time"
    header = "std_msgs/Header"
    for pkg in ("dvs_msgs", "prophesee_event_msgs"):
        types.update(get_types_from_msg(_EVENT_MSG.format(time=time), f"{pkg}/msg/Event"))
        types.update(get_types_from_msg(_ARRAY_MSG.format(header=header, pkg=pkg), f"{pkg}/msg/EventArray"))
    types.update(get_types_from_msg(_PACKET_MSG, PACKET_TYPE))
    ts.register(types)
    return ts


def _bag_paths(path: str):
    p = pathlib.Path(path)
    if p.is_dir():
        return [p]
    if p.suffix.lower() in (".db3", ".mcap"):
        if (p.parent / "metadata.yaml").exists():
            return [p.parent]
        raise _fail(path, "a ROS 2 storage file needs its bag folder's metadata.yaml beside it; pass the folder")
    return [p]


def _ros1_array(raw: bytes, path):
    """(height, width, events) of a ROS 1 EventArray's raw bytes."""
    try:
        flen = int(np.frombuffer(raw, "<u4", 1, 12)[0])
        height, width, n = (int(v) for v in np.frombuffer(raw, "<u4", 3, 16 + flen))
        ev = np.frombuffer(raw, _ROS1_EVENT, n, 28 + flen)
    except ValueError:
        raise _fail(path, "corrupt event message (shorter than its event count)") from None
    return height, width, ev


def _us(sec, nsec):
    return sec.astype(np.int64) * 1_000_000 + nsec.astype(np.int64) // 1000


class BagSource(EventSource):
    """One event topic of a ROS 1 / ROS 2 bag. ``topics`` maps every topic to its message type
    and count; ``topic`` and ``msgtype`` are the one read. After a full pass of :meth:`chunks`,
    ``backward_steps`` counts events earlier than the one before them (the windowing rejects
    such a stream)."""

    format = "rosbag"

    def __init__(self, path, *, sensor_hw=None, time_unit="auto", topic=None):
        super().__init__(path, sensor_hw=sensor_hw, time_unit=time_unit)
        if time_unit not in ("auto", "us"):
            raise _fail(self.path, f"--time-unit {time_unit} does not apply to a bag: its event times are read "
                        f"from the messages (in us)")
        self.time_unit = "us"
        self._paths = _bag_paths(self.path)
        self.ros_version = 1 if self._paths[0].suffix.lower() == ".bag" else 2
        self.topics, conns = read_topics(self.path)
        events = event_topics(self.topics)
        listing = ", ".join(f"{t} ({v['msgtype']})" for t, v in sorted(self.topics.items())) or "none"
        if topic is None:
            if not events:
                raise _fail(self.path, f"no event topic (types read: {', '.join(EVENT_TYPES)}); topics: {listing}")
            if len(events) > 1:
                raise _fail(self.path, f"several event topics ({', '.join(events)}); pick one with --topic")
            topic = events[0]
        if topic not in self.topics:
            raise _fail(self.path, f"no topic {topic!r}; topics: {listing}")
        if self.topics[topic]["msgtype"] not in EVENT_TYPES:
            raise _fail(self.path, f"topic {topic} has message type {self.topics[topic]['msgtype']}, not an event "
                        f"message type ({', '.join(EVENT_TYPES)})")
        self.topic, self.msgtype = topic, self.topics[topic]["msgtype"]
        self._conns = [c for c in conns if c.topic == topic]
        self.backward_steps = None
        self.encoding = None
        gen = self._messages()
        first = next(gen, None)  # the sensor size (and a packet's encoding)
        gen.close()
        file_hw = None
        if first is not None:
            h, w, _ = first
            file_hw = (int(h), int(w)) if h > 0 and w > 0 else None
        self.seekable = self.encoding != "evt3"
        self._resolve_sensor(file_hw)

    def _open(self):
        return _open(self._paths)

    # --------------------------------------------------------------------- messages

    def _messages(self, start_ns=None, decoder=None, reader=None):
        """(height, width, (x, y, t_us, p)) per message of the topic, from receive time ``start_ns``
        (in ``reader`` if given, else in a reader opened for this pass)."""
        if reader is None:
            try:
                opened = self._open()
                opened.open()
            except Exception as exc:  # noqa: BLE001 - rosbags raises its own errors for each layout
                raise self._corrupt(exc) from None
            try:
                yield from self._messages(start_ns, decoder, opened)
            finally:
                opened.close()
            return
        conns = [c for c in reader.connections if c.topic == self.topic]
        it = reader.messages(connections=conns, start=start_ns)
        while True:
            try:
                conn, _, raw = next(it)
            except StopIteration:
                return
            except Exception as exc:  # noqa: BLE001
                raise self._corrupt(exc) from None
            yield self._decode(reader, conn, raw, decoder)

    def _corrupt(self, exc):
        return _fail(self.path, f"corrupt ROS bag ({type(exc).__name__}: {exc})".replace("\n", " "))

    def _deserialize(self, reader, raw, msgtype):
        try:
            return reader.deserialize(raw, msgtype)
        except Exception as exc:  # noqa: BLE001 - rosbags' deserialisers raise several types
            raise _fail(self.path, f"topic {self.topic}: corrupt {_norm(msgtype)} message "
                        f"({type(exc).__name__}: {exc})".replace("\n", " ")) from None

    def _decode(self, reader, conn, raw, decoder):
        mtype = _norm(conn.msgtype)
        if mtype in ARRAY_TYPES:
            if self._paths[0].suffix.lower() == ".bag":
                h, w, ev = _ros1_array(raw, self.path)
                return h, w, (ev["x"], ev["y"], _us(ev["sec"], ev["nsec"]), ev["p"])
            msg = self._deserialize(reader, raw, conn.msgtype)
            ev = msg.events
            sec = np.fromiter((e.ts.sec for e in ev), np.int64, len(ev))
            nsec = np.fromiter((e.ts.nanosec for e in ev), np.int64, len(ev))
            return msg.height, msg.width, (np.fromiter((e.x for e in ev), np.int32, len(ev)),
                                           np.fromiter((e.y for e in ev), np.int32, len(ev)), _us(sec, nsec),
                                           np.fromiter((e.polarity for e in ev), np.uint8, len(ev)))
        msg = self._deserialize(reader, raw, conn.msgtype)
        enc = str(msg.encoding)
        if enc not in ENCODINGS:
            raise _fail(self.path, f"topic {self.topic}: unknown event encoding {enc!r} (read: {', '.join(ENCODINGS)})")
        if self.encoding is None:
            self.encoding = enc
        elif enc != self.encoding:
            raise _fail(self.path, f"topic {self.topic}: encoding changes from {self.encoding} to {enc}")
        data = np.asarray(msg.events, np.uint8)
        if enc == "mono":
            if data.size % 8:
                raise _fail(self.path, f"topic {self.topic}: a mono packet of {data.size} bytes (not 64-bit words)")
            w = data.view(">u8" if msg.is_bigendian else "<u8").astype(np.uint64)
            t = (int(msg.time_base) + (w & np.uint64(0xFFFFFFFF)).astype(np.int64)) // 1000
            return msg.height, msg.width, (((w >> np.uint64(32)) & np.uint64(0xFFFF)).astype(np.int32),
                                           ((w >> np.uint64(48)) & np.uint64(0x7FFF)).astype(np.int32), t,
                                           (w >> np.uint64(63)).astype(np.uint8))
        if decoder is None:  # only the first message is looked at (sensor size, encoding)
            return msg.height, msg.width, ()
        if data.size % 2:
            raise _fail(self.path, f"topic {self.topic}: an evt3 packet of {data.size} bytes (not 16-bit words)")
        out, bad = decoder.decode(data.view("<u2"))
        if bad is not None:  # raised by _raw_chunks once the events before the bad word are out
            self._cut = _fail(self.path, f"topic {self.topic}: corrupt EVT 3.0 packet (undefined word type "
                              f"0x{int(data.view('<u2')[bad]) >> 12:X}; the {decoder.events:,} events before "
                              f"it were read)")
        return msg.height, msg.width, out

    def _raw_chunks(self, chunk, start=0):
        start_ns, t_from = (None, None) if not start else divmod(int(start), 1 << 64)
        buf, n, last_t, backward = [], 0, None, 0
        decoder = Evt3Decoder() if self.encoding == "evt3" else None
        self._cut = None
        for _, _, ev in self._messages(start_ns, decoder):
            if len(ev) and len(ev[2]):
                x, y, t, p = ev
                if t_from is not None:  # the seek: the first event at or after t_from, then everything
                    i = int(np.argmax(t >= t_from)) if (t >= t_from).any() else len(t)
                    x, y, t, p = x[i:], y[i:], t[i:], p[i:]
                    t_from = None if len(t) else t_from
                if len(t):
                    backward += int(np.count_nonzero(np.diff(t) < 0)) + int(last_t is not None and t[0] < last_t)
                    last_t = int(t[-1])
                    buf.append((x, y, t, p))
                    n += len(t)
            if n >= chunk or (self._cut is not None and n):
                cat = [np.concatenate([b[k] for b in buf]) for k in range(4)]
                whole = n if self._cut is not None else n // chunk * chunk
                for i in range(0, whole, chunk):
                    yield tuple(a[i:min(i + chunk, whole)] for a in cat)
                buf, n = [tuple(a[whole:] for a in cat)], n - whole
            if self._cut is not None:
                raise self._cut
        if n:
            yield tuple(np.concatenate([b[k] for b in buf]) for k in range(4))
        if not start:
            self.backward_steps = backward

    # --------------------------------------------------------------------- seeking

    def _first_t_from(self, start_ns, reader=None):
        """The first event time of the messages from receive time ``start_ns`` (None: none)."""
        for _, _, ev in self._messages(start_ns, reader=reader):
            if len(ev) and len(ev[2]):
                return int(ev[2][0])
        return None

    def time_range(self):
        """(first, last) event time in us, from the first message and the last ones."""
        if not self.seekable:
            return None
        with self._open() as reader:
            first = self._first_t_from(None, reader)
            if first is None:
                return None
            begin, end = int(reader.start_time), int(reader.end_time)
            span = 1_000_000
            while True:  # widen back from the end until a message with events is found
                lo = max(begin, end - span)
                last = None
                for _, _, ev in self._messages(lo, reader=reader):
                    if len(ev) and len(ev[2]):
                        last = int(ev[2][-1])
                if last is not None or lo == begin:
                    return first, last
                span *= 16

    def seek_time(self, t_us: int) -> int:
        """A position for ``chunks(start=...)``: the first event at or after ``t_us``. For a bag
        it is not an event index but (receive time of the message to start from) << 64 | t_us;
        0 (the start) when ``t_us`` is at or before the first event."""
        if not self.seekable:
            raise _fail(self.path, f"an {self.encoding} topic is read in order only (no seeking)")
        with self._open() as reader:
            first = self._first_t_from(None, reader)
            if first is None or t_us <= first:
                return 0
            lo, hi = int(reader.start_time), int(reader.end_time)
            # the last receive time from which the first message starts before t_us
            while hi - lo > 1:
                mid = (lo + hi) // 2
                t = self._first_t_from(mid, reader)
                if t is not None and t < t_us:
                    lo = mid
                else:
                    hi = mid
        return (lo << 64) | int(t_us)

    # --------------------------------------------------------------------- summary

    def summary(self):
        """Per topic: message type and count; for the event topic also events, time range
        (us) and sensor size (one pass over it)."""
        n, t0, t1 = 0, None, None
        for x, y, t, p in self._raw_chunks(DEFAULT_CHUNK):
            n += len(t)
            t0 = int(t[0]) if t0 is None else t0
            t1 = int(t[-1])
        out = {k: dict(v) for k, v in self.topics.items()}
        out[self.topic].update(events=n, t_first_us=t0, t_last_us=t1, height=self.height, width=self.width,
                               encoding=self.encoding, backward_steps=self.backward_steps)
        return out


def _open(paths):
    store = Stores.ROS1_NOETIC if paths[0].suffix.lower() == ".bag" else Stores.ROS2_HUMBLE
    return AnyReader(paths, default_typestore=_typestore(store))


def read_topics(path):
    """({topic: {"msgtype", "messages"}}, connections) of a bag; a one-line error if unreadable."""
    try:
        with _open(_bag_paths(path)) as reader:
            conns = list(reader.connections)
    except EventGemError:
        raise
    except Exception as exc:  # noqa: BLE001 - rosbags raises its own errors for each layout
        raise _fail(path, f"not a readable ROS bag ({type(exc).__name__}: {exc})".replace("\n", " ")) from None
    topics = {}
    for c in conns:
        t = topics.setdefault(c.topic, {"msgtype": _norm(c.msgtype), "messages": 0})
        t["messages"] += int(c.msgcount)
    return topics, conns


def event_topics(topics) -> list:
    return sorted(t for t, v in topics.items() if v["msgtype"] in EVENT_TYPES)


def summarise_bag(path, *, sensor_hw=None) -> dict:
    """Every topic's message type and count; each event topic's events, time range (us),
    sensor size, encoding and backward steps (one pass over each event topic)."""
    topics, _ = read_topics(path)
    out = {k: dict(v) for k, v in topics.items()}
    for t in event_topics(topics):
        out[t] = BagSource(path, sensor_hw=sensor_hw, topic=t).summary()[t]
    return out


def _norm(msgtype: str) -> str:
    parts = str(msgtype).split("/")
    return f"{parts[0]}/msg/{parts[-1]}" if len(parts) >= 2 else str(msgtype)


def is_bag(path) -> bool:
    p = os.fspath(path)
    return os.path.isdir(p) or p.lower().endswith((".bag", ".db3", ".mcap"))
