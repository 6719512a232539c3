"""The EventVLAD baseline as Event-LAB runs it, over a whole traverse: polarity frames -> descriptors.

Stages (Event-LAB @ 7426cd6 ``baselines/eventvlad.py`` + ``utils/eventvlad_denoiser.py`` +
``baselines/eventvlad_featureextraction.py``; the golden fixture ``shared/golden/eventvlad``):

1. per frame, the denoiser's normalised 256x256 image (:mod:`eventgem_jax.frames.triplets`);
2. sliding triplets (frames i, i+1, i+2) -> ``EventDenoiser``'s reconstruction after the
   third bin (:mod:`eventgem_jax.models.eventvlad_denoiser`);
3. the saved 8-bit PNG, ``uint8(clip(y, 0, 1) * 255 + 0.5)``, kept on the device
   (:func:`to_uint8`); the reference writes and re-reads it, which changes nothing;
4. GRAY2RGB, ``cv2.resize(224x224, INTER_AREA)`` on the uint8 image, float32 minus the
   MatConvNet RGB mean (no /255, no std) (:func:`vgg_input`);
5. VGG16 to fc8, NetVLAD on the 1000 logits (:mod:`eventgem_jax.models.eventvlad`);
6. ``D = (1 - q @ r.T).T`` (refs x queries) on the raw, not unit-length, descriptors
   (:func:`distance_matrix`).

Places: triplet i describes window i + 1 (its centre frame), so a traverse of n windows has
n - 2 descriptors and its first and last window none (:func:`eventgem_jax.frames.triplets.triplet_centres`).

Everything from the polarity frames to the descriptors is one jit-compiled function of a
fixed batch of triplets; a traverse streams through it batch by batch, carrying the last
two images so triplets cross batch boundaries. How a batch's windows run (two at a time
on XLA:CPU, batched elsewhere) is the backend policy's choice (:mod:`eventgem_jax.backend`).
"""

from __future__ import annotations

import dataclasses
import functools
from collections.abc import Iterable, Iterator

import jax
import jax.numpy as jnp
import numpy as np
from flax import nnx

from eventgem_jax.backend import map_pairs, policy
from eventgem_jax.errors import EventGemError
from eventgem_jax.frames import triplets as T
from eventgem_jax.frames.resize import area_weights
from eventgem_jax.models import eventvlad as V
from eventgem_jax.models import eventvlad_denoiser as Dn

__all__ = ["EventVLAD", "distance_matrix", "to_uint8", "vgg_gray", "vgg_input"]


def to_uint8(y: jax.Array) -> jax.Array:
    """The denoiser's PNG: ``(clip(y, 0, 1) * 255 + 0.5).astype(uint8)`` (round half up), exactly.

    The product is rounded to float32 before the +0.5 as numpy does (an optimization barrier
    keeps XLA from fusing the two into one multiply-add, which would move pixels that sit
    on a rounding boundary).
    """
    scaled = jax.lax.optimization_barrier(jnp.clip(y.astype(jnp.float32), 0.0, 1.0) * np.float32(255.0))
    return jnp.floor(scaled + np.float32(0.5)).astype(jnp.uint8)


def vgg_gray(u8: jax.Array, size: int = 224) -> jax.Array:
    """(..., H, W) uint8 -> (..., size, size) uint8: ``cv2.resize(INTER_AREA)`` on the 8-bit image.

    OpenCV weights in float32 and rounds half to even (``cvRound``). At 256 -> 224 every
    weight is a multiple of 1/8, so each product and partial sum is exact in float32 and
    the summation order does not matter: the result is bit-exact.
    """
    h, w = u8.shape[-2:]
    wy = jnp.asarray(area_weights(h, size))
    wx = jnp.asarray(area_weights(w, size))
    hp = jax.lax.Precision.HIGHEST
    rows = jnp.einsum("...hw,ow->...ho", u8.astype(jnp.float32), wx, precision=hp)
    out = jnp.einsum("ph,...ho->...po", wy, rows, precision=hp)
    return jnp.clip(jnp.round(out), 0, 255).astype(jnp.uint8)


