"""Events per second for each representation: JAX (jit, steady state, host-to-device
transfer included) against straightforward numpy references (np.bincount /
np.maximum.at) in the same run, on the real DAVIS346 recording and a synthetic stream.

    python experiments/benchmarks/bench_representations.py [--events 10000000] [--repeats 3]

Prints one table; the ratio column (numpy time / JAX time) is what the targets refer to:
histogram >= 1x, MCTS and Tencode >= 2x on a 2-core CPU.
"""

from __future__ import annotations

import argparse
import os
import pathlib
import time

import jax
import numpy as np

from eventgem_jax.events.readers import open_events
from eventgem_jax.frames import representations as R
from eventgem_jax.frames.windows import pad_windows, time_windows

H, W = 260, 346
SHARED = pathlib.Path(os.environ.get("EVENTGEM_SHARED", pathlib.Path(__file__).resolve().parents[2].parent / "shared"))


# ----------------------------------------------------------------- numpy references (one window)

def np_hist(x, y, t, p, t_len):
    seg = (y.astype(np.int64) * W + x) * 2 + (p == 0)
    return np.bincount(seg, minlength=H * W * 2).reshape(H, W, 2).astype(np.float32)


def np_mcts(x, y, t, p, t_len, taus=np.array([10, 20, 30, 40, 50], np.float32) * np.float32(1e-3)):
    ok = y < 240
    seg = (y[ok].astype(np.int64) * W + x[ok]) * 2 + (p[ok] == 0)
    latest = np.full(240 * W * 2, -1, np.int64)
    np.maximum.at(latest, seg, t[ok])
    age = ((t_len - latest) * 1e-6).astype(np.float32)[:, None]
    v = np.where((latest >= 0)[:, None] & (age <= taus), np.exp(-age / taus), 0).astype(np.float32)
    return v.reshape(240, W, 2, 5)[:, 13:333].reshape(240, 320, 10)


def np_tencode(x, y, t, p, t_len):
    ok = y < 240
    x, y, t, p = x[ok], y[ok], t[ok], p[ok]
    seg = y.astype(np.int64) * W + x
    last = np.full(240 * W, -1, np.int64)
    np.maximum.at(last, seg, t)
    idx = np.arange(len(t))
    win = np.full(240 * W, -1, np.int64)
    np.maximum.at(win, seg, np.where(t == last[seg], idx, -1))
    fired = win >= 0
    wi = np.maximum(win, 0)
    tmin, tmax = t.min(), t.max()
    g = np.where(fired, 1 - (t[wi] - tmin) / max(tmax - tmin, 1), 0)
    out = np.stack([fired & (p[wi] > 0), g, fired & (p[wi] == 0)], -1).astype(np.float32)
    return out.reshape(240, W, 3)


NUMPY = {"histogram": np_hist, "mcts": np_mcts, "tencode": np_tencode}


def jax_fn(kind):
    if kind == "histogram":  # batches natively (no vmap) and needs no timestamps (not transferred)
        f = jax.jit(lambda x, y, p, v: R.histogram(x, y, p, v, height=H, width=W))
        return lambda x, y, t, p, v, tl: f(x, y, p, v)
    if kind == "mcts":
        f = lambda x, y, t, p, v, tl: R.mcts(x, y, t, p, v, t_end=tl, height=H, width=W)  # noqa: E731
    elif kind == "tencode":
        f = lambda x, y, t, p, v, tl: R.tencode(x, y, t, p, v, height=H, width=W, time_ordered=True)  # noqa: E731
    return jax.jit(jax.vmap(f))


def windows_of(events, batch):
    ws = list(time_windows([events], window_us=50_000))
    batches = []
    for i in range(0, len(ws) - batch + 1, batch):  # full batches only
        part = ws[i:i + batch]
        pe = pad_windows(part)
        tl = np.array([w.t_end_us - w.t_start_us for w in part], np.int32)
        batches.append((pe, tl))
    return ws, batches


def bench(name, events, batch, repeats):
    ws, batches = windows_of(events, batch)
    n_ev = sum(int(b[0].valid.sum()) for b in batches)
    rows = []
    for kind in ("histogram", "mcts", "tencode"):
        fn = jax_fn(kind)
        for pe, tl in batches:  # compile every capacity bucket
            jax.block_until_ready(fn(*pe, tl))
        best_j = np.inf
        for _ in range(repeats):
            t0 = time.perf_counter()
            for pe, tl in batches:  # host (numpy) arrays in: the transfer is part of each call
                out = fn(*pe, tl)
            jax.block_until_ready(out)
            best_j = min(best_j, time.perf_counter() - t0)
        host = [(w.events.x, w.events.y, w.events.t - w.t_start_us, w.events.p, w.t_end_us - w.t_start_us)
                for w in ws[: len(batches) * batch]]
        best_n = np.inf
        for _ in range(repeats):
            t0 = time.perf_counter()
            for args in host:
                NUMPY[kind](*args)
            best_n = min(best_n, time.perf_counter() - t0)
        rows.append((name, kind, n_ev, n_ev / best_j / 1e6, n_ev / best_n / 1e6, best_n / best_j))
    return rows


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--events", type=int, default=10_000_000, help="synthetic stream size (default 10M)")
    ap.add_argument("--batch", type=int, default=8, help="windows per compiled call")
    ap.add_argument("--repeats", type=int, default=3)
    args = ap.parse_args()
    print(f"jax {jax.__version__} on {jax.devices()[0].platform}, {os.cpu_count()} CPU cores")
    rows = []
    real = SHARED / "data" / "events" / "davis346_events.npz"
    if real.exists():
        ev = open_events(real).read_all()
        rows += bench("davis346 (real)", ev, 2, max(args.repeats, 30))  # 2 windows: many repeats
    else:
        print(f"(skipping the real recording: {real} not found)")
    rng = np.random.default_rng(0)
    n = args.events
    dur = max(n // 2, 50_000 * args.batch + 1)  # 2 Mev/s (us): a busy DAVIS346 driving scene
    t = np.sort(rng.integers(0, dur, n)).astype(np.int64)
    from eventgem_jax.events.container import Events
    ev = Events(rng.integers(0, W, n).astype(np.int32), rng.integers(0, H, n).astype(np.int32), t,
                rng.integers(0, 2, n).astype(np.uint8), H, W)
    rows += bench(f"synthetic {n / 1e6:g}M", ev, args.batch, args.repeats)
    print(f"{'input':<18}{'kind':<11}{'events':>12}{'JAX Mev/s':>11}{'numpy Mev/s':>13}{'ratio':>8}")
    for name, kind, nev, j, npv, r in rows:
        print(f"{name:<18}{kind:<11}{nev:>12,}{j:>11.1f}{npv:>13.1f}{r:>7.2f}x")


if __name__ == "__main__":
    main()
