"""Synthetic two-traverse event dataset: a camera driving a route past a generated street scene.

Everything is generated from a seed; nothing is downloaded. The output is the
Brisbane-Event-VPR layout that :func:`eventgem_jax.evaluation.datasets.open_traverse` reads
(``open_traverse("brisbane", root, name)``), so the real dataset path is what a demo runs::

    ROOT/NAME/NAME.hdf5                 events/{x,y,t,p}: uint16, uint16, uint64 epoch ns, uint8 (1 = ON)
    ROOT/NAME/NAME_ground_truth.nmea    NMEA 0183 RMC + GGA sentences with checksums, lat/lon, 1 Hz
    ROOT/NAME/NAME_hot_pixels.txt       "x, y" per line: the simulated hot pixels
    ROOT/NAME/NAME_meta.json            the generator's settings and the true path (for tests)

Traverse names are not in :data:`eventgem_jax.evaluation.datasets.BRISBANE_OFFSETS_S`, so the adapter gives
no offset and windows start at the first event; the NMEA track starts at the same second, so
Event-LAB's ``pose-start`` ground truth lines up with the windows.

Scene. A side-looking camera (focal ``focal_px``) passes three depth layers, each a long texture
strip indexed by distance along the route: a far skyline with clouds (``depth_m[0]``), building
facades with windows, doors and signs (``depth_m[1]``) and near poles, trees, parked cars and a
hedge (``depth_m[2]``). A layer at depth D scrolls by ``focal_px / D`` pixels per metre driven
(motion parallax); a lateral offset ``d`` towards the scene magnifies a layer by ``D / (D - d)``;
road bumps shift the view vertically. Textures are seeded multi-octave value noise plus shapes.

Event camera (per pixel, log intensity ``L = log(I + dark)``). Frames are rendered at ``fps``
and ``L`` is taken as linear in time between frames. A pixel fires an ON (OFF) event each time
``L`` rises (falls) a contrast threshold above (below) its memorised level -- several events per
frame interval when the change is large, each stamped at its interpolated crossing time --
and the memorised level moves by one threshold per crossing. Thresholds vary per pixel
(``threshold_sigma``). A pixel is blind for ``refractory_us`` after each event it emits: the
crossings in that time are lost (its memorised level still follows them, so no burst follows).
Background activity (Poisson, ``noise_hz`` per pixel, random polarity) and hot pixels (a few
pixels firing at ``hot_pixel_hz``) are added. Timestamps are quantised to 1 us, as a DAVIS346.

The query traverse drives the same route at a different speed profile, under different lighting
(global gain and contrast: ``I' = gain * I ** contrast``), with a different noise rate and a
small, slowly varying lateral offset.

All of it is numpy (frame rendering with OpenCV's ``warpAffine``); the scene's textures are
built by :mod:`eventgem_jax.events.scene`.
"""

from __future__ import annotations

import dataclasses
import datetime as _dt
import json
import pathlib

import cv2
import h5py
import numpy as np
from tqdm import tqdm

from eventgem_jax.errors import EventGemError
from eventgem_jax.events.scene import SENSOR_HW, Scene, SceneConfig, build_scene
from eventgem_jax.fsutil import atomic_dir
from eventgem_jax.geodesy import EARTH_RADIUS_M

GENERATOR_VERSION = 1  # bump when the output for a given seed changes


@dataclasses.dataclass(frozen=True, kw_only=True)
class CameraConfig:
    """The event-camera model (defaults: a DAVIS346 in daylight)."""

    sensor_hw: tuple[int, int] = SENSOR_HW
    threshold: float = 0.35  # log-intensity contrast threshold (ON and OFF)
    threshold_sigma: float = 0.03  # per-pixel threshold mismatch (std, in log units)
    refractory_us: int = 200
    dark: float = 0.01  # dark current added before the log
    noise_hz: float = 0.1  # background activity per pixel
    hot_pixels: int = 12
    hot_pixel_hz: float = 400.0


@dataclasses.dataclass(frozen=True, kw_only=True)
class TraverseConfig:
    """How one drive along the route differs from another."""

    name: str
    start_utc: str  # ISO time of the first event and first GPS sentence
    speed_mps: float = 6.0  # mean speed
    speed_wobble: float = 0.2  # relative amplitude of the smooth speed variation
    gain: float = 1.0  # global illumination gain
    contrast: float = 1.0  # exponent on intensity (contrast change)
    noise_scale: float = 1.0  # multiplies CameraConfig.noise_hz
    lateral_m: float = 0.0  # amplitude of the slowly varying lateral offset (towards the scene)
    bump_px: float = 1.5  # amplitude of vertical camera shake
    seed: int = 0


