"""Ground truth for a reference/query traverse pair, as Event-LAB builds it, plus a radius option.

Conventions:

* A :class:`Pose` track is ``t`` (N,) seconds (float64) and ``pos`` (N, D): ``kind="geo"`` is
  (lat, lon) in degrees (route steps by haversine, R = 6371 km); ``"xy"`` / ``"xyz"`` are metres
  (route steps Euclidean; NSAVP's ECEF positions use all three axes).
* Matrices are refs x queries, (R, Q), bool, aligned to the windows actually evaluated: window
  ``i`` of a traverse has its centre at ``(i + 0.5) * window_s`` after the traverse's time origin.

Event-LAB's rule (``datasets/groundtruths.py``, ``ground_truth_from_pose_only``, restated):

1. Cumulative route distance over the pose samples -> percentage of route completed
   (``100 * d / d_total``; a track that never moves falls back to percentage of time).
2. Frame centres at ``(i + 0.5) * window`` seconds after the **first pose sample** (Event-LAB
   synthesises "virtual frames" on the pose clock; ``align="absolute"`` instead places window i
   at ``origin_s + (i + 0.5) * window`` on the pose's own absolute clock, which is what the windows
   built from ``--offset`` really cover).
3. Percentage at each centre by linear interpolation in time, clamped to the first/last sample
   (``interp1d(fill_value=(first, last))``), then made non-decreasing (running maximum).
4. Each query maps to the reference with the nearest percentage (binary search; on an exact tie
   between the two neighbours the later reference wins, as Event-LAB's ``<=``).
5. Tolerance: Event-LAB's code dilates by a number of *places* (``create_GTtol``, config
   ``ground_truth_tolerance``); the project's reference (EventGeM / sparse-event-vpr's 70 m) is
   metres, so every reference within +-``tol_m`` metres **along the reference route** of the
   nearest reference is a match (70 m outdoor: Brisbane, NSAVP; 3 m indoor: Fast-and-Slow).
   ``tol_places`` reproduces Event-LAB's row dilation instead.

Event-LAB's NMEA reading (``_load_nmea_gps``), restated in :func:`read_nmea`.
"""

from __future__ import annotations

import dataclasses
import datetime as _dt
import pathlib

import numpy as np

from eventgem_jax.errors import EventGemError

EARTH_RADIUS_M = 6371000.0
TOLERANCE_M = {"outdoor": 70.0, "indoor": 3.0}
DEFAULT_MAX_EXTRAPOLATION_S = 5.0


@dataclasses.dataclass(frozen=True)
class Pose:
    """A pose track: ``t`` (N,) seconds, ``pos`` (N, D), ``kind`` in {"geo", "xy", "xyz"}.

    ``absolute`` says whether ``t`` is on an absolute clock (epoch / TAI seconds) that the
    event timestamps share, so windows can be placed on it with ``align="absolute"``.
    """

    t: np.ndarray
    pos: np.ndarray
    kind: str
    absolute: bool = False
    source: str = ""

    def __post_init__(self):
        t = np.asarray(self.t, np.float64)
        pos = np.asarray(self.pos, np.float64)
        if self.kind not in ("geo", "xy", "xyz"):
            raise EventGemError(f"pose kind must be geo, xy or xyz, got {self.kind!r}")
        if t.ndim != 1 or pos.ndim != 2 or len(t) != len(pos):
            raise EventGemError(f"pose {self.source}: t {t.shape} and positions {pos.shape} do not match")
        if len(t) < 2:
            raise EventGemError(f"pose track {self.source or ''} has {len(t)} usable samples; need at least 2")
        if not (np.isfinite(t).all() and np.isfinite(pos).all()):
            raise EventGemError(f"pose track {self.source} has NaN or infinite values")
        order = np.argsort(t, kind="stable")
        t, pos = t[order], pos[order]
        # Strictly increasing time, as Event-LAB enforces (equal stamps nudged by 1 us).
        for k in range(1, len(t)):
            if t[k] <= t[k - 1]:
                t[k] = t[k - 1] + 1e-6
        object.__setattr__(self, "t", t)
        object.__setattr__(self, "pos", pos)

    @property
    def duration_s(self) -> float:
        return float(self.t[-1] - self.t[0])


