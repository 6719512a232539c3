"""The synthetic street a demo traverse drives past: three seeded texture strips (far skyline
with clouds, building facades with windows, doors and signs, near poles, trees, parked cars
and a hedge), each indexed by distance along the route. See :mod:`eventgem_jax.events.synthetic`
for the camera and the event model that render them.
"""

from __future__ import annotations

import dataclasses
import math

import cv2
import numpy as np

SENSOR_HW = (260, 346)  # a DAVIS346


@dataclasses.dataclass(frozen=True, kw_only=True)
class SceneConfig:
    """The route and the street it passes."""

    route_m: float = 360.0
    focal_px: float = 250.0
    depth_m: tuple[float, float, float] = (250.0, 15.0, 8.0)  # far, facades, near objects
    start_latlon: tuple[float, float] = (-27.4698, 153.0251)
    heading_deg: float = 40.0  # initial heading (clockwise from north)
    turn_deg: float = 25.0  # amplitude of the gentle bends
    fps: float = 120.0  # rendering rate (the nearest layer moves about 2-3 px per frame)
    gps_hz: float = 1.0
    gps_noise_m: float = 0.3
    seed: int = 0


# --------------------------------------------------------------------------- textures


def value_noise(rng: np.random.Generator, shape: tuple[int, int], *, cell: float, octaves: int = 4) -> np.ndarray:
    """Multi-octave value noise in [0, 1], (H, W) float32: random grids upsampled bicubically."""

    h, w = shape
    out = np.zeros(shape, np.float32)
    amp, total = 1.0, 0.0
    for o in range(octaves):
        c = max(cell / 2 ** o, 1.0)
        gh, gw = max(int(h / c) + 2, 2), max(int(w / c) + 2, 2)
        grid = rng.random((gh, gw), dtype=np.float32)
        up = cv2.resize(grid, (int(gw * c), int(gh * c)), interpolation=cv2.INTER_CUBIC)
        out += amp * up[:h, :w]
        total += amp
        amp *= 0.5
    out /= total
    lo, hi = out.min(), out.max()
    return (out - lo) / max(hi - lo, 1e-6)


def _far_layer(rng, h, w):
    """Sky gradient with clouds, and a distant skyline silhouette. Opaque."""

    ys = np.linspace(0, 1, h, dtype=np.float32)[:, None]
    img = 0.85 - 0.25 * ys + 0.12 * (value_noise(rng, (h, w), cell=60, octaves=3) - 0.5)
    x = 0
    while x < w:
        bw = int(rng.integers(15, 60))
        top = int(h * rng.uniform(0.25, 0.55))
        img[top:, x:x + bw] = rng.uniform(0.3, 0.5)
        x += bw + int(rng.integers(0, 20))
    img = cv2.GaussianBlur(img, (0, 0), 1.0)
    return np.clip(img, 0.02, 1.0), np.ones((h, w), np.float32)


def _mid_layer(rng, h, w):
    """Building facades: varied widths, heights and shades, window grids, doors, signs; gaps and
    trees between some of them (transparent above the roofline)."""

    img = np.zeros((h, w), np.float32)
    alpha = np.zeros((h, w), np.float32)
    grain = value_noise(rng, (h, w), cell=32, octaves=2)
    x = int(rng.integers(0, 40))
    while x < w:
        bw = int(rng.integers(90, 420))
        roof = int(h * rng.uniform(0.05, 0.45))
        base = float(rng.uniform(0.2, 0.8))
        img[roof:, x:x + bw] = base
        alpha[roof:, x:x + bw] = 1.0
        # Window grid.
        ww, wh = int(rng.integers(10, 30)), int(rng.integers(12, 30))
        gx, gy = ww + int(rng.integers(6, 25)), wh + int(rng.integers(8, 25))
        lit = float(rng.uniform(-0.35, 0.35))
        for wy in range(roof + 10, int(h * 0.78) - wh, gy):
            for wx in range(x + 8, x + bw - ww - 4, gx):
                img[wy:wy + wh, wx:wx + ww] = np.clip(base + lit + rng.uniform(-0.1, 0.1), 0.05, 1.0)
        # Door and a shop sign.
        if bw > 120:
            dx = x + int(rng.integers(10, bw - 50))
            img[int(h * 0.8):, dx:dx + 36] = rng.uniform(0.05, 0.35)
            sx = x + int(rng.integers(5, bw - 80))
            img[int(h * 0.62):int(h * 0.62) + 22, sx:sx + int(rng.integers(40, 80))] = rng.uniform(0.6, 1.0)
        x += bw
        gap = int(rng.integers(0, 90)) if rng.random() < 0.5 else 0
        if gap > 30:  # a tree in the gap
            cx, cy, r = x + gap // 2, int(h * rng.uniform(0.35, 0.55)), int(rng.integers(20, 45))
            cv2.circle(img, (cx, cy), r, float(rng.uniform(0.15, 0.4)), -1)
            cv2.circle(alpha, (cx, cy), r, 1.0, -1)
            img[cy:, cx - 4:cx + 4] = 0.15
            alpha[cy:, cx - 4:cx + 4] = 1.0
        x += gap
    img = np.clip(img * (0.9 + 0.2 * grain), 0.02, 1.0)
    return cv2.GaussianBlur(img, (0, 0), 0.7), cv2.GaussianBlur(alpha, (0, 0), 0.7)