def default_traverses(seed: int = 0) -> tuple[TraverseConfig, TraverseConfig]:
    """The demo's reference and query: the query is 20 % faster on average, darker and lower in
    contrast, noisier, and drives up to 0.4 m off the reference line."""
    ref = TraverseConfig(name="synthetic_reference", start_utc="2024-05-01T06:30:00", seed=seed * 2 + 1)
    qry = TraverseConfig(name="synthetic_query", start_utc="2024-05-02T16:45:00", speed_mps=7.2, gain=0.6,
                         contrast=0.85, noise_scale=2.0, lateral_m=0.4, seed=seed * 2 + 2)
    return ref, qry


# --------------------------------------------------------------------------- motion


def _smooth_signal(rng, t, *, period_s: float, terms: int = 3):
    """Sum of a few sines with random phases, in [-1, 1]-ish, as a function of t (seconds)."""
    out = np.zeros_like(t)
    for k in range(terms):
        f = (1.0 + k * 0.7 + rng.uniform(-0.2, 0.2)) / period_s
        out += np.sin(2 * np.pi * f * t + rng.uniform(0, 2 * np.pi)) / (k + 1)
    return out / sum(1 / (k + 1) for k in range(terms))


@dataclasses.dataclass(frozen=True)
class Drive:
    """One traverse's motion sampled at the frame times: ``t`` (N,) seconds from the start,
    ``s`` distance along the route (m), ``lateral`` offset towards the scene (m), ``bump`` (px)."""

    t: np.ndarray
    s: np.ndarray
    lateral: np.ndarray
    bump: np.ndarray


def plan_drive(scene: SceneConfig, traverse: TraverseConfig) -> Drive:
    """Distance along the route against time: a smooth speed profile, integrated until the end."""
    rng = np.random.default_rng([traverse.seed, 7002])
    dt = 1.0 / scene.fps
    est = scene.route_m / (traverse.speed_mps * (1 - traverse.speed_wobble)) + 2.0
    t = np.arange(0.0, est, dt)
    v = traverse.speed_mps * (1.0 + traverse.speed_wobble * _smooth_signal(rng, t, period_s=20.0))
    s = np.concatenate([[0.0], np.cumsum((v[1:] + v[:-1]) * 0.5 * dt)])
    n = int(np.searchsorted(s, scene.route_m)) + 1
    t, s = t[:n], np.minimum(s[:n], scene.route_m)
    lateral = traverse.lateral_m * _smooth_signal(rng, t, period_s=15.0)
    bump = traverse.bump_px * _smooth_signal(rng, t, period_s=1.3, terms=4)
    return Drive(t=t, s=s, lateral=lateral, bump=bump)


def route_xy(scene: SceneConfig, s_m: np.ndarray, lateral_m: np.ndarray | None = None) -> np.ndarray:
    """(N, 2) north, east (m, from the route's start) of the points ``s_m`` metres along the
    route, offset ``lateral_m`` to the right of the direction of travel (the scene side)."""
    s_m = np.asarray(s_m, np.float64)
    grid = np.linspace(0.0, scene.route_m, 2001)
    heading = np.radians(scene.heading_deg + scene.turn_deg * np.sin(2 * np.pi * grid / max(scene.route_m, 1.0) * 1.5))
    ds = np.diff(grid)
    hm = 0.5 * (heading[1:] + heading[:-1])
    north = np.concatenate([[0.0], np.cumsum(ds * np.cos(hm))])
    east = np.concatenate([[0.0], np.cumsum(ds * np.sin(hm))])
    n, e, h = np.interp(s_m, grid, north), np.interp(s_m, grid, east), np.interp(s_m, grid, heading)
    if lateral_m is not None:
        n = n - np.asarray(lateral_m) * np.sin(h)
        e = e + np.asarray(lateral_m) * np.cos(h)
    return np.column_stack([n, e])


