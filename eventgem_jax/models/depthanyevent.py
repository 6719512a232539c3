"""Depth AnyEvent (Bartolomei et al.): DINOv2 + DPT head, feed-forward (DAv2) and recurrent (RecDAv2).

Conventions: NHWC float32; inputs are ImageNet-normalised images whose sides are multiples
of 14; the output is depth in metres (not disparity), (B, h, w, 1) at the network input
size. Attribute names mirror the authors' module tree at bartn8/depthanyevent@e1a80bf
(``pretrained.*``, ``depth_head.projects``, ``depth_head.resize_layers``,
``depth_head.scratch.refinenetN``, ``depth_head.gru_layer_N``), so
``weights_convert/depthanyevent.py`` is an identity table plus layout transposes.

Depth AnyEvent's changes to Depth-Anything-V2's DPT head: the upsample to the network
input uses ``align_corners=False`` and the final activation is selectable (softplus in
the shipped configs). The recurrent head adds, after each ``layerN_rn``, a
``RecurrentConvLayer``: a 3x3 conv with padding 0 (every map shrinks by 2 px) and ReLU, then
a ConvLSTM whose state is carried from window to window (see :class:`DepthAnyEvent`).
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
from flax import nnx

from eventgem_jax.backend import map_pairs, policy
from eventgem_jax.checkpoint import ModelConfig, ModelSpec
from eventgem_jax.errors import EventGemError
from eventgem_jax.frames.resize import resize_bilinear
from eventgem_jax.models.dinov2 import DINOv2Config, DinoVisionTransformer
from eventgem_jax.models.layers import ConvLSTM, PointwiseConv
from eventgem_jax.precision import CastAtUse, at_use, full

# encoder -> (DPT features, DPT out_channels, encoder taps), Depth-Anything-V2's model_configs.
HEAD_CONFIGS = {
    "vits": (64, (48, 96, 192, 384), (2, 5, 8, 11)),
    "vitb": (128, (96, 192, 384, 768), (2, 5, 8, 11)),
    "vitl": (256, (256, 512, 1024, 1024), (4, 11, 17, 23)),
}
MODEL_TYPES = {"DAv2": False, "RecDAv2": True}
ACTIVATIONS = ("relu", "sigmoid", "softplus")
# Keys of the authors' config["model"] this port understands (any other key would make the
# reference's get_depth_anything_v2 raise a TypeError too).
REFERENCE_KEYS = {"model_type", "encoder", "activation", "scale_factor", "inv_prediction", "input_size_width",
                  "input_size_height", "freeze_encoder", "input_channels", "recurrent_block_type", "features",
                  "out_channels", "use_bn", "use_clstoken"}


MODEL_NAME = "depthanyevent"  # the weights directory's model tag (weights_convert/depthanyevent.py)


@dataclasses.dataclass(frozen=True, kw_only=True)
class DepthAnyEventConfig(ModelConfig):
    """One Depth AnyEvent model; defaults are EventGeM 0.1.0's checkpoint (ViT-S, softplus)."""

    encoder: str = "vits"
    recurrent: bool = False
    activation: str = "softplus"
    scale_factor: float = 1.0
    inv_prediction: bool = True
    input_size_width: int = 350  # the Resize target the reference's infer_image uses
    input_size_height: int = 266
    features: int = 64
    out_channels: tuple[int, int, int, int] = (48, 96, 192, 384)
    taps: tuple[int, int, int, int] = (2, 5, 8, 11)
    head_align_corners: bool = False  # Depth AnyEvent's change (DAv2 upstream: True)
    fusion_align_corners: bool = True
    softplus_beta: float = 1.0  # nn.Softplus() defaults
    softplus_threshold: float = 20.0
    hidden: int = 32  # head_features_2

    def __post_init__(self):
        if self.encoder not in HEAD_CONFIGS:
            raise EventGemError(f"unknown encoder {self.encoder!r}; expected one of {sorted(HEAD_CONFIGS)}")
        if self.activation not in ACTIVATIONS:
            raise EventGemError(f"unknown activation {self.activation!r}; expected one of {ACTIVATIONS}")

    @classmethod
    def named(cls, encoder: str = "vits", **overrides) -> DepthAnyEventConfig:
        if encoder not in HEAD_CONFIGS:
            raise EventGemError(f"unknown encoder {encoder!r}; expected one of {sorted(HEAD_CONFIGS)}")
        feats, outs, taps = HEAD_CONFIGS[encoder]
        return cls(**{"encoder": encoder, "features": feats, "out_channels": outs, "taps": taps, **overrides})

    @classmethod
    def from_reference(cls, model: dict) -> DepthAnyEventConfig:
        """From the authors' ``checkpoint['config']['model']`` dict (what fetch_model reads)."""
        if not isinstance(model, dict):
            raise EventGemError(f"config['model'] must be a dict, got {type(model).__name__}")
        unknown = sorted(set(model) - REFERENCE_KEYS)
        if unknown:
            raise EventGemError(f"config['model'] has keys this port does not know: {unknown}")
        mtype = model.get("model_type", "DAv2")
        if mtype not in MODEL_TYPES:
            raise EventGemError(f"model_type {mtype!r} is not a Depth AnyEvent variant; "
                                f"expected one of {sorted(MODEL_TYPES)}")
        if model.get("input_channels", 3) != 3:
            raise EventGemError(f"input_channels={model['input_channels']} (an input_mapping stem) is not supported; "
                                f"EventGeM's Tencode has 3 channels")
        if MODEL_TYPES[mtype] and model.get("recurrent_block_type", "convlstm") != "convlstm":
            raise EventGemError(f"recurrent_block_type {model['recurrent_block_type']!r} is not supported "
                                f"(only convlstm)")
        if model.get("use_bn") or model.get("use_clstoken"):
            raise EventGemError("use_bn / use_clstoken heads are not supported (no shipped config uses them)")
        extra = {}
        for key in ("features", "out_channels"):
            if key in model:
                extra[key] = tuple(model[key]) if key == "out_channels" else int(model[key])
        return cls.named(
            str(model.get("encoder", "vitl")),  # the reference constructor's default
            recurrent=MODEL_TYPES[mtype],
            activation=str(model.get("activation", "relu")),
            scale_factor=float(model.get("scale_factor", 1.0)),
            inv_prediction=bool(model.get("inv_prediction", False)),
            input_size_width=int(model.get("input_size_width", 518)),
            input_size_height=int(model.get("input_size_height", 518)),
            **extra,
        )

    @property
    def dinov2(self) -> DINOv2Config:
        return DINOv2Config.named(self.encoder)


