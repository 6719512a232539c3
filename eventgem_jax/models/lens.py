"""LENS (Hines, Milford, Fischer, Sci. Robotics 2025; AdamDHines/LENS @ f44a08c) inference in JAX.

LENS is a three-layer spiking network for place recognition on tiny event frames:

    frame (uint8, roi x roi) -> one pixel per k x k block (k = roi // dims) -> /255
    -> Bernoulli raster over ``timebin`` steps -> IAF (identity on 0/1 input)
    -> W1 (feature, FN x IN) -> IAF -> W2 (output, DB x FN) -> IAF -> spike counts per place.

What the authors' code does, reproduced here (``shared/golden/lens/README.md``):

* **Subsampling**: a one-hot stride-k convolution whose "centre" is ``k//2 - 1`` (not the
  centre): pixel ``(k*i + c, k*j + c)`` with ``c = (k//2 - 1) mod k``, flattened ``i*dims + j``.
* **Noise**: ``torch.manual_seed(seed)`` inside every ``__getitem__``, so every frame is compared
  with **the same** uniform matrix ``U`` (timebin x roi*roi). It equals, bit for bit, numpy's
  ``RandomState(seed).randint(0, 2**32, ...)`` masked to 24 bits times ``2**-24``
  (:func:`noise_matrix`); spikes are ``U < x``.
* **IAF** (sinabs ``IAFSqueeze`` + ``MultiSpike`` + ``MembraneSubtract``, threshold 1,
  ``min_v_mem`` -1), per step: ``v += I; s = (v > 0) * trunc(v); v -= s; v = relu(v + 1) - 1``
  (written as the clamp, which is not bit-identical to ``max(v, -1)``). A step can emit several
  spikes.
* **State carried across queries**: the membranes are never reset between frames (the authors'
  loop); ``reset_state=True`` resets them at the start of every frame instead.
* The trained thresholds (``*.thr``) are kept in the model but unused at inference, as there.

Layout: weights are stored as NNX ``Linear`` kernels (in, out); rasters and currents are
(steps, neurons). The per-step currents are one product over all steps of a block of frames
(the inputs of a layer do not depend on its state), and the three IAF layers are ``lax.scan``
recurrences over the concatenated steps of the block, so the state flows from frame to frame.

The currents are summed in torch's order (:func:`torch_order_currents`): a spike lands on the
threshold's side its current's last bit puts it, so spike-exact parity needs the reference's
float32 sums, not merely close ones. The golden run's GEMM adds the K products of each current
in order, one rounding each (checked: all 150,000 recorded currents bit-identical), whereas
XLA:CPU's dot blocks the sum by the machine's vector width (on an AVX2-only CPU 6,698 of them
differ by an ulp and a spike moves by a step). ``exact_order=False`` uses the dot (faster).
"""

from __future__ import annotations

import dataclasses
import functools
import math
import re

import jax
import jax.numpy as jnp
import numpy as np
from flax import nnx

from eventgem_jax.checkpoint import ModelConfig, ModelSpec
from eventgem_jax.errors import EventGemError

__all__ = ["MODEL_NAME", "SPEC", "Lens", "LensConfig", "frame_hw", "iaf_scan", "input_intensity", "load",
           "noise_matrix",
           "rounded", "run", "spike_counts", "subsample_index", "torch_order_currents"]

MODEL_NAME = "lens"
THRESHOLD = 1.0   # sinabs IAFSqueeze spike_threshold
MIN_V_MEM = -1.0  # sinabs from_model default min_v_mem
_NAME_RE = re.compile(r"IN(\d+)_FN(\d+)_DB(\d+)")


