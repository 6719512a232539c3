"""Live event streams: ``tcp://HOST:PORT`` from dv-processing's ``NetworkWriter`` or DV's network output.

Needs the ``live`` extra (``pip install 'eventgem-jax[live]'``). A stream can be read once
only, so only ``eventgem localize`` takes it.
"""

from __future__ import annotations

import queue
import re
import socket
import threading
import time
from collections.abc import Iterator

from eventgem_jax.errors import EventGemError
from eventgem_jax.events.container import Events, make_events
from eventgem_jax.events.readers import DEFAULT_CHUNK, EventSource, _fail

LIVE_INSTALL = "pip install 'eventgem-jax[live]'"
_TCP_URL = re.compile(r"tcp://(?:\[(?P<v6>[0-9A-Fa-f:.]+)\]|(?P<host>[^:/\[\]\s]+)):(?P<port>\d+)/?")


def parse_tcp_url(url: str) -> tuple[str, int]:
    """``tcp://HOST:PORT`` (IPv6 as ``tcp://[::1]:PORT``) -> (host, port)."""
    m = _TCP_URL.fullmatch(url)
    if not m:
        raise EventGemError(f"{url!r}: a live source must look like tcp://HOST:PORT, e.g. tcp://127.0.0.1:7777")
    port = int(m.group("port"))
    if not 1 <= port <= 65535:
        raise EventGemError(f"{url}: port {port} is outside 1-65535")
    return m.group("v6") or m.group("host"), port


