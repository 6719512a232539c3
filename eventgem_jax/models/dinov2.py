"""DINOv2 ViT/14 encoder (Oquab et al. 2023) as Depth-Anything-V2 ships it, in Flax NNX.

Conventions: images NHWC float32 (already ImageNet-normalised), tokens (B, N, D) with the
class token first and patch tokens row-major over the (H/14, W/14) grid. Attribute names
mirror the PyTorch module tree of Depth-Anything-V2's ``dinov2.py`` (``blocks[i].attn.qkv``,
``ls1.gamma``, ``norm``), so the converter is an identity table plus transposes.

The reference interpolates the 37x37 position-embedding grid at run time for every input
size with ``F.interpolate(scale_factor=((h + 0.1) / 37, (w + 0.1) / 37), mode='bicubic')``
in float32; :func:`interpolate_pos_embed` reproduces it bit for bit under ``jit`` (torch's
bicubic kernel and its scale-factor coordinate rule; tests/test_resize.py). It runs inside
the compiled forward on every call (a 37x37x384 resize: negligible next to the ViT).
"""

from __future__ import annotations

import dataclasses
import math

import jax
import jax.numpy as jnp
from flax import nnx

from eventgem_jax.errors import EventGemError
from eventgem_jax.frames.resize import resize_bicubic
from eventgem_jax.models.layers import Attention, gelu

# name -> (embed_dim, depth, num_heads): Depth-Anything-V2's DINOv2 sizes.
ENCODERS = {
    "vits": (384, 12, 6),
    "vitb": (768, 12, 12),
    "vitl": (1024, 24, 16),
}


@dataclasses.dataclass(frozen=True, kw_only=True)
class DINOv2Config:
    """DINOv2 numerics as the reference builds them (``vit_small`` etc., img_size 518)."""

    embed_dim: int = 384
    depth: int = 12
    num_heads: int = 6
    mlp_ratio: float = 4.0
    patch_size: int = 14
    in_chans: int = 3
    img_size: int = 518  # the pos_embed grid is (img_size // patch_size) ** 2
    layer_norm_eps: float = 1e-6
    interpolate_offset: float = 0.1
    qkv_bias: bool = True

    @classmethod
    def named(cls, encoder: str, **overrides) -> DINOv2Config:
        if encoder not in ENCODERS:
            raise EventGemError(f"unknown DINOv2 encoder {encoder!r}; expected one of {sorted(ENCODERS)}")
        d, n, h = ENCODERS[encoder]
        return cls(embed_dim=d, depth=n, num_heads=h, **overrides)

    @property
    def grid(self) -> int:
        return self.img_size // self.patch_size


def interpolate_pos_embed(pos_embed: jax.Array, grid_hw: tuple[int, int], *, img_hw: tuple[int, int],
                          offset: float = 0.1) -> jax.Array:
    """DINOv2's ``interpolate_pos_encoding`` for a (gh, gw) patch grid.

    Returned unchanged when the grid already has as many patches and the image is square
    (the reference's test compares pixel sizes there, not patch counts).
    """
    n = pos_embed.shape[1] - 1
    gh, gw = grid_hw
    if gh * gw == n and img_hw[0] == img_hw[1]:
        return pos_embed
    side = math.sqrt(n)
    if int(side) ** 2 != n:
        raise EventGemError(f"pos_embed has {n} patch positions, not a square grid")
    dim = pos_embed.shape[-1]
    cls_pos, patch_pos = pos_embed[:, :1], pos_embed[:, 1:]
    grid = patch_pos.reshape(1, int(side), int(side), dim)
    sf = (float(gh + offset) / side, float(gw + offset) / side)
    grid = resize_bicubic(grid, scale_factor=sf)
    if grid.shape[1:3] != (gh, gw):
        raise EventGemError(f"pos_embed interpolation gave a {grid.shape[1:3]} grid, expected {(gh, gw)}")
    return jnp.concatenate([cls_pos, grid.reshape(1, gh * gw, dim)], axis=1)


class PatchEmbed(nnx.Module):
    def __init__(self, cfg: DINOv2Config, *, rngs: nnx.Rngs):
        p = cfg.patch_size
        self.proj = nnx.Conv(cfg.in_chans, cfg.embed_dim, (p, p), strides=(p, p), padding="VALID", rngs=rngs)

    def __call__(self, x):
        y = self.proj(x)
        return y.reshape(y.shape[0], -1, y.shape[-1])


