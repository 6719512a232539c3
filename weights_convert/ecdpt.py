"""``python -m weights_convert ecdpt pr.pt DIR``: the ECDPT ViT checkpoint EventGeM uses.

The authors' ``pr.pt`` is ``{"checkpoint": state_dict, ...}`` (``model`` / ``state_dict``
containers and a bare state dict are accepted too) from ECDPT's MoCo-style pre-training
wrapper: the query encoder under ``encoder_q.`` (possibly behind DDP's ``module.``), plus
a momentum encoder, projection heads and predictors EventGeM never reads. Those extras
are skipped by an explicit list (:data:`IGNORE`); anything else left over, every
missing weight and every shape mismatch is an error. ``pos_embed`` (MoCo-v3's sin-cos
table, halves swapped relative to ECDPT's own) is always taken from the file.

The model's size is read from the tensor shapes (embed dim, depth, MLP width, patch,
grid, prefix tokens); the head count cannot be, and is ``--num-heads`` (default 12, what
``vit_contrastive_patch16_small`` builds: head dim 32).
"""

from __future__ import annotations

import math
import re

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

NAME = "ecdpt"
HELP = "ECDPT ViT-S/16 (EventGeM's global descriptor), e.g. eventgem/ckpt/pr.pt"

CONTAINERS = ("checkpoint", "model", "state_dict")
PREFIXES = ("module.", "encoder_q.")
# Known extras of the pre-training wrapper (names after stripping PREFIXES), skipped on purpose.
IGNORE = (
    r"encoder_k\..*",  # momentum encoder (a full copy)
    r"(event|image)_head\..*",  # encoder_q projection heads
    r"pred\d*\..*",  # predictors
    r"to_event\..*",
    r"head\..*",  # classification head of the wrapper
)


def add_arguments(p) -> None:
    p.add_argument("--num-heads", type=int, default=12,
                   help="attention heads (not stored in the file; default 12, head dim 32, as ECDPT)")


def infer_config(sd: dict, *, num_heads: int = 12, what: str = "checkpoint"):
    """An :class:`EcdptConfig` from the shapes of a stripped ECDPT state dict."""
    from eventgem_jax.models.ecdpt import EcdptConfig

    need = ("patch_embed.proj.weight", "pos_embed", "tokens", "blocks.0.mlp.fc1.weight")
    absent = [k for k in need if k not in sd]
    if absent:
        sample = sorted(sd)[:6]
        raise ConversionError(f"{what}: not an ECDPT ViT checkpoint (no {', '.join(absent)}; "
                              f"its keys start {sample})")
    w = sd["patch_embed.proj.weight"]
    if w.ndim != 4 or w.shape[2] != w.shape[3]:
        raise ConversionError(f"{what}: patch_embed.proj.weight has shape {tuple(w.shape)}, "
                              f"expected (embed, in_chans, patch, patch)")
    embed, in_chans, patch = int(w.shape[0]), int(w.shape[1]), int(w.shape[2])
    pos = sd["pos_embed"]
    n = int(pos.shape[1]) if pos.ndim == 3 else -1
    grid = math.isqrt(max(n, 0))
    if n <= 0 or grid * grid != n:
        raise ConversionError(f"{what}: pos_embed has shape {tuple(pos.shape)}; ECDPT's covers a square grid of "
                              f"patches only (1, 196, {embed}) - is this another ViT layout?")
    tok = sd["tokens"]
    if tok.ndim != 3:
        raise ConversionError(f"{what}: tokens has shape {tuple(tok.shape)}, expected (1, n_prefix, embed)")
    depth = len({int(m.group(1)) for k in sd if (m := re.fullmatch(r"blocks\.(\d+)\..*", k))})
    if num_heads <= 0 or embed % num_heads:
        raise ConversionError(f"--num-heads {num_heads} does not divide the embedding width {embed}")
    return EcdptConfig(img_size=grid * patch, patch_size=patch, in_chans=in_chans, embed_dim=embed, depth=depth,
                       num_heads=num_heads, mlp_dim=int(sd["blocks.0.mlp.fc1.weight"].shape[0]),
                       qkv_bias="blocks.0.attn.qkv.bias" in sd, num_prefix_tokens=int(tok.shape[1]))


def table(cfg) -> dict[tuple, tuple[str, str]]:
    """Flax path -> (torch key, rule) for every backbone weight (GeM's p is not in the file)."""
    t = {
        ("backbone", "tokens"): ("tokens", "identity"),
        ("backbone", "pos_embed"): ("pos_embed", "identity"),
        ("backbone", "patch_embed", "proj", "kernel"): ("patch_embed.proj.weight", "conv"),
        ("backbone", "patch_embed", "proj", "bias"): ("patch_embed.proj.bias", "identity"),
        ("backbone", "norm", "scale"): ("norm.weight", "identity"),
        ("backbone", "norm", "bias"): ("norm.bias", "identity"),
    }
    for i in range(cfg.depth):
        b = ("backbone", "blocks", str(i))
        for norm in ("norm1", "norm2"):
            t[b + (norm, "scale")] = (f"blocks.{i}.{norm}.weight", "identity")
            t[b + (norm, "bias")] = (f"blocks.{i}.{norm}.bias", "identity")
        for mod in ("attn.qkv", "attn.proj", "mlp.fc1", "mlp.fc2"):
            path = b + tuple(mod.split("."))
            t[path + ("kernel",)] = (f"blocks.{i}.{mod}.weight", "linear")
            if mod != "attn.qkv" or cfg.qkv_bias:
                t[path + ("bias",)] = (f"blocks.{i}.{mod}.bias", "identity")
    return t


def convert_state_dict(sd: dict[str, np.ndarray], *, num_heads: int = 12, what: str = "checkpoint"):
    """(params, config) from a raw ECDPT state dict (prefixes not yet stripped)."""
    from eventgem_jax.models.ecdpt import SPEC

    sd = strip_prefixes(sd, PREFIXES)
    cfg = infer_config(sd, num_heads=num_heads, what=what)
    expected = {tuple(k.key for k in path): tuple(leaf.shape)
                for path, leaf in jax.tree_util.tree_flatten_with_path(SPEC.param_shapes(cfg))[0]
                if path[0].key == "backbone"}
    params = convert({k: v.astype(np.float32) if v.dtype.kind == "f" else v for k, v in sd.items()},
                     table(cfg), expected, ignore=IGNORE, what=what)
    params["gem"] = {"p": np.asarray(cfg.gem_p, np.float32)}
    return params, cfg


def run(args) -> None:
    from eventgem_jax.models.ecdpt import SPEC

    obj = load_torch_checkpoint(args.src)
    sd = to_numpy_state_dict(obj, args.src, CONTAINERS)
    params, cfg = convert_state_dict(sd, num_heads=args.num_heads, what=args.src)
    SPEC.save(args.dst, params, cfg, source=str(args.src), source_sha256=sha256_file(args.src),
              overwrite=args.overwrite)
    n = sum(int(np.size(a)) for a in _leaves(params))
    print(f"wrote {args.dst}: ECDPT depth {cfg.depth}, width {cfg.embed_dim}, {cfg.num_heads} heads, "
          f"{n:,} parameters")


def _leaves(tree):
    if isinstance(tree, dict):
        for v in tree.values():
            yield from _leaves(v)
    else:
        yield tree
