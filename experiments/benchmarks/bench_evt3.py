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
read, no container; words given in the reader's blocks of ``BLOCK_WORDS``) is printed too.

Both wall and CPU time (``time.process_time``) are recorded: on a shared machine the CPU time
moves less with the other processes. An untimed pass of each reader comes first, so that the
memory allocator is in the same state for both (numpy's fresh arrays cost page faults until
glibc has raised its mmap threshold; the decoder keeps its intermediates in reused arrays).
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
from eventgem_jax.events.evt3 import BLOCK_WORDS, Evt3Decoder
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


def timed(fn):
    """(wall s, this process's CPU s, fn()): on a shared machine the CPU time is the steadier."""
    w0, c0 = time.perf_counter(), time.process_time()
    out = fn()
    return time.perf_counter() - w0, time.process_time() - c0, out


def reader_pass(path, chunk):
    return timed(lambda: sum(len(c) for c in open_events(path).chunks(chunk)))


def decoder_pass(words, chunk):
    def run():
        dec, n = Evt3Decoder(), 0
        for i in range(0, words.size, chunk):
            (x, _, _, _), _ = dec.decode(words[i:i + chunk])
            n += x.size
        return n
    return timed(run)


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
        paths = {}
        for fmt, name in FILES.items():
            path, n, copies = tiled(SHARED / "data" / "events" / name, args.events, pathlib.Path(d))
            assert open_events(path).format == fmt
            paths[fmt] = path
            res[fmt] = {"file": name, "copies": copies, "events": n, "bytes": path.stat().st_size,
                        "best_s": float("inf"), "best_cpu_s": float("inf")}
        # an untimed pass of each first (the allocator then holds memory of the sizes both use),
        # then the passes alternate (EVT 3.0, EVT 2.0, EVT 3.0, ...) so that a change of the
        # machine's load falls on both readers alike; each keeps its best wall and CPU time
        for fmt in FILES:
            reader_pass(paths[fmt], args.chunk)
        for _ in range(args.repeats):
            for fmt in FILES:
                wall, cpu, n = reader_pass(paths[fmt], args.chunk)
                assert n == res[fmt]["events"]
                r = res[fmt]
                r["best_s"], r["best_cpu_s"] = min(r["best_s"], wall), min(r["best_cpu_s"], cpu)
        words = np.fromfile(paths["evt3"], "<u2", offset=read_raw_header(paths["evt3"])[1])
        dec = [decoder_pass(words, min(args.chunk, BLOCK_WORDS)) for _ in range(args.repeats)]  # the reader's blocks
        res["evt3"]["decoder_only_events_per_s"] = res["evt3"]["events"] / min(w for w, _, _ in dec)
        res["evt3"]["decoder_only_events_per_cpu_s"] = res["evt3"]["events"] / min(c for _, c, _ in dec)
    for fmt in FILES:
        r = res[fmt]
        n = r["events"]
        r["events_per_s"], r["events_per_cpu_s"] = n / r["best_s"], n / r["best_cpu_s"]
        r["mbytes_per_s"] = r["bytes"] / r["best_s"] / 1e6
        print(f"{fmt}: {n:,} events ({r['copies']} copies of {r['file']}, {r['bytes'] / n:.2f} bytes/event), "
              f"best {r['best_s']:.3f} s wall: {r['events_per_s'] / 1e6:.1f} Mev/s, {r['mbytes_per_s']:.1f} MB/s; "
              f"best {r['best_cpu_s']:.3f} s CPU: {r['events_per_cpu_s'] / 1e6:.1f} Mev/CPU-s")
    print(f"evt3 decoder alone (words in memory): {res['evt3']['decoder_only_events_per_s'] / 1e6:.1f} Mev/s wall, "
          f"{res['evt3']['decoder_only_events_per_cpu_s'] / 1e6:.1f} Mev/CPU-s")
    res["ratio_evt3_over_evt2"] = res["evt3"]["events_per_s"] / res["evt2"]["events_per_s"]
    res["ratio_evt3_over_evt2_cpu"] = res["evt3"]["events_per_cpu_s"] / res["evt2"]["events_per_cpu_s"]
    res["load_average_end"] = list(os.getloadavg())
    print(f"EVT 3.0 / EVT 2.0 events/s: {res['ratio_evt3_over_evt2']:.2f}x wall, "
          f"{res['ratio_evt3_over_evt2_cpu']:.2f}x CPU  "
          f"(load average {res['load_average_start'][0]:.1f} -> {res['load_average_end'][0]:.1f})")
    if args.out:
        pathlib.Path(args.out).write_text(json.dumps(res, indent=2) + "\n")


if __name__ == "__main__":
    main()