class NetworkSource(EventSource):
    """A live event stream from dv-processing's ``NetworkReader`` (AEDAT4 packets over TCP).

    The sensor size is the stream's event resolution (``sensor_hw`` overrides it); timestamps
    are the stream's, in us; each event packet becomes one :class:`Events` chunk (split at
    ``chunk_size``), converted through the packet's numpy view. ``num_events`` is None. A
    background thread drains the reader into a queue from the moment of connecting, so
    nothing the sender wrote before disconnecting is lost while the consumer is busy.

    Connecting first probes the server with a plain socket for ``connect_timeout_s`` (the
    reader's own constructor would block without limit on a server that says nothing),
    then opens the reader, which reads the stream definition.
    """

    format = "dv-tcp"
    live = True

    def __init__(self, url, *, sensor_hw=None, connect_timeout_s: float = 5.0, poll_s: float = 0.001):
        super().__init__(url, sensor_hw=sensor_hw, time_unit="us")
        host, port = parse_tcp_url(self.path)
        try:
            import dv_processing as dv
        except ImportError:
            raise _fail(self.path, f"live tcp:// sources need dv-processing: {LIVE_INSTALL}") from None
        if not connect_timeout_s > 0:
            raise EventGemError(f"connect timeout must be positive, got {connect_timeout_s}")
        try:
            infos = socket.getaddrinfo(host, port, type=socket.SOCK_STREAM)
        except socket.gaierror as exc:
            raise _fail(self.path, f"cannot resolve host {host!r} ({exc.strerror})") from None
        addr = infos[0][4][0]
        self._probe(addr, port, connect_timeout_s)
        try:
            self._reader = dv.io.NetworkReader(addr, port)
        except RuntimeError as exc:
            raise _fail(self.path, f"cannot open the stream ({str(exc).split(' [', 1)[0]})") from None
        if not self._reader.isEventStreamAvailable():
            raise _fail(self.path, "the server streams no events (its stream holds another data type)")
        res = self._reader.getEventResolution()
        self.camera = self._reader.getCameraName()
        self.poll_s = float(poll_s)
        self.end_reason = None
        self._taken = False
        self.time_unit = "us"
        self._resolve_sensor(None if res is None else (int(res[1]), int(res[0])))
        self._queue, self._stop = queue.SimpleQueue(), threading.Event()
        self._thread = threading.Thread(target=self._pump, name=f"eventgem {self.path}", daemon=True)
        self._thread.start()

    def _probe(self, addr, port, timeout):
        try:
            with socket.create_connection((addr, port), timeout=timeout) as s:
                s.settimeout(timeout)
                if not s.recv(1):
                    raise _fail(self.path, "the server closed the connection before sending a stream definition")
        except TimeoutError:
            raise _fail(self.path, f"no stream definition within {timeout:g} s of connecting (is this a "
                        f"dv-processing / DV network output?)") from None
        except OSError as exc:
            raise _fail(self.path, f"cannot connect ({exc.strerror or exc})") from None

    def _infer_sensor(self):
        raise _fail(self.path, "the stream declares no event resolution; pass the sensor size (--sensor WxH)")

    def _pump(self):
        # dv-processing's reader discards the packets it still holds once the sender
        # disconnects, so a thread drains it from the moment of connecting: the localiser
        # may be compiling or busy with a window while packets arrive.
        try:
            while not self._stop.is_set():
                batch = self._reader.getNextEventBatch()
                if batch is None:
                    if self._reader.isRunning():
                        time.sleep(self.poll_s)
                        continue
                    batch = self._reader.getNextEventBatch()  # the last packet before the disconnect
                    if batch is None:
                        break
                self._queue.put(("events", batch.numpy()))
        except Exception as exc:  # noqa: BLE001 - surfaces in chunks() as a one-line EventGemError
            self._queue.put(("error", str(exc)))
        self._queue.put(("end", None))

    def close(self) -> None:
        """Stops reading and drops the connection."""
        self._stop.set()
        self._thread.join(timeout=1.0)
        if not self._thread.is_alive():
            self._reader = None

    def chunks(self, chunk_size: int = DEFAULT_CHUNK, *, stall_timeout_s: float | None = None,
               on_stall=None, clock=time.monotonic) -> Iterator[Events]:
        """Yields the stream's events as they arrive, until the server disconnects.

        Args:
          chunk_size: most events per chunk (a larger packet is split).
          stall_timeout_s: when no packet has arrived for this long, call ``on_stall(idle_s)``,
            and again after each further ``stall_timeout_s``; None: never.
          on_stall: returns True to keep waiting, False to end the stream
            (``end_reason`` "stall abort").

        ``end_reason`` is then "disconnected" (everything received before the disconnect is
        yielded first) or "stall abort". A packet with no events yields an empty chunk.
        """
        if chunk_size <= 0:
            raise EventGemError(f"chunk_size must be positive, got {chunk_size}")
        if self._taken:
            raise _fail(self.path, "a live stream can be read once only")
        self._taken = True
        last = clock()
        next_stall = stall_timeout_s
        try:
            while True:
                try:
                    wait = None if next_stall is None else max(0.0, last + next_stall - clock())
                    kind, a = self._queue.get(timeout=wait)
                except queue.Empty:
                    if on_stall is not None and not on_stall(clock() - last):
                        self.end_reason = "stall abort"
                        return
                    next_stall += stall_timeout_s
                    continue
                if kind == "end":
                    self.end_reason = "disconnected"
                    return
                if kind == "error":
                    raise _fail(self.path, f"stream error ({a})")
                last, next_stall = clock(), stall_timeout_s
                if not len(a):
                    yield Events.empty(self.height, self.width)
                for i in range(0, len(a), chunk_size):
                    part = a[i:i + chunk_size]
                    yield make_events(part["x"], part["y"], part["timestamp"], part["polarity"], height=self.height,
                                      width=self.width, time_unit="us")
        finally:
            self.close()


def open_network(url: str, *, sensor_hw=None, connect_timeout_s: float = 5.0) -> NetworkSource:
    """Connects to a live ``tcp://HOST:PORT`` event stream (see :class:`NetworkSource`)."""
    return NetworkSource(url, sensor_hw=sensor_hw, connect_timeout_s=connect_timeout_s)
