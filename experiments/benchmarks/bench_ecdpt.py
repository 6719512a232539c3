"""ECDPT ViT-S/16 + GeM throughput, JAX vs PyTorch (timm), and top-50 retrieval cost.

    PYTHONPATH=. python experiments/benchmarks/bench_ecdpt.py [--threads 2] [--seconds 8]

* Same random weights in both frameworks (a timm ``VisionTransformer`` configured as
  ECDPT, converted with the project's converter); eval mode, ``torch.inference_mode``.
* Threads: torch ``set_num_threads(T)``; XLA's CPU thread pool follows the process's CPU
  affinity, which is narrowed to T cores before jax starts. T = all cores by default.
* GFLOP/s counts matmul + conv multiply-adds (2 FLOPs each) of the full forward, set
  against a 2048^3 float32 matmul measured in the same run with the same threads.
* Retrieval: top-50 of 15,000 queries against 13,000 references (the size of a
  Brisbane-Event-VPR traverse pair), 384-d, in a fresh subprocess so that its peak RSS
  is its own.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import subprocess
import sys
import time


def _timeit_pair(fa, fb, seconds: float, min_iters: int = 3) -> tuple[float, float]:
    """Median seconds per call of ``fa`` and ``fb``, run alternately so that load from
    other processes on a shared machine hits both alike."""
    fa(), fb()  # warm-up (compilation)
    ta, tb, start = [], [], time.perf_counter()
    while len(ta) < min_iters or time.perf_counter() - start < 2 * seconds:
        for f, ts in ((fa, ta), (fb, tb)):
            t = time.perf_counter()
            f()
            ts.append(time.perf_counter() - t)
    return sorted(ta)[len(ta) // 2], sorted(tb)[len(tb) // 2]


def model_bench(args) -> dict:
    from weights_convert.torch_setup import stub_torchvision_ops

    stub_torchvision_ops()  # before timm imports torchvision
    import jax
    import jax.numpy as jnp
    import numpy as np
    import timm.models.vision_transformer as vt
    import torch

    from eventgem_jax.models.ecdpt import SPEC, flops_per_window
    from eventgem_jax.stages.retrieval import DescriptorExtractor
    from weights_convert.ecdpt import convert_state_dict

    torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    tm = vt.VisionTransformer(img_size=224, patch_size=16, in_chans=2, embed_dim=384, depth=12, num_heads=12,
                              qkv_bias=True, class_token=False, reg_tokens=2, no_embed_class=True, global_pool="",
                              num_classes=0).eval()
    sd = {k.replace("reg_token", "tokens"): v.detach().numpy() for k, v in tm.state_dict().items()}
    params, cfg = convert_state_dict(sd)
    model = SPEC.from_params(params, cfg)
    flops = flops_per_window(cfg)

    def torch_desc(x):
        with torch.inference_mode():
            f = tm.forward_features(x)[:, 2:]
            g = f.clamp(min=1e-6).pow(5.0).mean(1).pow(0.2)
            return torch.nn.functional.normalize(g, dim=1)

    out = {"threads": args.threads, "jax": jax.__version__, "torch": torch.__version__,
           "gflop_per_window": flops / 1e9, "batches": {}}
    n = 2048
    a = np.random.default_rng(0).standard_normal((n, n)).astype(np.float32)
    ta = torch.from_numpy(a)
    ja = jnp.asarray(a)
    mm = jax.jit(lambda x: x @ x)
    t_mt, t_mj = _timeit_pair(lambda: ta @ ta, lambda: mm(ja).block_until_ready(), args.seconds / 2)
    out["sgemm_gflops_torch"], out["sgemm_gflops_jax"] = 2 * n ** 3 / t_mt / 1e9, 2 * n ** 3 / t_mj / 1e9
    sgemm = max(out["sgemm_gflops_torch"], out["sgemm_gflops_jax"])
    for bs in args.batches:
        x = np.random.default_rng(bs).uniform(-1, 1, (bs, 224, 224, 2)).astype(np.float32)
        xt = torch.from_numpy(x.transpose(0, 3, 1, 2).copy())
        ex = DescriptorExtractor(model, batch_size=bs)
        xj = jnp.asarray(x)
        fwd = ex._fn  # the compiled call describe uses, without host transfers
        t_torch, t_jax = _timeit_pair(lambda xt=xt: torch_desc(xt),
                                      lambda f=fwd, s=ex._state, x=xj: f(s, x).block_until_ready(), args.seconds)
        diff = float(np.abs(np.asarray(fwd(ex._state, xj)) - torch_desc(xt).numpy()).max())
        r = {"torch_windows_s": bs / t_torch, "jax_windows_s": bs / t_jax, "speedup": t_torch / t_jax,
             "jax_gflops": flops * bs / t_jax / 1e9, "torch_gflops": flops * bs / t_torch / 1e9,
             "max_abs_diff_descriptor": diff, "jax_micro_batch": ex.micro_batch}
        r["jax_fraction_of_sgemm"] = r["jax_gflops"] / sgemm
        r["torch_fraction_of_sgemm"] = r["torch_gflops"] / sgemm
        out["batches"][str(bs)] = r
        print(f"batch {bs}: torch {r['torch_windows_s']:.2f} win/s, jax {r['jax_windows_s']:.2f} win/s "
              f"({r['speedup']:.2f}x), jax {r['jax_gflops']:.0f} GFLOP/s = {100 * r['jax_fraction_of_sgemm']:.0f} % "
              f"of sgemm, |diff| {diff:.1e}", file=sys.stderr, flush=True)
    return out


def _peak_rss_mib() -> float:
    """This process's peak resident set (VmHWM). Unlike ``ru_maxrss``, which survives
    ``execve`` and so reports the parent's peak in a fresh subprocess, it starts afresh."""
    try:
        with open("/proc/self/status") as f:
            for line in f:
                if line.startswith("VmHWM:"):
                    return int(line.split()[1]) / 1024
    except OSError:
        pass
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


