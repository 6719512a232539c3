"""``eventgem train-lens``: train LENS (the authors' STDP + intrinsic plasticity) on a reference traverse.

The reference's frames become LENS frames (a frames dataset's images as they are; event windows
counted into the region of interest as LENS's tools do), one output neuron per frame. The
training is one compiled scan per layer (feature layer, then output layer), a few seconds for the
authors' 100-place example, so it is not resumable: it simply reruns. MODEL_DIR is a weights
folder for ``eventgem evaluate --method lens --lens-model MODEL_DIR``.
"""

from __future__ import annotations

import os
import pathlib
import sys

from tqdm import tqdm

from eventgem_jax.errors import EventGemError
from eventgem_jax.evaluation import datasets as D
from eventgem_jax.evaluation.context import TraverseData
from eventgem_jax.evaluation.methods.lens import lens_frames_of
from eventgem_jax.stages import lens as S
from eventgem_jax.training import lens as T
from eventgem_jax.training.lens import LensTrainConfig

NAME = "train-lens"
HELP = "train the LENS spiking network on a reference traverse (STDP + intrinsic plasticity)"


def add_arguments(p) -> None:
    p.add_argument("--dataset", required=True, choices=("brisbane", "nsavp", "fast-slow", "generic", "frames"))
    p.add_argument("--data-root", default=None, help="dataset folder (not for generic)")
    p.add_argument("--reference", required=True, help="reference traverse name (generic: event file)")
    p.add_argument("--window-ms", type=float, default=50.0, help="event datasets: the frames' time bin (default 50)")
    p.add_argument("--max-windows", type=int, default=None, help="use only the first N windows / frames")
    p.add_argument("--hot-pixels", choices=("dataset", "none"), default="dataset")
    p.add_argument("--frames", choices=("lens", "event-lab"), default="lens",
                   help="event datasets: LENS v0.1.1's square region with counts mod 256 (default), or Event-LAB's "
                        "full-sensor frames clipped to 0-255 (as evaluate's --lens-frames)")
    p.add_argument("--frame-size", type=int, default=80, help="--frames lens: region side (default 80)")
    p.add_argument("--origin", default=None, metavar="X,Y", help="event datasets: region origin (default centred)")
    p.add_argument("--dims", type=int, default=10, help="input side after subsampling (default 10: IN = 100)")
    p.add_argument("--feature-multiplier", type=float, default=2.0, help="FN = IN x this (default 2)")
    p.add_argument("--epochs", type=int, default=128, help="epochs per layer (default 128)")
    p.add_argument("--timebin", type=int, default=250, help="inference steps per frame stored with the model")
    p.add_argument("--seed", type=int, default=0, help="seed of the initial state and the sample order")
    p.add_argument("--out", required=True, metavar="MODEL_DIR", help="output weights folder")
    p.add_argument("--overwrite", action="store_true", help="replace an existing MODEL_DIR")
    p.add_argument("--quiet", action="store_true", help="no progress bar")


def run(args) -> int:
    if os.path.exists(args.out) and not args.overwrite:
        raise EventGemError(f"{args.out}: already exists; choose a new --out or pass --overwrite")
    for name in ("epochs", "dims", "timebin"):
        if getattr(args, name) < 1:
            raise EventGemError(f"--{name} must be positive, got {getattr(args, name)}")
    if args.dataset == "generic":
        t = D.Traverse(dataset="generic", name=pathlib.Path(args.reference).stem, events_path=pathlib.Path(args.reference))
    else:
        if args.data_root is None:
            raise EventGemError(f"--dataset {args.dataset} needs --data-root")
        t = D.open_traverse(args.dataset, args.data_root, args.reference)
    hp = t.hot_pixels() if args.hot_pixels == "dataset" and t.hot_pixels_path is not None else None
    td = TraverseData(traverse=t, window_us=int(round(args.window_ms * 1000)), max_windows=args.max_windows,
                      hot_pixels=hp)
    frames = lens_frames_of(td, frame_size=args.frame_size, origin=args.origin, frames=args.frames)
    tcfg = LensTrainConfig(epochs_feature=args.epochs, epochs_output=args.epochs)
    bar = None
    if not args.quiet:
        bar = tqdm(total=2 * args.epochs * len(frames), unit="step", desc="train-lens", dynamic_ncols=True)
    model = T.train_model(frames, seed=args.seed, dims=args.dims, feature_multiplier=args.feature_multiplier,
                          tcfg=tcfg, timebin=args.timebin, progress=None if bar is None else bar.update)
    if bar is not None:
        bar.close()
    T.save_model(args.out, model, source=f"eventgem train-lens --dataset {args.dataset} --reference {args.reference} "
                                         f"--seed {args.seed} --epochs {args.epochs}",
                 source_sha256=S.frames_sha256(frames), overwrite=args.overwrite)
    if not args.quiet:
        print(f"wrote {args.out}: LENS {model.cfg.name} trained on {len(frames)} frames of {args.reference}",
              file=sys.stderr)
    return 0
