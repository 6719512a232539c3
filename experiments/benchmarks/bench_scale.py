"""The whole ``eventgem`` method at Brisbane-Event-VPR size on this machine: time, peak memory, the dominant stage.

    PYTHONPATH=. python experiments/benchmarks/bench_scale.py [--refs 13000] [--queries 15000]
        [--sample-windows 128] [--rerank-queries N] [--events 20000] [--out FILE.json]

Two phases, each in its own subprocess so that each peak RSS (``ru_maxrss``) is its own:

* ``extract``: the feature stages exactly as ``eventgem evaluate --method eventgem`` runs them
  (:func:`eventgem_jax.pipeline.runners.global_descriptors` at batch 64, :func:`keypoint_sets` at batch
  16, full-size random-init ECDPT ViT-S/16 and SuperEvent) on ``--sample-windows`` synthetic
  346x260 windows of ``--events`` uniform events each. The first pass compiles; the second is
  timed. Their cost per window is constant (fixed shapes), so the traverse-size figure is the
  per-window cost x (refs + queries) windows.
* ``rank``: the ranking at full size on synthetic features of the real shapes and dtypes:
  (refs, 384) and (queries, 384) unit descriptors (queries = a reference + noise, so the shortlist
  is not trivial), keypoint sets of 160 keypoints x 256-d for EVERY window of both traverses
  (allocated in full: they dominate the memory), the (refs x queries) similarity, the top-50
  shortlist, and :func:`eventgem_jax.pipeline.runners.eventgem_rank` (ratio test + 1000-hypothesis
  RANSAC) on the first ``--rerank-queries`` queries (default all). With fewer, the re-rank time
  is scaled by queries / rerank-queries (its cost per query is constant: fixed shapes).

Speed only, never accuracy (random weights, synthetic features). On a shared machine the
figures move by up to 2x; the stage shares are the robust result.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import subprocess
import sys
import tempfile
import time

import numpy as np


def _peak_rss_gib() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2**20  # Linux: KiB


def phase_extract(args) -> dict:
    from eventgem_jax.events.readers import open_events
    from eventgem_jax.events.synthetic import write_uniform_events
    from eventgem_jax.models.registry import write_random_weights
    from eventgem_jax.pipeline.runners import Timed, global_descriptors, keypoint_sets

    tmp = tempfile.mkdtemp(prefix="bench-scale-")
    dirs = write_random_weights(f"{tmp}/w", models=("ecdpt", "superevent"))
    nw = args.sample_windows
    write_uniform_events(f"{tmp}/a.npz", nw * args.events + args.events // 2, duration_us=(nw + 1) * 50_000, seed=0)
    src = lambda: open_events(f"{tmp}/a.npz")  # noqa: E731
    kw = {"window_us": 50_000, "offset_us": None, "max_windows": nw, "hot_pixels": None}
    out = {}
    for rep in range(2):  # the first pass compiles every shape
        tg, tk = Timed(), Timed()
        desc, _ = global_descriptors(src, dirs["ecdpt"], window_kw=kw, timer=tg, batch_size=64)
        kps, _ = keypoint_sets(src, dirs["superevent"], height=260, width=346, window_kw=kw, timer=tk)
    n_done = len(desc)
    assert n_done == len(kps.valid) == nw, (n_done, len(kps.valid), nw)
    out["windows"] = n_done
    out["per_window_s"] = {
        "representations (histogram + ECDPT input)": tg.seconds["representations"] / n_done,
        "global (ECDPT + GeM)": tg.seconds["global"] / n_done,
        "representations (MCTS)": tk.seconds["representations"] / n_done,
        "keypoints (SuperEvent)": tk.seconds["keypoints"] / n_done,
    }
    out["peak_rss_gib"] = _peak_rss_gib()
    return out


def phase_rank(args) -> dict:
    import jax

    from eventgem_jax.pipeline.runners import RankConfig, Timed, eventgem_rank
    from eventgem_jax.rerank import fusion as RR
    from eventgem_jax.rerank.pairs import KeypointSet

    R, Q, K, D = args.refs, args.queries, 160, 256
    rng = np.random.default_rng(1)
    t0 = time.perf_counter()
    ref = rng.standard_normal((R, 384), dtype=np.float32)
    ref /= np.linalg.norm(ref, axis=1, keepdims=True)
    qry = ref[rng.integers(0, R, Q)] + 0.5 * rng.standard_normal((Q, 384), dtype=np.float32) / np.sqrt(384)
    qry /= np.linalg.norm(qry, axis=1, keepdims=True)

    def kset(n):
        kp = rng.uniform(0, [240, 320], (n, K, 2)).astype(np.float32)
        de = rng.standard_normal((n, K, D), dtype=np.float32)
        de /= np.linalg.norm(de, axis=2, keepdims=True)
        return KeypointSet(keypoints=kp, descriptors=de, valid=np.ones((n, K), bool))

    kr, kq = kset(R), kset(Q)
    t_synth = time.perf_counter() - t0
    feature_gib = sum(a.nbytes for a in (ref, qry, *kr, *kq)) / 2**30
    t0 = time.perf_counter()
    sim = (ref @ qry.T).astype(np.float32)
    t_sim = time.perf_counter() - t0
    t0 = time.perf_counter()
    idx, _ = RR.shortlist(1.0 - sim.T, 50)
    jax.block_until_ready(idx)
    t_short = time.perf_counter() - t0
    nq = Q if args.rerank_queries is None else min(args.rerank_queries, Q)
    timer = Timed()
    cfg = RankConfig()
    # Compile outside the timing: one query batch.
    eventgem_rank(sim[:, :cfg.query_batch], kr, KeypointSet(*(a[:cfg.query_batch] for a in kq)), config=cfg)
    t0 = time.perf_counter()
    out = eventgem_rank(sim[:, :nq], kr, KeypointSet(*(a[:nq] for a in kq)), config=cfg, timer=timer)
    t_rank_call = time.perf_counter() - t0
    assert out["keypoints"].shape == (R, nq)
    t_rerank = timer.seconds["rerank"]
    return {
        "refs": R, "queries": Q, "rerank_queries": nq, "feature_gib": feature_gib, "synthesis_s": t_synth,
        "similarity_s": t_sim, "shortlist_s": t_short, "rerank_s_measured": t_rerank,
        "rerank_s_per_query": t_rerank / nq, "rerank_s_full": t_rerank / nq * Q,
        "eventgem_rank_call_s": t_rank_call, "similarity_gib": sim.nbytes / 2**30,
        "peak_rss_gib": _peak_rss_gib(),
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--refs", type=int, default=13_000)
    ap.add_argument("--queries", type=int, default=15_000)
    ap.add_argument("--sample-windows", type=int, default=128,
                    help="windows timed in the extract phase (a multiple of 64, the global batch)")
    ap.add_argument("--events", type=int, default=20_000, help="events per synthetic window")
    ap.add_argument("--rerank-queries", type=int, default=None,
                    help="re-rank only the first N queries and scale (default: all)")
    ap.add_argument("--phase", choices=("extract", "rank"), default=None, help=argparse.SUPPRESS)
    ap.add_argument("--out", default=None, help="also write the JSON here")
    args = ap.parse_args()
    if args.phase:
        res = phase_extract(args) if args.phase == "extract" else phase_rank(args)
        print(json.dumps(res))
        return
    res = {"argv": sys.argv[1:], "cpu_count": os.cpu_count()}
    for phase in ("extract", "rank"):
        t0 = time.perf_counter()
        p = subprocess.run([sys.executable, __file__, "--phase", phase, *sys.argv[1:]], capture_output=True,
                           text=True, check=False)
        if p.returncode:
            sys.exit(f"phase {phase} failed:\n{p.stderr[-4000:]}")
        res[phase] = json.loads(p.stdout.strip().splitlines()[-1])
        res[phase]["wall_s"] = time.perf_counter() - t0
    n_win = args.refs + args.queries
    stages = {k: v * n_win for k, v in res["extract"]["per_window_s"].items()}
    r = res["rank"]
    stages["similarity (refs x queries)"] = r["similarity_s"]
    stages["shortlist (top 50)"] = r["shortlist_s"]
    stages["keypoint re-rank (ratio test + RANSAC)"] = r["rerank_s_full"]
    total = sum(stages.values())
    res["traverse_seconds"] = {k: round(v, 1) for k, v in stages.items()}
    res["total_hours"] = total / 3600
    res["shares"] = {k: round(v / total, 3) for k, v in stages.items()}
    res["dominant_stage"] = max(stages, key=stages.get)
    res["peak_rss_gib"] = max(res["extract"]["peak_rss_gib"], r["peak_rss_gib"])
    text = json.dumps(res, indent=2)
    print(text)
    if args.out:
        tmp = args.out + ".tmp"
        with open(tmp, "w") as f:
            f.write(text + "\n")
        os.replace(tmp, args.out)


if __name__ == "__main__":
    main()
