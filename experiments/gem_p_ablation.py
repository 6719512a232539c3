"""The paper's ablation of the GeM exponent p, plus the learned p as a row.

Run from the repository root, on a finished ``eventgem train-gem`` run (it reuses the run's
cached float16 token grids and ground truth: reference vs the held-out validation query)::

    PYTHONPATH=$PWD python experiments/gem_p_ablation.py RUN_DIR [--p 1 2.5 3 4 5 7.5 10] [--out TABLE.md]

Prints (and with ``--out`` writes) a markdown table of Recall@1/5/10 for the global stage
(GeM -> L2 -> cosine) at each fixed p, then the learned p (and whitening, if trained).
Note: the grids are float16 (the training cache), so figures can differ from ``evaluate``'s
float32 pipeline in the last digit of near-tied queries.
"""

from __future__ import annotations

import argparse
import os
import sys

import jax.numpy as jnp
import numpy as np

from eventgem_jax.metrics import recall_at_k
from eventgem_jax.models.gem import GemHead, load_gem


def describe(head, tokens, batch=256):
    return np.concatenate([np.asarray(head(jnp.asarray(tokens[i:i + batch]))) for i in range(0, len(tokens), batch)])


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("run_dir")
    ap.add_argument("--p", type=float, nargs="+", default=[1.0, 2.5, 3.0, 4.0, 5.0, 7.5, 10.0])
    ap.add_argument("--out", default=None, help="write the markdown table here")
    a = ap.parse_args(argv)
    tok = os.path.join(a.run_dir, "tokens")
    ref = np.load(os.path.join(tok, "reference.npy"), mmap_mode="r")
    val = np.load(os.path.join(tok, "val.npy"), mmap_mode="r")
    gt = np.load(os.path.join(tok, "ground_truth.npz"))["val"]
    dim = ref.shape[-1]
    rows = []
    for p in a.p:
        h = GemHead(dim, p=p)
        rows.append((f"{p:g}", recall_at_k(describe(h, ref) @ describe(h, val).T, gt)["recall_at"]))
    p, wh = load_gem(a.run_dir)
    h = GemHead(dim, p=p, whiten=wh is not None)
    if wh is not None:
        h.w[...], h.b[...] = jnp.asarray(wh["w"]), jnp.asarray(wh["b"])
    rows.append((f"learned {p:.3f}" + (" + whitening" if wh is not None else ""),
                 recall_at_k(describe(h, ref) @ describe(h, val).T, gt)["recall_at"]))
    lines = [f"GeM p ablation: {len(ref)} references x {len(val)} validation queries ({a.run_dir})", "",
             "| p | R@1 | R@5 | R@10 |", "|---|---|---|---|"]
    lines += [f"| {name} | {r[1]:.3f} | {r[5]:.3f} | {r[10]:.3f} |" for name, r in rows]
    text = "\n".join(lines) + "\n"
    sys.stdout.write(text)
    if a.out:
        with open(a.out, "w", encoding="utf-8") as f:
            f.write(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