def vgg_input(gray: jax.Array, mean_rgb=V.VGG_MEAN_RGB) -> jax.Array:
    """(..., 224, 224) uint8 gray -> (..., 224, 224, 3) float32: GRAY2RGB, minus the RGB mean."""
    return gray.astype(jnp.float32)[..., None] - jnp.asarray(mean_rgb, jnp.float32)


def distance_matrix(references, queries) -> np.ndarray:
    """Event-LAB's ``D = (1 - q @ r.T).T``: (n_ref, n_query) float32, rows = references."""
    r = jnp.asarray(references, jnp.float32)
    q = jnp.asarray(queries, jnp.float32)
    if r.ndim != 2 or q.ndim != 2 or r.shape[1] != q.shape[1]:
        raise EventGemError(f"distance_matrix needs (n, D) descriptors of one D, got {r.shape} and {q.shape}")
    return np.asarray(1.0 - jnp.matmul(q, r.T, precision=jax.lax.Precision.HIGHEST)).T


# --------------------------------------------------------------------------- compiled stages


def _per_window(fn, xs):
    """``fn`` (batch in, batch out) over a batch as the backend policy says: on XLA:CPU two
    windows a step as independent batch-1 graphs (:func:`~eventgem_jax.backend.map_pairs`;
    the batched graph's activations outgrow the caches), elsewhere as one batched graph."""
    if policy().pair_windows and xs.shape[0] > 1:
        return map_pairs(lambda x: fn(x[None])[0], xs)
    return fn(xs)


@functools.partial(jax.jit, static_argnames=("spec",))
def _images(frames, spec: T.DenoiserInputSpec):
    return jax.vmap(lambda f: T.denoiser_image(f, spec))(frames)


@functools.lru_cache(maxsize=8)
def _describe_fn(den_graph, net_graph, with_u8: bool):
    def run(den_state, net_state, images):
        den = nnx.merge(den_graph, den_state)
        net = nnx.merge(net_graph, net_state)
        u8 = to_uint8(_per_window(den.reconstruct, T.sliding_triplets(images)))
        x = vgg_input(vgg_gray(u8, net.cfg.input_size), net.cfg.mean_rgb)
        desc = _per_window(net, x)
        return (desc, u8) if with_u8 else desc

    return jax.jit(run)


@functools.lru_cache(maxsize=8)
def _vlad_fn(net_graph):
    def run(net_state, u8):
        net = nnx.merge(net_graph, net_state)
        trace = {}
        gray = vgg_gray(u8, net.cfg.input_size)
        desc = net(vgg_input(gray, net.cfg.mean_rgb), trace)
        return desc, gray, trace

    return jax.jit(run)


@dataclasses.dataclass
class TraverseDescriptors:
    """A traverse's descriptors: ``descriptors[j]`` describes window ``windows[j]``."""

    descriptors: np.ndarray  # (n - 2, D) float32, not unit length
    windows: np.ndarray  # (n - 2,) int64: 1 .. n - 2
    n_windows: int
    denoised_u8: np.ndarray | None = None  # (n - 2, 256, 256) uint8 when asked for