# --------------------------------------------------------------------------- layers


def _conv(i, o, k, *, pad, stride=1, bias=True, rngs):
    if k == 1 and pad == 0 and stride == 1:
        return PointwiseConv(i, o, use_bias=bias, rngs=rngs)
    return nnx.Conv(i, o, (k, k), strides=(stride, stride), padding=((pad, pad), (pad, pad)), use_bias=bias, rngs=rngs)


class Identity(nnx.Module):
    """A parameter-free slot (``nn.Identity`` / ``nn.ReLU`` inside the reference's lists)."""

    def __init__(self, fn=None):
        self.fn = fn

    def __call__(self, x):
        return x if self.fn is None else self.fn(x)


class ConvTranspose(CastAtUse, nnx.Module):
    """``nn.ConvTranspose2d(k, stride=k, padding=0)``: each input pixel paints a k x k block.

    ``kernel`` is (k, k, in, out): torch's (in, out, k, k) transposed, not flipped.
    """

    def __init__(self, i: int, o: int, k: int, *, rngs: nnx.Rngs):
        self.k = k
        self.kernel = nnx.Param(nnx.initializers.lecun_normal()(rngs.params(), (k, k, i, o)))
        self.bias = nnx.Param(jnp.zeros((o,), jnp.float32))

    def __call__(self, x):
        b, h, w, _ = x.shape
        x, kernel, bias = at_use(self.dtype, x, self.kernel[...], self.bias[...])
        y = jnp.einsum("bhwc,ijco->bhiwjo", x, kernel)
        return y.reshape(b, h * self.k, w * self.k, -1) + bias


