"""``python -m weights_convert superevent SRC DST_DIR``: SuperEvent's ``super_event_weights.pth``.

The file is a bare state dict (EventGeM 0.1.0 and SuperEvent both load it strictly). The
table maps every Flax path to its torch key by name (the NNX attributes mirror the torch
tree) with four renames: ``kernel`` -> ``weight`` (conv: OIHW -> HWIO, linear: transposed),
LayerNorm/BatchNorm ``scale`` -> ``weight``, ``mean``/``var`` -> ``running_mean``/``running_var``.
Two kinds of torch keys carry no parameter and are named explicitly: the BatchNorm
``num_batches_tracked`` counters, and ``detector.remove_dustbin.indices``, which must be
exactly 0..63 because the port drops the dustbin as the last of 65 channels.
"""

from __future__ import annotations

import jax
import numpy as np

from weights_convert.core import (
    ConversionError,
    convert,
    load_torch_checkpoint,
    nnx_table,
    sha256_file,
    to_numpy_state_dict,
)

NAME = "superevent"
HELP = "SuperEvent keypoint network (super_event_weights.pth, ethz-mrl/SuperEvent @ 7d71ec5)"

DUSTBIN_KEY = "detector.remove_dustbin.indices"
IGNORE = (r".*\.num_batches_tracked", r"detector\.remove_dustbin\.indices")
_LEAF = {"scale": "weight", "mean": "running_mean", "var": "running_var", "gamma": "gamma", "bias": "bias"}


def build_table(shapes: dict) -> tuple[dict, dict]:
    """(table, expected) for :func:`weights_convert.core.convert` from the model's param shapes."""
    return nnx_table(shapes, _LEAF)


def check_dustbin(sd: dict, n_channels: int, what: str) -> None:
    if DUSTBIN_KEY not in sd:
        raise ConversionError(f"{what} does not fit the model: 1 missing key(s): ['{DUSTBIN_KEY}']")
    idx = np.asarray(sd[DUSTBIN_KEY])
    if idx.shape != (n_channels - 1,) or not np.array_equal(idx, np.arange(n_channels - 1)):
        raise ConversionError(f"{what}: {DUSTBIN_KEY} must be 0..{n_channels - 2} (drop the last channel as "
                              f"the dustbin), got shape {idx.shape} values {idx.ravel()[:6].tolist()}...")


def convert_state_dict(sd: dict, cfg=None, *, what: str = "checkpoint") -> dict:
    """Torch state dict (numpy arrays) -> nested dict of float32 arrays for the NNX model."""
    from eventgem_jax.models.superevent import SPEC, SuperEventConfig

    cfg = cfg or SuperEventConfig()
    if not any(k.startswith("backbone.stages.") for k in sd):
        raise ConversionError(f"{what}: not a SuperEvent checkpoint (no 'backbone.stages.*' keys; "
                              f"first keys {sorted(sd)[:4]})")
    check_dustbin(sd, cfg.grid_size ** 2 + 1, what)
    table, expected = build_table(SPEC.param_shapes(cfg))
    nested = convert(sd, table, expected, ignore=IGNORE, what=what)
    return jax.tree.map(lambda a: a.astype(np.float32), nested)


def add_arguments(p) -> None:
    pass


def run(args) -> None:
    from eventgem_jax.models.superevent import SPEC, SuperEventConfig

    cfg = SuperEventConfig()
    obj = load_torch_checkpoint(args.src)
    # EventGeM unwraps a "model" / "state_dict" entry if present; the real file is bare.
    sd = to_numpy_state_dict(obj, args.src, containers=("state_dict", "model"))
    params = convert_state_dict(sd, cfg, what=args.src)
    SPEC.save(args.dst, params, cfg, source=str(args.src), source_sha256=sha256_file(args.src),
              overwrite=args.overwrite)
    n = sum(int(np.prod(a.shape)) for a in jax.tree.leaves(params))
    print(f"wrote {args.dst}: SuperEvent, {len(jax.tree.leaves(params))} arrays, {n:,} values")
