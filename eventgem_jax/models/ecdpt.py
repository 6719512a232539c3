"""ECDPT ViT-S/16 backbone + learnable GeM: EventGeM's global descriptor, in Flax NNX.

Conventions (see ``shared/docs/reference-facts.md``, "Global stage"):

* Input: NHWC ``(B, 224, 224, 2)`` in [-1, 1] (``representations.ecdpt_input``).
* Patch embedding: a 16x16 stride-16 convolution, tokens in row-major order; the
  patch-only ``pos_embed`` (1, 196, D) is added *before* the two learned prefix
  ``tokens`` (1, 2, D) are prepended (prefix tokens carry no position).
* 12 pre-norm blocks: ``x + attn(norm1(x))``, ``x + mlp(norm2(x))``; LayerNorm eps 1e-6
  with the two-pass variance torch uses; 12 heads of 32 (not timm's ViT-S 6); fused
  qkv laid out as [q | k | v] row blocks, each head 32 consecutive features; exact
  (erf) GELU; no LayerScale, no dropout.
* Features: the final norm of the last block, prefix tokens dropped, as a
  ``(B, 14, 14, D)`` grid.
* Descriptor: GeM, ``mean(clamp(x, 1e-6) ** p) ** (1 / p)`` over the grid with p
  learnable (init 5.0, the paper's fixed value), then L2 normalisation (eps 1e-12,
  as ``F.normalize``).

Attribute names mirror the PyTorch module tree (``patch_embed.proj``, ``tokens``,
``pos_embed``, ``blocks[i].attn.qkv``, ``mlp.fc1``, ``norm``), so the converter's table
is the identity plus a transpose rule.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
from flax import nnx

from eventgem_jax.checkpoint import ModelConfig, ModelSpec
from eventgem_jax.errors import EventGemError
from eventgem_jax.models.gem import GeM, l2_normalize
from eventgem_jax.models.layers import Attention, gelu

MODEL_NAME = "ecdpt"


@dataclasses.dataclass(frozen=True, kw_only=True)
class EcdptConfig(ModelConfig):
    """The ECDPT ViT + GeM configuration; defaults are EventGeM 0.1.0's numerics.

    Hashable (frozen), so it can be a static jit argument.
    """

    img_size: int = 224
    patch_size: int = 16
    in_chans: int = 2
    embed_dim: int = 384
    depth: int = 12
    num_heads: int = 12
    mlp_dim: int = 1536
    qkv_bias: bool = True
    num_prefix_tokens: int = 2
    ln_eps: float = 1e-6
    gelu_approximate: bool = False
    gem_p: float = 5.0
    gem_eps: float = 1e-6
    l2_eps: float = 1e-12

    def __post_init__(self):
        if self.img_size % self.patch_size:
            raise EventGemError(f"img_size {self.img_size} is not a multiple of patch_size {self.patch_size}")
        if self.embed_dim % self.num_heads:
            raise EventGemError(f"embed_dim {self.embed_dim} is not divisible by num_heads {self.num_heads}")
        for name in ("img_size", "patch_size", "in_chans", "embed_dim", "depth", "num_heads", "mlp_dim"):
            if getattr(self, name) <= 0:
                raise EventGemError(f"EcdptConfig.{name} must be positive, got {getattr(self, name)}")
        if not self.gem_p > 0:
            raise EventGemError(f"gem_p must be positive, got {self.gem_p}")

    @property
    def grid(self) -> int:
        return self.img_size // self.patch_size

    @property
    def num_patches(self) -> int:
        return self.grid * self.grid

    @property
    def head_dim(self) -> int:
        return self.embed_dim // self.num_heads


class Fixed(nnx.Variable):
    """A weight loaded from the checkpoint but never trained (ECDPT freezes ``pos_embed``)."""


# --------------------------------------------------------------------------- pure maths


# --------------------------------------------------------------------------- modules


def _layer_norm(dim: int, cfg: EcdptConfig, rngs):
    # use_fast_variance=False: torch's two-pass variance, not E[x^2] - E[x]^2.
    return nnx.LayerNorm(dim, epsilon=cfg.ln_eps, use_fast_variance=False, rngs=rngs)


class PatchEmbed(nnx.Module):
    def __init__(self, cfg: EcdptConfig, *, rngs: nnx.Rngs):
        p = cfg.patch_size
        self.proj = nnx.Conv(cfg.in_chans, cfg.embed_dim, (p, p), strides=(p, p), padding="VALID", rngs=rngs)

    def __call__(self, x: jax.Array) -> jax.Array:
        y = self.proj(x)
        return y.reshape(y.shape[0], -1, y.shape[-1])  # row-major, as torch flatten(2)


class Mlp(nnx.Module):
    def __init__(self, cfg: EcdptConfig, *, rngs: nnx.Rngs):
        self.fc1 = nnx.Linear(cfg.embed_dim, cfg.mlp_dim, rngs=rngs)
        self.fc2 = nnx.Linear(cfg.mlp_dim, cfg.embed_dim, rngs=rngs)
        self.approximate = cfg.gelu_approximate

    def __call__(self, x):
        return self.fc2(gelu(self.fc1(x), approximate=self.approximate))


class Block(nnx.Module):
    def __init__(self, cfg: EcdptConfig, *, rngs: nnx.Rngs):
        self.norm1 = _layer_norm(cfg.embed_dim, cfg, rngs)
        self.attn = Attention(cfg.embed_dim, cfg.num_heads, qkv_bias=cfg.qkv_bias, rngs=rngs)
        self.norm2 = _layer_norm(cfg.embed_dim, cfg, rngs)
        self.mlp = Mlp(cfg, rngs=rngs)

    def __call__(self, x):
        x = x + self.attn(self.norm1(x))
        return x + self.mlp(self.norm2(x))


class EcdptViT(nnx.Module):
    """The ECDPT encoder as EventGeM 0.1.0 runs it (its manual loop, not ``forward``)."""

    def __init__(self, cfg: EcdptConfig, *, rngs: nnx.Rngs):
        self.cfg = cfg
        d = cfg.embed_dim
        self.patch_embed = PatchEmbed(cfg, rngs=rngs)
        init = jax.nn.initializers.normal(0.02)
        self.tokens = nnx.Param(init(rngs.params(), (1, cfg.num_prefix_tokens, d)))
        # Placeholder only: the real table (MoCo-v3's sin-cos) always comes from the checkpoint.
        self.pos_embed = Fixed(init(rngs.params(), (1, cfg.num_patches, d)))
        self.blocks = nnx.List([Block(cfg, rngs=rngs) for _ in range(cfg.depth)])
        self.norm = _layer_norm(d, cfg, rngs)

    def check_input(self, x) -> None:
        c = self.cfg
        want = (c.img_size, c.img_size, c.in_chans)
        if x.ndim != 4 or tuple(x.shape[1:]) != want:
            raise EventGemError(f"ECDPT expects window batches of shape (n, {want[0]}, {want[1]}, {want[2]}) "
                                f"(NHWC ecdpt-input frames), got {tuple(x.shape)}")

    def embed(self, x):
        """Patch embedding (B, N, D) and the block-0 input (B, P + N, D)."""
        pe = self.patch_embed(x)
        t = pe + self.pos_embed[...]
        tok = jnp.broadcast_to(self.tokens[...], (x.shape[0],) + self.tokens.shape[1:])
        return pe, jnp.concatenate([tok.astype(t.dtype), t], axis=1)

    def __call__(self, x: jax.Array, *, intermediates: bool = False):
        """Patch-token features (B, grid, grid, D); with ``intermediates`` also a dict of
        ``patch_embed_out``, ``x_embed``, ``block0_out``, ``prefix_tokens_out``, ``patch_tokens``."""
        self.check_input(x)
        pe, h = self.embed(x)
        inter = {"patch_embed_out": pe, "x_embed": h}
        for i, blk in enumerate(self.blocks):
            h = blk(h)
            if i == 0:
                inter["block0_out"] = h
        h = self.norm(h)
        n_pre = self.cfg.num_prefix_tokens
        patches = h[:, n_pre:]
        g = self.cfg.grid
        feats = patches.reshape(x.shape[0], g, g, -1)
        if not intermediates:
            return feats
        inter.update(prefix_tokens_out=h[:, :n_pre], patch_tokens=patches)
        return feats, inter


class EcdptGeM(nnx.Module):
    """The global stage: ECDPT backbone -> GeM -> L2; ``__call__`` gives (B, D) descriptors."""

    def __init__(self, cfg: EcdptConfig = EcdptConfig(), *, rngs: nnx.Rngs | None = None):
        rngs = rngs if rngs is not None else nnx.Rngs(0)
        self.cfg = cfg
        self.backbone = EcdptViT(cfg, rngs=rngs)
        self.gem = GeM(cfg.gem_p, cfg.gem_eps)

    def __call__(self, x: jax.Array) -> jax.Array:
        return l2_normalize(self.gem(self.backbone(x)), self.cfg.l2_eps)

    def intermediates(self, x) -> dict:
        """Every stage the golden fixture records, plus ``gem`` and ``gem_l2``."""
        feats, inter = self.backbone(x, intermediates=True)
        inter["gem"] = self.gem(feats)
        inter["gem_l2"] = l2_normalize(inter["gem"], self.cfg.l2_eps)
        return inter


# --------------------------------------------------------------------------- weights


SPEC = ModelSpec(name=MODEL_NAME, config=EcdptConfig, build=EcdptGeM, small=EcdptConfig(depth=2), label="ECDPT",
                 convert="python -m weights_convert ecdpt SRC DIR", bfloat16="cast")
load = SPEC.load  # (model, meta) from a folder written by ``python -m weights_convert ecdpt`` (no torch needed)


def flops_per_window(cfg: EcdptConfig) -> float:
    """Multiply-add FLOPs (2 per MAC) of one forward pass, matmuls and convolution only."""
    n = cfg.num_patches + cfg.num_prefix_tokens
    d, m = cfg.embed_dim, cfg.mlp_dim
    per_block = 2 * n * d * 3 * d + 2 * 2 * n * n * d + 2 * n * d * d + 2 * 2 * n * d * m
    patch = 2 * cfg.num_patches * d * cfg.in_chans * cfg.patch_size ** 2
    return float(cfg.depth * per_block + patch)


__all__ = [
    "MODEL_NAME",
    "EcdptConfig",
    "EcdptGeM",
    "EcdptViT",
    "SPEC",
    "flops_per_window",
    "load",
]
