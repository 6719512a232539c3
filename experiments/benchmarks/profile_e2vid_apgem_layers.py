"""Where XLA:CPU loses to torch in E2VID and AP-GeM: every convolution and matmul of the two
networks, timed alone in both frameworks at the networks' own shapes.

    PYTHONPATH=. python experiments/benchmarks/profile_e2vid_apgem_layers.py [--batches 1,16] [--repeats 7]
        [--out experiments/results/profile_e2vid_apgem_layers.json]

The shapes come from the JAX models themselves: each network is traced (``jax.make_jaxpr``) on
a 260x346 input (E2VID: its 264x352 padded frame, one recurrent step; AP-GeM: an RGB image) and
every ``conv_general_dilated`` and ``dot_general`` is collected with its operand shapes, strides,
padding, dilation and count. Each distinct op is then run alone, jit-compiled, in JAX (the same
lax primitive) and in torch (``F.conv2d``, also for the 1x1 convolutions the JAX models write as
matmuls, as the torch models run them; ``torch.matmul`` otherwise; the same float32 data, NCHW,
``inference_mode``, ``set_num_threads`` = the cores), the two sides alternating call by call;
best of ``--repeats``. Weighted by the op's count, the per-op times give each framework's time in
its convolutions and matmuls, set against the whole network's measured time
(``bench_e2vid_apgem.py``): the rest is elementwise work (norms, activations, residual adds).
"""

from __future__ import annotations

import argparse
import collections
import json
import os
import platform

import jax
import jax.numpy as jnp
import numpy as np
from bench_e2vid_apgem import timed  # the sibling benchmark's warm-up-then-time helper
from flax import nnx

from weights_convert.torch_setup import stub_torchvision_ops


def collect(fn, *args):
    """{key: (count, eqn params)} of every conv_general_dilated / dot_general in ``fn``'s jaxpr."""
    ops = collections.OrderedDict()

    def walk(jaxpr):
        for e in jaxpr.eqns:
            for sub in jax.core.jaxprs_in_params(e.params) if hasattr(jax.core, "jaxprs_in_params") else ():
                walk(sub)
            for v in e.params.values():
                if hasattr(v, "jaxpr") and hasattr(v.jaxpr, "eqns"):
                    walk(v.jaxpr)
                elif hasattr(v, "eqns"):
                    walk(v)
            name = e.primitive.name
            if name not in ("conv_general_dilated", "dot_general"):
                continue
            shapes = tuple(tuple(int(d) for d in x.aval.shape) for x in e.invars)
            if name == "conv_general_dilated":
                p = e.params
                key = (name, shapes, tuple(p["window_strides"]), tuple(map(tuple, p["padding"])),
                       tuple(p["lhs_dilation"]), tuple(p["rhs_dilation"]), int(p["feature_group_count"]),
                       str(p["dimension_numbers"]))
                extra = dict(strides=p["window_strides"], padding=p["padding"], lhs_dilation=p["lhs_dilation"],
                             rhs_dilation=p["rhs_dilation"], dn=p["dimension_numbers"],
                             groups=p["feature_group_count"])
            else:
                key = (name, shapes, str(e.params["dimension_numbers"]))
                extra = dict(dn=e.params["dimension_numbers"])
            n, _ = ops.get(key, (0, None))
            ops[key] = (n + 1, extra)

    walk(jax.make_jaxpr(fn)(*args).jaxpr)
    return ops


def flops(key):
    name, shapes = key[0], key[1]
    if name == "dot_general":
        a, b = shapes
        return 2 * int(np.prod(a)) * b[-1] if len(b) == 2 else 2 * int(np.prod(a)) * int(np.prod(b)) // a[-1]
    lhs, rhs = shapes
    return None  # filled from the output shape below


def jax_op(key, extra):
    name = key[0]
    if name == "dot_general":
        return jax.jit(lambda a, b: jax.lax.dot_general(a, b, extra["dn"], precision=None))
    return jax.jit(lambda x, w: jax.lax.conv_general_dilated(
        x, w, extra["strides"], extra["padding"], extra["lhs_dilation"], extra["rhs_dilation"],
        extra["dn"], extra["groups"]))


def torch_op(key, extra, a, b):
    """A torch callable and its inputs computing the same op (NCHW / OIHW for convs)."""
    import torch
    import torch.nn.functional as F

    if key[0] == "dot_general" and a.ndim == 4 and b.ndim == 2:  # a 1x1 conv as a matmul: torch runs a conv
        x = torch.from_numpy(np.ascontiguousarray(np.transpose(a, (0, 3, 1, 2))))
        w = torch.from_numpy(np.ascontiguousarray(b.T[:, :, None, None]))
        return (lambda: F.conv2d(x, w)), None
    if key[0] == "dot_general":
        (ca, cb), _ = extra["dn"]
        ta = torch.from_numpy(np.ascontiguousarray(np.moveaxis(a, ca[0], -1)))
        tb = torch.from_numpy(np.ascontiguousarray(np.moveaxis(b, cb[0], 0)))
        return (lambda: torch.matmul(ta, tb)), None
    dn = extra["dn"]
    lhs_spec, rhs_spec, _ = dn.lhs_spec, dn.rhs_spec, dn.out_spec
    x = torch.from_numpy(np.ascontiguousarray(np.transpose(a, lhs_spec)))  # -> N, C, H, W
    w = torch.from_numpy(np.ascontiguousarray(np.transpose(b, rhs_spec)))  # -> O, I, H, W
    if any(d != 1 for d in extra["lhs_dilation"]):  # a transposed conv written as a dilated one
        return None, "lhs-dilated (transposed) conv: no direct torch counterpart at these operands"
    pad = [int(p) for pr in extra["padding"][::-1] for p in pr]  # F.pad order: W then H
    xp = F.pad(x, pad) if any(pad) else x
    return (lambda: F.conv2d(xp, w, stride=tuple(extra["strides"]), dilation=tuple(extra["rhs_dilation"]),
                             groups=extra["groups"])), None


