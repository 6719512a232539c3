"""SuperEvent keypoints and descriptors as EventGeM 0.1.0 extracts them, under jit.

Per window (EventGeM ``extract_superevent_features_for_dir`` + SuperEvent ``fast_nms``):

1. NMS: a pixel survives if it equals the max of its 5x5 neighbourhood (-inf padding), so
   plateaus survive whole ("ties survive", as in the reference).
2. Threshold: score > 1e-6 (the value ``fast_nms`` uses whenever top_k is given).
3. The top k by score (k = max(H, W) // 2 in EventGeM), equal scores in row-major order, as
   a stable sort of ``nonzero()`` output gives. Fewer than k candidates: ``valid`` is False
   for the rest, whose keypoints, scores and descriptors are 0.
4. Descriptors: the reference upsamples the coarse (H/8, W/8, 256) grid x8 bilinearly
   (align_corners=False), divides by ||d|| + 1e-6 and reads the integer pixel; here the
   same four-tap bilinear weights are applied at the k keypoints only, so the dense
   256 x H x W map is never built. Then L2 normalised (eps 1e-12, ``F.normalize``).
5. Coordinates: (x, y) = (col + left, row + top) in the full frame, the crop offsets of
   :func:`eventgem_jax.frames.representations.crop_offsets` added back.

All functions take one window; ``extract_batch`` vmaps over a leading batch axis.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np
from flax import nnx
from jax.sharding import PartitionSpec as P

from eventgem_jax.backend import map_pairs, policy
from eventgem_jax.errors import EventGemError
from eventgem_jax.models.gem import gem
from eventgem_jax.models.superevent import check_input_shape
from eventgem_jax.precision import full
from eventgem_jax.stages.retrieval import AXIS, pad_to_devices

__all__ = ["GEM_EPS", "KeypointExtractor", "default_top_k", "dense_descriptors", "extract", "extract_batch",
           "forward_window", "nms_mask", "sample_descriptors", "top_k_keypoints"]

NMS_BOX = 5
THRESHOLD = 1e-6


def default_top_k(height: int, width: int) -> int:
    """EventGeM's k = max(H, W) // 2 (160 at 240x320)."""
    return max(height, width) // 2


def nms_mask(prob: jax.Array, *, box: int = NMS_BOX) -> jax.Array:
    """(H, W) bool: pixels equal to their box x box max (torch max_pool2d pads with -inf)."""
    r = box // 2
    pooled = jax.lax.reduce_window(prob, -jnp.inf, jax.lax.max, (box, box), (1, 1), ((r, r), (r, r)))
    return prob == pooled


