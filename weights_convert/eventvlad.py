"""``python -m weights_convert eventvlad-denoiser|eventvlad-netvlad SRC DST``: EventVLAD's two checkpoints.

* ``eventvlad-denoiser``: Event-LAB's ``baselines/EventVLAD/denoiser_brisbane`` (or
  ``denoiser_carla``), a bare ``EventDenoiser`` state dict saved from ``nn.DataParallel``
  (every key ``module.``-prefixed; a ``{"state_dict": ...}`` wrapper or unprefixed keys are
  accepted too, as Event-LAB's script accepts them). Event-LAB loads it with
  ``strict=False``, so a wrong file leaves random layers silently; here every key is
  mapped or the conversion fails listing what is missing, unexpected or mis-shaped.
* ``eventvlad-netvlad``: ``vgg16_eventvlad.tar``, ``{"state_dict": sd, ...}`` in
  pytorch-NetVlad's naming (``encoder.<MatConvNet VGG16 layer>``, ``pool.centroids``,
  ``pool.conv.weight``, ``pool.lastfc.weight``); other top-level entries (epoch, optimizer,
  ...) are ignored. (K, D) come from ``pool.centroids``. The file has no
  ``pool.conv.bias``: a zero bias is written in its place, exactly as Event-LAB's loader
  synthesises it (a bias present in the file is used). Event-LAB's own module naming
  (``embed_net.base_model.*`` / ``embed_net.net_vlad.*``) is renamed to the same two roots.

Each table maps every Flax path to its torch key by name (the NNX attributes mirror the
torch tree): ``kernel`` -> ``weight`` (conv OIHW -> HWIO, linear transposed); the one
renaming is the DnCNN's ``mid_layer[j]`` -> ``mid_layer.{2j}`` (torch's Sequential
interleaves the LeakyReLUs).
"""

from __future__ import annotations

import types

import jax
import numpy as np

from weights_convert.core import (
    ConversionError,
    convert,
    load_torch_checkpoint,
    sha256_file,
    strip_prefixes,
    to_numpy_state_dict,
)

DENOISER_ROOTS = ("ReconNet.", "ErrorNet.")
VLAD_ROOTS = ("encoder.", "pool.")
VLAD_RENAMES = (("embed_net.base_model.", "encoder."), ("embed_net.net_vlad.", "pool."))
CONV_BIAS = "pool.conv.bias"


def _kinds(sd) -> str:
    roots = sorted({k.split(".")[0] for k in sd})
    return ", ".join(roots[:6]) + (" ..." if len(roots) > 6 else "")


def _table(shapes: dict, rename=None) -> tuple[dict, dict]:
    """(table, expected) from the model's parameter shapes: identity names, kernel rules."""
    table, expected = {}, {}
    for path, leaf in jax.tree_util.tree_flatten_with_path(shapes)[0]:
        keys = tuple(str(p.key) for p in path)
        torch_keys = list(rename(keys) if rename else keys)
        if keys[-1] == "kernel":
            torch_keys[-1], rule = "weight", ("conv" if len(leaf.shape) == 4 else "linear")
        else:
            rule = "identity"
        table[keys] = (".".join(torch_keys), rule)
        expected[keys] = tuple(leaf.shape)
    return table, expected


def _dncnn_names(keys):
    # ErrorNet.mid_layer[j] is torch's mid_layer.{2j}: the Sequential holds conv, LeakyReLU, ...
    if len(keys) > 2 and keys[0] == "ErrorNet" and keys[1] == "mid_layer":
        return keys[:2] + (str(2 * int(keys[2])),) + keys[3:]
    return keys


# --------------------------------------------------------------------------- denoiser


def convert_denoiser_state_dict(sd: dict, *, what: str = "checkpoint") -> tuple[dict, object]:
    """Torch state dict (numpy arrays) -> (nested float32 params, DenoiserConfig)."""
    from eventgem_jax.models.eventvlad_denoiser import SPEC, DenoiserConfig

    sd = strip_prefixes(sd, ("module.",))
    if any(k.startswith(VLAD_ROOTS) for k in sd):
        raise ConversionError(f"{what}: this is EventVLAD's VGG16 + NetVLAD checkpoint (keys {_kinds(sd)}), not "
                              f"the denoiser: convert it with 'python -m weights_convert eventvlad-netvlad'")
    if not any(k.startswith(DENOISER_ROOTS) for k in sd):
        raise ConversionError(f"{what}: not an EventVLAD denoiser checkpoint (no 'ReconNet.*' / 'ErrorNet.*' keys; "
                              f"key roots: {_kinds(sd)})")
    cfg = DenoiserConfig()
    table, expected = _table(SPEC.param_shapes(cfg), _dncnn_names)
    nested = convert(sd, table, expected, what=f"{what} (EventVLAD denoiser)")
    return jax.tree.map(lambda a: a.astype(np.float32), nested), cfg