@dataclasses.dataclass(frozen=True, kw_only=True)
class LensConfig(ModelConfig):
    """LENS network and inference settings; defaults are the authors' ``main.py`` defaults
    (dims 10, feature_multiplier 2, 100 places, timebin 250, torch seed 50)."""

    n_input: int = 100      # IN = dims * dims
    n_feature: int = 200    # FN
    n_places: int = 100     # DB: one output neuron per reference place
    timebin: int = 250      # simulation steps per frame
    noise_seed: int = 50    # torch.manual_seed in CustomImageDataset.__getitem__
    reset_state: bool = False  # authors: membranes carried from frame to frame

    def __post_init__(self):
        for name in ("n_input", "n_feature", "n_places", "timebin"):
            if int(getattr(self, name)) < 1:
                raise EventGemError(f"LENS {name} must be >= 1, got {getattr(self, name)}")
        if math.isqrt(self.n_input) ** 2 != self.n_input:
            raise EventGemError(f"LENS n_input must be a square (dims x dims), got {self.n_input}")

    @property
    def dims(self) -> int:
        return math.isqrt(self.n_input)

    @property
    def name(self) -> str:
        """The authors' architecture tag, e.g. ``IN100_FN200_DB100``."""
        return f"IN{self.n_input}_FN{self.n_feature}_DB{self.n_places}"

    @classmethod
    def from_name(cls, name: str, **kw) -> LensConfig:
        """Parses ``...LENS_IN100_FN200_DB100.pth`` (the authors' model file names)."""
        m = _NAME_RE.search(str(name))
        if m is None:
            raise EventGemError(f"{name}: no LENS architecture tag INxx_FNxx_DBxx in the name")
        return cls(n_input=int(m[1]), n_feature=int(m[2]), n_places=int(m[3]), **kw)


class LensLayer(nnx.Module):
    """One trained layer: ``w`` (bias-free Linear, torch ``w.weight`` transposed) and ``thr``."""

    def __init__(self, n_in: int, n_out: int, *, rngs: nnx.Rngs):
        self.w = nnx.Linear(n_in, n_out, use_bias=False, rngs=rngs)
        self.thr = nnx.Param(jnp.zeros((1, n_out), jnp.float32))


class Lens(nnx.Module):
    """The two trained LENS layers; attribute names mirror the authors' state dict."""

    def __init__(self, cfg: LensConfig, *, rngs: nnx.Rngs | None = None):
        rngs = rngs or nnx.Rngs(0)
        self.cfg = cfg
        self.feature_layer = LensLayer(cfg.n_input, cfg.n_feature, rngs=rngs)
        self.output_layer = LensLayer(cfg.n_feature, cfg.n_places, rngs=rngs)

    def weights(self) -> tuple[jax.Array, jax.Array]:
        """(W1 (FN, IN), W2 (DB, FN)) in the authors' (out, in) layout."""
        return self.feature_layer.w.kernel[...].T, self.output_layer.w.kernel[...].T


SPEC = ModelSpec(name=MODEL_NAME, config=LensConfig, build=Lens, label="LENS",
                 small=LensConfig(n_input=16, n_feature=32, n_places=8, timebin=20),
                 convert="python -m weights_convert lens SRC DIR' or 'eventgem train-lens", bfloat16="float32")
load = SPEC.load  # (model, meta) from ``python -m weights_convert lens`` or ``eventgem train-lens`` output


# --------------------------------------------------------------------------- input side


def frame_hw(roi) -> tuple[int, int]:
    """(height, width) of a LENS frame: ``roi`` is v0.1.1's square side or (height, width)."""
    if isinstance(roi, (tuple, list, np.ndarray)):
        h, w = (int(v) for v in roi)
        return h, w
    return int(roi), int(roi)


