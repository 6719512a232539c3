"""LENS speed: this port against the authors' code (AdamDHines/LENS @ f44a08c), in one run.

The authors' code is imported from a checkout OUTSIDE this repository (``--lens-repo``, e.g. a
``git archive`` of the fetched mirror); nothing of it is copied here. It needs torch, sinabs
3.1.3 (``pip install --no-deps sinabs pbr 'nir<=1.0.4' nirtorch``: samna is not needed for the
off-chip simulation) and pandas, on ``PYTHONPATH``. torchvision does not import beside this
project's CPU torch, so, as the golden fixture did, two tiny stand-ins are registered for the two
names LENS imports: ``transforms.Compose`` and ``io.read_image`` (PIL -> uint8 (1, H, W)).

* Inference: the authors' ``run_model.LENS.evaluate`` off-chip loop body, frame by frame: their
  ``CustomImageDataset`` (seed-50 Bernoulli raster, ``is_spiking``) -> ``sl.FlattenTime`` -> the
  ``sinabs.from_model`` network -> spike sum; against :func:`eventgem_jax.models.lens.run` on the
  same 100 query frames (PNG decoding excluded on both sides).
* Training: the authors' ``LENS_Trainer.train_layer`` (their STDP in ``blitnet.calc_stdp``, their
  loader over ``CustomImageDataset(test=False)``) for both layers, against
  :func:`eventgem_jax.training.lens.train` with the same step count.
  The authors' ``DataLoader`` uses ``num_workers=8``; here it is 0 (the reference's best case on
  a 2-core machine: 8 worker processes only add IPC there).

Usage::

    PYTHONPATH=.:/path/to/sinabs-and-pandas python experiments/benchmarks/bench_lens.py \\
        --lens-repo /tmp/LENS --epochs 8 --out experiments/results/bench_lens.json
"""

from __future__ import annotations

import argparse
import json
import os
import pathlib
import platform
import sys
import time
import types

import numpy as np

os.environ.setdefault("TQDM_DISABLE", "1")  # the authors' train_layer draws a bar per layer

REPO = pathlib.Path(__file__).resolve().parents[2]
DATA = pathlib.Path(os.environ.get("EVENTGEM_SHARED", REPO.parent / "shared")) / "data"


def _torchvision_standins():
    """The two torchvision names LENS imports (the golden fixture's stand-ins)."""
    import torch
    from PIL import Image

    tv = types.ModuleType("torchvision")
    tr = types.ModuleType("torchvision.transforms")
    io = types.ModuleType("torchvision.io")

    class Compose:
        def __init__(self, transforms):
            self.transforms = transforms

        def __call__(self, x):
            for t in self.transforms:
                x = t(x)
            return x

    def read_image(path):
        return torch.from_numpy(np.array(Image.open(path).convert("L"), np.uint8)[None].copy())

    tr.Compose = Compose
    io.read_image = read_image
    tv.transforms, tv.io = tr, io
    sys.modules.update({"torchvision": tv, "torchvision.transforms": tr, "torchvision.io": io})


def _csv(folder: pathlib.Path, tmp: pathlib.Path) -> pathlib.Path:
    names = sorted(p.name for p in folder.glob("*.png"))
    path = tmp / f"{folder.name}.csv"
    path.write_text("Image_name,index\n" + "".join(f"{n},{i}\n" for i, n in enumerate(names)))
    return path