def _near_layer(rng, h, w):
    """Poles, tree trunks, parked cars and a hedge along the bottom."""

    img = np.zeros((h, w), np.float32)
    alpha = np.zeros((h, w), np.float32)
    hedge_top = int(h * 0.86)
    hedge = 0.25 + 0.2 * value_noise(rng, (h - hedge_top, w), cell=12, octaves=2)
    img[hedge_top:] = hedge
    alpha[hedge_top:] = 1.0
    x = int(rng.integers(0, 100))
    while x < w:
        kind = rng.random()
        if kind < 0.45:  # pole
            pw = int(rng.integers(5, 12))
            top = int(h * rng.uniform(0.0, 0.3))
            img[top:, x:x + pw] = rng.uniform(0.05, 0.9)
            alpha[top:, x:x + pw] = 1.0
            x += pw
        elif kind < 0.75:  # car
            cw, ch = int(rng.integers(160, 230)), int(h * rng.uniform(0.18, 0.25))
            top = int(h * 0.9) - ch
            shade = float(rng.uniform(0.05, 0.95))
            cv2.rectangle(img, (x, top + ch // 3), (x + cw, top + ch), shade, -1)
            cv2.rectangle(alpha, (x, top + ch // 3), (x + cw, top + ch), 1.0, -1)
            cv2.rectangle(img, (x + cw // 5, top), (x + 4 * cw // 5, top + ch // 3), shade * 0.8, -1)
            cv2.rectangle(alpha, (x + cw // 5, top), (x + 4 * cw // 5, top + ch // 3), 1.0, -1)
            cv2.rectangle(img, (x + cw // 4, top + 4), (x + cw // 2 - 3, top + ch // 3), 0.15, -1)
            for wx in (x + cw // 5, x + 4 * cw // 5):
                cv2.circle(img, (wx, top + ch), ch // 4, 0.04, -1)
                cv2.circle(alpha, (wx, top + ch), ch // 4, 1.0, -1)
            x += cw
        else:  # tree: trunk and a noisy canopy
            r = int(rng.integers(30, 60))
            cx, cy = x + r, int(h * rng.uniform(0.15, 0.35))
            canopy = np.zeros((h, w), np.uint8)
            cv2.circle(canopy, (cx, cy), r, 1, -1)
            m = canopy.astype(bool)
            leaf = value_noise(rng, (2 * r + 2, 2 * r + 2), cell=8, octaves=1)
            ys, xs = np.nonzero(m)
            img[ys, xs] = 0.15 + 0.25 * leaf[ys - (cy - r), np.clip(xs - (cx - r), 0, 2 * r + 1)]
            alpha[m] = 1.0
            img[cy:, cx - 6:cx + 6] = 0.12
            alpha[cy:, cx - 6:cx + 6] = 1.0
            x += 2 * r
        x += int(rng.integers(40, 400))
    return np.clip(img, 0.02, 1.0), cv2.GaussianBlur(alpha, (0, 0), 0.6)


@dataclasses.dataclass(frozen=True)
class Scene:
    """Three texture strips (far, mid, near): ``images[i]`` and ``alphas[i]`` (H_i, W_i) float32,
    column 0 at route distance 0, ``px_per_m[i] = focal / depth``."""

    images: tuple
    alphas: tuple
    px_per_m: tuple
    margin: int
    config: SceneConfig


def build_scene(config: SceneConfig, *, sensor_hw=SENSOR_HW) -> Scene:
    """The street along the route (same config -> same arrays)."""
    h, w = sensor_hw
    rng = np.random.default_rng([config.seed, 7001])
    margin = w  # room for the view's width, magnification and shake at both ends
    images, alphas, rates = [], [], []
    for make, depth in zip((_far_layer, _mid_layer, _near_layer), config.depth_m):
        rate = config.focal_px / depth
        sw = math.ceil(config.route_m * rate) + 2 * margin
        sh = h + 2 * 16
        img, a = make(rng, sh, sw)
        images.append(np.ascontiguousarray(img, np.float32))
        alphas.append(np.ascontiguousarray(a, np.float32))
        rates.append(rate)
    return Scene(tuple(images), tuple(alphas), tuple(rates), margin, config)