def retrieval_bench(args) -> dict:
    import numpy as np

    from eventgem_jax.stages.retrieval import top_k

    rss0 = _peak_rss_mib()
    rng = np.random.default_rng(0)
    refs = rng.standard_normal((args.n_ref, 384)).astype(np.float32)
    qs = rng.standard_normal((args.n_query, 384)).astype(np.float32)
    refs /= np.linalg.norm(refs, axis=1, keepdims=True)
    qs /= np.linalg.norm(qs, axis=1, keepdims=True)
    top_k(refs[:4096], qs[:1024], 50)  # compile the block shapes once
    rss_data = _peak_rss_mib()
    t = time.perf_counter()
    top_k(refs, qs, 50)  # cold for the last-chunk shapes, as a user's first call
    first = time.perf_counter() - t
    t = time.perf_counter()
    top_k(refs, qs, 50)
    second = time.perf_counter() - t
    peak = _peak_rss_mib()
    return {"n_query": args.n_query, "n_ref": args.n_ref, "k": 50, "seconds_first_call": first,
            "seconds_warm": second, "peak_rss_mib": peak, "peak_rss_before_retrieval_mib": rss_data,
            "peak_rss_at_start_mib": rss0, "full_matrix_mib_avoided": args.n_query * args.n_ref * 4 / 2 ** 20,
            "block_mib": 1024 * 4096 * 4 / 2 ** 20}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--threads", type=int, default=os.cpu_count())
    p.add_argument("--seconds", type=float, default=8.0, help="timing budget per measurement")
    p.add_argument("--batches", type=int, nargs="+", default=[1, 32])
    p.add_argument("--part", choices=("all", "model", "retrieval"), default="all")
    p.add_argument("--n-query", type=int, default=15_000)
    p.add_argument("--n-ref", type=int, default=13_000)
    p.add_argument("--json", default=None, help="also write the figures here")
    args = p.parse_args()
    # Pin the process to T cores before jax starts: XLA sizes its CPU thread pool from the
    # schedulable CPUs, so both frameworks then run T threads.
    if hasattr(os, "sched_setaffinity") and args.threads < len(os.sched_getaffinity(0)):
        os.sched_setaffinity(0, sorted(os.sched_getaffinity(0))[: args.threads])
    res = {}
    if args.part in ("all", "model"):
        res["model"] = model_bench(args)
    if args.part == "retrieval":
        res["retrieval"] = retrieval_bench(args)
    elif args.part == "all":
        cmd = [sys.executable, os.path.abspath(__file__), "--part", "retrieval", "--threads", str(args.threads),
               "--n-query", str(args.n_query), "--n-ref", str(args.n_ref)]
        r = subprocess.run(cmd, capture_output=True, text=True, check=True)
        res["retrieval"] = json.loads(r.stdout)["retrieval"]
        rr = res["retrieval"]
        print(f"top-50, {rr['n_query']} x {rr['n_ref']}: {rr['seconds_warm']:.2f} s warm "
              f"({rr['seconds_first_call']:.2f} s first), peak RSS {rr['peak_rss_mib']:.0f} MiB, "
              f"{rr['peak_rss_before_retrieval_mib']:.0f} MiB before it (inputs + jax + compiled block) "
              f"(full matrix would be {rr['full_matrix_mib_avoided']:.0f} MiB)", file=sys.stderr)
    text = json.dumps(res, indent=2)
    print(text)
    if args.json:
        with open(args.json, "w") as f:
            f.write(text + "\n")


if __name__ == "__main__":
    main()
