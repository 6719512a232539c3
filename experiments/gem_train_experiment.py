"""What training GeM's p does: fixed p against trained p on the demo's generator, end to end.

    PYTHONPATH=$PWD python experiments/gem_train_experiment.py [--work DIR] [--route-seconds 30]
        [--epochs 6] [--negatives 4] [--out experiments/results/gem_train_experiment]

Three traverses of one synthetic route (``eventgem_jax.events.synthetic``, the demo's generator,
Brisbane-Event-VPR layout): a reference, a training query (the demo's query: faster, darker,
lower contrast, noisier, laterally offset) and a held-out validation query made under other
conditions (its own seed, another speed, brightness, contrast, noise and offset). Token grids
come from the small (2-block) random-init ECDPT backbone, through the same cache and ground
truth as ``eventgem train-gem`` (Event-LAB rule, ``--tolerance-m``, negatives beyond 3x it).

Rows: fixed p in {1, 2.5, 3, 4, 5, 7.5, 10} (no training), then trained p from p = 5 with the
triplet and AP losses, each with and without whitening. Reported: validation Recall@1/5/10 at
the best-validation epoch (the epoch is chosen on that same validation query, as train-gem
chooses it: an optimistic figure), Recall@1 at the last epoch, and the learned p.

Caveat: the backbone has random weights. Its token grids carry no learned notion of places;
the figures say what GeM pooling and its training do on such features, and nothing about the
real ECDPT's. They are a check that the training path works end to end and a baseline
against which real-weights runs can be compared, not a finding about EventGeM.

Writes ``OUT.md`` (the table and settings), ``OUT.json`` and ``OUT.png`` (Recall@1 per row).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import pathlib
import sys
import tempfile
import time

import jax
import jax.numpy as jnp
import matplotlib
import numpy as np

from eventgem_jax.evaluation.datasets import ground_truth, open_traverse
from eventgem_jax.events import synthetic as S
from eventgem_jax.metrics import recall_at_k
from eventgem_jax.models.gem import GemHead
from eventgem_jax.models.registry import write_random_weights
from eventgem_jax.training.gem import TrainConfig, train
from eventgem_jax.training.tokens import token_grids

FIXED_P = (1.0, 2.5, 3.0, 4.0, 5.0, 7.5, 10.0)
TRAINED = (("triplet", False), ("triplet", True), ("ap", False), ("ap", True))


def traverses(seed: int) -> tuple:
    ref, qry = S.default_traverses(seed)
    val = S.TraverseConfig(name="synthetic_val", start_utc="2024-05-03T09:10:00", speed_mps=5.4, gain=1.3,
                           contrast=1.1, noise_scale=1.5, lateral_m=-0.3, bump_px=2.0, seed=seed * 2 + 101)
    return ref, qry, val


def describe(head, tokens, batch: int = 256) -> np.ndarray:
    f = jax.jit(lambda x: head(x))
    return np.concatenate([np.asarray(f(jnp.asarray(tokens[i:i + batch]))) for i in range(0, len(tokens), batch)])


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--work", default=None, help="data, weights and token cache (default: a temporary folder)")
    ap.add_argument("--route-seconds", type=float, default=30.0)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--tolerance-m", type=float, default=20.0)
    ap.add_argument("--epochs", type=int, default=6)
    ap.add_argument("--lr", type=float, default=0.05)
    ap.add_argument("--negatives", type=int, default=4, help="mined negatives per query (train-gem's default: 8)")
    ap.add_argument("--out", default="experiments/results/gem_train_experiment")
    a = ap.parse_args(argv)
    t_start, cpu_start = time.perf_counter(), time.process_time()
    with tempfile.TemporaryDirectory() as tmp:
        work = pathlib.Path(a.work or tmp)
        data = work / "data"
        cfgs = traverses(a.seed)
        timing = {}
        t0 = time.perf_counter()
        if not all((data / c.name).is_dir() for c in cfgs):
            scene = S.build_scene(S.SceneConfig(route_m=a.route_seconds * cfgs[0].speed_mps, seed=a.seed))
            for c in cfgs:
                if not (data / c.name).is_dir():
                    S.write_traverse(data, scene, c)
        timing["generate_s"] = time.perf_counter() - t0
        t0 = time.perf_counter()
        wroot = work / "weights-small"
        if not (wroot / "ecdpt").is_dir():
            write_random_weights(wroot, seed=0, small=True, models=("ecdpt",))
        trav = {side: open_traverse("brisbane", data, c.name) for side, c in zip(("ref", "qry", "val"), cfgs)}
        grids = {side: token_grids(t, wroot / "ecdpt", window_us=50_000, hot_pixels=t.hot_pixels(),
                                   cache_path=work / "tokens" / f"{side}.npy") for side, t in trav.items()}
        timing["token_grids_s"] = time.perf_counter() - t0
        print(f"data and token grids ready ({time.perf_counter() - t_start:.0f} s)", flush=True)

        def gt(side, tol):
            return ground_truth(trav["ref"], trav[side], n_ref=len(grids["ref"]), n_qry=len(grids[side]),
                                window_s=0.05, tol_m=tol)[0]

        pos, near, val_gt = gt("qry", a.tolerance_m), gt("qry", 3 * a.tolerance_m), gt("val", a.tolerance_m)
        near = near | pos
        dim = grids["ref"].shape[-1]
        rows = []
        t0 = time.perf_counter()
        for p in FIXED_P:
            h = GemHead(dim, p=p)
            r = recall_at_k(describe(h, grids["ref"]) @ describe(h, grids["val"]).T, val_gt)["recall_at"]
            rows.append({"row": f"fixed p = {p:g}", "p": p, "recall": {k: float(v) for k, v in r.items()},
                         "last_r1": None, "best_epoch": None})
            print(rows[-1], flush=True)
        timing["fixed_s"] = time.perf_counter() - t0
        t0 = time.perf_counter()
        for loss, whiten in TRAINED:
            cfg = TrainConfig(loss=loss, whiten=whiten, p_init=5.0, learning_rate=a.lr, epochs=a.epochs,
                              patience=a.epochs, seed=a.seed, n_neg=a.negatives)
            res = train(grids["ref"], grids["qry"], pos, near, val_tokens=grids["val"], val_gt=val_gt, cfg=cfg)
            rows.append({"row": f"trained, {loss}" + (" + whitening" if whiten else ""), "p": res.p,
                         "recall": {k: float(v) for k, v in res.best_recall.items()},
                         "last_r1": res.history[-1]["val_recall"]["1"], "best_epoch": res.best_epoch,
                         "p_per_epoch": [h["p"] for h in res.history]})
            print(rows[-1], f"{time.perf_counter() - t0:.0f} s", flush=True)
        timing["train_s"] = time.perf_counter() - t0
        sizes = {side: int(len(g)) for side, g in grids.items()}
        n_val_q = int(val_gt.any(axis=0).sum())
    timing["total_s"] = time.perf_counter() - t_start
    timing["cpu_s"] = time.process_time() - cpu_start  # all threads: what the run costs on an idle machine
    settings = {"route_seconds": a.route_seconds, "seed": a.seed, "tolerance_m": a.tolerance_m, "epochs": a.epochs,
                "lr": a.lr, "windows": sizes, "val_queries_with_a_match": n_val_q,
                "traverses": [dataclasses.asdict(c) for c in cfgs], "backbone": "ECDPT ViT-S/16, 2 blocks, random init",
                "jax": jax.__version__, "backend": jax.default_backend()}
    lines = [f"GeM p: fixed vs trained, validation query {cfgs[2].name} ({n_val_q} of {sizes['val']} windows have a "
             f"reference within {a.tolerance_m:g} m; {sizes['ref']} references, {sizes['qry']} training queries)", "",
             "| row | p | val R@1 | R@5 | R@10 | R@1 last epoch | best epoch |", "|---|---|---|---|---|---|---|"]
    for r in rows:
        rec = r["recall"]
        last = "" if r["last_r1"] is None else f"{r['last_r1']:.3f}"
        be = "" if r["best_epoch"] is None else str(r["best_epoch"])
        lines.append(f"| {r['row']} | {r['p']:.3f} | {rec[1]:.3f} | {rec[5]:.3f} | {rec[10]:.3f} | {last} | {be} |")
    lines += ["", f"Random-init backbone (2 blocks): these figures describe GeM on random features, not on ECDPT's. "
              f"Trained rows start at p = 5, {a.epochs} epochs, Adam lr {a.lr}, batch 32 queries, "
              f"{a.negatives} mined negatives each (AP: 4 positives); their R@K is at the epoch chosen "
              f"on this validation query. Runtime {timing['total_s']:.0f} s wall, {timing['cpu_s']:.0f} s CPU (" +
              ", ".join(f"{k[:-2]} {v:.0f} s" for k, v in timing.items() if k not in ("total_s", "cpu_s")) +
              f"; {os.cpu_count()} cores, load average {os.getloadavg()[0]:.1f} at the end)."]
    text = "\n".join(lines) + "\n"
    sys.stdout.write(text)
    out = pathlib.Path(a.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.with_suffix(".md").write_text(f"Command: `PYTHONPATH=$PWD python experiments/gem_train_experiment.py "
                                      f"{' '.join(argv if argv is not None else sys.argv[1:])}`\n\n" + text)
    out.with_suffix(".json").write_text(json.dumps({"settings": settings, "rows": rows, "timing_s": timing},
                                                   indent=1))
    _plot(rows, out.with_suffix(".png"))
    return 0


def _plot(rows, path) -> None:
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(8, 3.8))
    names = [r["row"] for r in rows]
    x = np.arange(len(rows))
    for k, off, col in ((1, -0.25, "tab:blue"), (5, 0.0, "tab:orange"), (10, 0.25, "tab:green")):
        ax.bar(x + off, [r["recall"][k] for r in rows], 0.25, color=col, label=f"R@{k}")
    ax.set_xticks(x, [n.replace("trained, ", "trained\n").replace(" + ", "\n+ ") + f"\np={r['p']:.2f}"
                      if n.startswith("trained") else n.replace("fixed ", "") for n, r in zip(names, rows)],
                  fontsize=7)
    ax.set_ylim(0, 1.02)
    ax.set_ylabel("validation recall")
    ax.set_title("GeM p on the synthetic route (random-init backbone)", fontsize=9)
    ax.legend(fontsize=7, ncol=3)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


if __name__ == "__main__":
    sys.exit(main())
