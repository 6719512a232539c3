"""SuperEvent (Burkhardt et al., ethz-mrl/SuperEvent @ 7d71ec5) in Flax NNX.

RVT MaxViT backbone (3 stages) -> YOLOX PAFPN neck -> detector head (65 logits per 8x8
cell) and descriptor head (256-d coarse grid). Inference only: BatchNorm uses its running
statistics and no dropout / drop-path exists (both are 0 in the shipped config).

Conventions: NHWC everywhere. Input (B, H, W, 10) in [0, 1] with H and W multiples of
:meth:`SuperEventConfig.input_multiple` (40). Outputs at stride 8 (``grid_size``):
``logits`` (B, H/8, W/8, 65), ``descriptors_raw`` (B, H/8, W/8, 256) and the full-resolution
``prob`` (B, H, W) (softmax, dustbin dropped, pixel shuffle). The dense x8 descriptor map is
never built here: :mod:`eventgem_jax.stages.keypoints` samples the coarse grid at the keypoints.

Attribute names mirror the torch module tree (``backbone.stages[i].att_blocks[j].att_window
.self_attn.qkv``, ``fpn.C3_p[i].m[j].conv2.bn``, ``detector.layers[i].layers[0]``), so the
converter's table is the identity on names plus the kernel/scale/mean/var renames.
"""

from __future__ import annotations

import dataclasses
import functools
import math

import jax
import jax.numpy as jnp
from flax import nnx

from eventgem_jax.checkpoint import ModelConfig, ModelSpec
from eventgem_jax.errors import EventGemError
from eventgem_jax.models.layers import gelu
from eventgem_jax.precision import full

__all__ = ["MODEL_NAME", "SPEC", "SuperEvent", "SuperEventConfig", "check_input_shape", "count_params", "forward",
           "load"]

MODEL_NAME = "superevent"


@dataclasses.dataclass(frozen=True, kw_only=True)
class SuperEventConfig(ModelConfig):
    """SuperEvent hyper-parameters; defaults are config/super_event.yaml + backbones/maxvit.yaml
    merged as EventGeM 0.1.0 does (input_channels 10)."""

    input_channels: int = 10
    embed_dim: int = 32
    dim_multiplier: tuple[int, ...] = (1, 2, 4)
    num_blocks: tuple[int, ...] = (1, 1, 1)
    patch_size: int = 2  # stride of the first stage; later stages stride 2
    partition_size: int = 5  # window and grid partitions are 5x5 tokens
    dim_head: int = 8
    mlp_ratio: int = 4
    downsample_norm_eps: float = 1e-5  # RVT's post-downsample LayerNorm
    attn_norm_eps: float = 5e-5  # maxvit.yaml norm_eps (its comment says 1e-5; the value is 5e-5)
    fpn_depth: float = 0.67  # round(3 * depth) = 2 bottlenecks per CSP layer
    bn_eps: float = 1e-5  # torch BatchNorm2d default
    backbone_output_channels: int = 128
    grid_size: int = 8
    descriptor_size: int = 256
    descriptor_eps: float = 1e-6  # x / (||x|| + 1e-6) after the x8 upsample

    @property
    def stage_dims(self) -> tuple[int, ...]:
        return tuple(self.embed_dim * m for m in self.dim_multiplier)

    @property
    def input_multiple(self) -> int:
        """H and W must be multiples of this: total stride times the partition size."""
        return self.patch_size * 2 ** (len(self.num_blocks) - 1) * self.partition_size



def check_input_shape(shape, cfg: SuperEventConfig) -> None:
    """Raises a one-line error unless ``shape`` is (..., H, W, C) as the network needs."""
    if len(shape) < 3:
        raise EventGemError(f"SuperEvent input must be (H, W, {cfg.input_channels}) NHWC, got shape {tuple(shape)}")
    h, w, c = shape[-3:]
    if c != cfg.input_channels:
        raise EventGemError(f"SuperEvent needs {cfg.input_channels} input channels (an MCTS), got {c} "
                            f"(shape {tuple(shape)}; frames must be NHWC)")
    m = cfg.input_multiple
    if h % m or w % m or h == 0 or w == 0:
        raise EventGemError(f"SuperEvent input {h}x{w} is not a multiple of {m} in both H and W "
                            f"(crop it, e.g. with the eventgem MCTS preset's centre crop)")


