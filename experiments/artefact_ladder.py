"""How much an artefact grows per exported event capacity: one capacity vs a ladder of them.

    PYTHONPATH=. python experiments/artefact_ladder.py [--methods global,eventgem,eventgem-d]
        [--max-capacity 1048576] [--small] [--out FILE.json]

For each method, full-size random-init weights (``write_random_weights``; ``--small``: the
2-block ECDPT and a small depth network) are exported twice with ``eventgem export``'s code:
for the smallest capacity alone and for the default ladder (powers of two from 16,384 up to
``--max-capacity``). Both folders are written and their files summed on disk; the growth per
extra capacity is (ladder folder - one-capacity folder) / (rungs - 1) / one-capacity folder.
Sizes only (random weights have the real shapes).
"""

from __future__ import annotations

import argparse
import json
import os
import tempfile
import time


def _folder_bytes(path) -> int:
    return sum(os.path.getsize(os.path.join(path, f)) for f in os.listdir(path))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--methods", default="global,eventgem,eventgem-d")
    ap.add_argument("--max-capacity", type=int, default=1 << 20)
    ap.add_argument("--small", action="store_true")
    ap.add_argument("--out", default=None)
    args = ap.parse_args()

    from eventgem_jax.deploy.common import CHAINS
    from eventgem_jax.deploy.export import capacity_ladder, export_query, save_artefact
    from eventgem_jax.models.registry import write_random_weights

    methods = [m.strip() for m in args.methods.split(",") if m.strip()]
    tmp = tempfile.mkdtemp(prefix="artefact-ladder-")
    models = sorted({x for m in methods for x in CHAINS[m].models})
    depth = {"recurrent": True, **({"input_size_height": 84, "input_size_width": 112} if args.small else {})}
    write_random_weights(f"{tmp}/w", small=args.small, models=models, configs={"depthanyevent": depth})
    ladder = capacity_ladder(max_capacity=args.max_capacity)
    res = {"small": args.small, "ladder": list(ladder), "methods": {}}
    for m in methods:
        row = {}
        for name, caps in (("one", ladder[:1]), ("ladder", ladder)):
            t0 = time.perf_counter()
            files, man = export_query(f"{tmp}/w", method=m, sensor_hw=(260, 346), capacities=caps, bank_size=4096,
                                      top_k=50)
            out = f"{tmp}/{m}-{name}"
            save_artefact(out, files, man)
            row[name] = {"capacities": len(caps), "folder_bytes": _folder_bytes(out),
                         "representations_bytes": [man["bytes"][f] for f in man["stages"][0]["files"].values()],
                         "export_s": time.perf_counter() - t0}
        one, lad = row["one"]["folder_bytes"], row["ladder"]["folder_bytes"]
        row["growth_per_extra_capacity"] = (lad - one) / (len(ladder) - 1) / one
        res["methods"][m] = row
        print(f"{m}: one capacity {one:,} B, {len(ladder)} capacities {lad:,} B: "
              f"+{100 * row['growth_per_extra_capacity']:.3f} % per extra capacity", flush=True)
    text = json.dumps(res, indent=2)
    print(text)
    if args.out:
        with open(args.out + ".tmp", "w") as f:
            f.write(text + "\n")
        os.replace(args.out + ".tmp", args.out)


if __name__ == "__main__":
    main()