def route_latlon(scene: SceneConfig, s_m: np.ndarray, lateral_m: np.ndarray | None = None) -> np.ndarray:
    """(N, 2) lat, lon (deg) of the points ``s_m`` metres along the route, offset ``lateral_m``
    to the right of the direction of travel (the scene side)."""
    ne = route_xy(scene, s_m, lateral_m)
    lat0, lon0 = scene.start_latlon
    lat = lat0 + np.degrees(ne[:, 0] / EARTH_RADIUS_M)
    lon = lon0 + np.degrees(ne[:, 1] / (EARTH_RADIUS_M * np.cos(np.radians(lat0))))
    return np.column_stack([lat, lon])


# --------------------------------------------------------------------------- NMEA


def _checksum(body: str) -> str:
    x = 0
    for ch in body:
        x ^= ord(ch)
    return f"{x:02X}"


def _nmea_lat_lon(lat: float, lon: float) -> tuple[str, str, str, str]:
    def fmt(v, deg_digits):
        a = abs(v)
        d = int(a)
        m = (a - d) * 60.0
        if round(m, 5) >= 60.0:
            d, m = d + 1, 0.0
        return f"{d:0{deg_digits}d}{m:08.5f}"
    return fmt(lat, 2), "S" if lat < 0 else "N", fmt(lon, 3), "W" if lon < 0 else "E"


def nmea_sentences(times_utc: list, latlon: np.ndarray, speed_mps: np.ndarray, course_deg: np.ndarray) -> list[str]:
    """RMC + GGA sentences (with checksums) for each fix."""
    out = []
    for when, (lat, lon), v, c in zip(times_utc, latlon, speed_mps, course_deg):
        hms = when.strftime("%H%M%S") + f".{when.microsecond // 10000:02d}"
        la, ns, lo, ew = _nmea_lat_lon(float(lat), float(lon))
        rmc = f"GPRMC,{hms},A,{la},{ns},{lo},{ew},{v / 0.514444:.3f},{c % 360:.2f},{when.strftime('%d%m%y')},,,A"
        gga = f"GPGGA,{hms},{la},{ns},{lo},{ew},1,09,1.10,40.3,M,38.5,M,,"
        out += [f"${rmc}*{_checksum(rmc)}", f"${gga}*{_checksum(gga)}"]
    return out


# --------------------------------------------------------------------------- events


def _render(scene: Scene, x0: np.ndarray, lateral: float, bump: float, out_hw, gain, contrast, dark):
    """Log intensity (H, W) float32 of the view whose left edge is at strip columns ``x0``
    (one per layer), the camera ``lateral`` m towards the scene and shaken ``bump`` px."""

    h, w = out_hw
    comp = None
    for i, (img, alpha, depth) in enumerate(zip(scene.images, scene.alphas, scene.config.depth_m)):
        k = (depth - lateral) / depth  # source pixels per screen pixel (magnification 1/k)
        cx, cy = w / 2.0, h / 2.0
        sy0 = (img.shape[0] - h) / 2.0
        # screen (u, v) -> strip (x0 + cx + k (u - cx), sy0 + cy + k (v - cy - bump))
        m = np.array([[k, 0.0, x0[i] + cx - k * cx], [0.0, k, sy0 + cy - k * (cy + bump)]],
                     np.float64)
        flags = cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP
        layer = cv2.warpAffine(img, m, (w, h), flags=flags, borderMode=cv2.BORDER_REPLICATE)
        if comp is None:
            comp = layer
        else:
            a = cv2.warpAffine(alpha, m, (w, h), flags=flags, borderMode=cv2.BORDER_CONSTANT, borderValue=0.0)
            comp += a * (layer - comp)
    if contrast != 1.0:
        comp = np.power(comp, np.float32(contrast))
    return np.log(np.float32(gain) * comp + np.float32(dark))


@dataclasses.dataclass
class _EventBuffer:
    parts: list = dataclasses.field(default_factory=list)

    def add(self, t_us, idx, pol):
        if len(t_us):
            self.parts.append((t_us, idx, pol))

    def concat(self):
        if not self.parts:
            z = np.zeros(0, np.int64)
            return z, z, np.zeros(0, np.uint8)
        t, i, p = (np.concatenate(c) for c in zip(*self.parts))
        return t, i, p


