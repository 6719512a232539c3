"""``python -m weights_convert e2vid SRC DST_DIR``: E2VID's ``E2VID_lightweight.pth.tar``.

The file is ``{"arch": "E2VIDRecurrent", "model": {config}, "state_dict": {...}}`` (rpg_e2vid
``utils/loading_utils.py::load_model``; the config may instead sit at ``config.model``). The
network configuration is read from the file, with the defaults ``BaseE2VID`` applies to
missing entries (``num_encoders`` 4, ``use_upsample_conv`` True, ``norm`` None,
``skip_type`` sum, ``recurrent_block_type`` convlstm), never assumed: in particular the
golden fixture's ``norm: "BN"`` was inferred from the released file's size and key count,
not read from it (``shared/golden/e2vid/README.md``).

The table maps every Flax path to its torch key by name (the NNX attributes mirror the
torch tree): ``kernel`` -> ``weight`` (conv OIHW -> HWIO; ConvTranspose2d IOHW -> HWIO),
BatchNorm ``scale``/``mean``/``var`` -> ``weight``/``running_mean``/``running_var``. The BN
``num_batches_tracked`` counters carry no parameter and are the one ignored pattern.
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

NAME = "e2vid"
HELP = "E2VID recurrent reconstruction network (E2VID_lightweight.pth.tar, uzh-rpg/rpg_e2vid @ d0a7c00)"

IGNORE = (r".*\.num_batches_tracked",)
_LEAF = {"scale": "weight", "mean": "running_mean", "var": "running_var", "bias": "bias"}


def _kernel_rule(keys: tuple, shape: tuple) -> str:
    return "conv_transpose" if keys[-2] == "transposed_conv2d" else "conv"


def build_table(shapes: dict) -> tuple[dict, dict]:
    """(table, expected) for :func:`weights_convert.core.convert` from the model's param shapes."""
    return nnx_table(shapes, _LEAF, kernel_rule=_kernel_rule)


def read_config(obj, what: str):
    """The ``E2VIDConfig`` of a loaded checkpoint, with ``BaseE2VID``'s defaults for missing entries."""
    from eventgem_jax.errors import EventGemError
    from eventgem_jax.models.e2vid import E2VIDConfig

    if not isinstance(obj, dict) or "state_dict" not in obj or "arch" not in obj:
        keys = sorted(map(str, obj))[:8] if isinstance(obj, dict) else type(obj).__name__
        raise ConversionError(f"{what}: not an E2VID checkpoint (no 'state_dict' and 'arch' entries; found {keys})")
    arch = obj.get("arch")
    if arch != "E2VIDRecurrent":
        raise ConversionError(f"{what}: arch {arch!r} is not 'E2VIDRecurrent' (only the recurrent E2VID is ported)")
    raw = obj.get("model")
    if raw is None and isinstance(obj.get("config"), dict):
        raw = obj["config"].get("model")
    if not isinstance(raw, dict) or "num_bins" not in raw:
        raise ConversionError(f"{what}: no model configuration with 'num_bins' (looked at 'model' and 'config.model')")
    norm = str(raw["norm"]) if "norm" in raw else None  # BaseE2VID: str(config['norm']), None if absent
    try:
        return E2VIDConfig(
            num_bins=int(raw["num_bins"]),
            skip_type=str(raw.get("skip_type", "sum")),
            recurrent_block_type=str(raw.get("recurrent_block_type", "convlstm")),
            num_encoders=int(raw.get("num_encoders", 4)),
            base_num_channels=int(raw.get("base_num_channels", 32)),
            num_residual_blocks=int(raw.get("num_residual_blocks", 2)),
            use_upsample_conv=bool(raw.get("use_upsample_conv", True)),
            norm=None if norm == "None" else norm,
        )
    except EventGemError as exc:
        raise ConversionError(f"{what}: {exc}") from None


def convert_state_dict(sd: dict, cfg, *, what: str = "checkpoint") -> dict:
    """Torch state dict (numpy arrays) -> nested dict of float32 arrays for the NNX model."""
    from eventgem_jax.models.e2vid import SPEC

    if not any(k.startswith("unetrecurrent.") for k in sd):
        raise ConversionError(f"{what}: not an E2VID checkpoint (no 'unetrecurrent.*' keys; "
                              f"first keys {sorted(sd)[:4]})")
    table, expected = build_table(SPEC.param_shapes(cfg))
    nested = convert(sd, table, expected, ignore=IGNORE, what=what)
    return jax.tree.map(lambda a: a.astype(np.float32), nested)


def add_arguments(p) -> None:
    pass


def run(args) -> None:
    from eventgem_jax.models.e2vid import SPEC

    obj = load_torch_checkpoint(args.src)
    cfg = read_config(obj, args.src)
    sd = to_numpy_state_dict(obj["state_dict"], args.src, containers=())
    params = convert_state_dict(sd, cfg, what=args.src)
    SPEC.save(args.dst, params, cfg, source=str(args.src), source_sha256=sha256_file(args.src),
              overwrite=args.overwrite)
    n = sum(int(np.prod(a.shape)) for a in jax.tree.leaves(params))
    print(f"wrote {args.dst}: E2VID {cfg.to_dict()}, {len(jax.tree.leaves(params))} arrays, {n:,} values")
