"""One ``eventgem evaluate --method eventgem`` run as 1 and as 2 processes on this machine, and what
coordination would cost at Brisbane-Event-VPR size.

    PYTHONPATH=. python experiments/benchmarks/bench_distributed.py [--route-seconds 20] [--out FILE.json]

A 2-core machine cannot show a speed-up from a second process (both compete for the same two
cores), so the figures are where the time goes:

* ``one`` / ``two``: wall seconds of the same run (generated traverses, 500 ms windows, full-size
  random-init ECDPT and SuperEvent, no feature cache) as 1 and as 2 loopback processes.
* ``coordination``: process 0's seconds in gathers and barriers of the 2-process run, and the bytes
  it received (the seconds include waiting for the slower process).
* ``transfer``: the loopback gather rate, from gathering 64 MiB payloads between 2 processes.
* ``windowing_s_per_event``: a pass over a recording cutting windows without building their
  representations (per event: its cost follows the events, not the window count): what a process
  repeats for the windows of the other processes' shares.
* ``brisbane``: the coordination overhead extrapolated to a 28,000-window pair (bench_scale.json's
  one-process run) as a fraction of the ideal 2-process run time (one-process time / 2):
  the features' bytes per window x windows / the transfer rate, plus the repeated windowing of the
  other process's half, plus half the similarity and shortlist (every process computes them
  whole). The target (issue 19): under 10 %.
"""

from __future__ import annotations

import argparse
import json
import os
import pathlib
import socket
import subprocess
import sys
import tempfile
import time

import numpy as np

from eventgem_jax import distributed
from eventgem_jax.events import synthetic as S
from eventgem_jax.events.readers import open_events
from eventgem_jax.frames.build import GLOBAL_SPEC, iter_frames
from eventgem_jax.models.registry import write_random_weights

REPO = pathlib.Path(__file__).resolve().parents[2]
BRISBANE_WINDOWS = 28_000
BRISBANE_EVENTS_PER_WINDOW = 20_000  # bench_scale.py's --events default: a 50 ms Brisbane window


def _port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _launch(argv, n):
    port = _port()
    procs = [subprocess.Popen([sys.executable, *argv, "--coordinator", f"127.0.0.1:{port}", "--num-processes", str(n),
                               "--process-id", str(i)], cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                              text=True) for i in range(n)]
    outs = [p.communicate() for p in procs]
    for p, (so, se) in zip(procs, outs):
        if p.returncode:
            raise SystemExit(f"a process failed:\n{se[-3000:]}")
    return [so for so, _ in outs]


def _transfer(argv_self) -> dict:
    out = _launch([*argv_self, "--transfer-worker"], 2)
    return json.loads(out[0].strip().splitlines()[-1])


def transfer_worker(args) -> None:
    distributed.initialize(coordinator=args.coordinator, num_processes=args.num_processes, process_id=args.process_id)
    payload = {"x": np.random.default_rng(args.process_id).integers(0, 255, 64 << 20, dtype=np.uint8)}
    distributed.gather_arrays(payload)  # compiles the collectives
    t0 = time.perf_counter()
    reps = 3
    for _ in range(reps):
        distributed.gather_arrays(payload)
    dt = time.perf_counter() - t0
    received = reps * 2 * (64 << 20)
    print(json.dumps({"mib_per_s": received / dt / 2**20, "seconds": dt, "received_mib": received / 2**20}))
    distributed.finish()


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--route-seconds", type=float, default=20.0)
    ap.add_argument("--out", default=None)
    ap.add_argument("--transfer-worker", action="store_true", help=argparse.SUPPRESS)
    ap.add_argument("--coordinator", default=None, help=argparse.SUPPRESS)
    ap.add_argument("--num-processes", type=int, default=None, help=argparse.SUPPRESS)
    ap.add_argument("--process-id", type=int, default=None, help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.transfer_worker:
        return transfer_worker(args)

    tmp = pathlib.Path(tempfile.mkdtemp(prefix="bench-distributed-"))
    S.generate_dataset(tmp / "data", route_seconds=args.route_seconds, fps=60.0)
    write_random_weights(tmp / "weights", models=("ecdpt", "superevent"))
    ref, qry = (t.name for t in S.default_traverses(0))
    base = ["-m", "eventgem_jax.cli", "evaluate", "--dataset", "brisbane", "--data-root", str(tmp / "data"),
            "--reference", ref, "--query", qry, "--method", "eventgem", "--window-ms", "500", "--top-k", "10",
            "--latency-windows", "0", "--no-cache", "--weights", str(tmp / "weights"), "--quiet"]
    t0 = time.perf_counter()
    subprocess.run([sys.executable, *base, "--out", str(tmp / "one")], cwd=REPO, check=True)
    one = time.perf_counter() - t0
    t0 = time.perf_counter()
    _launch([*base, "--out", str(tmp / "two")], 2)
    two = time.perf_counter() - t0
    doc = json.loads((tmp / "two" / "results.json").read_text())
    windows = doc["reference"]["windows"] + doc["queries"][qry]["traverse"]["windows"]
    coord = doc["processes"]["coordination_process0"]

    src = lambda: open_events(tmp / "data" / ref / f"{ref}.hdf5")  # noqa: E731
    t0 = time.perf_counter()
    for _ in iter_frames(src(), GLOBAL_SPEC, window_us=500_000, skip_windows=10**9):  # cut, never built
        pass
    windowing = (time.perf_counter() - t0) / src().num_events  # per event: windows differ in size

    rate = _transfer([str(pathlib.Path(__file__).resolve())])
    scale = json.loads((REPO / "experiments" / "results" / "bench_scale.json").read_text())
    scale["argv_events_per_window"] = BRISBANE_EVENTS_PER_WINDOW
    one_brisbane = scale["total_hours"] * 3600
    bytes_per_window = coord["gathered_bytes"] / windows
    transfer_s = bytes_per_window * BRISBANE_WINDOWS / (rate["mib_per_s"] * 2**20)
    windowing_s = windowing * scale["argv_events_per_window"] * BRISBANE_WINDOWS / 2
    # the similarity and shortlist run whole on every process: half of it is extra
    ranking_s = 0.5 * (scale["rank"]["similarity_s"] + scale["rank"]["shortlist_s"])
    ideal = one_brisbane / 2
    res = {"machine": f"{os.cpu_count()} CPUs", "windows": windows, "one_process_s": one, "two_processes_s": two,
           "coordination_process0": coord, "transfer": rate, "windowing_s_per_event": windowing,
           "brisbane": {"windows": BRISBANE_WINDOWS, "one_process_s": one_brisbane, "ideal_two_process_s": ideal,
                        "gathered_bytes_per_window": bytes_per_window, "transfer_s": transfer_s,
                        "repeated_windowing_s": windowing_s, "repeated_ranking_s": ranking_s,
                        "overhead_fraction": (transfer_s + windowing_s + ranking_s) / ideal}}
    text = json.dumps(res, indent=2)
    print(text)
    if args.out:
        pathlib.Path(args.out).write_text(text + "\n")


if __name__ == "__main__":
    main()