def authors_inference(lens_repo, model_path, query_dir, tmp, n_frames):
    import sinabs.layers as sl
    import torch
    import torch.nn as nn
    from sinabs.from_torch import from_model

    sys.path.insert(0, str(lens_repo))
    from lens.src.dataset import CustomImageDataset, ProcessImage

    torch.set_num_threads(1)
    sd = torch.load(model_path, weights_only=True)
    w1, w2 = sd["feature_layer.w.weight"], sd["output_layer.w.weight"]
    k = 80 // 10
    conv = nn.Conv2d(1, 1, kernel_size=k, stride=k, padding=0, bias=False)
    kernel = torch.zeros(1, 1, k, k)
    kernel[0, 0, k // 2 - 1, k // 2 - 1] = 1
    conv.weight = nn.Parameter(kernel, requires_grad=False)
    lin1 = nn.Linear(w1.shape[1], w1.shape[0], bias=False)
    lin2 = nn.Linear(w2.shape[1], w2.shape[0], bias=False)
    lin1.weight, lin2.weight = nn.Parameter(w1), nn.Parameter(w2)
    net = from_model(nn.Sequential(conv, nn.ReLU(), nn.Flatten(), lin1, nn.ReLU(), lin2), input_shape=(1, 80, 80),
                     num_timesteps=250, add_spiking_output=True)
    ds = CustomImageDataset(annotations_file=str(_csv(query_dir, tmp)), img_dir=str(query_dir),
                            transform=lambda x: ProcessImage()(x), kernel_size=k, skip=1, max_samples=n_frames,
                            is_spiking=True, time_window=250)
    out = []
    t0 = time.perf_counter()
    with torch.no_grad():
        for i in range(len(ds)):
            spikes = ds[i][0].unsqueeze(0)
            spikes = sl.FlattenTime()(spikes)
            out.append(net(spikes).sum(dim=0).squeeze().tolist())
    return np.array(out, np.float32), time.perf_counter() - t0


def authors_training(lens_repo, ref_dir, tmp, epochs):
    import torch
    from torch.utils.data import DataLoader

    sys.path.insert(0, str(lens_repo))
    import lens.src.blitnet as bn
    from lens.src.dataset import CustomImageDataset, ProcessImage
    from lens.train_model import LENS_Trainer

    torch.set_num_threads(1)
    trainer = LENS_Trainer.__new__(LENS_Trainer)
    torch.nn.Module.__init__(trainer)
    trainer.args = types.SimpleNamespace(epoch_feat=epochs, epoch_out=epochs)
    trainer.reference_places, trainer.filter, trainer.device = 100, 1, torch.device("cpu")
    trainer.feature_layer = bn.SNNLayer(dims=[100, 200], thr_range=[0, 0.75], fire_rate=[0.4, 0.6], ip_rate=0.02,
                                        stdp_rate=0.01, p=[0.35, 0.75], device=trainer.device)
    trainer.output_layer = bn.SNNLayer(dims=[200, 100], thr_range=[0, 0.5], fire_rate=[0.5, 0.5], ip_rate=0.02,
                                       stdp_rate=0.01, p=[1.0, 1.0], spk_force=True, device=trainer.device)
    ds = CustomImageDataset(annotations_file=str(_csv(ref_dir, tmp)), img_dir=str(ref_dir), kernel_size=8,
                            transform=lambda x: ProcessImage(is_train=True)(x), skip=1, max_samples=100, test=False)
    loader = DataLoader(ds, batch_size=1, shuffle=True, num_workers=0)
    t0 = time.perf_counter()
    trainer.train_layer(loader, trainer.feature_layer, prev_layers=None)
    trainer.train_layer(loader, trainer.output_layer, prev_layers=["feature_layer"])
    return time.perf_counter() - t0


def ours_inference(model_dir, frames, repeats=3):
    from eventgem_jax.models import lens as L

    model, _ = L.load(model_dir)
    t0 = time.perf_counter()
    counts, _ = L.run(model, frames)
    first = time.perf_counter() - t0
    warm = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        L.run(model, frames)
        warm.append(time.perf_counter() - t0)
    return counts, first, float(np.median(warm))


def ours_training(frames, epochs, repeats=2):
    from eventgem_jax.training import lens as T
    from eventgem_jax.training.lens import LensTrainConfig

    tcfg = LensTrainConfig(epochs_feature=epochs, epochs_output=epochs)
    t0 = time.perf_counter()
    T.train_model(frames, seed=0, tcfg=tcfg)
    first = time.perf_counter() - t0
    warm = []
    for s in range(repeats):
        t0 = time.perf_counter()
        T.train_model(frames, seed=s + 1, tcfg=tcfg)
        warm.append(time.perf_counter() - t0)
    return first, float(np.median(warm))


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--lens-repo", required=True, help="a checkout of AdamDHines/LENS @ f44a08c (outside this repo)")
    ap.add_argument("--epochs", type=int, default=8, help="training epochs per layer on both sides (authors: 128)")
    ap.add_argument("--frames", type=int, default=100, help="query frames for inference")
    ap.add_argument("--out", default=None, help="write the figures as JSON here")
    args = ap.parse_args(argv)

    import tempfile

    import imageio.v3 as iio

    sys.path.insert(0, str(REPO))
    _torchvision_standins()
    from weights_convert.__main__ import main as convert

    ex = DATA / "lens_speck_example"
    src = DATA / "lens_models" / "example-reference_LENS_IN100_FN200_DB100.pth"
    with tempfile.TemporaryDirectory() as tmp:
        tmp = pathlib.Path(tmp)
        assert convert(["lens", str(src), str(tmp / "model")]) == 0
        qframes = np.stack([iio.imread(p) for p in sorted((ex / "example-query").glob("*.png"))])[:args.frames]
        rframes = np.stack([iio.imread(p) for p in sorted((ex / "example-reference").glob("*.png"))])
        ref_counts, t_ref_inf = authors_inference(args.lens_repo, src, ex / "example-query", tmp, args.frames)
        counts, t_first, t_warm = ours_inference(tmp / "model", qframes)
        same = bool(np.array_equal(ref_counts, counts))
        t_ref_train = authors_training(args.lens_repo, ex / "example-reference", tmp, args.epochs)
        tr_first, tr_warm = ours_training(rframes, args.epochs)
    steps = 2 * args.epochs * 100
    doc = {
        "machine": f"{platform.processor() or platform.machine()}, {os.cpu_count()} cores",
        "load_average_1min": os.getloadavg()[0],
        "inference": {"frames": args.frames, "authors_s": t_ref_inf, "ours_first_call_s": t_first,
                      "ours_warm_s": t_warm, "authors_fps": args.frames / t_ref_inf,
                      "ours_fps_warm": args.frames / t_warm, "ratio_warm": t_ref_inf / t_warm,
                      "ratio_incl_compile": t_ref_inf / t_first, "same_counts_as_authors": same},
        "training": {"steps": steps, "epochs_per_layer": args.epochs, "authors_s": t_ref_train,
                     "ours_first_call_s": tr_first, "ours_warm_s": tr_warm,
                     "authors_steps_per_s": steps / t_ref_train, "ours_steps_per_s_warm": steps / tr_warm,
                     "ratio_warm": t_ref_train / tr_warm, "ratio_incl_compile": t_ref_train / tr_first},
    }
    print(json.dumps(doc, indent=2))
    if args.out:
        pathlib.Path(args.out).write_text(json.dumps(doc, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
