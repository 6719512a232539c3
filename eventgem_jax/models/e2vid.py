"""E2VID (Rebecq et al., uzh-rpg/rpg_e2vid @ d0a7c00): ``E2VIDRecurrent`` -> ``UNetRecurrent``, in Flax NNX.

head conv 5x5 (ReLU, no norm) -> ``num_encoders`` x [conv 5x5 s2 -> norm -> ReLU -> ConvLSTM]
-> ``num_residual_blocks`` residual blocks -> decoders [skip (sum), ConvTranspose 5x5 s2
(output_padding 1) -> norm -> ReLU] -> skip with the head -> 1x1 conv -> norm -> sigmoid.
Inference only: BatchNorm uses its running statistics.

Conventions: NHWC. Input (B, H, W, num_bins) normalised voxel grids with H and W multiples
of ``2 ** num_encoders`` (the reconstructor pads to that); output (B, H, W, 1) in (0, 1).
The recurrent state is a tuple, one ``(h, c)`` pair per encoder, each (B, h_i, w_i, C_i);
:meth:`E2VID.init_state` gives the zeros the reference starts from (``prev_states=None``).

The configuration is read from the checkpoint (its ``model`` entry), never assumed;
:class:`E2VIDConfig` covers what ``E2VIDRecurrent`` builds with ConvLSTM blocks, sum or
concat skips, BatchNorm or no norm, and transposed-conv decoders. Attribute names mirror
the torch tree (``unetrecurrent.encoders[i].recurrent_block.Gates``), so the converter's
table is names plus the kernel / scale / mean / var renames.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
from flax import nnx

from eventgem_jax.checkpoint import ModelConfig, ModelSpec
from eventgem_jax.errors import EventGemError
from eventgem_jax.models.layers import ConvLSTM
from eventgem_jax.precision import CastAtUse, at_use, full

__all__ = ["MODEL_NAME", "SPEC", "E2VID", "E2VIDConfig", "load"]

MODEL_NAME = "e2vid"


@dataclasses.dataclass(frozen=True, kw_only=True)
class E2VIDConfig(ModelConfig):
    """``E2VIDRecurrent`` options (the checkpoint's ``model`` dict); defaults are
    E2VID_lightweight's as far as they are known (``norm`` is inferred, see the converter)."""

    num_bins: int = 5
    skip_type: str = "sum"
    recurrent_block_type: str = "convlstm"
    num_encoders: int = 3
    base_num_channels: int = 32
    num_residual_blocks: int = 2
    use_upsample_conv: bool = False
    norm: str | None = "BN"
    bn_eps: float = 1e-5  # torch BatchNorm2d default

    def __post_init__(self):
        problems = []
        if self.skip_type not in ("sum", "concat"):
            problems.append(f"skip_type {self.skip_type!r} (sum or concat)")
        if self.recurrent_block_type != "convlstm":
            problems.append(f"recurrent_block_type {self.recurrent_block_type!r} (only convlstm is ported)")
        if self.use_upsample_conv:
            problems.append("use_upsample_conv=True (only transposed-conv decoders are ported)")
        if self.norm not in ("BN", None):
            problems.append(f"norm {self.norm!r} (BN or None)")
        if self.num_bins <= 0 or self.num_encoders <= 0 or self.base_num_channels <= 0:
            problems.append("num_bins, num_encoders and base_num_channels must be positive")
        if problems:
            raise EventGemError("unsupported E2VID configuration: " + "; ".join(problems))

    @property
    def multiple(self) -> int:
        """H and W of the network input must be multiples of this."""
        return 2 ** self.num_encoders



def _conv(cin, cout, k, stride, pad, *, bias, rngs):
    return nnx.Conv(cin, cout, (k, k), strides=stride, padding=((pad, pad), (pad, pad)), use_bias=bias, rngs=rngs)


def _bn(c, cfg, rngs):
    return nnx.BatchNorm(c, use_running_average=True, epsilon=cfg.bn_eps, rngs=rngs)


class ConvLayer(nnx.Module):
    """conv -> optional BN -> optional ReLU; the conv has a bias only without BN (as the reference)."""

    def __init__(self, cin, cout, k, stride, pad, cfg, *, norm, relu, rngs):
        self.conv2d = _conv(cin, cout, k, stride, pad, bias=norm is None, rngs=rngs)
        self.norm_layer = _bn(cout, cfg, rngs) if norm == "BN" else None
        self.relu = relu

    def __call__(self, x):
        x = self.conv2d(x)
        if self.norm_layer is not None:
            x = self.norm_layer(x)
        return jax.nn.relu(x) if self.relu else x


class TransposedConv(CastAtUse, nnx.Module):
    """torch ``ConvTranspose2d(5, stride=2, padding=2, output_padding=1)``, HWIO kernel (5, 5, I, O).

    Computed as its sub-pixel form: output pixel (2m + a, 2n + b) only meets kernel taps of
    parity a + p (rows) and b + p (cols), so the four output phases are four 3x3 correlations
    of the undilated input (taps (4, 2, 0) for an even phase, (-, 3, 1) for an odd one, at
    input offsets -1, 0, +1), run as one conv with 4 O outputs and interleaved. The same sums
    as the dilated form without its multiplications by inserted zeros (a third of the work).
    """

    _TAPS = ((4, 2, 0), (5, 3, 1))  # per output phase; index 5 is a zero tap

    def __init__(self, cin, cout, k, pad, *, bias, rngs):
        if (k, pad) != (5, 2):
            raise EventGemError(f"only the 5x5, padding-2 transposed conv of E2VID is ported, got k={k} p={pad}")
        self.kernel = nnx.Param(nnx.initializers.lecun_normal()(rngs.params(), (k, k, cin, cout)))
        self.bias = nnx.Param(jnp.zeros((cout,))) if bias else None

    def __call__(self, x):
        w = jnp.pad(self.kernel[...], ((0, 1), (0, 1), (0, 0), (0, 0)))
        cin, cout = w.shape[2], w.shape[3]
        rows = [jnp.take(w, jnp.array(t), axis=0) for t in self._TAPS]
        phases = [jnp.take(r, jnp.array(t), axis=1) for r in rows for t in self._TAPS]  # (a, b) row-major
        x, k = at_use(self.dtype, x, jnp.stack(phases, axis=3).reshape(3, 3, cin, 4 * cout))
        y = jax.lax.conv_general_dilated(x, k, (1, 1), ((1, 1), (1, 1)), dimension_numbers=("NHWC", "HWIO", "NHWC"))
        b, h, wd, _ = y.shape
        y = y.reshape(b, h, wd, 2, 2, cout).transpose(0, 1, 3, 2, 4, 5).reshape(b, 2 * h, 2 * wd, cout)
        return y + self.bias[...].astype(y.dtype) if self.bias is not None else y


class TransposedConvLayer(nnx.Module):
    def __init__(self, cin, cout, cfg, *, rngs):
        self.transposed_conv2d = TransposedConv(cin, cout, 5, 2, bias=cfg.norm is None, rngs=rngs)
        self.norm_layer = _bn(cout, cfg, rngs) if cfg.norm == "BN" else None

    def __call__(self, x):
        x = self.transposed_conv2d(x)
        if self.norm_layer is not None:
            x = self.norm_layer(x)
        return jax.nn.relu(x)


class RecurrentConvLayer(nnx.Module):
    def __init__(self, cin, cout, cfg, *, rngs):
        self.conv = ConvLayer(cin, cout, 5, 2, 2, cfg, norm=cfg.norm, relu=True, rngs=rngs)
        self.recurrent_block = ConvLSTM(cout, cout, rngs=rngs)

    def __call__(self, x, state):
        return self.recurrent_block(self.conv(x), state)


class ResidualBlock(nnx.Module):
    def __init__(self, c, cfg, *, rngs):
        bias = cfg.norm is None
        self.conv1 = _conv(c, c, 3, 1, 1, bias=bias, rngs=rngs)
        self.bn1 = _bn(c, cfg, rngs) if cfg.norm == "BN" else None
        self.conv2 = _conv(c, c, 3, 1, 1, bias=bias, rngs=rngs)
        self.bn2 = _bn(c, cfg, rngs) if cfg.norm == "BN" else None

    def __call__(self, x):
        y = self.conv1(x)
        y = jax.nn.relu(self.bn1(y) if self.bn1 is not None else y)
        y = self.conv2(y)
        y = self.bn2(y) if self.bn2 is not None else y
        return jax.nn.relu(y + x)


class UNetRecurrent(nnx.Module):
    def __init__(self, cfg: E2VIDConfig, *, rngs):
        b, n = cfg.base_num_channels, cfg.num_encoders
        self.cfg = cfg
        self.head = ConvLayer(cfg.num_bins, b, 5, 1, 2, cfg, norm=None, relu=True, rngs=rngs)
        self.encoders = nnx.List([RecurrentConvLayer(b * 2 ** i, b * 2 ** (i + 1), cfg, rngs=rngs) for i in range(n)])
        top = b * 2 ** n
        self.resblocks = nnx.List([ResidualBlock(top, cfg, rngs=rngs) for _ in range(cfg.num_residual_blocks)])
        mult = 1 if cfg.skip_type == "sum" else 2
        sizes = [b * 2 ** (i + 1) for i in reversed(range(n))]
        self.decoders = nnx.List([TransposedConvLayer(mult * s, s // 2, cfg, rngs=rngs) for s in sizes])
        self.pred = ConvLayer(mult * b, 1, 1, 1, 0, cfg, norm=cfg.norm, relu=False, rngs=rngs)

    def _skip(self, x, y):
        return x + y if self.cfg.skip_type == "sum" else jnp.concatenate([x, y], axis=-1)

    def __call__(self, x, states, *, intermediates: bool = False):
        x = self.head(x)
        head = x
        blocks, new_states = [], []
        for enc, st in zip(self.encoders, states):
            h, c = enc(x, st)
            x = h
            blocks.append(h)
            new_states.append((h, c))
        for rb in self.resblocks:
            x = rb(x)
        for i, dec in enumerate(self.decoders):
            x = dec(self._skip(x, blocks[-1 - i]))
        img = jax.nn.sigmoid(full(self.pred(self._skip(x, head))))
        if intermediates:
            return img, tuple(new_states), {"head": head, "enc0_h": blocks[0]}
        return img, tuple(new_states)


class E2VID(nnx.Module):
    """``E2VIDRecurrent``: the recurrent UNet under the reference's attribute name."""

    def __init__(self, cfg: E2VIDConfig = E2VIDConfig(), *, rngs: nnx.Rngs):
        self.cfg = cfg
        self.unetrecurrent = UNetRecurrent(cfg, rngs=rngs)

    def __call__(self, x, states, *, intermediates: bool = False):
        """(B, H, W, num_bins), state -> ((B, H, W, 1) image in (0, 1), new state[, taps])."""
        return self.unetrecurrent(x, states, intermediates=intermediates)

    def init_state(self, batch: int, hw: tuple[int, int]):
        return init_state(self.cfg, batch, hw)


def init_state(cfg: E2VIDConfig, batch: int, hw: tuple[int, int]):
    """Zero ConvLSTM states for a (batch, H, W) padded input (the reference's ``prev_states=None``)."""
    h, w = hw
    if h % cfg.multiple or w % cfg.multiple:
        raise EventGemError(f"E2VID input {h}x{w} is not a multiple of {cfg.multiple} (pad it first)")
    out = []
    for i in range(cfg.num_encoders):
        s = (batch, h >> (i + 1), w >> (i + 1), cfg.base_num_channels * 2 ** (i + 1))
        out.append((jnp.zeros(s, jnp.float32), jnp.zeros(s, jnp.float32)))
    return tuple(out)


# --------------------------------------------------------------------------- weights


SPEC = ModelSpec(name=MODEL_NAME, config=E2VIDConfig, build=E2VID, label="E2VID",
                 small=E2VIDConfig(base_num_channels=4, num_encoders=2, num_residual_blocks=1),
                 convert="python -m weights_convert e2vid SRC DIR", bfloat16="cast")
load = SPEC.load  # (model, meta) from a folder written by ``python -m weights_convert e2vid``
