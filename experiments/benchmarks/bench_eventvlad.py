"""EventVLAD speed as ratios to the authors' PyTorch code, measured in the same process.

    python experiments/benchmarks/bench_eventvlad.py --authors-repo DIR [--batches 1,16] [--repeats 3]
        [--threads 2] [--out experiments/results/bench_eventvlad.json]

``--authors-repo``: a checkout of alexjunholee/EventVLAD @ b02f7c5 (its ``networks/`` is
imported as is, never copied; ``sklearn``, which ``netvlad.py`` imports for training-time
k-means only, is replaced by an empty stand-in when absent). Both sides hold the same random
weights: the authors' modules' own initialisation, converted with this package's converter.

Measured, steady state (compilation excluded), each torch run and each JAX run alternating
so machine load hits both alike; reported as best and median over the repeats:

* denoiser windows/s at each batch: the authors' ``EventDenoiser(x)`` on (B, 3, 256, 256), as
  Event-LAB's script calls it (it keeps channel 0), vs :meth:`EventDenoiser.reconstruct`
  under jit (which computes only what channel 0 needs);
* VGG16 + NetVLAD windows/s: ``EmbedNet(Imagenet_vgg(), NetVLAD(64, 1000))`` on
  (B, 3, 224, 224) vs the jitted :class:`EventVLADNet`;
* per-query Hz of ``eventvlad`` as the paper measures it: one new window at a time, from
  its polarity frame to its descriptor (the two previous images held), i.e. Event-LAB's
  per-frame numpy preprocessing + denoiser + PNG + cv2 resize + VGG16 + NetVLAD for the
  reference, :meth:`EventVLAD.stream` with one frame per batch for the port.

torch uses ``set_num_threads(--threads)``; XLA's CPU pool follows the process's CPU affinity.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import sys
import time
import types

import numpy as np


def authors_modules(repo):
    try:
        import sklearn.neighbors  # noqa: F401
    except ImportError:
        sk, nb = types.ModuleType("sklearn"), types.ModuleType("sklearn.neighbors")
        nb.NearestNeighbors = object
        sys.modules.update({"sklearn": sk, "sklearn.neighbors": nb})
    sys.path.insert(0, os.path.abspath(repo))
    from networks.EventDenoiser import EventDenoiser
    from networks.EventVLAD import Imagenet_vgg
    from networks.netvlad import EmbedNet, NetVLAD

    return EventDenoiser, Imagenet_vgg, EmbedNet, NetVLAD


def numpy_sd(module):
    return {k: v.detach().cpu().numpy() for k, v in module.state_dict().items()}


def timed(fn):
    t = time.perf_counter()
    fn()
    return time.perf_counter() - t


def alternate(fns: dict, repeats: int, warm=("jax",)) -> dict:
    """Seconds per call for each of ``fns``, run in turn ``repeats`` times, after one warm-up
    call of those named in ``warm`` (JAX compiles on its first call; torch does not)."""
    for k in warm:
        fns[k]()
    out = {k: [] for k in fns}
    for _ in range(repeats):
        for k, f in fns.items():
            out[k].append(timed(f))
    return out


def summary(times: dict, items: int) -> dict:
    return {k: {"best_s": min(v), "median_s": statistics.median(v), "per_s_best": items / min(v),
                "per_s_median": items / statistics.median(v), "runs_s": v} for k, v in times.items()}


def event_lab_query(frame, den_t, net_t, prev):
    """Event-LAB's per-frame path for one new window (numpy / cv2 / torch as its code does)."""
    import cv2
    import torch

    g = frame[..., 0] + frame[..., 1]
    maxv = float(g.max())
    if maxv <= 1.0 + 1e-6 and g.min() >= -1e-6:
        img = np.clip(g, 0.0, 1.0)
    else:
        v = float(np.percentile(g, 99.0))
        img = np.clip(g / (v if np.isfinite(v) and v > 0 else max(maxv, 1.0)), 0.0, 1.0)
    img = cv2.resize(img[:256, :320], (256, 256), interpolation=cv2.INTER_AREA)
    x = torch.from_numpy(np.stack([prev[0], prev[1], img])[None]).float()
    with torch.no_grad():
        y = den_t(x)
    den = (np.clip(y[0, 0].numpy(), 0.0, 1.0) * 255.0 + 0.5).astype(np.uint8)
    rgb = cv2.resize(cv2.cvtColor(den, cv2.COLOR_GRAY2RGB), (224, 224), interpolation=cv2.INTER_AREA)
    v = (rgb.astype(np.float32) - np.array([122.7449417, 114.9440994, 101.6417770], np.float32)).transpose(2, 0, 1)
    with torch.no_grad():
        return net_t(torch.from_numpy(v)[None]).numpy()


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--authors-repo", required=True)
    ap.add_argument("--batches", default="1,16")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--query-repeats", type=int, default=5)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--no-query", action="store_true", help="skip the per-query rate")
    ap.add_argument("--out")
    args = ap.parse_args()

    import jax
    import jax.numpy as jnp
    import torch
    from flax import nnx

    from eventgem_jax.models import eventvlad as V
    from eventgem_jax.models import eventvlad_denoiser as Dn
    from eventgem_jax.stages.eventvlad import EventVLAD
    from weights_convert.eventvlad import convert_denoiser_state_dict, convert_vlad_state_dict

    torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    EventDenoiser, Imagenet_vgg, EmbedNet, NetVLAD = authors_modules(args.authors_repo)
    den_t = EventDenoiser(3, slope=0.2, dep_U=5, dep_S=5).eval()
    net_t = EmbedNet(Imagenet_vgg(), NetVLAD(64, 1000, normalize_input=True)).eval()
    sd = {("encoder." + k[len("base_model."):] if k.startswith("base_model.") else "pool." + k[len("net_vlad."):]): v
          for k, v in numpy_sd(net_t).items()}
    den_j = Dn.SPEC.from_params(convert_denoiser_state_dict(numpy_sd(den_t))[0])
    vp, vcfg = convert_vlad_state_dict(sd)
    net_j = V.SPEC.from_params(vp, vcfg)
    ev = EventVLAD(den_j, net_j, batch_size=1)

    dg, ds = nnx.split(den_j)
    ng, ns = nnx.split(net_j)
    from eventgem_jax.stages.eventvlad import _per_window

    den_fn = jax.jit(lambda s, x: _per_window(nnx.merge(dg, s).reconstruct, x))
    net_fn = jax.jit(lambda s, x: _per_window(nnx.merge(ng, s), x))
    rng = np.random.default_rng(0)
    results = {"command": " ".join(sys.argv), "machine": platform.processor() or platform.machine(),
               "cpus": os.cpu_count(), "torch_threads": args.threads, "jax": jax.__version__,
               "torch": torch.__version__, "backend": jax.default_backend(), "stages": {}}
    for b in [int(s) for s in args.batches.split(",") if s]:  # --batches "": the per-query rate only
        x = rng.uniform(0, 1, (b, 3, 256, 256)).astype(np.float32)
        xt, xj = torch.from_numpy(x), jnp.asarray(x.transpose(0, 2, 3, 1))
        v = (rng.uniform(0, 255, (b, 3, 224, 224)) - 115).astype(np.float32)
        vt, vj = torch.from_numpy(v), jnp.asarray(v.transpose(0, 2, 3, 1))

        def den_torch():
            with torch.no_grad():
                den_t(xt)

        def net_torch():
            with torch.no_grad():
                net_t(vt)

        warm = ("jax", "torch") if b == 1 else ("jax",)
        stages = {
            "denoiser": alternate({"torch": den_torch, "jax": lambda: den_fn(ds, xj).block_until_ready()},
                                  args.repeats, warm),
            "vgg16_netvlad": alternate({"torch": net_torch, "jax": lambda: net_fn(ns, vj).block_until_ready()},
                                       args.repeats, warm),
        }
        for name, t in stages.items():
            s = summary(t, b)
            s["ratio_best"] = s["torch"]["best_s"] / s["jax"]["best_s"]
            s["ratio_median"] = s["torch"]["median_s"] / s["jax"]["median_s"]
            results["stages"][f"{name}_b{b}"] = s
            print(f"{name:14s} batch {b:2d}: torch {s['torch']['per_s_best']:.3f} win/s, jax "
                  f"{s['jax']['per_s_best']:.3f} win/s, ratio {s['ratio_best']:.2f}x best "
                  f"({s['ratio_median']:.2f}x median)", flush=True)

    if args.no_query:
        if args.out:
            with open(args.out, "w", encoding="utf-8") as f:
                json.dump(results, f, indent=2)
        return
    # Per-query Hz: one new window at a time, the two previous images held.
    frames = rng.poisson(0.5, (3 + args.query_repeats, 260, 346, 2)).astype(np.float32)
    prev = [np.clip(frames[i].sum(-1) / 5.0, 0, 1)[:256, :256] for i in range(2)]
    stream_iter = ev.stream([frames[i:i + 1] for i in range(len(frames))])
    next(stream_iter), next(stream_iter)  # the first two windows complete no triplet
    jq, tq = [], []
    for i in range(2, len(frames)):
        jq.append(timed(lambda: next(stream_iter)))
        tq.append(timed(lambda: event_lab_query(frames[i], den_t, net_t, prev)))
    jq, tq = jq[1:], tq[1:]  # the first call compiles
    results["per_query"] = {"jax_hz_best": 1 / min(jq), "jax_hz_median": 1 / statistics.median(jq),
                            "torch_hz_best": 1 / min(tq), "torch_hz_median": 1 / statistics.median(tq),
                            "ratio_best": min(tq) / min(jq), "ratio_median": statistics.median(tq) / statistics.median(jq),
                            "jax_runs_s": jq, "torch_runs_s": tq, "paper_gpu_hz": 20.21}
    q = results["per_query"]
    print(f"per query: jax {q['jax_hz_best']:.3f} Hz, torch {q['torch_hz_best']:.3f} Hz, ratio {q['ratio_best']:.2f}x "
          f"(paper, its GPU: 20.21 Hz)")
    if args.out:
        with open(args.out, "w", encoding="utf-8") as f:
            json.dump(results, f, indent=2)


if __name__ == "__main__":
    main()
