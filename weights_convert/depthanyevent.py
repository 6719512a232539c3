"""``python -m weights_convert depthanyevent SRC DST``: the authors' Depth AnyEvent checkpoints.

SRC is a ``{"config": {...}, "state_dict": ...}`` file as bartn8/depthanyevent saves it
(EventGeM 0.1.0 loads ``models/rec_dav2/synth/synth.pth`` this way). The encoder size and
the variant (``model_type`` DAv2 or RecDAv2) come only from ``config["model"]``. The
mapping is total: every Flax parameter has exactly one torch key (same dotted path,
``kernel``/``scale`` named ``weight``) and every torch key is used, except the explicit
skip list below.
"""

from __future__ import annotations

import os

from eventgem_jax.errors import EventGemError
from weights_convert.core import ConversionError, convert, load_torch_checkpoint, sha256_file, to_numpy_state_dict

NAME = "depthanyevent"
HELP = "Depth AnyEvent (DAv2 / RecDAv2, DINOv2 ViT + DPT head) checkpoint -> eventgem-jax weights"

# Stored by the reference but never used in its forward pass.
SKIP = [
    r"pretrained\.mask_token",  # masked-image-modelling token (training only)
    r"depth_head\.scratch\.refinenet4\.resConfUnit1\..*",  # refinenet4 gets one input: RCU1 never runs
]


def add_arguments(p) -> None:
    pass


def _module_kinds(model) -> dict:
    from flax import nnx

    from eventgem_jax.models.depthanyevent import ConvTranspose

    kinds = {}
    for path, node in nnx.graph.iter_graph(model):
        if isinstance(node, ConvTranspose):
            kinds[tuple(path)] = "conv_transpose"
        elif isinstance(node, nnx.Conv):
            kinds[tuple(path)] = "conv"
        elif isinstance(node, nnx.Linear):
            kinds[tuple(path)] = "linear"
        elif isinstance(node, nnx.LayerNorm):
            kinds[tuple(path)] = "norm"
    return kinds


def build_table(cfg):
    """(table flax path -> (torch key, rule), expected flax path -> shape) for ``cfg``."""
    from eventgem_jax.models.depthanyevent import SPEC

    return table_for(SPEC.abstract(cfg))


def table_for(model):
    """The identity table of any module built from this package's layers (abstract is fine):
    the torch key is the dotted attribute path, with ``kernel``/``scale`` named ``weight``."""
    from flax import nnx

    kinds = _module_kinds(model)
    table, expected = {}, {}
    for path, var in nnx.to_flat_state(nnx.state(model, nnx.Param)):
        path = tuple(path)
        expected[path] = tuple(var.shape)
        owner, leaf = path[:-1], path[-1]
        kind = kinds.get(owner)
        name = {"kernel": "weight", "scale": "weight"}.get(leaf, leaf) if kind else leaf
        rule = kind if (leaf == "kernel" and kind in ("conv", "linear", "conv_transpose")) else "identity"
        table[path] = (".".join(str(p) for p in owner + (name,)), rule)
    return table, expected


def read_config(obj, src):
    from eventgem_jax.models.depthanyevent import DepthAnyEventConfig

    if not isinstance(obj, dict) or "state_dict" not in obj:
        got = sorted(map(str, obj))[:8] if isinstance(obj, dict) else type(obj).__name__
        raise ConversionError(f"{src}: not a Depth AnyEvent checkpoint (expected a dict with 'config' and "
                              f"'state_dict', got keys {got})")
    config = obj.get("config")
    if not isinstance(config, dict) or not isinstance(config.get("model"), dict):
        raise ConversionError(f"{src}: the checkpoint has no embedded config['model'] (the encoder size and "
                              f"variant are known only from it)")
    try:
        return DepthAnyEventConfig.from_reference(config["model"])
    except EventGemError as exc:
        raise ConversionError(f"{src}: {exc}") from None


def convert_file(src):
    """Returns (params nested dict, DepthAnyEventConfig) for an authors' checkpoint file."""
    obj = load_torch_checkpoint(src)
    cfg = read_config(obj, src)
    sd = to_numpy_state_dict(obj, src, containers=("state_dict",))
    if not any(k.startswith("pretrained.") for k in sd) or not any(k.startswith("depth_head.") for k in sd):
        raise ConversionError(f"{src}: checkpoint for another model: no 'pretrained.*' / 'depth_head.*' keys "
                              f"(first keys: {sorted(sd)[:4]})")
    table, expected = build_table(cfg)
    variant = "RecDAv2" if cfg.recurrent else "DAv2"
    params = convert(sd, table, expected, ignore=SKIP, what=f"{src} ({variant} {cfg.encoder})")
    return params, cfg


def run(args) -> None:
    from eventgem_jax.models.depthanyevent import SPEC

    params, cfg = convert_file(args.src)
    SPEC.save(args.dst, params, cfg, source=os.path.abspath(args.src), source_sha256=sha256_file(args.src),
              overwrite=args.overwrite)
    variant = "RecDAv2" if cfg.recurrent else "DAv2"
    print(f"wrote {args.dst}: Depth AnyEvent {variant} ({cfg.encoder}, {cfg.activation})")