class LayerScale(nnx.Module):
    def __init__(self, dim: int):
        self.gamma = nnx.Param(jnp.ones((dim,), jnp.float32))

    def __call__(self, x):
        return x * self.gamma[...]


class Mlp(nnx.Module):
    def __init__(self, cfg: DINOv2Config, *, rngs: nnx.Rngs):
        hidden = int(cfg.embed_dim * cfg.mlp_ratio)
        self.fc1 = nnx.Linear(cfg.embed_dim, hidden, rngs=rngs)
        self.fc2 = nnx.Linear(hidden, cfg.embed_dim, rngs=rngs)

    def __call__(self, x):
        return self.fc2(gelu(self.fc1(x)))  # nn.GELU() is exact


class Block(nnx.Module):
    def __init__(self, cfg: DINOv2Config, *, rngs: nnx.Rngs):
        d, eps = cfg.embed_dim, cfg.layer_norm_eps
        self.norm1 = nnx.LayerNorm(d, epsilon=eps, rngs=rngs)
        # Query halves where the backend policy asks for them (layers.attention).
        self.attn = Attention(cfg.embed_dim, cfg.num_heads, qkv_bias=cfg.qkv_bias, split_queries=True, rngs=rngs)
        self.ls1 = LayerScale(d)
        self.norm2 = nnx.LayerNorm(d, epsilon=eps, rngs=rngs)
        self.mlp = Mlp(cfg, rngs=rngs)
        self.ls2 = LayerScale(d)

    def __call__(self, x):
        x = x + self.ls1(self.attn(self.norm1(x)))
        return x + self.ls2(self.mlp(self.norm2(x)))


class DinoVisionTransformer(nnx.Module):
    """DINOv2 backbone; :meth:`get_intermediate_layers` is what Depth-Anything-V2 calls.

    ``mask_token`` (training only) is not built; the converter skips it by name.
    """

    def __init__(self, cfg: DINOv2Config, *, rngs: nnx.Rngs):
        self.cfg = cfg
        d = cfg.embed_dim
        self.patch_embed = PatchEmbed(cfg, rngs=rngs)
        self.cls_token = nnx.Param(jnp.zeros((1, 1, d), jnp.float32))
        self.pos_embed = nnx.Param(jnp.zeros((1, cfg.grid ** 2 + 1, d), jnp.float32))
        self.blocks = nnx.List([Block(cfg, rngs=rngs) for _ in range(cfg.depth)])
        self.norm = nnx.LayerNorm(d, epsilon=cfg.layer_norm_eps, rngs=rngs)

    def prepare_tokens(self, x: jax.Array) -> jax.Array:
        b, h, w, c = x.shape
        p = self.cfg.patch_size
        if c != self.cfg.in_chans:
            raise EventGemError(f"DINOv2 expects {self.cfg.in_chans} input channels, got an input of shape {x.shape}")
        if h < p or w < p:
            raise EventGemError(f"input {h}x{w} is smaller than one {p}x{p} patch")
        if h % p or w % p:
            raise EventGemError(f"input {h}x{w} is not a multiple of the patch size {p} (resize it first)")
        tokens = self.patch_embed(x)
        cls = jnp.broadcast_to(self.cls_token[...], (b, 1, tokens.shape[-1]))
        tokens = jnp.concatenate([cls, tokens], axis=1)
        pos = interpolate_pos_embed(self.pos_embed[...], (h // p, w // p), img_hw=(h, w),
                                    offset=self.cfg.interpolate_offset)
        return tokens + pos

    def get_intermediate_layers(self, x: jax.Array, indices: tuple[int, ...]):
        """Patch tokens and class token of the blocks ``indices``, each after the final norm.

        Returns:
            tuple of (patch tokens (B, N, D), class token (B, D)), one per index.
        """
        if max(indices) >= len(self.blocks) or min(indices) < 0:
            raise EventGemError(f"tap indices {indices} outside 0..{len(self.blocks) - 1}")
        t = self.prepare_tokens(x)
        out = []
        for i, blk in enumerate(self.blocks):
            t = blk(t)
            if i in indices:
                out.append(t)
            if i >= max(indices):
                break
        out = [self.norm(o) for o in out]
        return tuple((o[:, 1:], o[:, 0]) for o in out)
