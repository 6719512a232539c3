"""GeM-exponent training speed on cached token grids: steps/s, time per epoch, peak memory.

    PYTHONPATH=$PWD python experiments/benchmarks/bench_gem_training.py [--refs 13000] [--queries 15000]
        [--steps 30] [--loop-steps 40] [--loss triplet] [--whiten] [--out experiments/results/gem_training.json]

Runs against whichever package is first on PYTHONPATH (the same script measured the code
before and after a change: see experiments/results/gem_training.md).

Synthetic float16 (n, 14, 14, 384) grids (the size of a Brisbane-Event-VPR traverse pair by
default), memory-mapped from a temporary .npy as the training cache is. Measured, each in
this run: one train step (batch 32 queries, 1 positive + 8 mined negatives each for the pair
losses, 4 positives for AP) as the median over ``--steps`` steps after compilation; describing
all references and queries (GeM + L2, the per-epoch pass that mining and validation need);
mining (similarity matrix + per-query top-k). Time per epoch = ceil(Q / 32) steps (the grids gathered from the memory map included) + describe +
mining (the validation pass is describe of the validation traverse plus Recall@K, not counted).
The training loop itself (:func:`train`: the step plus the batch gathers from the memory map,
the host transfers and the per-step checks) is timed as the difference of two runs that stop
after ``2`` and ``2 + --loop-steps`` steps, so compilation, describing and mining cancel.
Peak memory is the process's peak RSS (``ru_maxrss``); it counts the pages of the memory-mapped
grids that were touched (file-backed, reclaimable), so it overstates the anonymous memory.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import resource
import sys
import tempfile
import time

import jax
import jax.numpy as jnp
import numpy as np
import optax
from flax import nnx

from eventgem_jax.models.gem import GemHead
from eventgem_jax.training.gem import (
    TrainConfig,
    _gather,
    make_describe,
    make_train_step,
    train,
)
from eventgem_jax.training.gem_losses import epoch_plan


def _grids(path, n, rng, shape=(14, 14, 384)):
    arr = np.lib.format.open_memmap(path, mode="w+", dtype=np.float16, shape=(n, *shape))
    for i in range(0, n, 500):
        m = min(500, n - i)
        arr[i:i + m] = (rng.standard_normal((m, *shape), dtype=np.float32)).astype(np.float16)
    arr.flush()
    return np.load(path, mmap_mode="r")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--refs", type=int, default=13000)
    ap.add_argument("--queries", type=int, default=15000)
    ap.add_argument("--steps", type=int, default=30)
    ap.add_argument("--loop-steps", type=int, default=40)
    ap.add_argument("--loss", default="triplet", choices=("triplet", "contrastive", "ap"))
    ap.add_argument("--whiten", action="store_true")
    ap.add_argument("--out", default=None)
    a = ap.parse_args(argv)
    cfg = TrainConfig(loss=a.loss, whiten=a.whiten)
    rng = np.random.default_rng(0)
    with tempfile.TemporaryDirectory() as tmp:
        t0 = time.perf_counter()
        ref = _grids(os.path.join(tmp, "ref.npy"), a.refs, rng)
        qry = _grids(os.path.join(tmp, "qry.npy"), a.queries, rng)
        gen_s = time.perf_counter() - t0
        R, Q = a.refs, a.queries
        # a route: reference i and query j are the same place when i ~ j * R / Q
        pos, near = np.zeros((R, Q), bool), np.zeros((R, Q), bool)
        for j in range(0, Q, 1000):
            d = np.abs(np.arange(R, dtype=np.float32)[:, None] - (np.arange(j, min(j + 1000, Q)) * (R / Q))[None, :])
            pos[:, j:j + 1000], near[:, j:j + 1000] = d <= 2, d <= 6
        head = GemHead(384, p=cfg.p_init, whiten=cfg.whiten)
        graphdef, params_state, rest = nnx.split(head, nnx.Param, ...)
        describe = make_describe(graphdef, rest)
        t0 = time.perf_counter()
        dr = describe(params_state, ref)
        dq = describe(params_state, qry)
        describe_s = time.perf_counter() - t0
        t0 = time.perf_counter()
        sim = dr @ dq.T
        plan = epoch_plan(sim, pos, near, cfg=cfg, epoch=0)
        mine_s = time.perf_counter() - t0
        del sim
        tx = optax.adam(cfg.learning_rate)
        params = jax.tree.map(jnp.asarray, nnx.to_pure_dict(params_state))
        opt = tx.init(params)
        step = make_train_step(graphdef, rest, tx, cfg=cfg)
        times = []
        B = cfg.batch_size
        for i in range(a.steps + 1):
            t = time.perf_counter()
            sl = slice(i * B, (i + 1) * B)
            qi, pi, ni = plan["query"][sl], plan["pos"][sl], plan["neg"][sl]
            q, p_, n_ = _gather(qry, qi), _gather(ref, pi), _gather(ref, ni)
            params, opt, loss = step(params, opt, q, p_, plan["pos_valid"][sl], n_)[:3]
            jax.block_until_ready(loss)
            times.append(time.perf_counter() - t)
        step_s = float(np.median(times[1:]))  # the first includes compilation
        n_steps = -(-Q // B)
        epoch_s = n_steps * step_s + describe_s + mine_s
        loop = {}
        nv = min(Q, 512)
        for k in (2, 2 + a.loop_steps):
            t = time.perf_counter()
            r = train(ref, qry, pos, near, val_tokens=qry[:nv], val_gt=pos[:, :nv],
                      cfg=dataclasses.replace(cfg, epochs=1), max_steps=k)
            loop[k] = (time.perf_counter() - t, r.steps)
        (t_a, s_a), (t_b, s_b) = loop.values()
        loop_step_s = (t_b - t_a) / (s_b - s_a)
    peak_gib = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2**20
    res = {"refs": R, "queries": Q, "grid": [14, 14, 384], "dtype": "float16", "loss": a.loss, "whiten": a.whiten,
           "batch": B, "negatives": cfg.n_neg, "step_s_median": step_s, "steps_per_s": 1 / step_s,
           "loop_step_s": loop_step_s, "loop_steps_per_s": 1 / loop_step_s, "loop_steps": a.loop_steps,
           "steps_per_epoch": n_steps, "describe_all_s": describe_s, "mining_s": mine_s, "epoch_s": epoch_s,
           "peak_rss_gib": peak_gib, "cpus": os.cpu_count(), "jax": jax.__version__,
           "synthetic_generation_s": gen_s}
    print(json.dumps(res, indent=1))
    if a.out:
        os.makedirs(os.path.dirname(os.path.abspath(a.out)), exist_ok=True)
        with open(a.out, "w", encoding="utf-8") as f:
            json.dump(res, f, indent=1)
    return 0


if __name__ == "__main__":
    sys.exit(main())
