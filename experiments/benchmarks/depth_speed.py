"""Windows per second of Depth AnyEvent (DAv2, ViT-S) in JAX vs transformers' DepthAnything in PyTorch.

Network only (the 266x378 network input of a 240x346 Tencode window), random weights,
float32, CPU. Both run in the same process with the same thread budget: torch
``set_num_threads(T)``; XLA's CPU thread pool follows the process's CPU affinity, which is
narrowed to T cores before jax starts (T = all cores by default). The two sides alternate
call by call (the order flipping every round), so load from other processes on a shared
machine hits both alike; each figure is the best of ``--reps`` calls.
transformers' DepthAnythingForDepthEstimation is configured as the V2 ViT-S model (taps
3/6/9/12 of its 1-based stage list = blocks 2/5/8/11).

``--batched-graph`` also times, for batches > 1, the whole batch as one graph (the model's
per-window body called on the batch: what ``DepthAnyEvent`` ran before it looped over windows).

Usage: python experiments/benchmarks/depth_speed.py [--threads T] [--reps 5] [--batches 1,8] [--no-torch]
       [--batched-graph] [--out FILE.json]

``--out`` appends this run (its results, the ratios to transformers, the load average, the
commit) to a JSON list, so that several runs on one machine can be recorded side by side.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time


def main(argv=None):
    ap = argparse.ArgumentParser()
    ap.add_argument("--threads", type=int, default=len(os.sched_getaffinity(0)))
    ap.add_argument("--reps", type=int, default=5)
    ap.add_argument("--batches", default="1,8")
    ap.add_argument("--no-torch", action="store_true")
    ap.add_argument("--batched-graph", action="store_true")
    ap.add_argument("--out", default=None)
    args = ap.parse_args(argv)
    if args.threads < len(os.sched_getaffinity(0)):
        os.sched_setaffinity(0, sorted(os.sched_getaffinity(0))[: args.threads])

    import jax
    import numpy as np
    from flax import nnx

    from eventgem_jax.models.depthanyevent import DepthAnyEvent, DepthAnyEventConfig

    h, w = 266, 378
    batches = [int(v) for v in args.batches.split(",")]
    model = DepthAnyEvent(DepthAnyEventConfig.named("vits"), rngs=nnx.Rngs(0))
    graphdef, state = nnx.split(model)

    @jax.jit
    def fwd(state, x):
        return nnx.merge(graphdef, state)(x)[0]

    @jax.jit
    def fwd_batched(state, x):
        return nnx.merge(graphdef, state)._window(x, None, None)[0]

    inputs = {b: np.random.default_rng(0).standard_normal((b, h, w, 3)).astype(np.float32) for b in batches}
    sides = {}
    for b in batches:
        x = jax.device_put(inputs[b])
        sides["eventgem-jax", b] = lambda x=x: fwd(state, x).block_until_ready()
        if args.batched_graph and b > 1:
            sides["eventgem-jax-batched-graph", b] = lambda x=x: fwd_batched(state, x).block_until_ready()

    if not args.no_torch:
        import torch

        sys.path.insert(0, os.path.join(os.path.dirname(__file__), "..", ".."))
        from weights_convert.torch_setup import stub_torchvision_ops

        stub_torchvision_ops()  # before transformers imports torchvision (the project's one way)
        from transformers import DepthAnythingConfig, DepthAnythingForDepthEstimation, Dinov2Config

        torch.set_num_threads(args.threads)
        cfg = DepthAnythingConfig(
            backbone_config=Dinov2Config(hidden_size=384, num_attention_heads=6, intermediate_size=1536,
                                         image_size=518, out_indices=[3, 6, 9, 12], reshape_hidden_states=False,
                                         apply_layernorm=True),
            reassemble_hidden_size=384, neck_hidden_sizes=[48, 96, 192, 384], fusion_hidden_size=64,
            head_hidden_size=32, depth_estimation_type="relative")
        ref = DepthAnythingForDepthEstimation(cfg).eval()

        def torch_call(x):
            with torch.inference_mode():
                ref(pixel_values=x)

        for b in batches:
            x = torch.from_numpy(inputs[b].transpose(0, 3, 1, 2).copy())
            sides["transformers-torch", b] = lambda x=x: torch_call(x)

    first = {}
    for key, f in sides.items():  # compilation / warm-up
        t = time.perf_counter()
        f()
        first[key] = time.perf_counter() - t
    best = {key: float("inf") for key in sides}
    order = list(sides)
    for r in range(args.reps):
        for key in order if r % 2 == 0 else order[::-1]:
            t = time.perf_counter()
            sides[key]()
            best[key] = min(best[key], time.perf_counter() - t)
    results = []
    for (impl, b), t in best.items():
        results.append({"impl": impl, "batch": b, "windows_per_s": b / t, "first_call_s": first[impl, b],
                        "threads": args.threads})
        print(json.dumps(results[-1]), flush=True)
    if args.out:
        _append_run(args.out, results)
    return results


def _append_run(path, results):
    import subprocess

    rate = {(r["impl"], r["batch"]): r["windows_per_s"] for r in results}
    ratios = {f"batch {b}": rate["eventgem-jax", b] / rate["transformers-torch", b]
              for (impl, b) in rate if impl == "eventgem-jax" and ("transformers-torch", b) in rate}
    commit = subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True,
                            cwd=os.path.dirname(os.path.abspath(__file__))).stdout.strip()
    run = {"time_utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()), "commit": commit,
           "load_average_1min": os.getloadavg()[0], "results": results, "ratio_to_transformers": ratios}
    runs = []
    if os.path.exists(path):
        with open(path) as f:
            runs = json.load(f)
    runs.append(run)
    with open(path, "w") as f:
        json.dump(runs, f, indent=1)
    print(json.dumps({"ratio_to_transformers": ratios}), flush=True)


if __name__ == "__main__":
    main()