# --------------------------------------------------------------------------- pure helpers


def silu(x):
    return x * jax.nn.sigmoid(x)


def window_partition(x, p: int):
    """(B, H, W, C) -> (B * H/p * W/p, p*p, C): contiguous p x p blocks (RVT ``window_partition``)."""
    b, h, w, c = x.shape
    x = x.reshape(b, h // p, p, w // p, p, c).transpose(0, 1, 3, 2, 4, 5)
    return x.reshape(-1, p * p, c)


def grid_partition(x, g: int):
    """(B, H, W, C) -> (B * H/g * W/g, g*g, C): g x g tokens at stride (H/g, W/g) (RVT ``grid_partition``)."""
    b, h, w, c = x.shape
    x = x.reshape(b, g, h // g, g, w // g, c).transpose(0, 2, 4, 1, 3, 5)
    return x.reshape(-1, g * g, c)


# The attention module works on the image layout: qkv and proj are per-token linear maps,
# so they commute with the partition, and the partition can be folded into the one transpose
# that puts heads before tokens. Axes after the reshape: window (b, i, pi, j, pj, head, e),
# grid (b, gi, i, gj, j, head, e); each partition groups the tokens sharing (i, j).
_TO_HEADS = {False: (0, 1, 3, 5, 2, 4, 6), True: (0, 2, 4, 5, 1, 3, 6)}
_FROM_HEADS = {False: (0, 1, 4, 2, 5, 3, 6), True: (0, 4, 1, 5, 2, 3, 6)}


def to_heads(x, p: int, heads: int, *, grid: bool):
    """(B, H, W, F) -> (B * H/p * W/p, heads, p*p, F/heads), partition and head split in one go."""
    b, h, w, f = x.shape
    shape = (b, p, h // p, p, w // p) if grid else (b, h // p, p, w // p, p)
    x = x.reshape(*shape, heads, f // heads).transpose(_TO_HEADS[grid])
    return x.reshape(-1, heads, p * p, f // heads)


def from_heads(x, p: int, hw, *, grid: bool):
    """Inverse of :func:`to_heads`: (B', heads, p*p, e) -> (B, H, W, heads * e)."""
    h, w = hw
    heads, e = x.shape[1], x.shape[3]
    x = x.reshape(-1, h // p, w // p, heads, p, p, e).transpose(_FROM_HEADS[grid])
    return x.reshape(-1, h, w, heads * e)


def upsample_nearest2(x):
    """Nearest x2 (torch ``interpolate(scale_factor=2, mode='nearest')``), NHWC."""
    return jnp.repeat(jnp.repeat(x, 2, axis=1), 2, axis=2)


def pixel_shuffle_prob(logits, grid: int):
    """(B, Hc, Wc, grid^2 + 1) logits -> (B, Hc*grid, Wc*grid) probability: softmax over the
    cell's channels, dustbin (last channel) dropped, channel i*grid + j -> pixel (i, j)."""
    b, hc, wc, _ = logits.shape
    sm = jax.nn.softmax(logits, axis=-1)[..., : grid * grid]
    sm = sm.reshape(b, hc, wc, grid, grid).transpose(0, 1, 3, 2, 4)
    return sm.reshape(b, hc * grid, wc * grid)


# --------------------------------------------------------------------------- modules


def _conv(cin, cout, k, stride, *, bias, rngs):
    pad = k // 2  # every conv of the network pads symmetrically by k // 2
    return nnx.Conv(cin, cout, (k, k), strides=stride, padding=((pad, pad), (pad, pad)), use_bias=bias, rngs=rngs)


def _bn(c, cfg, rngs):
    return nnx.BatchNorm(c, use_running_average=True, epsilon=cfg.bn_eps, rngs=rngs)


def _ln(c, eps, rngs):
    return nnx.LayerNorm(c, epsilon=eps, use_fast_variance=False, rngs=rngs)


class ConvDownsampling(nnx.Module):
    """RVT ``ConvDownsampling_Cf2Cl``: 3x3 stride-2 pad-1 conv (no bias), channels-last LN."""

    def __init__(self, cin, cout, stride, cfg: SuperEventConfig, *, rngs):
        k = (stride - 1) * 2 + 1  # overlap=True
        self.conv = _conv(cin, cout, k, stride, bias=False, rngs=rngs)
        self.norm = _ln(cout, cfg.downsample_norm_eps, rngs)

    def __call__(self, x):
        return self.norm(self.conv(x))


class SelfAttention(nnx.Module):
    """RVT ``SelfAttentionCl`` over 5x5 partitions: qkv laid out per head as [q|k|v], no
    position bias. Takes and returns the image layout (B, H, W, C)."""

    def __init__(self, dim, cfg: SuperEventConfig, *, rngs):
        self.num_heads = dim // cfg.dim_head
        self.dim_head = cfg.dim_head
        self.qkv = nnx.Linear(dim, 3 * dim, rngs=rngs)
        self.proj = nnx.Linear(dim, dim, rngs=rngs)

    def __call__(self, x, *, partition: int, grid: bool):
        hw = x.shape[1:3]
        qkv = to_heads(self.qkv(x), partition, self.num_heads, grid=grid)  # (B', heads, N, 3 * dh)
        q, k, v = jnp.split(qkv, 3, axis=-1)
        attn = full(jnp.einsum("bhqd,bhkd->bhqk", q, k)) * (self.dim_head ** -0.5)  # softmax in float32
        attn = jax.nn.softmax(attn, axis=-1)
        out = jnp.einsum("bhqk,bhkd->bhqd", attn.astype(v.dtype), v)
        return self.proj(from_heads(out, partition, hw, grid=grid))


class LayerScale(nnx.Module):
    def __init__(self, dim):
        self.gamma = nnx.Param(jnp.full((dim,), 5e-5, jnp.float32))

    def __call__(self, x):
        return x * self.gamma[...]


class Mlp(nnx.Module):
    """RVT ``MLP`` (not gated): ``net = [Sequential(Linear, GELU), Dropout(0), Linear]``."""

    def __init__(self, dim, cfg: SuperEventConfig, *, rngs):
        inner = dim * cfg.mlp_ratio
        self.net = nnx.List([nnx.List([nnx.Linear(dim, inner, rngs=rngs)]), None, nnx.Linear(inner, dim, rngs=rngs)])

    def __call__(self, x):
        return self.net[2](gelu(self.net[0][0](x)))


class PartitionAttention(nnx.Module):
    """RVT ``PartitionAttentionCl``: x + ls1*attn(norm1(x)); x + ls2*mlp(norm2(x)).

    ``norm1`` is None (torch: Identity) for the window block right after the normed
    downsample; the partition is window (contiguous) or grid (strided) 5x5.
    """

    def __init__(self, dim, cfg: SuperEventConfig, *, grid: bool, skip_first_norm: bool, rngs):
        self.grid = grid
        self.partition = cfg.partition_size
        self.norm1 = None if skip_first_norm else _ln(dim, cfg.attn_norm_eps, rngs)
        self.self_attn = SelfAttention(dim, cfg, rngs=rngs)
        self.ls1 = LayerScale(dim)
        self.norm2 = _ln(dim, cfg.attn_norm_eps, rngs)
        self.mlp = Mlp(dim, cfg, rngs=rngs)
        self.ls2 = LayerScale(dim)

    def __call__(self, x):
        y = x if self.norm1 is None else self.norm1(x)
        x = x + self.ls1(self.self_attn(y, partition=self.partition, grid=self.grid))
        return x + self.ls2(self.mlp(self.norm2(x)))


class AttentionPair(nnx.Module):
    def __init__(self, dim, cfg, *, skip_first_norm, rngs):
        self.att_window = PartitionAttention(dim, cfg, grid=False, skip_first_norm=skip_first_norm, rngs=rngs)
        self.att_grid = PartitionAttention(dim, cfg, grid=True, skip_first_norm=False, rngs=rngs)

    def __call__(self, x):
        return self.att_grid(self.att_window(x))


class MaxViTStage(nnx.Module):
    def __init__(self, cin, dim, stride, num_blocks, cfg, *, rngs):
        self.downsample_cf2cl = ConvDownsampling(cin, dim, stride, cfg, rngs=rngs)
        self.att_blocks = nnx.List([AttentionPair(dim, cfg, skip_first_norm=(i == 0), rngs=rngs)
                                    for i in range(num_blocks)])

    def __call__(self, x):
        x = self.downsample_cf2cl(x)
        for blk in self.att_blocks:
            x = blk(x)
        return x


class MaxViTBackbone(nnx.Module):
    def __init__(self, cfg: SuperEventConfig, *, rngs):
        stages, cin = [], cfg.input_channels
        for i, (dim, n) in enumerate(zip(cfg.stage_dims, cfg.num_blocks)):
            stages.append(MaxViTStage(cin, dim, cfg.patch_size if i == 0 else 2, n, cfg, rngs=rngs))
            cin = dim
        self.stages = nnx.List(stages)

    def __call__(self, x) -> list:
        out = []
        for stage in self.stages:
            x = stage(x)
            out.append(x)
        return out


class BaseConv(nnx.Module):
    """YOLOX ``BaseConv``: conv (no bias, pad (k-1)//2) + BatchNorm + SiLU."""

    def __init__(self, cin, cout, k, stride, cfg, *, rngs):
        self.conv = _conv(cin, cout, k, stride, bias=False, rngs=rngs)
        self.bn = _bn(cout, cfg, rngs)

    def __call__(self, x):
        return silu(self.bn(self.conv(x)))


class Bottleneck(nnx.Module):
    """YOLOX ``Bottleneck`` with shortcut=False (as the PAFPN builds it): no residual."""

    def __init__(self, c, cfg, *, rngs):
        self.conv1 = BaseConv(c, c, 1, 1, cfg, rngs=rngs)
        self.conv2 = BaseConv(c, c, 3, 1, cfg, rngs=rngs)

    def __call__(self, x):
        return self.conv2(self.conv1(x))


class CSPLayer(nnx.Module):
    def __init__(self, cin, cout, n, cfg, *, rngs):
        hidden = int(cout * 0.5)
        self.conv1 = BaseConv(cin, hidden, 1, 1, cfg, rngs=rngs)
        self.conv2 = BaseConv(cin, hidden, 1, 1, cfg, rngs=rngs)
        self.conv3 = BaseConv(2 * hidden, cout, 1, 1, cfg, rngs=rngs)
        self.m = nnx.List([Bottleneck(hidden, cfg, rngs=rngs) for _ in range(n)])

    def __call__(self, x):
        x1 = self.conv1(x)
        for b in self.m:
            x1 = b(x1)
        return self.conv3(jnp.concatenate([x1, self.conv2(x)], axis=-1))


class PAFPN(nnx.Module):
    """YOLOX PAFPN as SuperEvent modifies it (pixel_wise_predictions False): top-down path
    to stride 2, bottom-up path back until ``backbone_output_channels`` is reached."""

    def __init__(self, cfg: SuperEventConfig, *, rngs):
        ch = cfg.stage_dims
        n = round(3 * cfg.fpn_depth)
        self.reduce_conv = nnx.List([BaseConv(ch[-i - 1], ch[-i - 2], 1, 1, cfg, rngs=rngs) for i in range(len(ch) - 1)])
        self.C3_p = nnx.List([CSPLayer(2 * ch[-i - 2], ch[-i - 2], n, cfg, rngs=rngs) for i in range(len(ch) - 1)])
        bu, c3n = [], []
        for i in range(len(ch) - 1):
            bu.append(BaseConv(ch[i], ch[i], 3, 2, cfg, rngs=rngs))
            c3n.append(CSPLayer(2 * ch[i], ch[i + 1], n, cfg, rngs=rngs))
            if ch[i + 1] == cfg.backbone_output_channels:
                break
        self.bu_conv = nnx.List(bu)
        self.C3_n = nnx.List(c3n)

    def __call__(self, feats: list):
        fpn_out, f = [], feats[-1]
        for i in range(len(self.C3_p)):
            fpn_out.append(self.reduce_conv[i](f))
            f = jnp.concatenate([upsample_nearest2(fpn_out[i]), feats[-i - 2]], axis=-1)
            f = self.C3_p[i](f)
        for i in range(len(self.C3_n)):
            p = jnp.concatenate([self.bu_conv[i](f), fpn_out[-i - 1]], axis=-1)
            f = self.C3_n[i](p)
        return f


class VggBlock(nnx.Module):
    """SuperEvent ``VggBlock``: ``layers = [Conv (bias, pad k//2), BatchNorm]``, then ReLU."""

    def __init__(self, cin, cout, k, cfg, *, activate: bool, rngs):
        self.activate = activate
        self.layers = nnx.List([_conv(cin, cout, k, 1, bias=True, rngs=rngs), _bn(cout, cfg, rngs)])

    def __call__(self, x):
        x = self.layers[1](self.layers[0](x))
        return jax.nn.relu(x) if self.activate else x


class Head(nnx.Module):
    """Detector / descriptor head trunk: 3x3 VggBlock to 256 + ReLU, 1x1 VggBlock, no activation."""

    def __init__(self, cin, cout, cfg, *, rngs):
        self.layers = nnx.List([VggBlock(cin, 256, 3, cfg, activate=True, rngs=rngs),
                                VggBlock(256, cout, 1, cfg, activate=False, rngs=rngs)])

    def __call__(self, x):
        return self.layers[1](self.layers[0](x))


class SuperEvent(nnx.Module):
    """The network; ``__call__`` maps (B, H, W, 10) to a dict of NHWC outputs (see module doc)."""

    def __init__(self, cfg: SuperEventConfig = SuperEventConfig(), *, rngs: nnx.Rngs):
        self.cfg = cfg
        self.backbone = MaxViTBackbone(cfg, rngs=rngs)
        self.fpn = PAFPN(cfg, rngs=rngs)
        self.detector = Head(cfg.backbone_output_channels, cfg.grid_size ** 2 + 1, cfg, rngs=rngs)
        self.descriptor = Head(cfg.backbone_output_channels, cfg.descriptor_size, cfg, rngs=rngs)

    def features(self, x: jax.Array) -> dict:
        """Backbone stage outputs and the FPN output (for parity tests and debugging)."""
        stages = self.backbone(x)
        return {"stages": stages, "fpn": self.fpn(stages)}

    def __call__(self, x: jax.Array, *, intermediates: bool = False) -> dict:
        feats = self.features(x)
        logits = full(self.detector(feats["fpn"]))  # the cell softmax and the NMS scores in float32
        out = {
            "logits": logits,
            "prob": pixel_shuffle_prob(logits, self.cfg.grid_size),
            "descriptors_raw": full(self.descriptor(feats["fpn"])),
        }
        if intermediates:
            out.update(feats)
        return out


# --------------------------------------------------------------------------- weights


SPEC = ModelSpec(name=MODEL_NAME, config=SuperEventConfig, build=SuperEvent, small=SuperEventConfig(),  # 1.5M already
                 label="SuperEvent", convert="python -m weights_convert superevent SRC DIR", bfloat16="cast")
load = SPEC.load  # (model, meta) from a folder written by ``python -m weights_convert superevent``


def count_params(cfg: SuperEventConfig = SuperEventConfig()) -> int:
    """Learnable parameters (BatchNorm running statistics excluded)."""
    leaves = jax.tree.leaves(nnx.to_pure_dict(nnx.state(SPEC.abstract(cfg), nnx.Param)))
    return int(sum(math.prod(a.shape) for a in leaves))


@functools.lru_cache(maxsize=8)
def _jitted_forward(graphdef, intermediates):
    def f(state, x):
        return nnx.merge(graphdef, state)(x, intermediates=intermediates)

    return jax.jit(f)


def forward(model: SuperEvent, x: jax.Array, *, intermediates: bool = False) -> dict:
    """Jit-compiled forward of ``model`` (split into graph and state, as plain ``jax.jit`` wants)."""
    check_input_shape(x.shape, model.cfg)
    graphdef, state = nnx.split(model)
    return _jitted_forward(graphdef, intermediates)(state, jnp.asarray(x, jnp.float32))