class ResidualConvUnit(nnx.Module):
    def __init__(self, f: int, *, rngs: nnx.Rngs):
        self.conv1 = _conv(f, f, 3, pad=1, rngs=rngs)
        self.conv2 = _conv(f, f, 3, pad=1, rngs=rngs)

    def __call__(self, x):
        return self.conv2(jax.nn.relu(self.conv1(jax.nn.relu(x)))) + x


class FeatureFusionBlock(nnx.Module):
    """x0 (+ RCU1(x1)) -> RCU2 -> bilinear (align_corners=True) to ``size`` or x2 -> 1x1 conv."""

    def __init__(self, f: int, *, skip: bool, align_corners: bool, rngs: nnx.Rngs):
        self.align_corners = align_corners
        # refinenet4's resConfUnit1 exists in the reference but is never called: not built.
        self.resConfUnit1 = ResidualConvUnit(f, rngs=rngs) if skip else None
        self.resConfUnit2 = ResidualConvUnit(f, rngs=rngs)
        self.out_conv = _conv(f, f, 1, pad=0, rngs=rngs)

    def __call__(self, x0, x1=None, *, size=None):
        out = x0 if x1 is None else x0 + self.resConfUnit1(x1)
        out = self.resConfUnit2(out)
        if size is None:  # scale_factor=2: floor(2 n); align_corners ignores the factor
            size = (2 * out.shape[1], 2 * out.shape[2])
        out = resize_bilinear(out, size, align_corners=self.align_corners, torch_layout="contiguous")
        return self.out_conv(out)