def profile(name, ops, repeats):
    import torch

    rng = np.random.default_rng(0)
    rows = []
    for key, (count, extra) in ops.items():
        a = rng.standard_normal(key[1][0]).astype(np.float32)
        b = (rng.standard_normal(key[1][1]) * 0.05).astype(np.float32)
        f = jax_op(key, extra)
        ja, jb = jnp.asarray(a), jnp.asarray(b)
        out = f(ja, jb)
        run_j = lambda: f(ja, jb).block_until_ready()  # noqa: E731
        tfn, why = torch_op(key, extra, a, b)
        n_out = int(np.prod(out.shape))
        k = int(np.prod(key[1][1])) // (int(out.shape[-1]) if key[0] == "conv_general_dilated" else 1)
        fl = 2 * n_out * (k if key[0] == "conv_general_dilated" else key[1][0][-1])
        tj, tt = [], []
        for r in range(repeats):  # alternate the sides, the order flipping every round
            sides = [("j", run_j), ("t", tfn)] if r % 2 == 0 else [("t", tfn), ("j", run_j)]
            for s, fn in sides:
                if fn is None:
                    continue
                with torch.inference_mode():
                    (tj if s == "j" else tt).append(float(timed(fn, 1).min()))
        row = {"op": key[0], "shapes": [list(s) for s in key[1]], "count": count, "gflop": fl / 1e9,
               "jax_ms": 1e3 * min(tj), "torch_ms": None if not tt else 1e3 * min(tt)}
        if key[0] == "conv_general_dilated":
            row.update(strides=list(extra["strides"]), padding=[list(p) for p in extra["padding"]],
                       lhs_dilation=list(extra["lhs_dilation"]))
        if why:
            row["torch_note"] = why
        rows.append(row)
        print(f"{name}: {row['op'][:4]} {row['shapes']} x{count}: jax {row['jax_ms']:.2f} ms, torch "
              f"{row['torch_ms'] if row['torch_ms'] is None else round(row['torch_ms'], 2)} ms", flush=True)
    tot_j = sum(r["jax_ms"] * r["count"] for r in rows)
    both = [r for r in rows if r["torch_ms"] is not None]
    return {"ops": rows, "jax_ms_total": tot_j,
            "jax_ms_comparable": sum(r["jax_ms"] * r["count"] for r in both),
            "torch_ms_comparable": sum(r["torch_ms"] * r["count"] for r in both)}


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--batches", default="1,16")
    ap.add_argument("--repeats", type=int, default=7)
    ap.add_argument("--out", default=None)
    args = ap.parse_args()
    stub_torchvision_ops()
    import torch

    torch.set_num_threads(os.cpu_count())
    from eventgem_jax.models import apgem as A
    from eventgem_jax.models import e2vid as E
    from eventgem_jax.stages import e2vid as RC

    report = {"machine": f"{platform.machine()}, {os.cpu_count()} cores", "jax": jax.__version__,
              "torch": torch.__version__, "load_average_1min": os.getloadavg()[0], "networks": {}}
    em = E.E2VID(E.E2VIDConfig(), rngs=nnx.Rngs(0))
    am = A.APGeM(A.APGeMConfig(), rngs=nnx.Rngs(1))
    for b in [int(s) for s in args.batches.split(",")]:
        crop = RC.Crop(260, 346, em.cfg.num_encoders)
        state = E.init_state(em.cfg, b, crop.padded_hw)
        vox = jnp.zeros((b, 260, 346, em.cfg.num_bins), jnp.float32)
        e_ops = collect(lambda v, s: RC._pass(em, v, s, crop), vox, state)
        a_ops = collect(lambda x: am(A.prepare_images(x)), jnp.zeros((b, 260, 346, 3), jnp.uint8))
        for name, ops in (("e2vid", e_ops), ("apgem", a_ops)):
            res = profile(f"{name} b{b}", ops, args.repeats)
            report["networks"][f"{name}_b{b}"] = res
            print(f"{name} b{b}: convs+matmuls jax {res['jax_ms_total']:.1f} ms; comparable ops jax "
                  f"{res['jax_ms_comparable']:.1f} vs torch {res['torch_ms_comparable']:.1f} ms "
                  f"({res['torch_ms_comparable'] / res['jax_ms_comparable']:.2f}x)", flush=True)
    if args.out:
        with open(args.out, "w") as f:
            json.dump(report, f, indent=1)


if __name__ == "__main__":
    main()