# --------------------------------------------------------------------------- NMEA


def _nmea_checksum_ok(body: str, given: str) -> bool:
    x = 0
    for ch in body:
        x ^= ord(ch)
    try:
        return x == int(given, 16)
    except ValueError:
        return False


def _nmea_coord(value: str, hemi: str, deg_digits: int) -> float:
    if not value:
        return 0.0
    deg = float(value[:deg_digits])
    minutes = float(value[deg_digits:])
    v = deg + minutes / 60.0
    return -v if hemi in ("S", "W") else v


def _nmea_time(hhmmss: str):
    if not hhmmss or len(hhmmss) < 6:
        return None
    h, m = int(hhmmss[0:2]), int(hhmmss[2:4])
    s = float(hhmmss[4:])
    return h * 3600 + m * 60 + s


def read_nmea(path) -> Pose:
    """GPS track from an NMEA 0183 file, kept exactly as Event-LAB keeps it.

    Rules (Event-LAB ``_load_nmea_gps`` with pynmea2, restated): sentences other than GSV, VTG
    and GSA carrying a time and position (RMC, GGA, GLL) are read in file order; a line whose
    checksum is present and wrong is skipped; the first such sentence sets the time origin;
    a fix is kept only if lat != 0, lon != 0, lat != previous kept lat **and** lon != previous
    kept lon (previous starts at 0, 0), and the Euclidean step in degrees exceeds 1e-4; time is
    the time-of-day difference to the origin (no date roll-over, as in Event-LAB); equal times
    are nudged to be strictly increasing.

    ``Pose.t`` is returned on the absolute UTC epoch clock (origin date from the first RMC
    sentence, so it lines up with Brisbane-Event-VPR's epoch-ns events); Event-LAB's relative
    time is ``t - t[0]`` plus the gap between the origin sentence and the first kept fix.
    """
    path = pathlib.Path(path)
    try:
        lines = path.read_text(encoding="utf-8", errors="replace").splitlines()
    except OSError as exc:
        raise EventGemError(f"{path}: cannot read NMEA file ({exc})") from None
    lats, lons, ts = [], [], []
    origin = None
    date = None
    prev_lat, prev_lon = 0.0, 0.0
    for line in lines:
        i = line.find("$")
        if i < 0:
            continue
        s = line[i + 1:].strip()
        if "*" in s:
            body, _, cs = s.partition("*")
            if cs and not _nmea_checksum_ok(body, cs[:2]):
                continue
        else:
            body = s
        f = body.split(",")
        kind = f[0][-3:]
        try:
            if kind == "RMC" and len(f) >= 10:
                tod, lat, lon = _nmea_time(f[1]), _nmea_coord(f[3], f[4], 2), _nmea_coord(f[5], f[6], 3)
                if date is None and len(f[9]) == 6:
                    date = _dt.datetime.strptime(f[9], "%d%m%y").replace(tzinfo=_dt.timezone.utc)
            elif kind == "GGA" and len(f) >= 6:
                tod, lat, lon = _nmea_time(f[1]), _nmea_coord(f[2], f[3], 2), _nmea_coord(f[4], f[5], 3)
            elif kind == "GLL" and len(f) >= 6:
                tod, lat, lon = _nmea_time(f[5]), _nmea_coord(f[1], f[2], 2), _nmea_coord(f[3], f[4], 3)
            else:
                continue
        except ValueError:
            continue
        if tod is None:
            continue
        if origin is None:
            origin = tod
        step = np.hypot(lat - prev_lat, lon - prev_lon)
        if lat != 0 and lon != 0 and lat != prev_lat and lon != prev_lon and step > 0.0001:
            lats.append(lat)
            lons.append(lon)
            ts.append(tod - origin)
            prev_lat, prev_lon = lat, lon
    if len(ts) < 2:
        raise EventGemError(f"{path}: NMEA file has {len(ts)} usable GPS fixes (need at least 2)")
    base = origin if date is None else date.timestamp() + origin
    return Pose(t=np.asarray(ts) + base, pos=np.column_stack([lats, lons]), kind="geo",
                absolute=date is not None, source=str(path))


