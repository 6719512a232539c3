"""Online localiser throughput at batch 1: exported artefact vs jit model code vs the offline pipeline.

    PYTHONPATH=. python experiments/benchmarks/bench_localize.py [--methods global,eventgem,eventgem-d]
        [--windows 8] [--events 20000] [--rounds 2] [--small] [--out FILE.json]

* Random-init weights (``write_random_weights``; full size unless ``--small``; the depth model is
  a recurrent RecDAv2, EventGeM 0.1.0's default) and a synthetic 346x260 traverse of
  ``--windows`` 50 ms windows with ``--events`` uniform events each: speed only, never accuracy.
  The bank is the same traverse.
* ``artefact``: ``eventgem localize --artefact`` (the chain of exported stage functions, weights
  as constants), exported for one capacity, the bucket of the largest window (every window
  runs at it; the jit variants at each window's own bucket), the bank padded to its size;
  ``artefact_fused``: the same artefact's ``--fused`` function (``--timing fused``).
* ``jit``: ``eventgem localize --weights`` (the same stage functions jit-compiled from the Python
  model code); ``jit_fused``: the whole chain as one jit.
* ``pipeline``: the offline :mod:`eventgem_jax.pipeline.runners` functions at batch 1, one window at a
  time (``global_descriptors`` / ``keypoint_sets`` / ``depth_maps`` with ``batch_size=1``, then
  ``eventgem_rank`` with ``query_batch=1``), its per-stage seconds from ``pipeline.Timed``
  (``rerank`` and ``depth_rerank`` are parts of ``rank``); its Hz counts those stages' seconds
  only, not the weight loading each of these functions does first.
* Every variant first runs once untimed (compiles), then ``--rounds`` rounds run every variant in
  turn (alternating, so the shared machine's load hits all alike); Hz = windows / summed
  end-to-end seconds of each round, and the ratios compare variants within the same round.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import tempfile
import time


def _pipeline(method, src, wdir, kw, bank, k):
    """One pass of the offline pipeline at batch 1; returns (Hz, per-stage ms per window)."""
    from eventgem_jax.pipeline.runners import (
        RankConfig,
        Timed,
        depth_maps,
        eventgem_rank,
        global_descriptors,
        keypoint_sets,
    )
    from eventgem_jax.rerank.pairs import KeypointSet

    timer = Timed()
    q, _ = global_descriptors(src, f"{wdir}/ecdpt", window_kw=kw, timer=timer, batch_size=1)
    a = bank.arrays
    sim = a["descriptors"] @ q.T  # (R, Q)
    kp_ref = kp_q = d_ref = d_q = None
    if method in ("eventgem", "eventgem-d"):
        kp_q, _ = keypoint_sets(src, f"{wdir}/superevent", height=260, width=346, window_kw=kw, timer=timer,
                                batch_size=1)
        kp_ref = KeypointSet(a["keypoints"], a["kp_descriptors"], a["kp_valid"])
    if method == "eventgem-d":
        d_q = depth_maps(src, f"{wdir}/depthanyevent", window_kw=kw, timer=timer, batch_size=1)
        d_ref = a["depth"]
    t1 = time.perf_counter()
    eventgem_rank(sim, kp_ref, kp_q, d_ref, d_q, config=RankConfig(top_k=k, query_batch=1), timer=timer)
    timer.add("rank", time.perf_counter() - t1)  # all of eventgem_rank: its rerank / depth_rerank are parts of it
    # the per-window work only: model loading (each pipeline function loads its weights) is excluded
    dt = sum(timer.seconds.get(k, 0.0) for k in ("representations", "global", "keypoints", "depth", "rank"))
    n = len(q)
    return n / dt, {s: v / n * 1e3 for s, v in timer.seconds.items()}


def bench(method, tmp, wdir, args):
    from eventgem_jax.deploy import artefact as A
    from eventgem_jax.deploy import bank as B
    from eventgem_jax.deploy import export as E
    from eventgem_jax.deploy import localize as L
    from eventgem_jax.deploy import query as Q
    from eventgem_jax.events.readers import open_events

    src = lambda: open_events(f"{tmp}/a.npz")
    kw = {"window_us": 50_000, "max_windows": args.windows}
    t0 = time.perf_counter()
    arrays, man = B.build_bank(src, wdir, method=method, window_kw=kw, batch_size=8)
    B.save_bank(f"{tmp}/bank-{method}", arrays, man)
    bank = B.load_bank(f"{tmp}/bank-{method}")
    t_bank = time.perf_counter() - t0
    from eventgem_jax.frames.windows import bucket_capacity

    cap = bucket_capacity(int(args.events * 1.3))
    k = min(50, bank.size)
    t0 = time.perf_counter()
    files, aman = E.export_query(wdir, method=method, sensor_hw=(260, 346), capacities=(cap,), bank_size=bank.size,
                                 top_k=k, fused=True)
    E.save_artefact(f"{tmp}/art-{method}", files, aman)
    t_export = time.perf_counter() - t0
    res = {"method": method, "windows": bank.size, "capacity": cap, "bank_seconds": t_bank,
           "export_seconds": t_export, "artefact_bytes": {f: len(b) for f, b in files.items()}}
    quiet = lambda rec: None
    art = A.Artefact(f"{tmp}/art-{method}")
    art_fused = A.Artefact(f"{tmp}/art-{method}", timing="fused")
    live, _ = Q.live_query(wdir, sensor_hw=(260, 346), top_k=k, method=method)
    live_fused, _ = Q.live_query(wdir, sensor_hw=(260, 346), top_k=k, method=method, timing="fused")
    variants = {
        "artefact": lambda: L.localize(src(), bank, art, window_kw=kw, emit=quiet, bank_size=bank.size),
        "artefact_fused": lambda: L.localize(src(), bank, art_fused, window_kw=kw, emit=quiet, bank_size=bank.size),
        "jit": lambda: L.localize(src(), bank, live, window_kw=kw, emit=quiet),
        "jit_fused": lambda: L.localize(src(), bank, live_fused, window_kw=kw, emit=quiet),
        "pipeline": lambda: _pipeline(method, src, wdir, kw, bank, k),
    }
    for f in variants.values():  # compile every variant (and every capacity bucket) once
        f()
    rounds = []
    for r in range(args.rounds):
        out = {}
        for name, f in variants.items():
            if name == "pipeline":
                hz, stages = f()
                out[name] = {"hz": hz, "stage_ms_per_window": stages}
            else:
                out[name] = f()
        for a, b in (("artefact", "pipeline"), ("artefact", "jit"), ("artefact", "artefact_fused"),
                     ("jit", "pipeline"), ("jit", "jit_fused")):
            out[f"{a}_over_{b}"] = out[a]["hz"] / out[b]["hz"]
        rounds.append(out)
        print(f"{method} round {r}: " + ", ".join(f"{n} {out[n]['hz']:.2f} Hz" for n in variants), flush=True)
    res["rounds"] = rounds
    res["median_ratios"] = {key: statistics.median(r[key] for r in rounds) for key in rounds[0] if "_over_" in key}
    return res


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--methods", default="global,eventgem,eventgem-d")
    ap.add_argument("--windows", type=int, default=8)
    ap.add_argument("--events", type=int, default=20_000, help="events per window")
    ap.add_argument("--rounds", type=int, default=2)
    ap.add_argument("--small", action="store_true", help="2-block ECDPT (quick)")
    ap.add_argument("--out", default=None, help="also write the JSON here")
    args = ap.parse_args()

    from eventgem_jax.deploy.common import CHAINS
    from eventgem_jax.events.synthetic import write_uniform_events
    from eventgem_jax.models.registry import write_random_weights

    methods = [m.strip() for m in args.methods.split(",") if m.strip()]
    for m in methods:
        if m not in CHAINS:
            raise SystemExit(f"unknown method {m!r}")
    tmp = tempfile.mkdtemp(prefix="bench-localize-")
    models = sorted({x for m in methods for x in CHAINS[m].models})
    t0 = time.perf_counter()
    write_random_weights(f"{tmp}/w", small=args.small, models=models,
                         configs={"depthanyevent": {"recurrent": True}})
    print(f"weights: {time.perf_counter() - t0:.0f} s", flush=True)
    write_uniform_events(f"{tmp}/a.npz", args.windows * args.events + args.events // 2,
                         duration_us=(args.windows + 1) * 50_000, seed=0)
    res = {"events_per_window": args.events, "small": args.small, "rounds": args.rounds, "cpu_count": os.cpu_count(),
           "load_average_start": os.getloadavg(), "methods": {}}
    for m in methods:
        res["methods"][m] = bench(m, tmp, f"{tmp}/w", args)
    res["load_average_end"] = os.getloadavg()
    text = json.dumps(res, indent=2)
    print(text)
    if args.out:
        tmpf = f"{args.out}.tmp"
        with open(tmpf, "w") as f:
            f.write(text + "\n")
        os.replace(tmpf, args.out)


if __name__ == "__main__":
    main()