def simulate_events(scene: Scene, drive: Drive, traverse: TraverseConfig, camera: CameraConfig,
                    *, progress: bool = False):
    """Events of one traverse: (t_us (N,) int64 from the start, x, y uint16, p uint8, hot (K, 2) x, y),
    time-ordered (ties in pixel order)."""
    h, w = camera.sensor_hw
    npx = h * w
    rng = np.random.default_rng([traverse.seed, 7003])
    c_on = np.maximum(camera.threshold + camera.threshold_sigma * rng.standard_normal(npx), 0.05).astype(np.float32)
    c_off = np.maximum(camera.threshold + camera.threshold_sigma * rng.standard_normal(npx), 0.05).astype(np.float32)
    refr = float(camera.refractory_us)
    margin = scene.margin

    def frame(k):
        x0 = np.array([margin + drive.s[k] * r - w / 2.0 for r in scene.px_per_m])
        return _render(scene, x0, float(drive.lateral[k]), float(drive.bump[k]), (h, w), traverse.gain,
                       traverse.contrast, camera.dark).ravel()

    t_us = drive.t * 1e6
    prev = frame(0)
    mem = prev.copy()
    last = np.full(npx, -1e12)
    buf = _EventBuffer()
    noise_rate = camera.noise_hz * traverse.noise_scale
    hot_lin = rng.choice(npx, size=camera.hot_pixels, replace=False) if camera.hot_pixels else np.zeros(0, np.int64)
    hot_pol = rng.integers(0, 2, len(hot_lin)).astype(np.uint8)
    bar = None
    if progress:

        bar = tqdm(total=len(drive.t) - 1, unit="frame", desc=traverse.name, leave=False, dynamic_ncols=True)
    for k in range(1, len(drive.t)):
        cur = frame(k)
        ta, tb = t_us[k - 1], t_us[k]
        dt = tb - ta
        d = cur - mem
        n_on = np.floor(d / c_on)
        n_off = np.floor(-d / c_off)
        fire = np.flatnonzero((n_on >= 1) | (n_off >= 1))
        parts = []
        if len(fire):
            on = n_on[fire] >= 1
            n = np.where(on, n_on[fire], n_off[fire]).astype(np.int64)
            c = np.where(on, c_on[fire], c_off[fire])
            sign = np.where(on, 1.0, -1.0).astype(np.float32)
            slope = (cur[fire] - prev[fire]) * sign  # > 0: the change since the last frame, in the firing direction
            # Crossing k (1..n) is at level mem + k c sign; its time on the linear ramp prev -> cur.
            first = (mem[fire] + c * sign - prev[fire]) * sign  # log distance to the first crossing
            t1 = ta + np.clip(first / np.maximum(slope, 1e-9), 0.0, 1.0) * dt
            step = np.where(slope > 1e-9, c / np.maximum(slope, 1e-9) * dt, 0.0)
            # Refractory: the first kept crossing is the first >= last + refr; then every m-th.
            lst = last[fire]
            k0 = np.where(t1 >= lst + refr, 0,
                          np.ceil((lst + refr - t1) / np.maximum(step, 1e-9))).astype(np.int64)
            m = np.maximum(np.ceil(refr / np.maximum(step, 1e-9)), 1).astype(np.int64)
            m = np.where(step > 0, m, n + 1)
            n_keep = np.where(k0 < n, (n - 1 - k0) // m + 1, 0)
            mem[fire] += n * c * sign
            sel = n_keep > 0
            if sel.any():
                fi, nk, k0s, ms = fire[sel], n_keep[sel], k0[sel], m[sel]
                rep = np.repeat(np.arange(len(fi)), nk)
                j = np.arange(len(rep)) - np.repeat(np.cumsum(nk) - nk, nk)
                kk = k0s[rep] + j * ms[rep]
                te = np.minimum(t1[sel][rep] + kk * step[sel][rep], tb)
                te = np.floor(te)
                buf_pol = on[sel][rep].astype(np.uint8)
                last[fi] = te[np.cumsum(nk) - 1]
                parts.append((te.astype(np.int64), fi[rep], buf_pol))
        # Background activity and hot pixels, uniform in the interval (they do not move mem).
        n_noise = rng.poisson(noise_rate * npx * dt * 1e-6)
        n_hot = rng.poisson(camera.hot_pixel_hz * dt * 1e-6, len(hot_lin))
        if n_noise or n_hot.any():
            idx = np.concatenate([rng.integers(0, npx, n_noise), np.repeat(hot_lin, n_hot)])
            pol = np.concatenate([rng.integers(0, 2, n_noise).astype(np.uint8), np.repeat(hot_pol, n_hot)])
            te = np.floor(ta + rng.random(len(idx)) * dt).astype(np.int64)
            parts.append((te, idx.astype(np.int64), pol))
        if parts:
            # One interval's events, time-ordered (ties: signal before noise, then pixel order).
            te, idx, pol = (np.concatenate(c) for c in zip(*parts)) if len(parts) > 1 else parts[0]
            o = np.argsort(te, kind="stable")
            buf.add(te[o], idx[o], pol[o])
        prev = cur
        if bar is not None and k % 200 == 0:
            bar.update(200)
    if bar is not None:
        bar.close()
    t, idx, p = buf.concat()  # intervals are disjoint and each is sorted: the stream is ordered
    hot = np.column_stack([hot_lin % w, hot_lin // w]).astype(np.int64)
    return t, (idx % w).astype(np.uint16), (idx // w).astype(np.uint16), p, hot


# --------------------------------------------------------------------------- writing


def start_epoch_s(start_utc: str) -> float:
    """An ISO UTC time (``2024-05-01T06:30:00``, fractions allowed) as epoch seconds."""
    try:
        when = _dt.datetime.fromisoformat(start_utc).replace(tzinfo=_dt.timezone.utc)
    except ValueError:
        raise EventGemError(f"start_utc must be an ISO time like 2024-05-01T06:30:00, got {start_utc!r}") from None
    return when.timestamp()


def gps_track(scene: SceneConfig, drive: Drive, traverse: TraverseConfig):
    """The traverse's GPS fixes at ``scene.gps_hz`` from the start, on the (lateral-offset) true
    path plus ``scene.gps_noise_m`` of noise: (t (N,) s from the start, lat/lon (N, 2) deg,
    speed (N,) m/s, course (N,) deg)."""
    rng = np.random.default_rng([traverse.seed, 7004])
    t_fix = np.arange(0.0, drive.t[-1] + 1e-9, 1.0 / scene.gps_hz)
    s_fix = np.interp(t_fix, drive.t, drive.s)
    lat_fix = np.interp(t_fix, drive.t, drive.lateral)
    ll = route_latlon(scene, s_fix, lat_fix)
    if scene.gps_noise_m > 0:
        noise = rng.standard_normal((len(t_fix), 2)) * scene.gps_noise_m
        ll[:, 0] += np.degrees(noise[:, 0] / EARTH_RADIUS_M)
        ll[:, 1] += np.degrees(noise[:, 1] / (EARTH_RADIUS_M * np.cos(np.radians(scene.start_latlon[0]))))
    v_fix = np.gradient(s_fix, t_fix) if len(t_fix) > 1 else np.zeros(1)
    ahead = route_latlon(scene, s_fix + 1.0)
    here = route_latlon(scene, s_fix)
    course = np.degrees(np.arctan2((ahead[:, 1] - here[:, 1]) * np.cos(np.radians(here[:, 0])),
                                   ahead[:, 0] - here[:, 0]))
    return t_fix, ll, v_fix, course


def summary(traverse: TraverseConfig, camera: CameraConfig, scene: SceneConfig, drive: Drive, t_us, p, hot,
            t0_s: float, gps_fixes: int) -> dict:
    """A traverse's summary (events, duration, rate, ON fraction, settings, the true path at 10 Hz)."""
    dur = float(drive.t[-1])
    step = max(int(scene.fps // 10), 1)
    return {
        "name": traverse.name, "events": len(t_us), "duration_s": dur,
        "rate_ev_per_s": len(t_us) / max(dur, 1e-9), "on_fraction": float(p.mean()) if len(p) else 0.0,
        "start_epoch_s": t0_s, "route_m": scene.route_m, "gps_fixes": gps_fixes,
        "hot_pixels": hot.tolist(),
        "traverse": dataclasses.asdict(traverse), "camera": dataclasses.asdict(camera),
        "scene": dataclasses.asdict(scene),
        # The true path at 10 Hz: seconds from the start, metres along the route, lateral offset.
        "path": {"t_s": drive.t[::step].round(4).tolist(), "s_m": drive.s[::step].round(4).tolist(),
                 "lateral_m": drive.lateral[::step].round(4).tolist()},
    }


def write_traverse(root, scene: Scene, traverse: TraverseConfig, camera: CameraConfig = CameraConfig(),
                   *, progress: bool = False) -> dict:
    """Simulates one traverse and writes it under ``ROOT/NAME/`` (temp folder, then rename).
    Returns a summary (events, duration, rate, ON fraction, paths)."""

    root = pathlib.Path(root)
    name = traverse.name
    drive = plan_drive(scene.config, traverse)
    t_us, x, y, p, hot = simulate_events(scene, drive, traverse, camera, progress=progress)
    t0_s = start_epoch_s(traverse.start_utc)
    t0_us = round(t0_s * 1e6)
    cfg = scene.config
    t_fix, ll, v_fix, course = gps_track(cfg, drive, traverse)
    start = _dt.datetime.fromtimestamp(t0_s, _dt.timezone.utc)
    times = [start + _dt.timedelta(seconds=float(tf)) for tf in t_fix]
    sentences = nmea_sentences(times, ll, v_fix, course)

    final = root / name
    with atomic_dir(final) as staging:
        tmp = pathlib.Path(staging)
        with h5py.File(tmp / f"{name}.hdf5", "w", track_order=False) as h5:
            g = h5.create_group("events")
            g.attrs["height"], g.attrs["width"] = camera.sensor_hw
            g.create_dataset("x", data=x, chunks=True, track_times=False)
            g.create_dataset("y", data=y, chunks=True, track_times=False)
            g.create_dataset("t", data=((t_us + t0_us) * 1000).astype(np.uint64), chunks=True, track_times=False)
            g.create_dataset("p", data=p, chunks=True, track_times=False)
        (tmp / f"{name}_ground_truth.nmea").write_text("\r\n".join(sentences) + "\r\n", encoding="ascii",
                                                         newline="")
        (tmp / f"{name}_hot_pixels.txt").write_text("".join(f"{a}, {b}\n" for a, b in hot))
        out = summary(traverse, camera, cfg, drive, t_us, p, hot, t0_s, len(t_fix))
        (tmp / f"{name}_meta.json").write_text(json.dumps(out, indent=1))
    out["folder"] = str(final)
    return out


def generate_dataset(root, *, route_seconds: float = 60.0, seed: int = 0, camera: CameraConfig = CameraConfig(),
                     traverses: tuple[TraverseConfig, ...] | None = None, fps: float = 120.0,
                     progress: bool = False) -> list[dict]:
    """A reference and one or more query traverses of one route under ``root`` (Brisbane-Event-VPR
    layout).

    Args:
      route_seconds: length of the route in seconds of the reference's drive (route metres =
        seconds x the reference's mean speed).
      seed: seeds the scene, both drives, the event noise and the GPS noise.
      traverses: (reference, query, ...) configs, the reference first; default
        :func:`default_traverses`.
      fps: rendering rate.

    Returns:
      the traverse summaries, in order (see :func:`write_traverse`).
    """
    if not route_seconds > 0:
        raise EventGemError(f"route_seconds must be positive, got {route_seconds}")
    if not fps > 0:
        raise EventGemError(f"fps must be positive, got {fps}")
    traverses = tuple(traverses or default_traverses(seed))
    if len(traverses) < 2 or len({t.name for t in traverses}) != len(traverses):
        raise EventGemError("traverses: a reference and at least one query, with distinct names")
    scene_cfg = SceneConfig(route_m=route_seconds * traverses[0].speed_mps, fps=fps, seed=seed)
    scene = build_scene(scene_cfg, sensor_hw=camera.sensor_hw)
    return [write_traverse(root, scene, t, camera, progress=progress) for t in traverses]


def write_uniform_events(path, n: int, *, duration_us: int, sensor_hw=SENSOR_HW, seed: int = 0) -> None:
    """An .npz recording of ``n`` events uniform over the sensor and ``[0, duration_us)``, sorted
    in time (speed tests and shape tests only: no scene, no motion)."""
    h, w = sensor_hw
    rng = np.random.default_rng(seed)
    np.savez(path, x=rng.integers(0, w, n).astype(np.uint16), y=rng.integers(0, h, n).astype(np.uint16),
             t=np.sort(rng.integers(0, duration_us, n)).astype(np.int64), p=rng.integers(0, 2, n).astype(np.uint8),
             sensor_hw=np.array([h, w]))
