"""E2VID's whole-traverse stage: event windows -> voxel grids -> recurrent E2VID -> 8-bit frames.

Two modes:

* ``compat=None`` (default): one grayscale pass a window; the frame is the reconstruction
  after the authors' unsharp mask and byte cast, cropped to the sensor: (H, W) uint8.
* ``compat="event-lab"``: what Event-LAB runs (``run_reconstruction.py ... --color``,
  rpg_e2vid @ d0a7c00, ``image_reconstructor.py``): five passes a window, each with its own
  recurrent state -- the full-resolution grayscale and the four half-resolution sub-lattices
  R ``[0::2, 0::2]``, G ``[0::2, 1::2]``, W ``[1::2, 0::2]``, B ``[1::2, 1::2]`` -- and
  ``merge_channels_into_color_image`` (OpenCV, on the host): (H, W, 3) uint8 **RGB** (the
  PNG's BGR reversed, which is what AP-GeM reads). ``--color`` disables auto-HDR, so the
  tone map is the fixed ``255 img`` in both modes.

Per pass (``ImageReconstructor.update_reconstruction``): reflection pad to the next multiple
of ``2 ** num_encoders`` (``CropParameters``), network, unsharp mask ``1.3 img - 0.3 K * img``
with the zero-padded 5x5 kernel ``gkern(5, 1.0)`` (the square root of an outer product of
normal-CDF differences), ``clamp(255 img, 0, 255)``, a truncating byte cast, crop.

The recurrent state is carried across windows with ``lax.scan`` inside one jit call per chunk
of windows, and returned, so a traverse runs chunk by chunk with bounded memory.
"""

from __future__ import annotations

import dataclasses
import functools
import math

import cv2
import jax
import jax.numpy as jnp
import numpy as np
from flax import nnx

from eventgem_jax.errors import EventGemError
from eventgem_jax.frames import voxel
from eventgem_jax.frames.windows import bucket_capacity, pad_windows, time_windows
from eventgem_jax.models.e2vid import E2VID, init_state

COMPAT_MODES = (None, "event-lab")
UNSHARP_AMOUNT = 0.3
UNSHARP_SIGMA = 1.0
UNSHARP_SIZE = 5
HALF_SLICES = {"R": (0, 0), "G": (0, 1), "W": (1, 0), "B": (1, 1)}  # (row, col) offsets of each sub-lattice


