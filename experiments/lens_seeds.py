"""LENS trained from scratch by ``eventgem train-lens`` on the real Speck example reference, five
seeds, each evaluated on the example query beside the authors' shipped model.

Every model goes through the two commands a user runs (in one process, so the compiled training
and inference are reused)::

    eventgem train-lens --dataset frames --data-root ../shared/data/lens_speck_example \\
        --reference example-reference --seed S --out MODELS/seedS
    eventgem evaluate --dataset frames --data-root ../shared/data/lens_speck_example \\
        --reference example-reference --query example-query --method lens --lens-model MODELS/seedS

Usage: ``python experiments/lens_seeds.py --out experiments/results/lens_seeds.json``
"""

from __future__ import annotations

import argparse
import json
import os
import pathlib
import sys
import tempfile

import numpy as np

REPO = pathlib.Path(__file__).resolve().parents[1]
SHARED = pathlib.Path(os.environ.get("EVENTGEM_SHARED", REPO.parent / "shared"))


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2, 3, 4])
    ap.add_argument("--out", default=None)
    args = ap.parse_args(argv)
    sys.path.insert(0, str(REPO))
    from eventgem_jax.cli import main as eventgem
    from eventgem_jax.stages.lens import lens_ground_truth, recall_tie_band
    from weights_convert.__main__ import main as convert

    data = SHARED / "data" / "lens_speck_example"
    common = ["--dataset", "frames", "--data-root", str(data), "--reference", "example-reference"]
    rows = {}
    with tempfile.TemporaryDirectory() as tmp:
        tmp = pathlib.Path(tmp)
        models = {"shipped (authors' example model)": tmp / "shipped"}
        assert convert(["lens", str(SHARED / "data" / "lens_models" / "example-reference_LENS_IN100_FN200_DB100.pth"),
                        str(models["shipped (authors' example model)"])]) == 0
        for s in args.seeds:
            models[f"train-lens --seed {s}"] = tmp / f"seed{s}"
            assert eventgem(["train-lens", *common, "--seed", str(s), "--quiet", "--out", str(tmp / f"seed{s}")]) == 0
        for name, mdir in models.items():
            out = tmp / f"eval-{mdir.name}"
            assert eventgem(["evaluate", *common, "--query", "example-query", "--method", "lens", "--lens-model",
                             str(mdir), "--no-cache", "--quiet", "--out", str(out)]) == 0
            doc = json.loads((out / "results.json").read_text())
            r = doc["queries"]["example-query"]["methods"]["lens"]
            seq = np.load(out / "example-query" / "similarity_lens_sequence_matched.npy")
            band = recall_tie_band(seq, lens_ground_truth(np.load(out / "example-query" / "gt.npy"), 2, 3),
                                   ks=(1, 5, 10))
            rows[name] = {"recall_at": r["recall_at"], "tie_band_R@1": [band["lo"][1], band["hi"][1]],
                          "ties_at_k": r["ties_at_k"]}
            print(f"{name:34s} R@1 {r['recall_at']['1']:.3f} (ties: {band['lo'][1]:.3f}-{band['hi'][1]:.3f})  "
                  f"R@5 {r['recall_at']['5']:.3f}  R@10 {r['recall_at']['10']:.3f}")
    seeds = [rows[f"train-lens --seed {s}"]["recall_at"]["1"] for s in args.seeds]
    doc = {"command": "python experiments/lens_seeds.py", "tie_rule": "stable: lower reference index first",
           "protocol": "sequence length 2, ground truth dilated by 3 frames (LENS run_model.py)",
           "models": rows, "seeds_R@1_mean": float(np.mean(seeds)), "seeds_R@1_std": float(np.std(seeds))}
    print(f"seeds: R@1 mean {doc['seeds_R@1_mean']:.3f} +- {doc['seeds_R@1_std']:.3f}")
    if args.out:
        pathlib.Path(args.out).write_text(json.dumps(doc, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