class Scratch(nnx.Module):
    def __init__(self, cfg: DepthAnyEventConfig, *, rngs: nnx.Rngs):
        f = cfg.features
        for n, c in enumerate(cfg.out_channels, start=1):
            setattr(self, f"layer{n}_rn", _conv(c, f, 3, pad=1, bias=False, rngs=rngs))
        for n in range(1, 5):
            setattr(self, f"refinenet{n}",
                    FeatureFusionBlock(f, skip=n != 4, align_corners=cfg.fusion_align_corners, rngs=rngs))
        self.output_conv1 = _conv(f, f // 2, 3, pad=1, rngs=rngs)
        self.output_conv2 = nnx.List([_conv(f // 2, cfg.hidden, 3, pad=1, rngs=rngs), Identity(jax.nn.relu),
                                      _conv(cfg.hidden, 1, 1, pad=0, rngs=rngs)])


class ConvLayer(nnx.Module):
    """e2vid-style ConvLayer: conv (padding 0 in RecurrentConvLayer's default) then ReLU."""

    def __init__(self, i: int, o: int, *, rngs: nnx.Rngs):
        self.conv2d = _conv(i, o, 3, pad=0, rngs=rngs)

    def __call__(self, x):
        return jax.nn.relu(self.conv2d(x))


class RecurrentConvLayer(nnx.Module):
    def __init__(self, f: int, *, rngs: nnx.Rngs):
        self.conv = ConvLayer(f, f, rngs=rngs)
        self.recurrent_block = ConvLSTM(f, f, rngs=rngs)

    def __call__(self, x, state):
        h, c = self.recurrent_block(self.conv(x), state)
        return h, (h, c)


class DPTHead(nnx.Module):
    def __init__(self, cfg: DepthAnyEventConfig, in_channels: int, *, rngs: nnx.Rngs):
        self.cfg = cfg
        oc = cfg.out_channels
        self.projects = nnx.List([_conv(in_channels, c, 1, pad=0, rngs=rngs) for c in oc])
        self.resize_layers = nnx.List([
            ConvTranspose(oc[0], oc[0], 4, rngs=rngs),
            ConvTranspose(oc[1], oc[1], 2, rngs=rngs),
            Identity(),
            _conv(oc[3], oc[3], 3, pad=1, stride=2, rngs=rngs),
        ])
        self.scratch = Scratch(cfg, rngs=rngs)
        if cfg.recurrent:
            for n in range(1, 5):
                setattr(self, f"gru_layer_{n}", RecurrentConvLayer(cfg.features, rngs=rngs))

    def __call__(self, taps, grid_hw, state=None, *, trace=None):
        gh, gw = grid_hw
        layers = []
        for i, (tokens, _cls) in enumerate(taps):
            x = tokens.reshape(tokens.shape[0], gh, gw, tokens.shape[-1])
            layers.append(self.resize_layers[i](self.projects[i](x)))
        s = self.scratch
        rn = [s.layer1_rn(layers[0]), s.layer2_rn(layers[1]), s.layer3_rn(layers[2]), s.layer4_rn(layers[3])]
        if trace is not None:
            trace["rn"] = tuple(rn)
        new_state = None
        if self.cfg.recurrent:
            if state is None:
                raise EventGemError("the recurrent head needs a state (DepthAnyEvent.init_state)")
            grus = (self.gru_layer_4, self.gru_layer_3, self.gru_layer_2, self.gru_layer_1)
            new_state = []
            for lvl, gru in zip((3, 2, 1, 0), grus):  # reference order: level 4 first
                rn[lvl], st = gru(rn[lvl], state[3 - lvl])
                new_state.append(st)
            new_state = tuple(new_state)
        path4 = s.refinenet4(rn[3], size=rn[2].shape[1:3])
        path3 = s.refinenet3(path4, rn[2], size=rn[1].shape[1:3])
        path2 = s.refinenet2(path3, rn[1], size=rn[0].shape[1:3])
        path1 = s.refinenet1(path2, rn[0])
        out = s.output_conv1(path1)
        out = resize_bilinear(out, (gh * 14, gw * 14), align_corners=self.cfg.head_align_corners)
        for layer in s.output_conv2:
            out = layer(out)
        out = full(out)  # the activation (and its 1 / (y + 1e-6) inversion) in float32
        if trace is not None:
            trace.update(path4=path4, path1=path1, logits=out)
        return final_activation(out, self.cfg), new_state


def final_activation(logits: jax.Array, cfg: DepthAnyEventConfig) -> jax.Array:
    """The head's selectable activation, then the reference forward's inversion and scale."""
    if cfg.activation == "softplus":  # nn.Softplus(beta, threshold): linear above the threshold
        bx = logits * cfg.softplus_beta
        y = jnp.where(bx > cfg.softplus_threshold, logits, jnp.log1p(jnp.exp(jnp.minimum(bx, cfg.softplus_threshold)))
                      / cfg.softplus_beta)
    elif cfg.activation == "sigmoid":
        y = jax.nn.sigmoid(logits)
    else:
        y = jax.nn.relu(logits)
    if cfg.inv_prediction:  # softplus outputs are depth already: no inversion, as in the reference
        if cfg.activation == "relu":
            y = 1.0 / (y + 1e-6)
        elif cfg.activation == "sigmoid":
            y = 1.0 - y
    return y * cfg.scale_factor


State = tuple  # ((h4, c4), (h3, c3), (h2, c2), (h1, c1)), each (B, h', w', features)


class DepthAnyEvent(nnx.Module):
    """Depth AnyEvent on ImageNet-normalised NHWC input whose sides are multiples of 14.

    Recurrent state (``cfg.recurrent``): the tuple ``((h4, c4), (h3, c3), (h2, c2), (h1, c1))``
    of ConvLSTM hidden and cell maps, level 4 (coarsest) first, as the reference returns it.
    The reference starts from zeros (``prev_states=None``), which :meth:`init_state` gives;
    the caller threads the returned state into the next window (EventGeM 0.1.0 never resets
    it, not even between the reference and the query traverse). The call is pure: state in,
    state out, so :func:`scan_windows` can carry it with ``jax.lax.scan``.
    """

    def __init__(self, cfg: DepthAnyEventConfig, *, rngs: nnx.Rngs):
        self.cfg = cfg
        self.pretrained = DinoVisionTransformer(cfg.dinov2, rngs=rngs)
        self.depth_head = DPTHead(cfg, cfg.dinov2.embed_dim, rngs=rngs)

    def state_shapes(self, batch: int, input_hw: tuple[int, int]) -> tuple:
        return state_shapes(self.cfg, batch, input_hw)

    def init_state(self, batch: int, input_hw: tuple[int, int]) -> State:
        return tuple((jnp.zeros(s, jnp.float32), jnp.zeros(s, jnp.float32))
                     for s in state_shapes(self.cfg, batch, input_hw))

    def __call__(self, x: jax.Array, state: State | None = None, *, trace: dict | None = None):
        """Args: x (B, H, W, 3) normalised, H and W multiples of 14; state for the recurrent variant.

        Returns:
            (depth (B, H, W, 1) metres before clipping, new state or None). ``trace``, a dict,
            receives the intermediates (taps, rn, path4, path1, logits) for parity tests.
        """
        if x.ndim != 4:
            raise EventGemError(f"DepthAnyEvent expects (B, H, W, 3), got shape {x.shape}")
        if self.cfg.recurrent and state is None:
            state = self.init_state(x.shape[0], x.shape[1:3])
        if x.shape[0] == 1 or not policy().pair_windows:
            return self._window(x, state, trace)

        # Under the CPU policy (eventgem_jax.backend) a batch runs two windows a step as
        # independent batch-1 graphs: on XLA:CPU the batched graph's activations (attention
        # scores, MLP activations, head maps) outgrow the caches. Results therefore do not
        # depend on the batch size (bit for bit). Accelerators keep the batched graph.
        def one(args):
            xi, si = args
            tr = None if trace is None else {}
            y, new = self._window(xi[None], jax.tree.map(lambda a: a[None], si), tr)
            return jax.tree.map(lambda a: a[0], (y, new, tr))

        y, new, tr = map_pairs(one, (x, state))
        if trace is not None:
            trace.update(tr)
        return y, new

    def _window(self, x, state, trace):
        p = self.cfg.dinov2.patch_size
        taps = self.pretrained.get_intermediate_layers(x, self.cfg.taps)
        if trace is not None:
            trace["taps"] = taps
        return self.depth_head(taps, (x.shape[1] // p, x.shape[2] // p), state, trace=trace)


def level_sizes(input_hw: tuple[int, int], patch: int = 14) -> list[tuple[int, int]]:
    """Spatial sizes of the four DPT maps (layer1 .. layer4) for a network input size."""
    gh, gw = input_hw[0] // patch, input_hw[1] // patch
    return [(4 * gh, 4 * gw), (2 * gh, 2 * gw), (gh, gw), ((gh - 1) // 2 + 1, (gw - 1) // 2 + 1)]


def state_shapes(cfg: DepthAnyEventConfig, batch: int, input_hw: tuple[int, int]) -> tuple:
    """ConvLSTM state shapes, level 4 first; each map is 2 px smaller (padding-0 conv)."""
    sizes = level_sizes(input_hw, cfg.dinov2.patch_size)
    out = []
    for h, w in reversed(sizes):
        if h < 3 or w < 3:
            raise EventGemError(f"input {input_hw} is too small for the recurrent head (a {h}x{w} map)")
        out.append((batch, h - 2, w - 2, cfg.features))
    return tuple(out)


def scan_windows(model: DepthAnyEvent, frames: jax.Array, state: State) -> tuple[jax.Array, State]:
    """Runs the recurrent model over windows with ``jax.lax.scan``, carrying the state.

    Args:
        frames: (T, B, H, W, 3) normalised network inputs, in time order.
        state: the state before the first window (``model.init_state`` for a fresh start).

    Returns:
        (depth (T, B, H, W, 1), state after the last window).
    """
    graphdef, params = nnx.split(model)

    def step(carry, x):
        y, new = nnx.merge(graphdef, params)(x, carry)
        return new, y

    final, ys = jax.lax.scan(step, state, frames)
    return ys, final


# ``small``: the default (no DINOv2 smaller than ViT-S exists); a test shrinks the input size instead.
SPEC = ModelSpec(name=MODEL_NAME, config=DepthAnyEventConfig, build=DepthAnyEvent, small=DepthAnyEventConfig(),
                 label="Depth AnyEvent", convert="python -m weights_convert depthanyevent SRC DIR", bfloat16="cast")
load = SPEC.load  # (model, meta) from a folder written by ``python -m weights_convert depthanyevent``
