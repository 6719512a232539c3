"""One check of every stage on an accelerator: speed at batch 1 and a large batch, and the
accelerator's outputs against the CPU's.

    python experiments/benchmarks/accelerator_check.py            # on a GPU / TPU host, < 4 min
    python experiments/benchmarks/accelerator_check.py --small    # small sizes (CPU: the tests run this)
    python experiments/benchmarks/accelerator_check.py --out experiments/results/accelerator_check.json

Each stage (representations, ECDPT + GeM, SuperEvent keypoints, Depth AnyEvent, the keypoint
and depth re-ranks, the localiser's per-window query) runs on random-init weights and a
generated recording twice: on the default device under its backend policy (the candidate) and
on the CPU device under the CPU policy (the reference). The table gives ms per window for
both, the largest difference, the tolerance (the golden parity tolerances of
``tests/``: what the port may differ from the authors' float32 code, so also what two
devices may differ by) and whether it holds. On a CPU-only host the candidate is the CPU
under the accelerator policy (the batched graphs), so the script checks that the CPU-only
batching tricks change no result. Matmuls run at ``highest`` precision (no TF32 on GPUs), as
parity needs: importing the package pins it (:mod:`eventgem_jax.backend`), and the script
refuses to run if it is not in force. The exit status is 1 when any tolerance fails.

The bfloat16 columns (``--precision bfloat16``, :mod:`eventgem_jax.precision`): each network
stage (ECDPT + GeM, SuperEvent, Depth AnyEvent) and the localiser run a third time on the
candidate with the networks loaded at bfloat16: ms per window, the speed-up over the
candidate's float32, and the largest difference to the candidate's float32 output (for ECDPT
also the smallest descriptor cosine). The bfloat16 figures are not checked against a tolerance
here (their targets, on the golden inputs, are in ``experiments/precision_report.py``); on a
CPU bfloat16 is emulated, so its speed-up there is below 1 and says nothing of a GPU's.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time

import jax
import jax.numpy as jnp
import numpy as np

from eventgem_jax import backend, precision
from eventgem_jax.deploy.query import live_query
from eventgem_jax.events.readers import open_events
from eventgem_jax.events.synthetic import write_uniform_events
from eventgem_jax.frames import representations as R
from eventgem_jax.frames.windows import pad_windows, time_windows
from eventgem_jax.models import depthanyevent, ecdpt, superevent
from eventgem_jax.models.depthanyevent import DepthAnyEventConfig
from eventgem_jax.models.registry import write_random_weights
from eventgem_jax.pipeline.runners import RankConfig, eventgem_rank
from eventgem_jax.rerank.pairs import KeypointSet
from eventgem_jax.stages.depth import DepthPredictor
from eventgem_jax.stages.keypoints import KeypointExtractor
from eventgem_jax.stages.retrieval import DescriptorExtractor

SENSOR_HW = (260, 346)
# Largest allowed |candidate - reference|, per stage output (see the module docstring).
TOLERANCE = {"representations": 2e-7, "ecdpt+gem": 1e-5, "superevent": 5e-6, "depth": 5e-5,
             "rerank": 1e-6, "localiser": 1e-5}


def _timed(fn, repeats: int):
    """(result of the first call, seconds of the fastest of ``repeats`` later calls)."""
    out = jax.block_until_ready(fn())  # compile + first run
    best = float("inf")
    for _ in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(fn())
        best = min(best, time.perf_counter() - t0)
    return out, best


def _max_diff(a, b) -> float:
    la, lb = jax.tree.leaves(a), jax.tree.leaves(b)
    return max(float(np.max(np.abs(np.asarray(x, np.float64) - np.asarray(y, np.float64)), initial=0.0))
               for x, y in zip(la, lb))


def _min_cosine(a, b) -> float:
    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    return float(np.min(np.sum(a * b, -1) / (np.linalg.norm(a, axis=-1) * np.linalg.norm(b, axis=-1))))


class Check:
    """Runs stage functions on the candidate and the reference device; collects the table."""

    def __init__(self, repeats: int):
        self.repeats = repeats
        self.cpu = jax.devices("cpu")[0]
        self.candidate = jax.devices()[0]
        self.cand_policy = backend.policy().name if self.candidate.platform != "cpu" else "accelerator"
        self.rows = []

    def run(self, stage: str, batch: int, make, bf16=None):
        """``make()`` -> a zero-argument function computing the stage (built inside the device
        and policy context, so its inputs and compilations land there). ``bf16``: the same at
        bfloat16 (called with ``--precision bfloat16`` in force), run on the candidate only."""
        res = {}
        sides = [("candidate", self.candidate, self.cand_policy, make, "float32"), ("cpu", self.cpu, "cpu", make, "float32")]
        if bf16 is not None:
            sides.append(("bf16", self.candidate, self.cand_policy, bf16, "bfloat16"))
        for side, device, pol, fn, prec in sides:
            with jax.default_device(device), backend.use_policy(pol), precision.use(prec):
                out, sec = _timed(fn(), self.repeats)
                res[side] = (jax.tree.map(np.asarray, out), sec)
        diff = _max_diff(res["candidate"][0], res["cpu"][0])
        row = {"stage": stage, "batch": batch, "candidate_ms_per_window": 1e3 * res["candidate"][1] / batch,
               "cpu_ms_per_window": 1e3 * res["cpu"][1] / batch, "max_abs_diff": diff,
               "tolerance": TOLERANCE[stage], "ok": diff <= TOLERANCE[stage]}
        if bf16 is not None:
            row.update(bf16_ms_per_window=1e3 * res["bf16"][1] / batch, bf16_speedup=res["candidate"][1] / res["bf16"][1],
                       bf16_max_abs_diff=_max_diff(res["bf16"][0], res["candidate"][0]))
            if stage == "ecdpt+gem":
                row["bf16_min_cosine"] = _min_cosine(res["bf16"][0], res["candidate"][0])
        self.rows.append(row)
        extra = (f"; bf16 {row['bf16_ms_per_window']:9.2f} ms/window (x{row['bf16_speedup']:.2f}), "
                 f"diff {row['bf16_max_abs_diff']:.2e}") if bf16 is not None else ""
        print(f"  {stage:<16} batch {batch:>3}: {row['candidate_ms_per_window']:9.2f} ms/window "
              f"(cpu {row['cpu_ms_per_window']:9.2f}), max diff {diff:.2e} {'ok' if row['ok'] else 'FAIL'}{extra}",
              flush=True)


def _windows(path, n: int, events: int):
    src = open_events(path)
    wins = list(time_windows(src.chunks(), window_us=50_000, max_windows=n))
    return pad_windows(wins, capacity=int(2 ** np.ceil(np.log2(events * 1.5))))


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--small", action="store_true", help="small sizes and a 2-block ECDPT (CPU, tests)")
    ap.add_argument("--batch", type=int, default=None, help="the large batch (default 32; --small 4)")
    ap.add_argument("--repeats", type=int, default=None, help="timed calls per measurement (default 5; --small 1)")
    ap.add_argument("--out", default=None, help="also write the table as JSON here")
    args = ap.parse_args(argv)
    big = args.batch or (4 if args.small else 32)
    check = Check(args.repeats or (1 if args.small else 5))
    if jax.config.jax_default_matmul_precision != backend.MATMUL_PRECISION:
        raise SystemExit(f"jax_default_matmul_precision is {jax.config.jax_default_matmul_precision!r}, not the "
                         f"package's pinned {backend.MATMUL_PRECISION!r}: float32 would not be float32 here")
    events = 2_000 if args.small else 20_000
    tmp = tempfile.mkdtemp(prefix="accelerator-check-")
    depth_cfg = DepthAnyEventConfig(input_size_height=70, input_size_width=98) if args.small else DepthAnyEventConfig()
    w = write_random_weights(f"{tmp}/w", models=("ecdpt", "superevent", "depthanyevent"), small=args.small,
                             configs={"depthanyevent": depth_cfg})
    write_uniform_events(f"{tmp}/ev.npz", events * (big + 1), duration_us=(big + 1) * 50_000, sensor_hw=SENSOR_HW)
    padded = _windows(f"{tmp}/ev.npz", big, events)
    h, wd = SENSOR_HW
    mcfg = R.MCTS_PRESETS["eventgem"]
    e_model, _ = ecdpt.load(w["ecdpt"])
    s_model, _ = superevent.load(w["superevent"])
    d_model, _ = depthanyevent.load(w["depthanyevent"])
    with precision.use("bfloat16"):  # as --precision bfloat16 loads them
        e16, s16, d16 = (m.load(w[m.MODEL_NAME])[0] for m in (ecdpt, superevent, depthanyevent))
    print(f"candidate: {check.candidate.platform} ({check.candidate.device_kind}), policy {check.cand_policy}; "
          f"reference: cpu, policy cpu; large batch {big}", flush=True)

    def reps(b):
        ev = jax.tree.map(lambda a: jnp.asarray(a[:b]), tuple(padded))
        t_len = jnp.full((b,), 50_000, jnp.int32)

        @jax.jit
        def f(x, y, t, p, valid, t_len):
            hist = R.histogram(x, y, p, valid, height=h, width=wd)
            one = jax.vmap(lambda *a: (R.mcts(*a[:5], t_end=a[5], height=h, width=wd, cfg=mcfg),
                                       R.tencode(*a[:5], height=h, width=wd, time_ordered=True)))
            m, tc = one(x, y, t, p, valid, t_len)
            return jax.vmap(R.ecdpt_input)(hist), m, R.tencode_depth_input(tc)

        return lambda: f(*ev, t_len)

    for b in (1, big):
        check.run("representations", b, lambda b=b: reps(b))
    with jax.default_device(check.cpu):
        ecdpt_in, mcts, depth_in = (np.asarray(a) for a in reps(big)())
    top, left, _, _ = R.crop_offsets(R.mcts_rows(h, mcfg), wd, mcfg.crop_multiple)
    stages = {"ecdpt+gem": (e_model, e16, lambda m, b: DescriptorExtractor(m, batch_size=b), ecdpt_in),
              "superevent": (s_model, s16, lambda m, b: KeypointExtractor(m, offset=(top, left)), mcts),
              "depth": (d_model, d16, lambda m, b: DepthPredictor(m), depth_in)}
    for stage, (m32, m16, build, x) in stages.items():
        for b in (1, big):
            def make(m, b=b, build=build, x=x):
                ex = build(m, b)
                return lambda: ex(x[:b])
            check.run(stage, b, lambda m=m32, make=make: make(m), bf16=lambda m=m16, make=make: make(m))

    # Re-ranks: the large batch of queries against as many references (their own features).
    with jax.default_device(check.cpu):
        desc = DescriptorExtractor(e_model, batch_size=big)(ecdpt_in)
        kp = KeypointExtractor(s_model, offset=(top, left))(mcts)
        depth = np.asarray(DepthPredictor(d_model)(depth_in))
    kps = KeypointSet(kp["keypoints"], kp["descriptors"], kp["valid"])
    sim = (desc @ desc.T).astype(np.float32)
    cfg = RankConfig(top_k=min(10, big), hypotheses=100)
    check.run("rerank", big, lambda: lambda: eventgem_rank(sim, kps, kps, depth, depth, config=cfg)["depth"])

    # The localiser's per-window query (global method), a bank of the descriptors above.
    bank = {"bank": np.asarray(desc, np.float32), "bank_valid": np.ones(len(desc), bool)}

    def localiser():
        chain, _ = live_query(f"{tmp}/w", sensor_hw=SENSOR_HW, top_k=min(5, big), method="global")
        window = {"x": padded.x[0], "y": padded.y[0], "t": padded.t[0], "p": padded.p[0], "valid": padded.valid[0],
                  "t_len": np.int32(50_000)}
        return lambda: chain(**window, **bank)["scores"]

    check.run("localiser", 1, localiser, bf16=localiser)  # bf16: live_query loads at the precision in force
    ok = all(r["ok"] for r in check.rows)
    print(f"\n| stage | batch | {check.candidate.platform} ({check.cand_policy} policy) ms/window | "
          f"cpu (cpu policy) ms/window | max diff | tolerance | ok | bf16 ms/window | bf16 speed-up | "
          f"bf16 max diff to f32 |")
    print("|---|---|---|---|---|---|---|---|---|---|")
    for r in check.rows:
        bf = (f"{r['bf16_ms_per_window']:.2f} | x{r['bf16_speedup']:.2f} | {r['bf16_max_abs_diff']:.2e}"
              + (f" (cosine >= {r['bf16_min_cosine']:.4f})" if "bf16_min_cosine" in r else "")
              if "bf16_ms_per_window" in r else "- | - | -")
        print(f"| {r['stage']} | {r['batch']} | {r['candidate_ms_per_window']:.2f} | {r['cpu_ms_per_window']:.2f} | "
              f"{r['max_abs_diff']:.2e} | {r['tolerance']:.0e} | {'yes' if r['ok'] else 'NO'} | {bf} |")
    if args.out:
        doc = {"candidate": {"platform": check.candidate.platform, "device_kind": check.candidate.device_kind,
                             "policy": check.cand_policy}, "small": args.small, "large_batch": big, "rows": check.rows,
               "jax": jax.__version__}
        with open(args.out, "w") as f:
            json.dump(doc, f, indent=2)
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