def _axis_pixels(n: int, dims: int, what: str, *, drop_extra: bool) -> np.ndarray:
    """The pixels along one axis of ``n`` the one-hot stride-k convolution keeps (k = n // dims):
    its first ``dims`` outputs; ``drop_extra`` allows the convolution more outputs than that."""
    k = n // dims if dims else 0
    blocks = (n - k) // k + 1 if k else 0
    if k < 1 or blocks < dims or (blocks > dims and not drop_extra):
        raise EventGemError(f"LENS frames of {what} do not subsample to {dims}x{dims} "
                            f"(the authors' kernel {n} // {dims} = {k} gives {blocks})")
    c = (k // 2 - 1) % k  # the code's "centre", torch's negative index for k = 1
    return k * np.arange(dims) + c


def subsample_index(roi, dims: int) -> np.ndarray:
    """Flat pixel indices (dims*dims,) the authors' one-hot stride-k convolution selects.

    ``roi``: v0.1.1's square side, or (height, width) of a W x H region (the Event-LAB LENS's
    ``--roi_dim W H``). v0.1.1 takes square frames only; the W x H form is its natural extension
    (inferred: that LENS version is not readable): a kernel per axis, ``k_y = H // dims``,
    ``k_x = W // dims``, each with v0.1.1's "centre" ``k//2 - 1``, flattened row-major ``i*dims + j``.
    A square region raises when an axis does not give exactly ``dims`` blocks (v0.1.1's network
    would then see another input size). A non-square one (only the newer LENS takes them) keeps the
    first ``dims`` blocks of an axis that gives more, so its trailing pixels are not read: on the
    paper's NSAVP setting (640 x 480, dims 28) ``640 // 28 = 22`` gives 29 columns and the last
    ``640 - 28 * 22 = 24`` are dropped (no integer kernel gives 28 blocks of 640); the network takes
    ``dims * dims`` inputs, so it cannot read more (also inferred). Fewer than ``dims`` blocks raise."""
    h, w = frame_hw(roi)
    dims = int(dims)
    what = f"{h}x{w} pixels" if h != w else f"{h}x{h} pixels"
    rows = _axis_pixels(h, dims, what, drop_extra=h != w)
    cols = _axis_pixels(w, dims, what, drop_extra=h != w)
    return (rows[:, None] * w + cols[None, :]).reshape(-1)


@functools.lru_cache(maxsize=4)
def _noise_full(timebin: int, n_pixels: int, seed: int) -> np.ndarray:
    u = np.random.RandomState(seed).randint(0, 2 ** 32, timebin * n_pixels, dtype=np.uint64).astype(np.uint32)
    return ((u & 0xFFFFFF).astype(np.float32) * np.float32(2.0 ** -24)).reshape(timebin, n_pixels)


@functools.lru_cache(maxsize=4)
def _noise_columns(timebin: int, n_pixels: int, seed: int, columns: tuple) -> np.ndarray:
    """The ``columns`` of :func:`_noise_full` drawn one row at a time (a full-sensor frame's
    matrix would not fit in memory: 1000 x 89,960 for a DAVIS346). The draws are the same
    sequence (one 32-bit output per value), so the columns are bit-identical."""
    rs, idx = np.random.RandomState(seed), np.asarray(columns)
    out = np.empty((timebin, len(idx)), np.float32)
    for t in range(timebin):
        u = rs.randint(0, 2 ** 32, n_pixels, dtype=np.uint64).astype(np.uint32)[idx]
        out[t] = (u & 0xFFFFFF).astype(np.float32) * np.float32(2.0 ** -24)
    return out


def noise_matrix(timebin: int, roi, dims: int, seed: int = 50) -> np.ndarray:
    """(timebin, dims*dims) float32: the columns of torch's ``manual_seed(seed); rand(timebin,
    H*W)`` that the subsampling keeps, regenerated bit-exactly with numpy (torch's CPU
    ``rand`` is mt19937 output masked to 24 bits times 2**-24). ``roi``: as :func:`subsample_index`."""
    h, w = frame_hw(roi)
    idx = subsample_index((h, w), dims)
    if h * w <= 160 * 160:
        return np.ascontiguousarray(_noise_full(int(timebin), h * w, int(seed))[:, idx])
    return _noise_columns(int(timebin), h * w, int(seed), tuple(int(i) for i in idx)).copy()


def input_intensity(frames, dims: int) -> np.ndarray:
    """(n, dims*dims) float32 ``uint8 / 255`` at the subsampled pixels of uint8 frames (n, H, W)
    (square in v0.1.1; W x H as :func:`subsample_index`)."""
    frames = np.asarray(frames)
    if frames.ndim != 3:
        raise EventGemError(f"LENS frames must be a stack (n, H, W), got shape {frames.shape}")
    if frames.dtype != np.uint8:
        raise EventGemError(f"LENS frames must be uint8 event-count images, got {frames.dtype}")
    idx = subsample_index(frames.shape[1:], dims)
    return frames.reshape(len(frames), -1)[:, idx].astype(np.float32) / np.float32(255)


# --------------------------------------------------------------------------- the network


def zero_state(cfg: LensConfig) -> tuple[jax.Array, jax.Array, jax.Array]:
    return (jnp.zeros(cfg.n_input, jnp.float32), jnp.zeros(cfg.n_feature, jnp.float32),
            jnp.zeros(cfg.n_places, jnp.float32))


def _iaf_step(v, i):
    v = v + i
    s = jnp.where(v > 0, jnp.trunc(v / THRESHOLD), 0.0).astype(v.dtype)
    v = v - s * THRESHOLD
    v = jax.nn.relu(v - MIN_V_MEM) + MIN_V_MEM
    return v, s


def iaf_scan(currents: jax.Array, v0: jax.Array, reset: jax.Array | None = None,
             keep: jax.Array | None = None) -> tuple[jax.Array, jax.Array]:
    """sinabs IAF (MultiSpike, MembraneSubtract, min_v_mem -1) over steps.

    Args:
      currents: (steps, n) input currents.
      v0: (n,) membrane before the first step.
      reset: optional (steps,) bool; where True the membrane is zeroed before that step.
      keep: optional (steps,) bool; where False the step is padding: the membrane is left as it
        was and no spike is emitted (a zero-current step is not an identity: the min_v_mem clamp
        rounds the membrane).

    Returns:
      (spikes (steps, n) float32 counts, final membrane (n,)).
    """
    if reset is None and keep is None:
        v, s = jax.lax.scan(_iaf_step, v0, currents)
        return s, v
    steps = currents.shape[0]
    reset = jnp.zeros(steps, bool) if reset is None else reset
    keep = jnp.ones(steps, bool) if keep is None else keep

    def step(v, xs):
        i, r, k = xs
        v_new, s = _iaf_step(jnp.where(r, jnp.zeros_like(v), v), i)
        return jnp.where(k, v_new, v), jnp.where(k, s, jnp.zeros_like(s))

    v, s = jax.lax.scan(step, v0, (currents, reset, keep))
    return s, v


def rounded(p: jax.Array, zero: jax.Array) -> jax.Array:
    """``p`` as a stored float32, so that no later add is fused with the multiply that made it.

    XLA:CPU contracts ``a + b * c`` into one FMA (a single rounding), where torch rounds the
    product first. An OR with a traced zero (opaque to the compiler) leaves the bits unchanged
    and keeps the product a separate, rounded value.
    """
    return jax.lax.bitcast_convert_type(jax.lax.bitcast_convert_type(p, jnp.uint32) | zero, jnp.float32)


def torch_order_currents(spikes: jax.Array, wt: jax.Array, zero: jax.Array) -> jax.Array:
    """``spikes @ wt`` ((m, K) @ (K, n)) summed as the golden run's torch GEMM sums it: for each
    output, the K products in order, each rounded, each add rounded (a rolled ``lax.scan`` over
    K, which XLA does not re-associate; ``zero``: a traced uint32 0, see :func:`rounded`)."""

    def step(acc, xs):
        s_k, w_k = xs
        return acc + rounded(s_k[:, None] * w_k[None, :], zero), None

    acc, _ = jax.lax.scan(step, jnp.zeros((spikes.shape[0], wt.shape[1]), jnp.float32), (spikes.T, wt))
    return acc


def spike_counts(w1, w2, intensity, noise, state, *, reset_state: bool = False, with_spikes: bool = False,
                 exact_order: bool = True, n_valid: int | None = None):
    """LENS on a block of frames, membranes carried through the block.

    Args:
      w1: (FN, IN) feature weights; w2: (DB, FN) output weights (the authors' layout).
      intensity: (n, IN) float32 ``uint8/255`` per frame at the subsampled pixels.
      noise: (T, IN) the shared uniform matrix (:func:`noise_matrix`).
      state: the three membranes before the first frame.
      reset_state: zero the membranes at the start of every frame.
      exact_order: sum the currents in torch's order (:func:`torch_order_currents`, spike-exact
        parity on any CPU); False: one dot each (faster, an ulp away on some machines).
      with_spikes: also return the per-step input raster and feature / output spikes and currents.
      n_valid: only the first ``n_valid`` frames are real, the rest pad the block to a shape
        already compiled: their steps leave the membranes as they were and count no spike.

    Returns:
      dict with ``counts`` (n, DB) float32 output spike counts (the similarity row of each frame
      against every place), ``state`` (the membranes after the last frame) and, with
      ``with_spikes``, ``raster`` (n, T, IN), ``feature_spikes`` (n, T, FN), ``output_spikes``
      (n, T, DB), ``feature_current`` (n, T, FN), ``output_current`` (n, T, DB).
    """
    valid = None if n_valid is None else np.int32(n_valid)  # a host scalar: no device op to convert it
    return _spike_counts(w1, w2, intensity, noise, state, jnp.zeros((), jnp.uint32), valid, reset_state=reset_state,
                         with_spikes=with_spikes, exact_order=exact_order)


@functools.partial(jax.jit, static_argnames=("reset_state", "with_spikes", "exact_order"))
def _spike_counts(w1, w2, intensity, noise, state, zero, n_valid, *, reset_state: bool, with_spikes: bool,
                  exact_order: bool):
    n, n_in = intensity.shape
    t = noise.shape[0]
    raster = (noise[None, :, :] < intensity[:, None, :]).astype(jnp.float32).reshape(n * t, n_in)
    reset = (jnp.arange(n * t) % t == 0) if reset_state else None
    keep = None if n_valid is None else jnp.arange(n * t) < n_valid * t
    v1, v2, v3 = state
    s1, v1 = iaf_scan(raster, v1, reset, keep)

    def currents(s, w):
        if exact_order:
            return torch_order_currents(s, w.T, zero)
        return jnp.dot(s, w.T, precision=jax.lax.Precision.HIGHEST)

    i2 = currents(s1, w1)
    s2, v2 = iaf_scan(i2, v2, reset, keep)
    i3 = currents(s2, w2)
    s3, v3 = iaf_scan(i3, v3, reset, keep)
    out = {"counts": s3.reshape(n, t, -1).sum(axis=1), "state": (v1, v2, v3)}
    if with_spikes:
        out.update(raster=raster.reshape(n, t, n_in), feature_spikes=s2.reshape(n, t, -1),
                   output_spikes=s3.reshape(n, t, -1), feature_current=i2.reshape(n, t, -1),
                   output_current=i3.reshape(n, t, -1))
    return out


def run(model: Lens, frames, *, state=None, block: int = 64, progress=None) -> tuple[np.ndarray, tuple]:
    """Similarity rows of uint8 frames (n, H, W) against the model's places.

    Frames are processed in order, in equal blocks of at most ``block`` frames (the membranes
    flow across blocks exactly as across frames); a short last block is padded to the others'
    size with masked frames, so any traverse with the same block size reuses the same two
    compiled graphs: the block, and the block with masked padding (only the short block runs
    the masked one: its per-step select would slow every block). Returns ``(counts (n, DB)
    float32, state)``; pass the state back to continue a traverse.
    """
    cfg = model.cfg
    frames = np.asarray(frames)
    if frames.ndim != 3 or len(frames) == 0:
        raise EventGemError(f"LENS needs a non-empty stack of frames (n, H, W), got shape {frames.shape}")
    x = input_intensity(frames, cfg.dims)
    if x.shape[1] != cfg.n_input:
        raise EventGemError(f"frames give {x.shape[1]} inputs, the model takes {cfg.n_input}")
    noise = jnp.asarray(noise_matrix(cfg.timebin, frames.shape[1:], cfg.dims, cfg.noise_seed))
    w1, w2 = model.weights()
    state = zero_state(cfg) if state is None else state
    size = math.ceil(len(x) / math.ceil(len(x) / block))  # equal blocks of at most `block`
    rows = []
    for a in range(0, len(x), size):
        xb = x[a:a + size]
        m = len(xb)
        if m < size:  # the short last block, padded to the compiled shape with masked frames
            xb = np.concatenate([xb, np.zeros((size - m, xb.shape[1]), xb.dtype)])
        out = spike_counts(w1, w2, jnp.asarray(xb), noise, state, reset_state=cfg.reset_state,
                           n_valid=m if m < size else None)
        state = out["state"]
        rows.append(np.asarray(out["counts"])[:m])
        if progress is not None:
            progress(m)
    return np.concatenate(rows), state
