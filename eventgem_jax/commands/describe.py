"""``eventgem describe FILE --weights DIR --out desc.npz``: one global descriptor per window."""

from __future__ import annotations

import json
import os
import sys
import zipfile

import jax
import numpy as np

from eventgem_jax.commands import (
    add_distributed_arguments,
    add_precision_argument,
    add_source_arguments,
    add_window_arguments,
    gather_rows,
    join_run,
    open_source,
    window_kwargs,
    window_share,
)
from eventgem_jax.errors import EventGemError
from eventgem_jax.frames import representations as R
from eventgem_jax.frames.build import RepresentationSpec, iter_frames, load_frames, save_npz_atomic
from eventgem_jax.models import ecdpt
from eventgem_jax.models.gem import apply_gem
from eventgem_jax.stages.retrieval import DescriptorExtractor, mesh_for

NAME = "describe"
HELP = "ECDPT ViT + GeM descriptor (384-d, L2-normalised) for every window of a recording"
DESCRIPTION = HELP + """

FILE is an event recording (windowed as `eventgem represent` does) or a frames file from
`eventgem represent --kind histogram|ecdpt-input` (then the window options do not apply).
--weights is a directory from `python -m weights_convert ecdpt pr.pt DIR`.

Writes OUT.npz with `descriptors` (n, 384) float32 (GeM, then L2-normalised),
`t_start_us`, `t_end_us` (the windows, absolute microseconds) and `model` (a JSON line:
the config and the source checkpoint's SHA-256).
"""


def add_arguments(p) -> None:
    p.add_argument("file", help="event recording (.npz .npy .h5 .aedat4 .raw .txt) or a frames .npz")
    p.add_argument("--weights", required=True, metavar="DIR", help="converted ECDPT weights directory")
    p.add_argument("--order", choices=("pos_neg", "neg_pos"), default="pos_neg",
                   help="histogram channel order for recordings (default pos_neg, EventGeM's offline order)")
    add_window_arguments(p)
    add_source_arguments(p)
    p.add_argument("--batch-size", type=int, default=32, help="windows per compiled call (default 32)")
    p.add_argument("--devices", type=int, default=1,
                   help="shard the batch over this many devices (default 1; 0: all)")
    p.add_argument("--gem", default=None, metavar="RUN_DIR", help="use the p (and whitening) trained by train-gem")
    p.add_argument("--out", required=True, help="output .npz")
    p.add_argument("--quiet", action="store_true", help="no progress bar or summary")
    add_precision_argument(p)
    add_distributed_arguments(p)


def is_frames_file(path) -> bool:
    """A ``.npz`` written by ``eventgem represent`` (it holds ``frames`` and ``kind``)."""
    path = os.fspath(path)
    if not path.endswith(".npz") or not os.path.isfile(path):
        return False
    try:
        with zipfile.ZipFile(path) as z:
            names = set(z.namelist())
    except (zipfile.BadZipFile, OSError):
        return False
    return {"frames.npy", "kind.npy"} <= names


def frames_from_file(path):
    """(ecdpt-input frames (n, 224, 224, 2), t_start_us, t_end_us) from a frames file."""


    batch, kind = load_frames(path, kinds=("histogram", "ecdpt-input"))
    frames = batch.frames.astype(np.float32)
    if frames.shape[-1] != 2:
        raise EventGemError(f"{path}: {kind.split()[0]} frames must have 2 channels, got shape {frames.shape}")
    if kind.split()[0] == "histogram" and len(frames):
        fn = jax.jit(jax.vmap(R.ecdpt_input))
        frames = np.concatenate([np.asarray(fn(frames[i:i + 64])) for i in range(0, len(frames), 64)])
    return frames, batch.t_start_us, batch.t_end_us


def run(args) -> int:
    cluster = join_run(args)  # several processes: each describes its share of the windows
    if not args.out.endswith(".npz"):
        raise EventGemError(f"--out must end in .npz, got {args.out!r}")
    parent = os.path.dirname(os.path.abspath(args.out))
    if not os.path.isdir(parent):
        raise EventGemError(f"{args.out}: the output folder {parent} does not exist")
    if args.batch_size <= 0:
        raise EventGemError(f"--batch-size must be positive, got {args.batch_size}")
    model, meta = ecdpt.load(args.weights)
    if getattr(args, "gem", None):
        model = apply_gem(model, args.gem)
    extractor = DescriptorExtractor(model, batch_size=args.batch_size, mesh=mesh_for(args.devices))
    progress = not args.quiet and cluster.writer
    if is_frames_file(args.file):
        if any(v is not None for v in (args.offset_s, args.events_per_window, args.max_windows, args.hot_pixels)):
            raise EventGemError(f"{args.file} is a frames file: window options apply to event recordings only")
        frames, t0, t1 = frames_from_file(args.file)
        if not len(frames):
            raise EventGemError(f"{args.file}: holds no windows")
        start, stop = cluster.share(len(frames))
        mine = slice(start, stop)
        got = {"d": extractor(frames[mine], progress=progress), "t0": t0[mine], "t1": t1[mine]} \
            if len(frames[mine]) else None
    else:
        source = open_source(args)
        spec = RepresentationSpec(kind="ecdpt-input", order=args.order)
        parts, t0, t1 = [], [], []
        kw = window_share(cluster, source, window_kwargs(args))
        for fb in (iter_frames(source, spec, **kw, batch_size=args.batch_size, progress=progress) if kw else ()):
            parts.extend(extractor.stream([fb.frames]))
            t0.append(fb.t_start_us)
            t1.append(fb.t_end_us)
        got = {"d": np.concatenate(parts), "t0": np.concatenate(t0), "t1": np.concatenate(t1)} if parts else None
    got = gather_rows(cluster, got, "descriptors")
    if got is None:
        raise EventGemError(f"{args.file}: no windows (is the recording empty or --offset-s past its end?)")
    if not cluster.writer:
        return 0
    desc = got["d"]
    info = {"model": meta.get("model"), "config": meta.get("config"), "source_sha256": meta.get("source_sha256")}
    save_npz_atomic(args.out, descriptors=desc.astype(np.float32), t_start_us=np.asarray(got["t0"], np.int64),
                    t_end_us=np.asarray(got["t1"], np.int64), model=np.array(json.dumps(info, sort_keys=True)))
    if not args.quiet:
        print(f"wrote {args.out}: descriptors {desc.shape}", file=sys.stderr)
    return 0
