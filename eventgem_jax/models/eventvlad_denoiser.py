"""EventVLAD's event denoiser (Lee & Kim, IROS 2021; alexjunholee/EventVLAD @ b02f7c5) in Flax NNX.

``EventDenoiser(3, slope=0.2, dep_U=5, dep_S=5)`` as Event-LAB's ``utils/eventvlad_denoiser.py``
builds it. Two branches on a triplet of event images (B, H, W, 3), bins as channels:

* ``ReconNet``: a recurrent UNet (E2VID's ``UNetRecurrent``) run on bin 0, then 1, then 2,
  carrying one ConvGRU state per encoder; the prediction after the last bin is the
  denoised image. ``BaseE2VID`` overwrites the depth argument with its defaults, so the
  net has 4 encoders, 32 base channels and 2 residual blocks whatever ``dep_U`` says. Head
  5x5 conv -> 4 x (5x5 stride-2 conv + ReLU, ConvGRU 3x3) -> 2 residual blocks -> 4 x
  (bilinear x2, align_corners=False, then 5x5 conv + ReLU), each decoder fed the **sum** of
  the previous output and the matching encoder output -> 1x1 ``pred`` on the sum with the
  head (no activation).
* ``ErrorNet``: a DnCNN (3x3 convs, LeakyReLU 0.2) estimating the noise. Event-LAB discards
  it, so :meth:`EventDenoiser.reconstruct` never computes it; ``__call__`` does (parity).

Only the last bin's prediction is kept, so the residual blocks, decoders and ``pred`` run
once per triplet, after the encoders have seen every bin (the reference computes and drops
them for the earlier bins); and the first bin's ConvGRU state is zero, so its reset gate
and the state halves of its kernels are skipped. Both change only the summation order.

Conventions: NHWC, float32. Attribute names mirror the torch module tree
(``ReconNet.unetrecurrent.encoders[i].recurrent_block.update_gate``,
``ErrorNet.mid_layer[j]`` for torch's ``mid_layer.{2j}``), so the converter's table is the
identity on names plus the kernel layout rule.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
from flax import nnx

from eventgem_jax.checkpoint import ModelConfig, ModelSpec
from eventgem_jax.errors import EventGemError
from eventgem_jax.precision import at_use, full

__all__ = ["MODEL_NAME", "SPEC", "DenoiserConfig", "EventDenoiser", "load", "upsample2_bilinear"]

MODEL_NAME = "eventvlad-denoiser"


@dataclasses.dataclass(frozen=True, kw_only=True)
class DenoiserConfig(ModelConfig):
    """The network's hyper-parameters (Event-LAB's defaults; ``dep_U`` has no effect on it)."""

    num_bins: int = 3
    base_channels: int = 32
    num_encoders: int = 4
    num_residual_blocks: int = 2
    kernel_size: int = 5
    recurrent_kernel_size: int = 3
    dncnn_depth: int = 5  # dep_S: conv1, dep_S - 2 mid convs, conv_last
    dncnn_filters: int = 64
    slope: float = 0.2  # DnCNN LeakyReLU

    @property
    def input_multiple(self) -> int:
        """H and W must be multiples of this (one factor 2 per encoder)."""
        return 2 ** self.num_encoders



def _conv(cin: int, cout: int, k: int, *, stride: int = 1, rngs: nnx.Rngs) -> nnx.Conv:
    p = k // 2  # every conv of the net pads k // 2 (torch zero padding)
    return nnx.Conv(cin, cout, (k, k), strides=(stride, stride), padding=((p, p), (p, p)), rngs=rngs)


def _conv_with(x, kernel, bias, stride: int = 1, *, dtype=None):
    """A conv with a kernel assembled from parts of the stored ones (zero padding k // 2), in
    ``dtype`` (the stored convs' compute dtype, :mod:`eventgem_jax.precision`)."""
    x, kernel, bias = at_use(dtype, x, kernel, bias)
    p = kernel.shape[0] // 2
    y = jax.lax.conv_general_dilated(x, kernel, (stride, stride), [(p, p), (p, p)],
                                     dimension_numbers=("NHWC", "HWIO", "NHWC"))
    return y + bias


def upsample2_bilinear(x: jax.Array) -> jax.Array:
    """torch ``interpolate(scale_factor=2, mode='bilinear', align_corners=False)``, NHWC.

    At scale 2 every output pixel sits a quarter pixel from its two nearest inputs (edges
    clamped), so the weights are 3/4 and 1/4 along each axis: written as shifted slices,
    no gathers.
    """
    def axis2(a, ax):
        n = a.shape[ax]
        first = jax.lax.slice_in_dim(a, 0, 1, axis=ax)
        last = jax.lax.slice_in_dim(a, n - 1, n, axis=ax)
        prev = jnp.concatenate([first, jax.lax.slice_in_dim(a, 0, n - 1, axis=ax)], axis=ax)
        nxt = jnp.concatenate([jax.lax.slice_in_dim(a, 1, n, axis=ax), last], axis=ax)
        even = 0.25 * prev + 0.75 * a
        odd = 0.75 * a + 0.25 * nxt
        out = jnp.stack([even, odd], axis=ax + 1)
        return out.reshape(a.shape[:ax] + (2 * n,) + a.shape[ax + 1:])

    return axis2(axis2(x, x.ndim - 2), x.ndim - 3)


# --------------------------------------------------------------------------- ReconNet


class ConvLayer(nnx.Module):
    """E2VID ``ConvLayer``: conv, then ReLU unless ``relu`` is False (no norm in this net)."""

    def __init__(self, cin, cout, k, *, stride=1, relu=True, rngs):
        self.conv2d = _conv(cin, cout, k, stride=stride, rngs=rngs)
        self.relu = relu

    def __call__(self, x):
        y = self.conv2d(x)
        return jax.nn.relu(y) if self.relu else y


class ConvGRU(nnx.Module):
    """E2VID ``ConvGRU``: gates on [input, state]; new = state (1 - u) + tanh(out) u."""

    def __init__(self, channels: int, k: int, *, rngs):
        self.channels = channels
        self.reset_gate = _conv(2 * channels, channels, k, rngs=rngs)
        self.update_gate = _conv(2 * channels, channels, k, rngs=rngs)
        self.out_gate = _conv(2 * channels, channels, k, rngs=rngs)

    def __call__(self, x, state=None):
        c = self.channels
        wu, wr, wo = (g.kernel[...] for g in (self.update_gate, self.reset_gate, self.out_gate))
        bu, br, bo = (g.bias[...] for g in (self.update_gate, self.reset_gate, self.out_gate))
        dt = self.update_gate.dtype
        # The gates leave their convs as float32 (full): the state and its update stay float32.
        if state is None:
            # Zero state: the reset gate multiplies zeros and the state halves of the kernels
            # see zeros, so one conv of the input gives the update and output gates.
            g = full(_conv_with(x, jnp.concatenate([wu[:, :, :c], wo[:, :, :c]], -1), jnp.concatenate([bu, bo]),
                                dtype=dt))
            return jnp.tanh(g[..., c:]) * jax.nn.sigmoid(g[..., :c])
        # update and reset read the same [x, state]: one conv with both kernels.
        g = full(_conv_with(jnp.concatenate([x, state], -1), jnp.concatenate([wu, wr], -1), jnp.concatenate([bu, br]),
                            dtype=dt))
        update, reset = jax.nn.sigmoid(g[..., :c]), jax.nn.sigmoid(g[..., c:])
        out = jnp.tanh(full(self.out_gate(jnp.concatenate([x, state * reset], -1))))
        return state * (1 - update) + out * update


class RecurrentConvLayer(nnx.Module):
    def __init__(self, cin, cout, k, rk, *, rngs):
        self.conv = ConvLayer(cin, cout, k, stride=2, rngs=rngs)
        self.recurrent_block = ConvGRU(cout, rk, rngs=rngs)

    def __call__(self, x, state=None):
        s = self.recurrent_block(self.conv(x), state)
        return s, s


class ResidualBlock(nnx.Module):
    def __init__(self, channels, *, rngs):
        self.conv1 = _conv(channels, channels, 3, rngs=rngs)
        self.conv2 = _conv(channels, channels, 3, rngs=rngs)

    def __call__(self, x):
        return jax.nn.relu(self.conv2(jax.nn.relu(self.conv1(x))) + x)


class UpsampleConvLayer(nnx.Module):
    def __init__(self, cin, cout, k, *, rngs):
        self.conv2d = _conv(cin, cout, k, rngs=rngs)

    def __call__(self, x):
        return jax.nn.relu(self.conv2d(upsample2_bilinear(x)))


class UNetRecurrent(nnx.Module):
    def __init__(self, cfg: DenoiserConfig, *, rngs):
        b, k, n = cfg.base_channels, cfg.kernel_size, cfg.num_encoders
        self.head = ConvLayer(1, b, k, rngs=rngs)
        self.encoders = nnx.List([RecurrentConvLayer(b * 2 ** i, b * 2 ** (i + 1), k, cfg.recurrent_kernel_size,
                                                     rngs=rngs) for i in range(n)])
        top = b * 2 ** n
        self.resblocks = nnx.List([ResidualBlock(top, rngs=rngs) for _ in range(cfg.num_residual_blocks)])
        self.decoders = nnx.List([UpsampleConvLayer(c, c // 2, k, rngs=rngs)
                                  for c in (b * 2 ** (i + 1) for i in reversed(range(n)))])
        self.pred = ConvLayer(b, 1, 1, relu=False, rngs=rngs)

    def encode(self, x, states=None):
        """One bin (B, H, W, 1) -> (head, encoder outputs, new states); outputs == states (GRU)."""
        head = self.head(x)
        y, blocks = head, []
        for i, enc in enumerate(self.encoders):
            y, _ = enc(y, None if states is None else states[i])
            blocks.append(y)
        return head, tuple(blocks)

    def decode(self, head, blocks):
        """The image (B, H, W, 1) from the head and the encoder outputs of the same bin."""
        y = blocks[-1]
        for res in self.resblocks:
            y = res(y)
        for i, dec in enumerate(self.decoders):
            y = dec(y + blocks[len(blocks) - 1 - i])
        return full(self.pred(y + head))


class RecurrUNet(nnx.Module):
    def __init__(self, cfg: DenoiserConfig, *, rngs):
        self.unetrecurrent = UNetRecurrent(cfg, rngs=rngs)

    def __call__(self, x, *, all_steps: bool = False):
        """Bins (B, H, W, T) -> the image after the last bin (B, H, W, 1), or every bin's
        image (T, B, H, W, 1) with ``all_steps`` (the reference computes all of them)."""
        bins = jnp.moveaxis(x, -1, 0)[..., None]
        net = self.unetrecurrent
        head, states = net.encode(bins[0])
        if bins.shape[0] == 1:
            out = net.decode(head, states)
            return out[None] if all_steps else out
        if all_steps:
            first = net.decode(head, states)
        graphdef, params = nnx.split(net)

        def step(carry, b):
            h, s = nnx.merge(graphdef, params).encode(b, carry)
            return s, (nnx.merge(graphdef, params).decode(h, s) if all_steps else None)

        if all_steps:
            _, rest = jax.lax.scan(step, states, bins[1:])
            return jnp.concatenate([first[None], rest])
        # Only the last bin's prediction is kept: the earlier bins only advance the states.
        states, _ = jax.lax.scan(step, states, bins[1:-1])
        head, states = net.encode(bins[-1], states)
        return net.decode(head, states)


# --------------------------------------------------------------------------- ErrorNet


class DnCNN(nnx.Module):
    def __init__(self, cfg: DenoiserConfig, cin: int, *, rngs):
        f = cfg.dncnn_filters
        self.slope = cfg.slope
        self.conv1 = _conv(cin, f, 3, rngs=rngs)
        self.mid_layer = nnx.List([_conv(f, f, 3, rngs=rngs) for _ in range(cfg.dncnn_depth - 2)])
        self.conv_last = _conv(f, 1, 3, rngs=rngs)

    def __call__(self, x):
        y = jax.nn.leaky_relu(self.conv1(x), self.slope)
        for conv in self.mid_layer:
            y = jax.nn.leaky_relu(conv(y), self.slope)
        return self.conv_last(y)


class EventDenoiser(nnx.Module):
    def __init__(self, cfg: DenoiserConfig = DenoiserConfig(), *, rngs: nnx.Rngs):
        self.cfg = cfg
        self.ReconNet = RecurrUNet(cfg, rngs=rngs)
        self.ErrorNet = DnCNN(cfg, cfg.num_bins, rngs=rngs)

    def check_input(self, shape) -> None:
        m, t = self.cfg.input_multiple, self.cfg.num_bins
        if len(shape) != 4 or shape[-1] != t:
            raise EventGemError(f"the EventVLAD denoiser expects (B, H, W, {t}) triplets (bins as channels), "
                                f"got shape {tuple(shape)}")
        if shape[1] % m or shape[2] % m or not shape[1] or not shape[2]:
            raise EventGemError(f"denoiser input {shape[1]}x{shape[2]} is not a multiple of {m} in H and W")

    def reconstruct(self, x: jax.Array) -> jax.Array:
        """(B, H, W, T) -> the denoised image (B, H, W): ReconNet after the last bin."""
        self.check_input(x.shape)
        return self.ReconNet(x)[..., 0]

    def __call__(self, x: jax.Array) -> jax.Array:
        """The reference's full output (B, H, W, 2): [reconstruction, error estimate]."""
        self.check_input(x.shape)
        return jnp.concatenate([self.ReconNet(x), full(self.ErrorNet(x))], -1)


# --------------------------------------------------------------------------- weights


SPEC = ModelSpec(name=MODEL_NAME, config=DenoiserConfig, build=EventDenoiser, label="EventVLAD denoiser",
                 small=DenoiserConfig(base_channels=4, dncnn_filters=8),
                 convert="python -m weights_convert eventvlad-denoiser SRC DIR", bfloat16="cast")
load = SPEC.load  # (model, meta) from a folder written by ``python -m weights_convert eventvlad-denoiser``
