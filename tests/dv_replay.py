"""A dv-processing NetworkWriter replaying an AEDAT4 recording, faults on demand (test helper).

``python tests/dv_replay.py FILE PORT [--start-on-stdin] [--hold-after K] [--backwards-after K]
[--outside-after K]``

Prints ``ready`` once listening, waits until a client has been connected for ``--settle-s``
(the localiser probes the port first) or, with ``--start-on-stdin``, for a line on stdin, writes the recording's event packets in file order and
exits, which disconnects the client. Faults, after packet K: hold until a line arrives on
stdin; re-send the first 100 events of packet 0 (timestamps going backwards); send 7 events
outside the sensor at packet K's last timestamp. It exits with ``os._exit``:
dv-processing's writer destructor waits on its connected clients.
"""

from __future__ import annotations

import argparse
import os
import sys
import time

import dv_processing as dv


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("file")
    ap.add_argument("port", type=int)
    ap.add_argument("--hold-after", type=int, default=None)
    ap.add_argument("--backwards-after", type=int, default=None)
    ap.add_argument("--outside-after", type=int, default=None)
    ap.add_argument("--settle-s", type=float, default=0.3)
    ap.add_argument("--start-on-stdin", action="store_true")
    a = ap.parse_args()
    rec = dv.io.MonoCameraRecording(a.file)
    packets = []
    while (b := rec.getNextEventBatch()) is not None:
        packets.append(b)
    w, h = rec.getEventResolution()
    writer = dv.io.NetworkWriter("127.0.0.1", a.port, dv.io.Stream.EventStream(0, "events", rec.getCameraName(),
                                                                               (w, h)))
    print("ready", flush=True)
    deadline = time.monotonic() + 20
    while writer.getClientCount() == 0 and time.monotonic() < deadline:
        time.sleep(0.005)
    if a.start_on_stdin:
        sys.stdin.readline()
    else:
        time.sleep(a.settle_s)
    for k, b in enumerate(packets):
        writer.writeEvents(b)
        if k == a.backwards_after:
            writer.writeEvents(packets[0].slice(0, 100))
        if k == a.outside_after:
            bad = dv.EventStore()
            t = b.getHighestTime()
            for j in range(7):
                bad.push_back(t, w + j, j, True)  # x past the right edge
            writer.writeEvents(bad)
        if k == a.hold_after:
            while writer.getQueuedPacketCount():
                time.sleep(0.005)
            sys.stdin.readline()
    while writer.getQueuedPacketCount():
        time.sleep(0.005)
    time.sleep(0.3)
    sys.stdout.flush()
    os._exit(0)


if __name__ == "__main__":
    main()