# --------------------------------------------------------------------------- route geometry


def haversine_m(lat1, lon1, lat2, lon2):
    """Great-circle distance in metres (R = 6371 km), elementwise."""
    lat1, lon1, lat2, lon2 = (np.radians(np.asarray(v, np.float64)) for v in (lat1, lon1, lat2, lon2))
    a = np.sin((lat2 - lat1) / 2) ** 2 + np.cos(lat1) * np.cos(lat2) * np.sin((lon2 - lon1) / 2) ** 2
    return 2 * EARTH_RADIUS_M * np.arctan2(np.sqrt(a), np.sqrt(1 - a))


def cumulative_distance_m(pose: Pose) -> np.ndarray:
    """(N,) distance along the track from its first sample, metres."""
    p = pose.pos
    if pose.kind == "geo":
        step = haversine_m(p[:-1, 0], p[:-1, 1], p[1:, 0], p[1:, 1])
    else:
        step = np.linalg.norm(np.diff(p, axis=0), axis=1)
    return np.concatenate([[0.0], np.cumsum(step)])


def route_length_m(pose: Pose) -> float:
    return float(cumulative_distance_m(pose)[-1])


def frame_times(pose: Pose, n_frames: int, window_s: float, *, align: str = "pose-start",
                origin_s: float | None = None, max_extrapolation_s: float | None = None) -> np.ndarray:
    """(n_frames,) centre times of the evaluated windows on the pose clock (seconds).

    Args:
      pose: the traverse's pose track.
      n_frames: number of windows evaluated.
      window_s: window length (seconds).
      align: ``"pose-start"`` (Event-LAB: centre i at ``pose.t[0] + (i + 0.5) * window_s``) or
        ``"absolute"`` (centre i at ``origin_s + (i + 0.5) * window_s``; needs ``origin_s``, the
        absolute start of window 0 on the pose clock, e.g. the Brisbane offset).
      max_extrapolation_s: error when a centre falls more than this outside the pose track
        (default 5 s: real tracks start/stop a few seconds off the events, e.g. the Brisbane
        sunset2 GPS starts 2.35 s after its event offset; positions there are clamped to the
        track's ends, as Event-LAB clamps everything).
    """
    if n_frames <= 0:
        raise EventGemError(f"traverse has {n_frames} windows; nothing to evaluate")
    if not window_s > 0:
        raise EventGemError(f"window length must be positive, got {window_s}")
    if align == "pose-start":
        t0 = float(pose.t[0])
    elif align == "absolute":
        if origin_s is None:
            raise EventGemError("align='absolute' needs the absolute start time of the first window")
        t0 = float(origin_s)
    else:
        raise EventGemError(f"align must be 'pose-start' or 'absolute', got {align!r}")
    centres = t0 + (np.arange(n_frames, dtype=np.float64) + 0.5) * window_s
    slack = DEFAULT_MAX_EXTRAPOLATION_S if max_extrapolation_s is None else max_extrapolation_s
    if centres[0] < pose.t[0] - slack or centres[-1] > pose.t[-1] + slack:
        raise EventGemError(
            f"pose track {pose.source} covers {pose.t[0]:.3f}..{pose.t[-1]:.3f} s "
            f"({pose.duration_s:.1f} s) but the {n_frames} windows span {centres[0] - window_s / 2:.3f}.."
            f"{centres[-1] + window_s / 2:.3f} s: the pose track is shorter than the events "
            f"(limit the windows, e.g. --max-windows, or pass a longer track)")
    return centres


def route_percentage(pose: Pose, times_s: np.ndarray) -> np.ndarray:
    """Percentage of route completed at ``times_s`` (interpolated, clamped, non-decreasing)."""
    d = cumulative_distance_m(pose)
    total = d[-1]
    if total < 1e-6:
        perc = (pose.t - pose.t[0]) / max(pose.t[-1] - pose.t[0], 1e-9) * 100.0
    else:
        perc = d / total * 100.0
    out = np.interp(np.asarray(times_s, np.float64), pose.t, perc)  # clamps to the ends
    return np.maximum.accumulate(np.clip(out, 0.0, 100.0))


