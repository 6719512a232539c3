"""EventGeM-D's depth stage: Tencode frames -> Depth AnyEvent -> metric depth maps.

Conventions: frames NHWC float32 in [0, 1] (RGB Tencode as EventGeM reloads it from its
8-bit PNG, :func:`eventgem_jax.frames.representations.tencode_depth_input`); depth (B, H, W)
float32 metres at the frame size, clipped to [0, 80] as EventGeM's ``convert_pred_for_vis``
does. Pre/post-processing follow the reference's ``infer_image`` / ``image2tensor``:
aspect-preserving size to multiples of 14 ('lower_bound' against the config's
input_size_width x input_size_height), torch bicubic resize (align_corners=False), ImageNet
mean/std, network, bilinear back to the frame size (align_corners=False).
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np
from flax import nnx
from jax.sharding import PartitionSpec as P

from eventgem_jax.errors import EventGemError
from eventgem_jax.frames.representations import exact_div
from eventgem_jax.frames.resize import resize_bicubic, resize_bilinear
from eventgem_jax.models.depthanyevent import DepthAnyEvent, DepthAnyEventConfig, scan_windows
from eventgem_jax.stages.retrieval import AXIS, pad_to_devices

IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)
MAX_DEPTH_M = 80.0


def _constrain(x: float, multiple: int, min_val: int) -> int:
    # Depth-Anything-V2 util/transform.py Resize.constrain_to_multiple_of (np.round: half to even)
    y = int(np.round(x / multiple) * multiple)
    if y < min_val:
        y = int(np.ceil(x / multiple) * multiple)
    return y


def network_size(height: int, width: int, *, target_hw: tuple[int, int] = (266, 350),
                 multiple: int = 14) -> tuple[int, int]:
    """The reference's Resize(keep_aspect_ratio, lower_bound, ensure_multiple_of=14) size.

    240x346 with the shipped 266x350 target gives 266x378.
    """
    if height <= 0 or width <= 0:
        raise EventGemError(f"frame size must be positive, got {height}x{width}")
    sh, sw = target_hw[0] / height, target_hw[1] / width
    s = max(sh, sw)  # lower_bound: scale so that both sides reach the target
    return _constrain(s * height, multiple, target_hw[0]), _constrain(s * width, multiple, target_hw[1])


def preprocess(frames: jax.Array, net_hw: tuple[int, int]) -> jax.Array:
    """(B, H, W, 3) [0, 1] -> (B, h, w, 3) network input: torch bicubic, then (x - mean) / std.

    The reference normalises in place per channel with Python floats, i.e. float32
    subtract then a true float32 division (:func:`exact_div` keeps XLA from using a reciprocal).
    """
    x = resize_bicubic(frames.astype(jnp.float32), net_hw, align_corners=False)
    mean = jnp.asarray(IMAGENET_MEAN, jnp.float32)
    std = jnp.asarray(IMAGENET_STD, jnp.float32)
    return exact_div(x - mean, std)


def postprocess(depth: jax.Array, out_hw: tuple[int, int], *, max_depth: float = MAX_DEPTH_M) -> jax.Array:
    """(B, h, w, 1) network depth -> (B, H, W) metres: bilinear back, clip to [0, max_depth]."""
    d = resize_bilinear(depth, out_hw, align_corners=False)[..., 0]
    return jnp.clip(d, 0.0, max_depth)


def check_frames(frames) -> None:
    shape = tuple(np.shape(frames))
    if len(shape) != 4 or shape[-1] != 3:
        raise EventGemError(f"depth expects Tencode frames (n, H, W, 3), got shape {shape}"
                            + (f" ({shape[-1]} channels; build them with --kind tencode)" if len(shape) == 4 else ""))
    if shape[1] < 14 or shape[2] < 14:
        raise EventGemError(f"frames {shape[1]}x{shape[2]} are smaller than one 14x14 patch")


# --------------------------------------------------------------------------- entry points


@functools.partial(jax.jit, static_argnames=("net_hw",))
def _predict(graphdef, state, frames, net_hw):
    model = nnx.merge(graphdef, state)
    depth, _ = model(preprocess(frames, net_hw))
    return postprocess(depth, frames.shape[1:3])


@functools.lru_cache(maxsize=8)
def _predict_sharded(graphdef, net_hw, mesh):
    """:func:`_predict` with each device running it on its share of the batch."""


    def run(state, frames):
        model = nnx.merge(graphdef, state)
        depth, _ = model(preprocess(frames, net_hw))
        return postprocess(depth, frames.shape[1:3])

    return jax.jit(jax.shard_map(run, mesh=mesh, in_specs=(P(), P(AXIS)), out_specs=P(AXIS)))


@functools.partial(jax.jit, static_argnames=("net_hw",))
def _predict_seq(graphdef, state, frames, carry, net_hw):
    model = nnx.merge(graphdef, state)
    x = jax.vmap(lambda f: preprocess(f, net_hw))(frames)
    depth, carry = scan_windows(model, x, carry)
    return jax.vmap(lambda d: postprocess(d, frames.shape[2:4]))(depth), carry


class DepthPredictor:
    """A Depth AnyEvent model split once into graph and parameters, for repeated calls
    (:func:`predict_depth` / :func:`predict_depth_sequence` split on every call).

    Args:
        model: a :class:`~eventgem_jax.models.depthanyevent.DepthAnyEvent`.
        mesh: feed-forward models only: shard each batch over this 1-D mesh (padded to a
            multiple of its devices).
        net_hw: network input size; default :func:`network_size` of the frames and the
            config's target.
    """

    def __init__(self, model: DepthAnyEvent, *, mesh=None, net_hw: tuple[int, int] | None = None):
        self.cfg = model.cfg
        self.mesh = mesh
        self.net_hw = None if net_hw is None else tuple(net_hw)
        self._graphdef, self._state = nnx.split(model)

    def _net_hw(self, h: int, w: int) -> tuple[int, int]:
        return self.net_hw or tuple(network_size(h, w, target_hw=_target(self.cfg)))

    def __call__(self, frames) -> jax.Array:
        """Feed-forward depth: frames (B, H, W, 3) Tencode in [0, 1] -> (B, H, W) float32
        metres in [0, 80]."""
        if self.cfg.recurrent:
            raise EventGemError("this is a recurrent (RecDAv2) model: use predict_depth_sequence")
        check_frames(frames)
        net_hw = self._net_hw(frames.shape[1], frames.shape[2])
        if self.mesh is None:
            return _predict(self._graphdef, self._state, jnp.asarray(frames, jnp.float32), net_hw)
        x, n = pad_to_devices(jnp.asarray(frames, jnp.float32), self.mesh)
        return _predict_sharded(self._graphdef, net_hw, self.mesh)(self._state, x)[:n]

    def sequence(self, frames, state=None):
        """Recurrent depth over consecutive windows, the ConvLSTM state carried by ``lax.scan``.

        Args:
            frames: (T, H, W, 3) Tencode windows in time order (one stream), or (T, B, H, W, 3)
                for B independent streams.
            state: the state before the first window; None starts from zeros, as the reference
                does for ``prev_states=None``. Pass the returned state to continue a traverse.

        Returns:
            (depth (T, H, W) or (T, B, H, W) metres in [0, 80], state after the last window).
        """
        if not self.cfg.recurrent:
            raise EventGemError("this is a feed-forward (DAv2) model: use predict_depth")
        frames = jnp.asarray(frames, jnp.float32)
        single = frames.ndim == 4
        if single:
            frames = frames[:, None]
        if frames.ndim != 5:
            raise EventGemError(f"predict_depth_sequence expects (T, H, W, 3) or (T, B, H, W, 3), got {frames.shape}")
        check_frames(frames[0])
        net_hw = self._net_hw(frames.shape[2], frames.shape[3])
        if state is None:
            state = nnx.merge(self._graphdef, self._state).init_state(frames.shape[1], net_hw)
        depth, state = _predict_seq(self._graphdef, self._state, frames, state, net_hw)
        return (depth[:, 0] if single else depth), state


def predict_depth(model: DepthAnyEvent, frames, *, net_hw: tuple[int, int] | None = None, mesh=None) -> jax.Array:
    """Feed-forward depth for a batch of independent frames (see :meth:`DepthPredictor.__call__`)."""
    return DepthPredictor(model, mesh=mesh, net_hw=net_hw)(frames)


def predict_depth_sequence(model: DepthAnyEvent, frames, state=None, *, net_hw: tuple[int, int] | None = None):
    """Recurrent depth over consecutive windows (see :meth:`DepthPredictor.sequence`)."""
    return DepthPredictor(model, net_hw=net_hw).sequence(frames, state)


def _target(cfg: DepthAnyEventConfig) -> tuple[int, int]:
    return (cfg.input_size_height, cfg.input_size_width)
