"""SuperEvent keypoints: windows per second at 240x320, and the share of the matmul peak.

    python experiments/benchmarks/bench_superevent.py [--batches 1,16] [--repeats 5]

Measures in one process, all steady state (compilation excluded, host-to-device transfer and
device-to-host copies included, as the CLI pays them):
  * the machine's float32 matmul rate (jit 2048x2048 @ 2048x2048, best of the repeats);
  * ``KeypointExtractor`` (network + NMS + top-k + descriptor sampling) at batch 1 and 16;
  * the network alone and the extraction alone, to split the time;
  * XLA's FLOP count of the compiled network per window, and the achieved GFLOP/s as a
    fraction of the matmul rate.
Weights are random (shapes of the real network); the timing does not depend on them.
Reports the best (min) and median window rate over the repeats: on a shared machine the
best is the closest to the code's own speed. ``CPU s/win`` (process CPU time, all threads)
does not depend on how much of the machine other processes take.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import time

import jax
import jax.numpy as jnp
import numpy as np
from flax import nnx

from eventgem_jax.models import superevent as S
from eventgem_jax.stages import keypoints as K

H, W = 240, 320


def random_model(seed=0):
    rng = np.random.default_rng(seed)
    shapes = S.SPEC.param_shapes()

    def fill(path, a):
        name = path[-1].key
        if name == "var":
            return rng.uniform(0.5, 1.5, a.shape).astype(np.float32)
        if name in ("scale", "gamma"):
            return (1 + 0.1 * rng.standard_normal(a.shape)).astype(np.float32)
        fan_in = int(np.prod(a.shape[:-1])) if name == "kernel" else 1
        std = 1 / np.sqrt(fan_in) if name == "kernel" else 0.02
        return (std * rng.standard_normal(a.shape)).astype(np.float32)

    return S.SPEC.from_params(jax.tree_util.tree_map_with_path(fill, shapes))


def timed(fn, repeats, cpu=None):
    """Wall seconds per call (array over repeats); ``cpu`` (a list) receives CPU seconds per call."""
    fn()  # compile / warm up
    out = []
    for _ in range(repeats):
        t, c = time.perf_counter(), time.process_time()
        fn()
        out.append(time.perf_counter() - t)
        if cpu is not None:
            cpu.append(time.process_time() - c)
    return np.array(out)


def matmul_peak(repeats, n=2048):
    a = jnp.asarray(np.random.default_rng(0).standard_normal((n, n), np.float32))
    f = jax.jit(lambda a: a @ a)
    ts = timed(lambda: f(a).block_until_ready(), repeats)
    return 2 * n ** 3 / ts.min() / 1e9


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--batches", default="1,16")
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--json", default=None, help="also write the results here")
    args = ap.parse_args(argv)
    batches = [int(b) for b in args.batches.split(",")]

    model = random_model()
    graphdef, state = nnx.split(model)
    ex = K.KeypointExtractor(model, offset=(0, 13))
    fwd = jax.jit(lambda st, x: nnx.merge(graphdef, st)(x))
    k = K.default_top_k(H, W)
    rng = np.random.default_rng(1)

    flops_per_window = None
    rows = []
    peak_before = matmul_peak(args.repeats)
    for b in batches:
        x = ((rng.random((b, H, W, 10)) < 0.1) * rng.random((b, H, W, 10))).astype(np.float32)
        xd = jnp.asarray(x)
        if flops_per_window is None:
            cost = fwd.lower(state, xd).compile().cost_analysis()
            cost = cost[0] if isinstance(cost, (list, tuple)) else cost
            flops_per_window = float(cost["flops"]) / b
        cpu = []
        t_all = timed(lambda x=x: ex(x), args.repeats, cpu)
        t_net = timed(lambda xd=xd: jax.block_until_ready(fwd(state, xd)), args.repeats)
        o = fwd(state, xd)
        prob, raw = jax.block_until_ready((o["prob"], o["descriptors_raw"]))
        t_kp = timed(lambda p=prob, r=raw: jax.block_until_ready(K.extract_batch(p, r, k=k, offset=(0, 13))), args.repeats)
        rows.append({"batch": b, "windows_per_s_best": b / t_all.min(), "windows_per_s_median": b / np.median(t_all),
                     "network_ms_per_window": 1e3 * t_net.min() / b, "extraction_ms_per_window": 1e3 * t_kp.min() / b,
                     "cpu_s_per_window": float(np.median(cpu)) / b})
    peak_after = matmul_peak(args.repeats)
    peak = max(peak_before, peak_after)
    for r in rows:
        r["gflops_per_s"] = flops_per_window * r["windows_per_s_best"] / 1e9
        r["fraction_of_matmul_peak"] = r["gflops_per_s"] / peak

    print(f"device: {jax.devices()[0].device_kind} ({os.cpu_count()} cores visible), jax {jax.__version__}, "
          f"{platform.processor() or platform.machine()}")
    print(f"matmul peak (f32 2048^3, best of {args.repeats}): {peak:.1f} GFLOP/s "
          f"(before {peak_before:.1f}, after {peak_after:.1f})")
    print(f"network: {flops_per_window / 1e9:.2f} GFLOP per window (XLA cost analysis), k = {k}")
    print(f"load average at the end: {os.getloadavg()[0]:.2f} (other processes share the cores)")
    print(f"{'batch':>5} {'win/s best':>10} {'win/s med':>10} {'net ms/win':>10} {'kp ms/win':>10} "
          f"{'CPU s/win':>9} {'GFLOP/s':>8} {'of peak':>8}")
    for r in rows:
        print(f"{r['batch']:>5} {r['windows_per_s_best']:>10.2f} {r['windows_per_s_median']:>10.2f} "
              f"{r['network_ms_per_window']:>10.1f} {r['extraction_ms_per_window']:>10.2f} "
              f"{r['cpu_s_per_window']:>9.3f} "
              f"{r['gflops_per_s']:>8.1f} {100 * r['fraction_of_matmul_peak']:>7.1f}%")
    if args.json:
        with open(args.json, "w") as f:
            json.dump({"matmul_peak_gflops": peak, "gflop_per_window": flops_per_window / 1e9, "rows": rows}, f, indent=2)


if __name__ == "__main__":
    main()
