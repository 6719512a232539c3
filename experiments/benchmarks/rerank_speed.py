"""Per-query re-rank time: our batched jit version against the reference Python/OpenCV loop.

Run from the repository root (CPU; both sides in the same process, same machine)::

    PYTHONPATH=$PWD python experiments/benchmarks/rerank_speed.py [--batch 16] [--repeats 3]

Keypoints: 50 candidates x 160 keypoints x 256-d per query, built from the real SuperPoint
sets exactly as ``experiments/rerank_agreement.py`` builds its shortlists (so RANSAC sees
real match statistics). Reference loop = per candidate ``BFMatcher(NORM_L2).knnMatch(k=2)``,
Lowe 0.8, ``findHomography(USAC_FAST, 5.0, maxIters=100)`` (EventGeM). Ours =
``rerank_keypoints`` on a batch of queries, hypothesis budgets 100 and 1000. Also the floor:
the re-rank's descriptor GEMMs alone, and the rate of one 2048^3 sgemm (``gemm_floor``).

Depth: 50 candidates of 240x346 depth maps per query. Reference loop = per candidate
``cv2.resize(INTER_AREA)`` of both maps, ``np.percentile`` normalisation, skimage SSIM
(EventGeM-D's ``_compute_robust_depth_distance``). Ours = ``rerank_depth`` on the batch,
resizing the shortlisted full-size maps inside the call.
"""

from __future__ import annotations

import argparse
import importlib.util
import json
import os
import pathlib
import time

import cv2
import jax
import jax.numpy as jnp
import numpy as np

from eventgem_jax.rerank.fusion import (
    DepthRerankConfig,
    KeypointRerankConfig,
    depth_thumbnails,
    rerank_depth,
    rerank_keypoints,
)
from eventgem_jax.rerank.pairs import KeypointSet

HERE = pathlib.Path(__file__).resolve().parent
spec = importlib.util.spec_from_file_location("rerank_agreement", HERE.parent / "rerank_agreement.py")
agree = importlib.util.module_from_spec(spec)
spec.loader.exec_module(agree)


def best_of(fn, repeats):
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        jax.block_until_ready(fn())
        times.append(time.perf_counter() - t)
    return min(times)