@dataclasses.dataclass(frozen=True)
class Crop:
    """rpg_e2vid ``CropParameters``: reflection padding to a multiple of ``2 ** num_encoders`` and
    the crop window back to the sensor, both from the same (H, W)."""

    height: int
    width: int
    num_encoders: int

    @staticmethod
    def _optimal(size, n):
        return int(2 ** n * math.ceil(size / 2 ** n))

    @property
    def padded_hw(self) -> tuple[int, int]:
        return self._optimal(self.height, self.num_encoders), self._optimal(self.width, self.num_encoders)

    @property
    def pads(self) -> tuple[tuple[int, int], tuple[int, int]]:
        ph, pw = self.padded_hw
        return ((math.ceil(0.5 * (ph - self.height)), math.floor(0.5 * (ph - self.height))),
                (math.ceil(0.5 * (pw - self.width)), math.floor(0.5 * (pw - self.width))))

    @property
    def window(self) -> tuple[int, int, int, int]:
        """(iy0, iy1, ix0, ix1) of the sensor inside the padded frame."""
        ph, pw = self.padded_hw
        cy, cx = ph // 2, pw // 2
        return (cy - self.height // 2, cy + math.ceil(self.height / 2),
                cx - self.width // 2, cx + math.ceil(self.width / 2))

    def pad(self, x):
        """(..., H, W, C) -> reflection padded (torch ``ReflectionPad2d``)."""
        (t, b), (l, r) = self.pads
        if max(t, b) >= self.height or max(l, r) >= self.width:
            raise EventGemError(f"a {self.height}x{self.width} frame is too small to reflection-pad to "
                                f"{self.padded_hw[0]}x{self.padded_hw[1]}")
        widths = [(0, 0)] * (x.ndim - 3) + [(t, b), (l, r), (0, 0)]
        return jnp.pad(x, widths, mode="reflect")

    def crop(self, x):
        """(..., Hp, Wp) -> (..., H, W)."""
        y0, y1, x0, x1 = self.window
        return x[..., y0:y1, x0:x1]


def gkern(size: int = UNSHARP_SIZE, nsig: float = UNSHARP_SIGMA) -> np.ndarray:
    """rpg_e2vid ``gkern``: ``sqrt(outer(k1, k1)) / sum``, k1 the normal-CDF differences over
    ``linspace(-nsig - d/2, nsig + d/2, size + 1)``, ``d = (2 nsig + 1) / size``; float32."""
    d = (2 * nsig + 1.0) / size
    xs = np.linspace(-nsig - d / 2.0, nsig + d / 2.0, size + 1)
    cdf = np.array([0.5 * (1.0 + math.erf(v / math.sqrt(2.0))) for v in xs])
    k1 = np.diff(cdf)
    raw = np.sqrt(np.outer(k1, k1))
    return (raw / raw.sum()).astype(np.float32)


def unsharp(img, *, amount: float = UNSHARP_AMOUNT, sigma: float = UNSHARP_SIGMA):
    """(B, H, W, 1) -> ``(1 + amount) img - amount (K * img)``, K zero-padded (``UnsharpMaskFilter``)."""
    if amount <= 0:
        return img
    k = jnp.asarray(gkern(UNSHARP_SIZE, sigma))[:, :, None, None]
    p = UNSHARP_SIZE // 2
    blurred = jax.lax.conv_general_dilated(img, k, (1, 1), ((p, p), (p, p)),
                                           dimension_numbers=("NHWC", "HWIO", "NHWC"))
    return (1.0 + amount) * img - amount * blurred


def to_bytes(img):
    """``IntensityRescaler`` with Imin 0, Imax 1: ``clamp(255 img, 0, 255).byte()`` (truncates)."""
    return jnp.clip(255.0 * img, 0.0, 255.0).astype(jnp.uint8)


def _pass(model: E2VID, x, state, crop: Crop):
    """One reconstruction pass of a batch: (B, H, W, bins) normalised voxels -> (B, H, W) uint8."""
    img, state = model(crop.pad(x), state)
    u8 = to_bytes(unsharp(img))[..., 0]
    return crop.crop(u8), state


def half_lattices(vox):
    """(H, W, C) -> (4, H/2, W/2, C): the R, G, W, B sub-lattices, in that order."""
    return jnp.stack([vox[r::2, c::2] for r, c in HALF_SLICES.values()])


def initial_state(model: E2VID, height: int, width: int, *, compat: str | None = None):
    """The zero states a traverse starts from: a grayscale state, plus (compat) a batch-4 half-res state."""
    check_compat(compat)
    cfg = model.cfg
    gray = init_state(cfg, 1, Crop(height, width, cfg.num_encoders).padded_hw)
    if compat is None:
        return {"gray": gray}
    if height % 2 or width % 2:
        raise EventGemError(f"the Event-LAB colour passes need an even sensor size, got {height}x{width}")
    half = init_state(cfg, 4, Crop(height // 2, width // 2, cfg.num_encoders).padded_hw)
    return {"gray": gray, "half": half}


def check_compat(compat):
    if compat not in COMPAT_MODES:
        raise EventGemError(f"unknown compat mode {compat!r}; choose one of {[m for m in COMPAT_MODES if m]}")


@functools.partial(jax.jit, static_argnames=("hw",))
def _scan(graphdef, params, voxels, state, hw):
    model = nnx.merge(graphdef, params)
    h, w = hw
    n_enc = model.cfg.num_encoders
    full, half = Crop(h, w, n_enc), Crop(h // 2, w // 2, n_enc)

    def step(carry, vox):
        gray, g_state = _pass(model, vox[None], carry["gray"], full)
        new = {"gray": g_state}
        out = {"gray": gray[0]}
        if "half" in carry:
            chans, h_state = _pass(model, half_lattices(vox), carry["half"], half)
            new["half"] = h_state
            out["half"] = chans
        return new, out

    state, out = jax.lax.scan(step, state, voxels)
    return out, state


def reconstruct_voxels(model: E2VID, voxels, state=None, *, compat: str | None = None):
    """Runs E2VID over consecutive windows' normalised voxel grids.

    Args:
        voxels: (T, H, W, num_bins) float32 from :func:`eventgem_jax.frames.voxel.voxel_grids`, in time order.
        state: the state returned by the previous call (None: start from zeros).
        compat: None or "event-lab" (see the module docstring).

    Returns:
        (outputs, state): outputs ``{"gray": (T, H, W) uint8}`` plus, under compat,
        ``{"half": (T, 4, H/2, W/2) uint8}`` (R, G, W, B); merge them with :func:`merge_color`.
    """
    check_compat(compat)
    voxels = jnp.asarray(voxels, jnp.float32)
    if voxels.ndim != 4 or voxels.shape[-1] != model.cfg.num_bins:
        raise EventGemError(f"voxel grids must be (T, H, W, {model.cfg.num_bins}), got {tuple(voxels.shape)}")
    t, h, w, _ = voxels.shape
    if state is None:
        state = initial_state(model, h, w, compat=compat)
    elif ("half" in state) != (compat is not None):
        raise EventGemError("the recurrent state passed belongs to the other reconstruction mode")
    graphdef, params = nnx.split(model)
    out, state = _scan(graphdef, params, voxels, state, (h, w))
    return out, state


def shift_image(img: np.ndarray, dx: int, dy: int) -> np.ndarray:
    """rpg_e2vid ``shift_image``: ``np.roll`` by (dy, dx), the vacated edge replicated from row dy / column dx."""
    out = np.roll(np.roll(img, dy, axis=0), dx, axis=1)
    if dy > 0:
        out[:dy, :] = out[dy, :][None]
    if dx > 0:
        out[:, :dx] = out[:, dx][:, None]
    return out


def merge_color(gray: np.ndarray, half: np.ndarray) -> np.ndarray:
    """``merge_channels_into_color_image`` for one window: (H, W) gray + (4, H/2, W/2) R, G, W, B -> (H, W, 3) RGB.

    Each channel is upsampled x2 (``cv2.INTER_LINEAR``), B shifted by (1, 1), G by dx 1, W by
    dy 1; BGR = [B, addWeighted(G, .5, W, .5), R]; the LAB L plane is replaced by the
    grayscale reconstruction and converted back (OpenCV's 8-bit LAB), as the reference does.
    """
    up = {name: cv2.resize(np.ascontiguousarray(half[i]), dsize=None, fx=2, fy=2, interpolation=cv2.INTER_LINEAR)
          for i, name in enumerate(HALF_SLICES)}
    up["B"] = shift_image(up["B"], 1, 1)
    up["G"] = shift_image(up["G"], 1, 0)
    up["W"] = shift_image(up["W"], 0, 1)
    gw = cv2.addWeighted(src1=up["G"], alpha=0.5, src2=up["W"], beta=0.5, gamma=0.0, dtype=cv2.CV_8U)
    bgr = np.dstack([up["B"], gw, up["R"]])
    lab = cv2.cvtColor(bgr, cv2.COLOR_BGR2LAB)
    lab[:, :, 0] = gray
    return cv2.cvtColor(lab, cv2.COLOR_LAB2BGR)[..., ::-1].copy()


def frames_from_outputs(out: dict) -> np.ndarray:
    """Host frames of :func:`reconstruct_voxels`'s outputs: (T, H, W) gray, or (T, H, W, 3) RGB under compat."""
    gray = np.asarray(out["gray"])
    if "half" not in out:
        return gray
    half = np.asarray(out["half"])
    return np.stack([merge_color(g, hc) for g, hc in zip(gray, half)]) if len(gray) else \
        np.zeros(gray.shape + (3,), np.uint8)


# --------------------------------------------------------------------------- whole traverse


def _check_nonempty(n_events, index):
    if n_events == 0:
        raise EventGemError(f"window {index} holds no events: E2VID's voxel grid needs at least one event a "
                            f"window (use longer windows, or --compat event-lab, whose windows never are empty)")


def _voxels_grid(windows, hot_mask, hw, num_bins):
    for w in windows:
        _check_nonempty(len(w.events), w.index)
        if w.events.t[-1] - w.events.t[0] > voxel.max_window_us(num_bins):
            raise EventGemError(f"window {w.index} spans more than {voxel.max_window_us(num_bins):,} us")
    padded = pad_windows(windows)
    return voxel.voxel_grids(padded, hot_mask, height=hw[0], width=hw[1], num_bins=num_bins)


def _voxels_eventlab(windows, hot_mask, hw, num_bins):
    cap = bucket_capacity(max(len(ev) for ev, _ in windows))
    n = len(windows)
    cols = {k: np.zeros((n, cap), dt) for k, dt in (("x", np.int32), ("y", np.int32), ("b", np.int32),
                                                    ("f", np.float32), ("p", np.uint8), ("v", bool))}
    for i, (ev, ts) in enumerate(windows):
        b, f = voxel.split_seconds(ts, num_bins=num_bins)
        k = len(ev)
        cols["x"][i, :k], cols["y"][i, :k], cols["b"][i, :k], cols["f"][i, :k] = ev.x, ev.y, b, f
        cols["p"][i, :k], cols["v"][i, :k] = ev.p > 0, True
    return voxel.voxel_grids_from_bins(cols["x"], cols["y"], cols["b"], cols["f"], cols["p"], cols["v"], hot_mask,
                                       height=hw[0], width=hw[1], num_bins=num_bins)


def reconstruct_stream(model: E2VID, chunks, *, window_ms: float = 50.0, compat: str | None = None,
                       hot_pixels=None, offset_us: int | None = None, chunk_windows: int = 8, state=None):
    """Reconstructs a whole recording, ``chunk_windows`` windows per jit call, the state carried.

    Args:
        chunks: time-ordered :class:`~eventgem_jax.events.Events` chunks (``open_events(p).chunks()``).
        window_ms: window length. Default mode: the project's fixed window grid
            (:func:`eventgem_jax.frames.windows.time_windows`, so frames align with ground-truth
            windows); ``compat="event-lab"``: E2VID's fixed-duration reader with drifting edges
            (:func:`eventgem_jax.frames.voxel.eventlab_windows`).
        hot_pixels: (n, 2) (x, y) pixels zeroed in every voxel grid (their events still count
            for the window edges and the time normalisation, as in the reference).
        state: a state returned by an earlier call, to continue a traverse.

    Yields:
        ``(frames, info, state)`` per chunk: frames (n, H, W) uint8, or (n, H, W, 3) RGB under
        compat; info ``{"t_end_us": (n,) int64 window ends, "event_end": (n,) cumulative event counts}``.
    """
    check_compat(compat)
    if chunk_windows <= 0:
        raise EventGemError(f"chunk_windows must be positive, got {chunk_windows}")
    nb = model.cfg.num_bins
    hw = mask = None
    seen = 0
    produced = 0
    if compat is None:
        source = time_windows(chunks, window_us=int(round(window_ms * 1000)), offset_us=offset_us)
    else:
        source = voxel.eventlab_windows(chunks, window_ms=window_ms)
    batch = []

    def flush(batch, state):
        nonlocal hw, mask, seen
        if compat is None:
            first = batch[0].events
            ends = np.array([w.t_end_us for w in batch], np.int64)
            counts = np.array([len(w.events) for w in batch], np.int64)
        else:
            first = batch[0][0]
            ends = np.array([int(ev.t[-1]) for ev, _ in batch], np.int64)
            counts = np.array([len(ev) for ev, _ in batch], np.int64)
        if hw is None:
            hw = (first.height, first.width)
            mask = voxel.hot_pixel_mask(hot_pixels, *hw)
        build = _voxels_grid if compat is None else _voxels_eventlab
        vox = build(batch, jnp.asarray(mask), hw, nb)
        out, state = reconstruct_voxels(model, vox, state, compat=compat)
        event_end = seen + np.cumsum(counts)
        seen = int(event_end[-1])
        return frames_from_outputs(out), {"t_end_us": ends, "event_end": event_end}, state

    for w in source:
        batch.append(w)
        if len(batch) == chunk_windows:
            frames, info, state = flush(batch, state)
            produced += len(frames)
            batch = []
            yield frames, info, state
    if batch:
        frames, info, state = flush(batch, state)
        produced += len(frames)
        yield frames, info, state
    if produced == 0:
        raise EventGemError(f"the recording is shorter than one {window_ms:g} ms window: no frame to reconstruct")