def nearest_reference(ref_perc: np.ndarray, qry_perc: np.ndarray) -> np.ndarray:
    """(Q,) index of the reference with the nearest percentage (tie -> the later reference)."""
    idx = np.searchsorted(ref_perc, qry_perc, side="left")
    left = np.clip(idx - 1, 0, len(ref_perc) - 1)
    right = np.clip(idx, 0, len(ref_perc) - 1)
    choose_right = np.abs(ref_perc[right] - qry_perc) <= np.abs(ref_perc[left] - qry_perc)
    return np.where(choose_right, right, left).astype(np.int64)


def eventlab_ground_truth(ref_pose: Pose, qry_pose: Pose, *, n_ref: int, n_qry: int, window_s: float,
                          tol_m: float | None = 70.0, tol_places: int | None = None,
                          align: str = "pose-start", ref_origin_s: float | None = None,
                          qry_origin_s: float | None = None,
                          max_extrapolation_s: float | None = None) -> tuple[np.ndarray, dict]:
    """Event-LAB ground truth (module docstring, steps 1-5), refs x queries.

    Args:
      ref_pose, qry_pose: pose tracks.
      n_ref, n_qry: windows evaluated per traverse (the matrix shape).
      window_s: window length in seconds.
      tol_m: tolerance in metres along the reference route (70 outdoor, 3 indoor).
      tol_places: instead of ``tol_m``, Event-LAB's dilation by this many rows.
      align, ref_origin_s, qry_origin_s, max_extrapolation_s: see :func:`frame_times`.

    Returns:
      (gt (n_ref, n_qry) bool, info) with info holding route lengths, the nearest-reference
      index per query and match counts.
    """
    if (tol_m is None) == (tol_places is None):
        raise EventGemError("give exactly one of tol_m (metres) or tol_places (rows)")
    if tol_m is not None and tol_m < 0 or tol_places is not None and tol_places < 0:
        raise EventGemError("tolerance must be >= 0")
    t_ref = frame_times(ref_pose, n_ref, window_s, align=align, origin_s=ref_origin_s,
                        max_extrapolation_s=max_extrapolation_s)
    t_qry = frame_times(qry_pose, n_qry, window_s, align=align, origin_s=qry_origin_s,
                        max_extrapolation_s=max_extrapolation_s)
    ref_perc = route_percentage(ref_pose, t_ref)
    qry_perc = route_percentage(qry_pose, t_qry)
    best = nearest_reference(ref_perc, qry_perc)
    ref_len = route_length_m(ref_pose)
    if tol_m is not None:
        along = ref_perc / 100.0 * ref_len  # metres along the reference route at each reference
        lo = np.searchsorted(along, along[best] - tol_m, side="left")
        hi = np.searchsorted(along, along[best] + tol_m, side="right")
    else:
        lo = np.maximum(best - tol_places, 0)
        hi = np.minimum(best + tol_places + 1, n_ref)
    rows = np.arange(n_ref)[:, None]
    gt = (rows >= lo[None, :]) & (rows < hi[None, :])
    info = {
        "rule": "eventlab-route-percentage",
        "tolerance_m": tol_m, "tolerance_places": tol_places, "align": align,
        "reference_route_m": ref_len, "query_route_m": route_length_m(qry_pose),
        "nearest_reference": best,
        "matches_per_query_mean": float(gt.sum(0).mean()),
        "num_matches": int(gt.sum()),
    }
    return gt, info


def positions_at(pose: Pose, times_s: np.ndarray) -> np.ndarray:
    """(N, D) positions linearly interpolated at ``times_s`` (clamped to the track's ends)."""
    return np.column_stack([np.interp(times_s, pose.t, pose.pos[:, d]) for d in range(pose.pos.shape[1])])