def top_k_keypoints(prob: jax.Array, *, k: int, box: int = NMS_BOX, threshold: float = THRESHOLD):
    """NMS + threshold + top k of one (H, W) probability map.

    Returns:
      rc: (k, 2) int32 (row, col) in the map; scores: (k,) float32; valid: (k,) bool.
    """
    h, w = prob.shape
    if k > h * w:
        raise EventGemError(f"top-k {k} exceeds the {h}x{w} map")
    keep = nms_mask(prob, box=box) & (prob > threshold)
    masked = jnp.where(keep, prob, -jnp.inf).reshape(-1)
    # lax.top_k orders equal values by index, i.e. row-major, like torch.sort on nonzero().
    scores, idx = jax.lax.top_k(masked, k)
    valid = scores > -jnp.inf
    rc = jnp.stack([idx // w, idx % w], axis=-1).astype(jnp.int32)
    return jnp.where(valid[:, None], rc, 0), jnp.where(valid, scores, 0.0), valid


def _bilinear_taps(p, n_coarse: int, grid: int):
    """Source taps of torch's bilinear x``grid`` upsample (align_corners=False) at output
    pixel ``p``: s = max((p + 0.5) / grid - 0.5, 0), i0 = floor(s), i1 = min(i0 + 1, n - 1)."""
    s = jnp.maximum((p.astype(jnp.float32) + 0.5) / grid - 0.5, 0.0)
    i0 = jnp.floor(s).astype(jnp.int32)
    i1 = jnp.minimum(i0 + 1, n_coarse - 1)
    l1 = s - i0.astype(jnp.float32)
    return i0, i1, 1.0 - l1, l1


def sample_descriptors(desc_raw: jax.Array, rc: jax.Array, *, grid: int = 8, eps: float = 1e-6) -> jax.Array:
    """Descriptors of the dense x``grid`` map at integer pixels ``rc`` (k, 2), from the coarse
    (Hc, Wc, D) grid without building the dense map; returns (k, D), L2-normalised."""
    hc, wc, d = desc_raw.shape
    y0, y1, wy0, wy1 = _bilinear_taps(rc[:, 0], hc, grid)
    x0, x1, wx0, wx1 = _bilinear_taps(rc[:, 1], wc, grid)
    flat = desc_raw.reshape(hc * wc, d)

    def tap(yy, xx):
        return jnp.take(flat, yy * wc + xx, axis=0)

    # Same association as torch's upsample_bilinear2d kernel: rows outside, columns inside.
    v = wy0[:, None] * (wx0[:, None] * tap(y0, x0) + wx1[:, None] * tap(y0, x1)) + \
        wy1[:, None] * (wx0[:, None] * tap(y1, x0) + wx1[:, None] * tap(y1, x1))
    v = v / (jnp.sqrt(jnp.sum(v * v, axis=-1, keepdims=True)) + eps)  # the dense map's own norm
    return v / jnp.maximum(jnp.linalg.norm(v, axis=-1, keepdims=True), 1e-12)  # EventGeM's F.normalize


def dense_descriptors(desc_raw: jax.Array, *, grid: int = 8, eps: float = 1e-6) -> jax.Array:
    """The reference's full (H, W, D) map (for tests only: it is 78 MB at 240x320)."""
    hc, wc, _ = desc_raw.shape
    rows, cols = jnp.meshgrid(jnp.arange(hc * grid), jnp.arange(wc * grid), indexing="ij")
    rc = jnp.stack([rows.ravel(), cols.ravel()], -1)
    hc_, wc_ = _bilinear_taps(rc[:, 0], hc, grid), _bilinear_taps(rc[:, 1], wc, grid)
    flat = desc_raw.reshape(hc * wc, -1)
    y0, y1, wy0, wy1 = hc_
    x0, x1, wx0, wx1 = wc_
    t = lambda yy, xx: flat[yy * wc + xx]
    v = wy0[:, None] * (wx0[:, None] * t(y0, x0) + wx1[:, None] * t(y0, x1)) + \
        wy1[:, None] * (wx0[:, None] * t(y1, x0) + wx1[:, None] * t(y1, x1))
    v = v / (jnp.sqrt(jnp.sum(v * v, axis=-1, keepdims=True)) + eps)
    return v.reshape(hc * grid, wc * grid, -1)


def extract(prob: jax.Array, desc_raw: jax.Array, *, k: int, offset: tuple[int, int] = (0, 0),
            grid: int = 8, box: int = NMS_BOX, threshold: float = THRESHOLD, eps: float = 1e-6) -> dict:
    """Keypoints of one window.

    Args:
      prob: (H, W) detector probability. desc_raw: (H/grid, W/grid, D) coarse descriptors.
      k: static number of keypoints. offset: (top, left) crop offset added to the coordinates.

    Returns:
      dict with ``keypoints`` (k, 2) float32 (x, y) in the full frame, ``scores`` (k,),
      ``descriptors`` (k, D) float32, ``valid`` (k,) bool; invalid rows are 0.
    """
    rc, scores, valid = top_k_keypoints(prob, k=k, box=box, threshold=threshold)
    desc = sample_descriptors(desc_raw, rc, grid=grid, eps=eps)
    top, left = offset
    xy = jnp.stack([rc[:, 1] + left, rc[:, 0] + top], axis=-1).astype(jnp.float32)
    return {
        "keypoints": jnp.where(valid[:, None], xy, 0.0),
        "scores": scores.astype(jnp.float32),
        "descriptors": jnp.where(valid[:, None], desc, 0.0).astype(jnp.float32),
        "valid": valid,
    }


@functools.partial(jax.jit, static_argnames=("k", "offset", "grid", "box", "threshold", "eps"))
def extract_batch(prob: jax.Array, desc_raw: jax.Array, *, k: int, offset: tuple[int, int] = (0, 0),
                  grid: int = 8, box: int = NMS_BOX, threshold: float = THRESHOLD, eps: float = 1e-6) -> dict:
    """:func:`extract` vmapped over a leading batch axis of ``prob`` (B, H, W) and ``desc_raw``."""
    fn = functools.partial(extract, k=k, offset=offset, grid=grid, box=box, threshold=threshold, eps=eps)
    return jax.vmap(fn)(prob, desc_raw)


# --------------------------------------------------------------------------- model + extraction


GEM_EPS = 1e-6  # the GeM clamp of EventGeM HEAD 0611d85's SuperEvent global descriptor


def forward_window(model, x: jax.Array, *, k: int, offset: tuple[int, int] = (0, 0), grid: int = 8,
                   eps: float = 1e-6, gem_p: float | None = None) -> dict:
    """One (H, W, C) window through SuperEvent and :func:`extract` (the per-window body of every
    compiled keypoint stage: offline, deployed, latency); ``gem_p``: also ``gem`` (C_fpn,), GeM
    (p, clamp 1e-6) over the FPN feature map both heads read, from the same forward."""
    out = model(x[None], intermediates=gem_p is not None)
    res = extract(out["prob"][0], out["descriptors_raw"][0], k=k, offset=offset, grid=grid, eps=eps)
    if gem_p is not None:
        res["gem"] = gem(full(out["fpn"]), gem_p, GEM_EPS)[0]  # clamp and power in float32 under any precision
    return res


@functools.lru_cache(maxsize=16)
def _forward_extract(graphdef, *, k, offset, grid, eps, chunk, mesh=None, gem_p=None):
    """The compiled network + extraction for one model structure and setting (cached, so
    every extractor of the same model shares compilations; the graph is closed over rather
    than a static argument, so a call does not hash it). ``mesh``: each device runs the same
    per-window program on its share of the batch (``shard_map`` over the batch axis).
    ``gem_p``: also ``gem``, GeM (p, clamp 1e-6) over the FPN map the heads read, from the
    same forward (:mod:`eventgem_jax.stages.superevent_global`)."""

    def one(state, x):  # (H, W, C) -> per-window outputs
        return forward_window(nnx.merge(graphdef, state), x, k=k, offset=offset, grid=grid, eps=eps, gem_p=gem_p)

    # ``chunk`` windows a network call (lax.map); at chunk None the backend policy decides: two
    # windows a step as independent graphs on CPU (a whole batch of 240x320 activations
    # overflows its caches), the batched graph on accelerators.
    def run(state, frames):
        if chunk is not None:
            return jax.lax.map(lambda x: one(state, x), frames, batch_size=chunk)
        if policy().pair_windows:
            return map_pairs(lambda x: one(state, x), frames)
        return jax.vmap(lambda x: one(state, x))(frames)

    if mesh is None:
        return jax.jit(run)


    return jax.jit(jax.shard_map(run, mesh=mesh, in_specs=(P(), P(AXIS)), out_specs=P(AXIS)))


class KeypointExtractor:
    """SuperEvent forward + extraction as one compiled function per (batch, H, W, k, offset).

    Args:
      model: a :class:`~eventgem_jax.models.superevent.SuperEvent`.
      k: keypoints per window (default EventGeM's max(H, W) // 2 of the network input).
      offset: (top, left) crop offset of the network input inside the full frame.
      chunk: windows per network call inside the compiled batch; None (default): as the
        backend policy (:mod:`eventgem_jax.backend`) says.
      mesh: shard each batch's windows over this 1-D mesh (``eventgem_jax.stages.retrieval.make_mesh``);
        a batch is padded with empty frames to a multiple of the devices, the padding dropped.
      gem_p: also return ``gem`` (B, 128), GeM with this exponent over the FPN feature map, in
        the same compiled graph (:mod:`eventgem_jax.stages.superevent_global`); None: keypoints only.
    """

    def __init__(self, model, *, k: int | None = None, offset: tuple[int, int] = (0, 0), chunk: int | None = None,
                 mesh=None, gem_p: float | None = None):
        self.mesh = mesh
        self.gem_p = None if gem_p is None else float(gem_p)
        self.chunk = None if chunk is None else int(chunk)
        self.cfg = model.cfg
        self.k = k
        self.offset = (int(offset[0]), int(offset[1]))
        self._graphdef, self._state = nnx.split(model)
        self._fns = {}

    def __call__(self, frames) -> dict:
        """frames (B, H, W, C) NHWC float32 -> dict of numpy arrays (see :func:`extract`)."""

        # numpy, or a jax.Array already on the device (iter_frames(device=True)): kept there.
        frames = frames if isinstance(frames, jax.Array) else np.asarray(frames, np.float32)
        if frames.ndim != 4:
            raise EventGemError(f"frames must be (n, H, W, {self.cfg.input_channels}) NHWC, got shape {frames.shape}")
        check_input_shape(frames.shape, self.cfg)
        finite = np.asarray(jnp.isfinite(frames).reshape(len(frames), -1).all(axis=1))
        if not finite.all():
            raise EventGemError(f"frame {int(np.argmin(finite))} holds NaN or infinite values; "
                                f"SuperEvent needs finite input in [0, 1]")
        k = self.k if self.k is not None else default_top_k(*frames.shape[1:3])
        if k not in self._fns:
            self._fns[k] = _forward_extract(self._graphdef, k=k, offset=self.offset, grid=self.cfg.grid_size,
                                            eps=self.cfg.descriptor_eps, chunk=self.chunk, mesh=self.mesh,
                                            gem_p=self.gem_p)
        if self.mesh is None:
            return jax.tree.map(np.asarray, self._fns[k](self._state, jnp.asarray(frames, jnp.float32)))

        x, n = pad_to_devices(jnp.asarray(frames, jnp.float32), self.mesh)
        return jax.tree.map(lambda a: np.asarray(a)[:n], self._fns[k](self._state, x))