def keypoint_bench(batch, repeats):
    sets = agree.load_sets()
    lists = agree.build_shortlists(sets, (batch + 7) // 8, seed=3)[:batch]
    q = [agree.pad(*sets[sl["query"]][1:]) for sl in lists]
    cands = [agree.pad(*c) for sl in lists for c in sl["cands"]]
    # Device arrays, as the keypoint stage hands them over (no host transfer in the timing).
    query = KeypointSet(*(jnp.asarray(np.stack(a)) for a in zip(*q)))
    refs = KeypointSet(*(jnp.asarray(np.stack(a)) for a in zip(*cands)))
    idx = np.arange(batch * 50, dtype=np.int32).reshape(batch, 50)
    dist = np.stack([sl["base"] for sl in lists])

    def ref_loop():
        for sl in lists:
            kq, dq = sets[sl["query"]][1:]
            for c in sl["cands"]:
                agree.cv_inliers(kq, dq, c[0], c[1])

    out = dict(opencv_loop_ms_per_query=best_of(ref_loop, repeats) / batch * 1e3)
    for h in (100, 1000):
        cfg = KeypointRerankConfig(num_hypotheses=h)
        run = lambda: rerank_keypoints(jax.random.key(0), idx, dist, query, refs, config=cfg)
        t = time.perf_counter()
        jax.block_until_ready(run())
        out[f"ours_{h}_compile_s"] = time.perf_counter() - t
        out[f"ours_{h}_ms_per_query"] = best_of(run, repeats) / batch * 1e3
        out[f"speedup_{h}"] = out["opencv_loop_ms_per_query"] / out[f"ours_{h}_ms_per_query"]
    out.update(gemm_floor(query, refs, idx, repeats))
    return out


def gemm_floor(query, refs, idx, repeats):
    """The floor of the keypoint re-rank on this CPU: its descriptor matmuls alone.

    Brute-force matching needs every (query, candidate) descriptor product, 50 x 160 x 160
    x 256 multiply-adds per query, in OpenCV's BFMatcher as here. Timed as the re-rank
    runs them (one small GEMM per pair, candidates already gathered), next to the rate of
    one large sgemm, which is about the most this CPU gives float32 matmuls.
    """
    hp = jax.lax.Precision.HIGHEST
    dr = jax.block_until_ready(refs.descriptors[jnp.asarray(idx)])  # (q, k, nr, d)
    pairs = jax.jit(lambda dq, dr: jnp.einsum("qnd,qkmd->qknm", dq, dr, precision=hp))
    jax.block_until_ready(pairs(query.descriptors, dr))
    q, k, nr, d = dr.shape
    flops = 2.0 * q * k * query.descriptors.shape[1] * nr * d
    t = best_of(lambda: pairs(query.descriptors, dr), repeats)
    n = 2048
    a = jnp.asarray(np.random.default_rng(0).normal(size=(n, n)).astype(np.float32))
    mm = jax.jit(lambda a: jnp.matmul(a, a, precision=hp))
    jax.block_until_ready(mm(a))
    rate = 2.0 * n ** 3 / best_of(lambda: mm(a), repeats)
    return dict(pair_gemms_ms_per_query=t / q * 1e3, pair_gemms_gflops=flops / t / 1e9, sgemm_2048_gflops=rate / 1e9,
                sgemm_rate_floor_ms_per_query=flops / q / rate * 1e3)


def depth_bench(batch, repeats):
    from skimage.metrics import structural_similarity

    rng = np.random.default_rng(0)
    yy, xx = np.mgrid[:240, :346] / 40.0
    n_ref = batch * 50
    phase = rng.uniform(0, 6, n_ref + batch)[:, None, None]
    maps = (5 + 3 * np.sin(xx[None] + phase) * np.cos(yy[None])).astype(np.float32)
    maps += rng.normal(0, 0.3, maps.shape).astype(np.float32)
    maps[rng.random(maps.shape) < 0.05] = 0
    dq, dr = maps[:batch], maps[batch:]
    idx = np.arange(n_ref, dtype=np.int32).reshape(batch, 50)
    dist = rng.uniform(0.5, 1.0, (batch, 50)).astype(np.float32)

    def err(r, q):
        r = cv2.resize(r, (28, 28), interpolation=cv2.INTER_AREA)
        q = cv2.resize(q, (28, 28), interpolation=cv2.INTER_AREA)
        m = (r > 0) & (q > 0)
        if m.sum() < 100:
            return 1.0

        def norm(d):
            v1, v99 = np.percentile(d[m], [1, 99])
            return np.clip((d - v1) / (v99 - v1), 0, 1)

        _, s = structural_similarity(norm(r), norm(q), full=True, data_range=1.0, win_size=7)
        return 1.0 - s[m].mean()

    def ref_loop():
        for a in range(batch):
            for b in range(50):
                err(dr[idx[a, b]], dq[a])

    out = dict(skimage_loop_ms_per_query=best_of(ref_loop, repeats) / batch * 1e3)
    cfg = DepthRerankConfig()
    # Device arrays, as the depth network hands them over (no host transfer in the timing).
    dqj, drj = jnp.asarray(dq), jnp.asarray(dr)

    def full_maps():
        return rerank_depth(idx, dist, dqj, drj, config=cfg)

    jax.block_until_ready(full_maps())
    out["ours_full_maps_ms_per_query"] = best_of(full_maps, repeats) / batch * 1e3
    out["speedup_full_maps"] = out["skimage_loop_ms_per_query"] / out["ours_full_maps_ms_per_query"]
    # The intended use: reference thumbnails computed once for the database.
    tr = jax.block_until_ready(depth_thumbnails(drj, config=cfg))

    def db_thumbs():
        return rerank_depth(idx, dist, dqj, tr, config=cfg)

    jax.block_until_ready(db_thumbs())
    out["ours_db_thumbnails_ms_per_query"] = best_of(db_thumbs, repeats) / batch * 1e3
    out["speedup_db_thumbnails"] = out["skimage_loop_ms_per_query"] / out["ours_db_thumbnails_ms_per_query"]
    return out


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--batch", type=int, default=16)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--out", default=str(HERE.parent / "results"))
    args = ap.parse_args()
    cv2.setRNGSeed(0)
    res = dict(device=str(jax.devices()[0]), cpu_count=os.cpu_count(), opencv_threads=cv2.getNumThreads(),
               batch=args.batch, keypoints=keypoint_bench(args.batch, args.repeats),
               depth=depth_bench(args.batch, args.repeats))
    os.makedirs(args.out, exist_ok=True)
    path = os.path.join(args.out, "rerank_speed.json")
    with open(path, "w") as f:
        json.dump(res, f, indent=1)
    print(json.dumps(res, indent=1))


if __name__ == "__main__":
    main()