class EventVLAD:
    """EventVLAD over polarity frames: the denoiser and VGG16 + NetVLAD under one jit.

    Args:
        denoiser: an :class:`~eventgem_jax.models.eventvlad_denoiser.EventDenoiser` (from its
            weights folder: ``eventvlad_denoiser.load(dir)[0]``, as every network loads).
        net: an :class:`~eventgem_jax.models.eventvlad.EventVLADNet` (``eventvlad.load(dir)[0]``).
        spec: the denoiser's input options (Event-LAB's defaults).
        batch_size: triplets per compiled call (the last batch is padded, so one compile
            serves a traverse).
    """

    def __init__(self, denoiser: Dn.EventDenoiser, net: V.EventVLADNet, *,
                 spec: T.DenoiserInputSpec = T.DenoiserInputSpec(), batch_size: int = 8):
        if batch_size < 1:
            raise EventGemError(f"batch_size must be positive, got {batch_size}")
        if spec.size % denoiser.cfg.input_multiple:
            raise EventGemError(f"the denoiser input size {spec.size} is not a multiple of "
                                f"{denoiser.cfg.input_multiple}")
        self.spec, self.batch_size = spec, batch_size
        self._den = nnx.split(denoiser)
        self._net = nnx.split(net)
        self.dim = net.cfg.dim

    def images(self, frames) -> jax.Array:
        """(n, H, W, 2) polarity frames -> (n, 256, 256) denoiser images."""
        frames = jnp.asarray(frames, jnp.float32)
        if frames.ndim != 4 or frames.shape[-1] != 2:
            raise EventGemError(f"EventVLAD needs polarity frames (n, H, W, 2), got shape {tuple(frames.shape)}")
        self.spec.cropped_hw(frames.shape[1], frames.shape[2])
        return _images(frames, self.spec)

    def describe_images(self, images) -> np.ndarray:
        """(m + 2, S, S) consecutive denoiser images -> (m, D) descriptors, one per triplet."""
        return self._describe_images(jnp.asarray(images, jnp.float32), False)

    def _describe_images(self, images, with_u8: bool):
        """(m + 2, S, S) images -> descriptors (m, D) [and u8], in batches of ``batch_size``
        triplets; a shorter remainder is padded to the next power of two (at most log2 of the
        batch size extra compiles, never a full batch of padding for a few windows)."""
        m = images.shape[0] - 2
        fn = _describe_fn(self._den[0], self._net[0], with_u8)
        out = []
        for s in range(0, m, self.batch_size):
            left = min(self.batch_size, m - s)
            b = min(self.batch_size, 1 << (left - 1).bit_length())
            chunk = images[s:s + left + 2]
            pad = b + 2 - chunk.shape[0]
            if pad:  # repeat the last image: the padded triplets' results are dropped
                chunk = jnp.concatenate([chunk, jnp.repeat(chunk[-1:], pad, axis=0)])
            res = fn(self._den[1], self._net[1], chunk)
            out.append(jax.tree.map(lambda a: np.asarray(a)[: b - pad], res))
        return jax.tree.map(lambda *a: np.concatenate(a), *out)

    def describe(self, frames, *, keep_u8: bool = False) -> TraverseDescriptors:
        """All of a traverse's descriptors from its (n, H, W, 2) polarity frames (n >= 3)."""
        n = int(np.shape(frames)[0])
        windows = T.triplet_centres(n)
        res = self._describe_images(self.images(frames), keep_u8)
        desc, u8 = res if keep_u8 else (res, None)
        return TraverseDescriptors(desc, windows, n, u8)

    def stream(self, frame_batches: Iterable) -> Iterator[np.ndarray]:
        """Descriptors as frames arrive: yields (k, D) for each batch of (k, H, W, 2) frames,
        one per triplet completed by that batch (the first two frames of the traverse
        complete none). The last two images are carried from batch to batch."""
        held = None
        for frames in frame_batches:
            imgs = self.images(frames)
            held = imgs if held is None else jnp.concatenate([held, imgs])
            if held.shape[0] < 3:
                yield np.zeros((0, self.dim), np.float32)
                continue
            yield self._describe_images(held, False)
            held = held[-2:]

    def describe_png(self, u8, *, trace: bool = False):
        """The VGG16 + NetVLAD stage alone from denoised 8-bit images (m, 256, 256) uint8.

        Returns (descriptors (m, D), VGG input gray (m, 224, 224) uint8[, taps dict]).
        """
        u8 = jnp.asarray(u8)
        if u8.ndim != 3 or u8.dtype != jnp.uint8:
            raise EventGemError(f"describe_png needs (m, H, W) uint8 images, got {u8.dtype} {tuple(u8.shape)}")
        desc, gray, taps = _vlad_fn(self._net[0])(self._net[1], u8)
        out = (np.asarray(desc), np.asarray(gray))
        return out + ({k: np.asarray(v) for k, v in taps.items()},) if trace else out
