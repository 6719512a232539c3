"""eventgem-se (the authors' later SuperEvent-only pipeline) vs eventgem (the paper's two backbones), in one run.

    PYTHONPATH=. python experiments/benchmarks/bench_eventgem_se.py [--out DIR] [--route-seconds 60]
        [--window-ms 2000] [--small-weights] [--json FILE]

One ``eventgem demo`` run (its synthetic Brisbane-layout dataset, random-init weights, full size
unless ``--small-weights``) with ``--method eventgem --method eventgem-se``, so both methods see the
same data, the same machine load and the same feature cache. From its results.json, per method:

* ``hz_latency``: the paper's Hz, batch 1 (the demo times 3 windows per query): eventgem runs
  ECDPT + GeM and SuperEvent per window, eventgem-se one SuperEvent forward (GeM and keypoints);
* ``hz_batched``: offline throughput of the query-side stages in compiled batches; in one run
  the SuperEvent forward is computed once and both methods are charged its same seconds, so
  the difference between them is eventgem's ECDPT + GeM stage (and the two re-ranks' filters);
* Recall@1/5/10 on the demo's data (random weights: a check that both run, not their accuracy).

It prints a table and the ratios eventgem-se / eventgem; the machine it ran on and whether it was
shared belong with any figure quoted from it.
"""

from __future__ import annotations

import argparse
import json
import pathlib
import tempfile

METHODS = ("eventgem", "eventgem-se")


def main(argv=None) -> int:
    from eventgem_jax.cli import main as cli

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default=None, help="demo folder (default: a temporary one)")
    ap.add_argument("--route-seconds", type=float, default=60.0)
    ap.add_argument("--window-ms", type=float, default=2000.0)
    ap.add_argument("--small-weights", action="store_true")
    ap.add_argument("--json", default=None, help="also write the figures here")
    args = ap.parse_args(argv)
    out = pathlib.Path(args.out or tempfile.mkdtemp(prefix="bench_eventgem_se_"))
    cmd = ["demo", "--out", str(out), "--route-seconds", str(args.route_seconds), "--window-ms", str(args.window_ms)]
    cmd += [a for m in METHODS for a in ("--method", m)] + (["--small-weights"] if args.small_weights else [])
    if cli(cmd) != 0:
        return 1
    doc = json.loads((out / "results" / "results.json").read_text())
    rows = {}
    for m in METHODS:
        recs = [q["methods"][m] for q in doc["queries"].values()]
        rows[m] = {"hz_latency": doc["latency"][m]["hz"], "hz_batched": recs[0]["hz_batched"],
                   "recall_at": recs[0]["recall_at"]}
    print("| method | R@1 | R@5 | R@10 | Hz (latency, batch 1) | Hz (batched) |")
    print("|---|---|---|---|---|---|")
    for m, r in rows.items():
        ra = r["recall_at"]
        print(f"| {m} | {ra['1']:.3f} | {ra['5']:.3f} | {ra['10']:.3f} | {r['hz_latency']:.2f} | "
              f"{r['hz_batched']:.2f} |")
    a, b = rows["eventgem-se"], rows["eventgem"]
    ratios = {k: a[k] / b[k] for k in ("hz_latency", "hz_batched") if a[k] and b[k]}
    print("eventgem-se / eventgem: " + ", ".join(f"{k} {v:.2f}x" for k, v in ratios.items()))
    if args.json:
        pathlib.Path(args.json).write_text(json.dumps({"rows": rows, "ratios": ratios}, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