def run_denoiser(args) -> None:
    from eventgem_jax.models.eventvlad_denoiser import SPEC

    sd = to_numpy_state_dict(load_torch_checkpoint(args.src), args.src, containers=("state_dict",))
    params, cfg = convert_denoiser_state_dict(sd, what=args.src)
    SPEC.save(args.dst, params, cfg, source=str(args.src), source_sha256=sha256_file(args.src),
              overwrite=args.overwrite)
    n = sum(int(np.prod(a.shape)) for a in jax.tree.leaves(params))
    print(f"wrote {args.dst}: EventVLAD denoiser, {len(jax.tree.leaves(params))} arrays, {n:,} values")


# --------------------------------------------------------------------------- VGG16 + NetVLAD


def convert_vlad_state_dict(sd: dict, *, what: str = "checkpoint") -> tuple[dict, object]:
    """Torch state dict (numpy arrays) -> (nested float32 params, VladConfig)."""
    from eventgem_jax.models.eventvlad import SPEC, VladConfig

    sd = strip_prefixes(sd, ("module.",))
    renamed = {}
    for k, v in sd.items():
        for old, new in VLAD_RENAMES:
            if k.startswith(old):
                k = new + k[len(old):]
        if k in renamed:
            raise ConversionError(f"{what}: key {k!r} appears twice (under two namings)")
        renamed[k] = v
    sd = renamed
    if any(k.startswith(DENOISER_ROOTS) for k in sd):
        raise ConversionError(f"{what}: this is EventVLAD's denoiser checkpoint (keys {_kinds(sd)}), not the "
                              f"VGG16 + NetVLAD one: convert it with 'python -m weights_convert eventvlad-denoiser'")
    if not any(k.startswith("encoder.") for k in sd) or not any(k.startswith("pool.") for k in sd):
        raise ConversionError(f"{what}: not an EventVLAD VGG16 + NetVLAD checkpoint (expected 'encoder.*' and "
                              f"'pool.*' keys; key roots: {_kinds(sd)})")
    cent = sd.get("pool.centroids")
    if cent is None or np.ndim(cent) != 2:
        raise ConversionError(f"{what}: 'pool.centroids' (K, D) is missing or not 2-D "
                              f"(got shape {None if cent is None else np.shape(cent)})")
    cfg = VladConfig(num_clusters=int(cent.shape[0]), dim=int(cent.shape[1]))
    if CONV_BIAS not in sd:  # Event-LAB's loader synthesises the same zero bias
        sd = {**sd, CONV_BIAS: np.zeros(cfg.num_clusters, np.float32)}
    table, expected = _table(SPEC.param_shapes(cfg))
    nested = convert(sd, table, expected, what=f"{what} (EventVLAD VGG16 + NetVLAD)")
    return jax.tree.map(lambda a: a.astype(np.float32), nested), cfg


def run_vlad(args) -> None:
    from eventgem_jax.models.eventvlad import SPEC

    obj = load_torch_checkpoint(args.src)
    sd = to_numpy_state_dict(obj, args.src, containers=("state_dict", "model_state_dict"))
    params, cfg = convert_vlad_state_dict(sd, what=args.src)
    SPEC.save(args.dst, params, cfg, source=str(args.src), source_sha256=sha256_file(args.src),
              overwrite=args.overwrite)
    n = sum(int(np.prod(a.shape)) for a in jax.tree.leaves(params))
    print(f"wrote {args.dst}: EventVLAD VGG16 + NetVLAD (K={cfg.num_clusters}, D={cfg.dim}), "
          f"{len(jax.tree.leaves(params))} arrays, {n:,} values")


def _no_arguments(p) -> None:
    pass


COMMANDS = [
    types.SimpleNamespace(NAME="eventvlad-denoiser", run=run_denoiser, add_arguments=_no_arguments,
                          HELP="EventVLAD's event denoiser (Event-LAB baselines/EventVLAD/denoiser_brisbane)"),
    types.SimpleNamespace(NAME="eventvlad-netvlad", run=run_vlad, add_arguments=_no_arguments,
                          HELP="EventVLAD's VGG16 + NetVLAD (Event-LAB vgg16_eventvlad.tar)"),
]
