"""Events per second of the EVT 3.0 reader beside the EVT 2.0 reader, same machine, same run.

    python experiments/benchmarks/bench_evt3.py [--events 10000000] [--repeats 3] [--out FILE.json]

Each input is a real recording from ``../shared/data/events`` (EVT 3.0: the Gen4.1 file, 219,596
events with single and vector events; EVT 2.0: the Gen3 file, about 539k events) whose data words
are repeated after its header until it holds about ``--events`` events, written to a temporary
file. A pass is ``open_events(file).chunks()`` to the end (file read, decode, the ``Events``
container), timed best of ``--repeats``; the figure is events/s and the ratio EVT 3.0 / EVT 2.0
(the issue's aim: >= 1). Repeating the words makes each copy's times start again below the last
copy's end: the decoders do the same work (the EVT 3.0 reader counts those backward steps, which
costs it one comparison per chunk). The in-memory rate of :class:`Evt3Decoder` alone (no file
read, no container) is printed too.
"""

from __future__ import annotations

import argparse
import json
import os
import pathlib
import platform
import tempfile
import time

import numpy as np

from eventgem_jax.events.evt2 import read_raw_header
from eventgem_jax.events.evt3 import Evt3Decoder
from eventgem_jax.events.readers import DEFAULT_CHUNK, open_events

SHARED = pathlib.Path(os.environ.get("EVENTGEM_SHARED", pathlib.Path(__file__).resolve().parents[2].parent / "shared"))
FILES = {"evt3": "prophesee_evt3.raw", "evt2": "prophesee_evt2.raw"}


def tiled(src: pathlib.Path, n_events: int, tmp: pathlib.Path):
    """A copy of ``src`` whose data words repeat until about ``n_events``; (path, events, copies)."""
    per_copy = sum(len(c) for c in open_events(src).chunks())
    header, start = read_raw_header(src)
    raw = src.read_bytes()
    copies = max(1, round(n_events / per_copy))
    out = tmp / src.name
    with open(out, "wb") as f:
        f.write(raw[:start])
        for _ in range(copies):
            f.write(raw[start:])
    return out, per_copy * copies, copies


def reader_pass(path, chunk):
    t0 = time.perf_counter()
    n = sum(len(c) for c in open_events(path).chunks(chunk))
    return time.perf_counter() - t0, n


def decoder_pass(words, chunk):
    dec = Evt3Decoder()
    t0 = time.perf_counter()
    n = 0
    for i in range(0, words.size, chunk):
        (x, _, _, _), _ = dec.decode(words[i:i + chunk])
        n += x.size
    return time.perf_counter() - t0, n


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--events", type=int, default=10_000_000, help="events per input (default 10M)")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--chunk", type=int, default=DEFAULT_CHUNK, help="reader chunk (words read per step)")
    ap.add_argument("--out", default=None, help="also write the figures to this JSON file")
    args = ap.parse_args()
    res = {"events_target": args.events, "repeats": args.repeats, "chunk": args.chunk, "cpu_count": os.cpu_count(),
           "machine": platform.processor() or platform.machine(), "numpy": np.__version__,
           "load_average_start": list(os.getloadavg())}
    with tempfile.TemporaryDirectory() as d:
        for fmt, name in FILES.items():
            path, n, copies = tiled(SHARED / "data" / "events" / name, args.events, pathlib.Path(d))
            assert open_events(path).format == fmt
            best = min(reader_pass(path, args.chunk)[0] for _ in range(args.repeats))
            res[fmt] = {"file": name, "copies": copies, "events": n, "bytes": path.stat().st_size,
                        "best_s": best, "events_per_s": n / best}
            res[fmt]["mbytes_per_s"] = res[fmt]["bytes"] / best / 1e6
            print(f"{fmt}: {n:,} events ({copies} copies of {name}), best {best:.3f} s: {n / best / 1e6:.1f} Mev/s, "
                  f"{res[fmt]['mbytes_per_s']:.1f} MB/s ({res[fmt]['bytes'] / n:.2f} bytes/event)")
            if fmt == "evt3":
                words = np.fromfile(path, "<u2", offset=read_raw_header(path)[1])
                best_d = min(decoder_pass(words, args.chunk)[0] for _ in range(args.repeats))
                res[fmt]["decoder_only_events_per_s"] = n / best_d
                print(f"evt3 decoder alone (words in memory): {n / best_d / 1e6:.1f} Mev/s")
    res["ratio_evt3_over_evt2"] = res["evt3"]["events_per_s"] / res["evt2"]["events_per_s"]
    res["load_average_end"] = list(os.getloadavg())
    print(f"EVT 3.0 / EVT 2.0 events/s: {res['ratio_evt3_over_evt2']:.2f}x  "
          f"(load average {res['load_average_start'][0]:.1f} -> {res['load_average_end'][0]:.1f})")
    if args.out:
        pathlib.Path(args.out).write_text(json.dumps(res, indent=2) + "\n")


if __name__ == "__main__":
    main()