def radius_ground_truth(ref_pose: Pose, qry_pose: Pose, *, n_ref: int, n_qry: int, window_s: float,
                        radius_m: float = 70.0, align: str = "pose-start", ref_origin_s: float | None = None,
                        qry_origin_s: float | None = None,
                        max_extrapolation_s: float | None = None) -> tuple[np.ndarray, dict]:
    """Plain radius ground truth: a reference matches if its interpolated position is within
    ``radius_m`` of the query's (haversine for geo tracks, Euclidean for metric ones)."""
    if ref_pose.kind != qry_pose.kind:
        raise EventGemError(f"reference pose is {ref_pose.kind} but query pose is {qry_pose.kind}")
    if not radius_m > 0:
        raise EventGemError(f"radius must be positive, got {radius_m}")
    pr = positions_at(ref_pose, frame_times(ref_pose, n_ref, window_s, align=align, origin_s=ref_origin_s,
                                            max_extrapolation_s=max_extrapolation_s))
    pq = positions_at(qry_pose, frame_times(qry_pose, n_qry, window_s, align=align, origin_s=qry_origin_s,
                                            max_extrapolation_s=max_extrapolation_s))
    gt = np.zeros((n_ref, n_qry), bool)
    for j0 in range(0, n_qry, 512):
        q = pq[j0:j0 + 512]
        if ref_pose.kind == "geo":
            d = haversine_m(pr[:, None, 0], pr[:, None, 1], q[None, :, 0], q[None, :, 1])
        else:
            d = np.linalg.norm(pr[:, None, :] - q[None, :, :], axis=-1)
        gt[:, j0:j0 + 512] = d <= radius_m
    info = {"rule": "radius", "radius_m": radius_m, "align": align, "num_matches": int(gt.sum())}
    return gt, info


def check_overlap(gt: np.ndarray) -> None:
    """Error when no query has a true reference (the traverses do not overlap)."""
    if not np.asarray(gt).any():
        raise EventGemError("the ground truth has no match at all: the reference and query traverses "
                            "do not overlap (wrong traverse, wrong offset or tolerance?)")


def resize_nearest(gt: np.ndarray, shape: tuple[int, int]) -> np.ndarray:
    """Nearest-neighbour resize of a boolean matrix (pixel-centre mapping).

    Output cell i reads input ``floor((i + 0.5) * n_in / n_out)``: skimage's
    ``resize(order=0, anti_aliasing=False)`` mapping, up to rounding at exact halves.
    """
    g = np.asarray(gt)
    rows = np.minimum(np.floor((np.arange(shape[0]) + 0.5) * g.shape[0] / shape[0]).astype(int), g.shape[0] - 1)
    cols = np.minimum(np.floor((np.arange(shape[1]) + 0.5) * g.shape[1] / shape[1]).astype(int), g.shape[1] - 1)
    return g[rows][:, cols]


def eventgem_compat_ground_truth(ref_pose: Pose, qry_pose: Pose, *, n_ref: int, n_qry: int, window_s: float,
                                 tol_m: float | None = 70.0, tol_places: int | None = None) -> tuple[np.ndarray, dict]:
    """Ground truth the way EventGeM 0.1.0 obtains it (compatibility mode).

    Event-LAB builds the matrix on *virtual* frames, ``floor(pose duration / window)`` per
    traverse, centred ``(i + 0.5) * window`` after the first pose sample; EventGeM's
    ``analysis.recall`` then resizes it nearest-neighbour (skimage ``order=0``) to the shape of
    the similarity matrix when the two differ. Same rule otherwise as :func:`eventlab_ground_truth`.
    """
    nv_ref = max(int(np.floor(ref_pose.duration_s / window_s)), 1)
    nv_qry = max(int(np.floor(qry_pose.duration_s / window_s)), 1)
    gt, info = eventlab_ground_truth(ref_pose, qry_pose, n_ref=nv_ref, n_qry=nv_qry, window_s=window_s,
                                     tol_m=tol_m, tol_places=tol_places, align="pose-start")
    info = dict(info, rule="eventgem-0.1.0-virtual-frames", virtual_shape=[nv_ref, nv_qry])
    info.pop("nearest_reference")
    out = gt if gt.shape == (n_ref, n_qry) else resize_nearest(gt, (n_ref, n_qry))
    info["num_matches"] = int(out.sum())
    return out, info
