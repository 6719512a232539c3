"""Ground truth for a reference/query traverse pair, as Event-LAB and EventGeM 0.1.0 build it.

Conventions:

* A :class:`Pose` track is ``t`` (N,) seconds (float64) and ``pos`` (N, D): ``kind="geo"`` is
  (lat, lon) in degrees (route steps by haversine, R = 6371 km); ``"xy"`` / ``"xyz"`` are metres
  (route steps Euclidean; NSAVP's ECEF positions: x and y as Event-LAB, or all three axes,
  ``--nsavp-distance``). ``origin_s`` is the
  track's time origin on the ``t`` clock (Event-LAB's t = 0: the **first NMEA sentence**, not the
  first kept fix; other tracks: the first sample) and ``t_rel`` the sample times after it, as
  Event-LAB computes them (so its frame counts and centres are reproduced to the bit).
* Matrices are refs x queries, (R, Q), bool.

The rules (``--gt-rule``):

``eventgem-0.1.0`` (default: the rule behind the paper's numbers)
    Event-LAB's ``ground_truth_from_pose_only`` on **virtual frames** -- ``floor(T_end / window)``
    per traverse, T_end the last kept fix after the origin, centres ``(i + 0.5) * window`` clipped
    to [0, T_end] -- dilated along the reference route by ``create_GTtol_by_distance``, then
    resized nearest-neighbour to the similarity matrix's shape, as EventGeM's ``analysis.recall``
    does (skimage ``resize(order=0)``). The evaluated windows are never placed in time: the
    resize stretches the virtual matrix onto them.
``per-window`` (alias ``eventlab``)
    The same route-percentage rule with one frame per evaluated window: centre i at
    ``origin + (i + 0.5) * window`` (``align="pose-start"``) or at ``origin_s + (i + 0.5) * window``
    on the absolute clock (``align="absolute"``).
``radius``
    A reference matches when its interpolated position is within ``radius_m`` of the query's.

Event-LAB's route-percentage steps (``datasets/groundtruths.py``), restated:

1. Cumulative route distance over the pose samples -> percentage of route completed
   (``100 * d / d_total``; a track that never moves falls back to percentage of time).
2. Percentage at each frame centre by linear interpolation (scipy ``interp1d``), filled with the
   first / last sample's value outside the track -- frames before the first fix or after the
   last are **clamped** there (counted in the info), then made non-decreasing (running maximum).
3. Each query maps to the reference with the nearest percentage (binary search; on an exact tie
   between the two neighbours the later reference wins, as Event-LAB's ``<=``).
4. Every reference r with ``|d_r - d_best| <= tol_m`` metres along the reference route is a match
   (70 m outdoor: Brisbane, NSAVP; 3 m indoor: Fast-and-Slow; EventGeM's
   ``eventlab_config.py`` sets ``ground_truth_tolerance``), skipped when tol is 0 or the
   reference never moves. ``tol_places`` dilates by rows instead (Event-LAB's ``create_GTtol``).
"""

from __future__ import annotations

import dataclasses
import datetime as _dt
import pathlib

import numpy as np
import pynmea2
from scipy import ndimage

from eventgem_jax.errors import EventGemError
from eventgem_jax.geodesy import haversine_m

TOLERANCE_M = {"outdoor": 70.0, "indoor": 3.0}
DEFAULT_MAX_EXTRAPOLATION_S = 5.0
RULES = ("eventgem-0.1.0", "per-window", "radius")
RULE_ALIASES = {"eventlab": "per-window"}
_CHUNK = 1024  # query columns per block when a matrix is filled


def canonical_rule(rule: str) -> str:
    """The rule's name (``eventlab`` is the per-window rule's former name)."""
    rule = RULE_ALIASES.get(rule, rule)
    if rule not in RULES:
        raise EventGemError(f"ground-truth rule must be one of {', '.join(RULES)}, got {rule!r}")
    return rule


@dataclasses.dataclass(frozen=True)
class Pose:
    """A pose track: ``t`` (N,) seconds, ``pos`` (N, D), ``kind`` in {"geo", "xy", "xyz"}.

    ``absolute`` says whether ``t`` is on an absolute clock (epoch / TAI seconds) that the
    event timestamps share, so windows can be placed on it with ``align="absolute"``.
    ``origin_s``: the time origin on the ``t`` clock (default ``t[0]``); ``t_rel``: seconds
    after it as Event-LAB computes them (default ``t - origin_s``).
    """

    t: np.ndarray
    pos: np.ndarray
    kind: str
    absolute: bool = False
    source: str = ""
    origin_s: float | None = None
    t_rel: np.ndarray | None = None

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
        origin = float(t[0]) if self.origin_s is None else float(self.origin_s)
        rel = t - origin if self.t_rel is None else np.asarray(self.t_rel, np.float64)[order]
        if rel.shape != t.shape:
            raise EventGemError(f"pose {self.source}: t_rel {rel.shape} does not match t {t.shape}")
        # Strictly increasing time, as Event-LAB enforces (equal stamps nudged by 1 us).
        for a in (t, rel):
            for k in range(1, len(a)):
                if a[k] <= a[k - 1]:
                    a[k] = a[k - 1] + 1e-6
        object.__setattr__(self, "t", t)
        object.__setattr__(self, "pos", pos)
        object.__setattr__(self, "origin_s", origin)
        object.__setattr__(self, "t_rel", rel)

    @property
    def duration_s(self) -> float:
        return float(self.t[-1] - self.t[0])


# --------------------------------------------------------------------------- NMEA


def _event_lab_dt(t, t0) -> float:
    # Event-LAB's time of day difference, term by term (no date roll-over).
    return ((t.hour - t0.hour) * 3600 + (t.minute - t0.minute) * 60 + (t.second - t0.second)
            + (t.microsecond - t0.microsecond) / 1e6)


def read_nmea(path) -> Pose:
    """GPS track from an NMEA 0183 file, kept exactly as Event-LAB's ``_load_nmea_gps`` keeps it.

    Parsed with pynmea2, as Event-LAB does; its filter, restated: lines pynmea2 refuses (bad
    checksum, not NMEA, e.g. Brisbane's ``$GSENSOR`` lines) and GSV, VTG and GSA sentences are
    skipped; the first remaining sentence with a time sets the time origin (whether or not it
    carries a usable fix); a fix is kept only if lat != 0, lon != 0, lat != the previous kept
    lat **and** lon != the previous kept lon (previous starts at 0, 0), and the Euclidean step
    in degrees exceeds 1e-4; its time is the time-of-day difference to the origin. Sentences
    without a time or a position (e.g. ZDA, TXT), which stop Event-LAB with an AttributeError,
    are skipped here.

    ``Pose.t`` is on the absolute UTC epoch clock (the date of the first RMC sentence, so it
    lines up with Brisbane-Event-VPR's epoch-ns events), ``Pose.origin_s`` the origin sentence's
    time on it, ``Pose.t_rel`` Event-LAB's relative times.
    """
    path = pathlib.Path(path)
    try:
        lines = path.read_text(encoding="utf-8", errors="replace").splitlines()
    except OSError as exc:
        raise EventGemError(f"{path}: cannot read NMEA file ({exc})") from None
    lats, lons, rel = [], [], []
    origin = date = None
    prev_lat, prev_lon = 0.0, 0.0
    for line in lines:
        try:
            msg = pynmea2.parse(line)
            if msg.sentence_type in ("GSV", "VTG", "GSA"):
                continue
            stamp = getattr(msg, "timestamp", None)
            lat, lon = float(msg.latitude), float(msg.longitude)
        except (pynmea2.ParseError, AttributeError, ValueError, TypeError):
            continue
        if date is None and msg.sentence_type == "RMC" and getattr(msg, "datestamp", None) is not None:
            date = msg.datestamp
        if stamp is None:
            continue
        if origin is None:
            origin = stamp
        step = np.linalg.norm(np.array([lat, lon]) - np.array([prev_lat, prev_lon]))
        if lat != 0 and lon != 0 and lat != prev_lat and lon != prev_lon and step > 0.0001:
            lats.append(lat)
            lons.append(lon)
            rel.append(_event_lab_dt(stamp, origin))
            prev_lat, prev_lon = lat, lon
    if len(rel) < 2:
        raise EventGemError(f"{path}: NMEA file has {len(rel)} usable GPS fixes (need at least 2)")
    tod = origin.hour * 3600 + origin.minute * 60 + origin.second + origin.microsecond / 1e6
    base = tod if date is None else _dt.datetime.combine(date, _dt.time(), _dt.timezone.utc).timestamp() + tod
    rel = np.asarray(rel, np.float64)
    return Pose(t=rel + base, pos=np.column_stack([lats, lons]), kind="geo", absolute=date is not None,
                source=str(path), origin_s=base, t_rel=rel)


# --------------------------------------------------------------------------- route geometry


def cumulative_distance_m(pose: Pose) -> np.ndarray:
    """(N,) distance along the track from its first sample, metres."""
    p = pose.pos
    if pose.kind == "geo":
        step = haversine_m(p[:-1, 0], p[:-1, 1], p[1:, 0], p[1:, 1])
    elif pose.kind == "xy":
        step = np.hypot(*np.diff(p, axis=0).T)
    else:
        step = np.linalg.norm(np.diff(p, axis=0), axis=1)
    return np.cumsum(np.concatenate([[0.0], step]))


def route_length_m(pose: Pose) -> float:
    return float(cumulative_distance_m(pose)[-1])


def _sample_percentages(pose: Pose) -> np.ndarray:
    """(N,) percentage of route completed at each sample (Event-LAB ``_percent_route_over_time``)."""
    d = cumulative_distance_m(pose)
    if d[-1] < 1e-6:  # stationary: percentage of time
        return np.clip(pose.t_rel / max(float(pose.t_rel[-1]), 1e-9) * 100.0, 0.0, 100.0)
    return np.clip(d / d[-1] * 100.0, 0.0, 100.0)


def route_percentage(pose: Pose, times_rel_s: np.ndarray) -> np.ndarray:
    """Percentage of route completed at ``times_rel_s`` (seconds after ``pose.origin_s``):
    interpolated, clamped to the track's ends, non-decreasing (Event-LAB steps 1-2)."""
    # scipy's interp1d(fill_value=(first, last)), which Event-LAB calls, delegates to np.interp for
    # 1-D float64 data; np.interp's end values are that fill.
    out = np.interp(np.asarray(times_rel_s, np.float64), pose.t_rel, _sample_percentages(pose))
    return np.maximum.accumulate(np.clip(out, 0.0, 100.0))


def clamped_counts(pose: Pose, times_rel_s: np.ndarray) -> dict:
    """How many frame centres lie before the first / after the last pose sample (their position
    is clamped to that sample's, as Event-LAB's ``interp1d`` fill does)."""
    t = np.asarray(times_rel_s)
    return {"before_track": int((t < pose.t_rel[0]).sum()), "after_track": int((t > pose.t_rel[-1]).sum())}


def frame_times(pose: Pose, n_frames: int, window_s: float, *, align: str = "pose-start",
                origin_s: float | None = None, max_extrapolation_s: float | None = None) -> np.ndarray:
    """(n_frames,) centre times of the evaluated windows on the pose clock ``pose.t`` (seconds).

    Args:
      pose: the traverse's pose track.
      n_frames: number of windows evaluated.
      window_s: window length (seconds).
      align: ``"pose-start"`` (Event-LAB: centre i at ``pose.origin_s + (i + 0.5) * window_s``,
        the origin being the first NMEA sentence) or ``"absolute"`` (centre i at
        ``origin_s + (i + 0.5) * window_s``; needs ``origin_s``, the absolute start of window 0 on
        the pose clock, e.g. the Brisbane offset).
      max_extrapolation_s: error when a centre falls more than this outside the pose track
        (default 5 s; ``inf``: never, positions clamp to the track's ends as Event-LAB's do).
    """
    if n_frames <= 0:
        raise EventGemError(f"traverse has {n_frames} windows; nothing to evaluate")
    if not window_s > 0:
        raise EventGemError(f"window length must be positive, got {window_s}")
    if align == "pose-start":
        t0 = float(pose.origin_s)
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


def nearest_reference(ref_perc: np.ndarray, qry_perc: np.ndarray) -> np.ndarray:
    """(Q,) index of the reference with the nearest percentage (tie -> the later reference)."""
    idx = np.searchsorted(ref_perc, qry_perc, side="left")
    left = np.clip(idx - 1, 0, len(ref_perc) - 1)
    right = np.clip(idx, 0, len(ref_perc) - 1)
    choose_right = np.abs(ref_perc[right] - qry_perc) <= np.abs(ref_perc[left] - qry_perc)
    return np.where(choose_right, right, left).astype(np.int64)


def _check_tolerance(tol_m, tol_places):
    if (tol_m is None) == (tol_places is None):
        raise EventGemError("give exactly one of tol_m (metres) or tol_places (rows)")
    if tol_m is not None and tol_m < 0 or tol_places is not None and tol_places < 0:
        raise EventGemError("tolerance must be >= 0")


def _interval(values: np.ndarray, centre: np.ndarray, tol: float) -> tuple[np.ndarray, np.ndarray]:
    """Per centre c, the index range [lo, hi) of the non-decreasing ``values`` with
    ``|v - c| <= tol``, the predicate evaluated exactly as written (``fl(v - c)`` is monotone
    in v, so the matches are contiguous): a binary search, then steps over rounding ties."""
    n = len(values)

    def ok(i):
        return np.abs(values[np.clip(i, 0, n - 1)] - centre) <= tol

    lo = np.searchsorted(values, centre - tol, side="left")
    hi = np.searchsorted(values, centre + tol, side="right")
    for _ in range(n):  # a few ulps at most: two or three rounds
        down_lo, up_lo = (lo > 0) & ok(lo - 1), (lo < n) & ~ok(lo) & (values[np.clip(lo, 0, n - 1)] < centre)
        up_hi, down_hi = (hi < n) & ok(hi), (hi > 0) & ~ok(hi - 1) & (values[np.clip(hi - 1, 0, n - 1)] > centre)
        if not (down_lo.any() or up_lo.any() or up_hi.any() or down_hi.any()):
            break
        lo = lo - down_lo + up_lo
        hi = hi + up_hi - down_hi
    return lo, np.maximum(hi, lo)


def _dilated(ref_perc, ref_len, best, rows, cols, tol_m, tol_places) -> np.ndarray:
    """``out[i, j]``: is reference ``rows[i]`` a match of query ``cols[j]`` (whose nearest reference
    is ``best[cols[j]]``)? Event-LAB's ``create_GTtol_by_distance`` predicate ``|d_r - d_best| <=
    tol`` (or its row dilation ``|r - best| <= tol_places``), evaluated only at the rows and
    columns asked for; ``rows`` must be non-decreasing."""
    b = best[cols]
    if tol_places is not None:
        lo, hi = np.searchsorted(rows, b - tol_places, side="left"), np.searchsorted(rows, b + tol_places, side="right")
    elif tol_m > 0 and ref_len > 0.0:
        along = ref_perc / 100.0 * ref_len  # metres along the reference route at each reference frame
        lo, hi = _interval(along[rows], along[b], float(tol_m))
    else:  # no dilation: the nearest reference only
        lo, hi = np.searchsorted(rows, b, side="left"), np.searchsorted(rows, b, side="right")
    out = np.zeros((len(rows), len(cols)), bool)
    r = np.arange(len(rows))[:, None]
    for j0 in range(0, len(cols), _CHUNK):
        out[:, j0:j0 + _CHUNK] = (r >= lo[None, j0:j0 + _CHUNK]) & (r < hi[None, j0:j0 + _CHUNK])
    return out


def eventlab_ground_truth(ref_pose: Pose, qry_pose: Pose, *, n_ref: int, n_qry: int, window_s: float,
                          tol_m: float | None = 70.0, tol_places: int | None = None,
                          align: str = "pose-start", ref_origin_s: float | None = None,
                          qry_origin_s: float | None = None) -> tuple[np.ndarray, dict]:
    """The per-window rule (module docstring): one frame per evaluated window, refs x queries.

    Windows outside the pose track are clamped to its ends, as Event-LAB clamps; the info counts
    them (``clamped``).

    Args:
      ref_pose, qry_pose: pose tracks.
      n_ref, n_qry: windows evaluated per traverse (the matrix shape).
      window_s: window length in seconds.
      tol_m: tolerance in metres along the reference route (70 outdoor, 3 indoor).
      tol_places: instead of ``tol_m``, Event-LAB's dilation by this many rows.
      align, ref_origin_s, qry_origin_s: see :func:`frame_times`.

    Returns:
      (gt (n_ref, n_qry) bool, info) with info holding route lengths, the nearest-reference
      index per query, clamped-window counts and match counts.
    """
    _check_tolerance(tol_m, tol_places)
    kw = dict(align=align, max_extrapolation_s=np.inf)
    t_ref = frame_times(ref_pose, n_ref, window_s, origin_s=ref_origin_s, **kw) - ref_pose.origin_s
    t_qry = frame_times(qry_pose, n_qry, window_s, origin_s=qry_origin_s, **kw) - qry_pose.origin_s
    ref_perc, qry_perc = route_percentage(ref_pose, t_ref), route_percentage(qry_pose, t_qry)
    best = nearest_reference(ref_perc, qry_perc)
    ref_len = route_length_m(ref_pose)
    gt = _dilated(ref_perc, ref_len, best, np.arange(n_ref), np.arange(n_qry), tol_m, tol_places)
    info = {
        "rule": "per-window",
        "tolerance_m": tol_m, "tolerance_places": tol_places, "align": align,
        "time_origin": "the first NMEA sentence (else the first pose sample)" if align == "pose-start" else
                       "each window's absolute start",
        "reference_route_m": ref_len, "query_route_m": route_length_m(qry_pose),
        "nearest_reference": best,
        "clamped": {"reference": clamped_counts(ref_pose, t_ref), "query": clamped_counts(qry_pose, t_qry)},
        "matches_per_query_mean": float(gt.sum(0).mean()),
        "num_matches": int(gt.sum()),
    }
    return gt, info


def virtual_frame_centres(pose: Pose, window_s: float) -> np.ndarray:
    """Event-LAB's virtual frame centres (``_frame_centers_by_dt``): ``floor(T_end / window)``
    centres ``(i + 0.5) * window`` after the origin, clipped to [0, T_end], T_end the last
    sample's time after the origin (one centre when the track is shorter than a window)."""
    t_end = float(pose.t_rel[-1])
    if t_end <= 0 or window_s <= 0:
        raise EventGemError(f"pose track {pose.source} ends {t_end:.3f} s after its origin: no virtual frames")
    n = int(np.floor(t_end / window_s))
    if n <= 0:
        return np.array([min(0.5 * window_s, t_end)])
    return np.clip((np.arange(n, dtype=float) + 0.5) * window_s, 0.0, t_end)


def nearest_resize_index(n_in: int, n_out: int) -> np.ndarray:
    """(n_out,) input index each output cell of a nearest-neighbour resize of ``n_in`` cells reads,
    as skimage's ``resize(order=0, anti_aliasing=False)`` (EventGeM's and Event-LAB's resize)
    computes it: that call's own ``scipy.ndimage.zoom`` (zoom ``1 / (n_in / n_out)``, grid mode,
    mirror edges) applied to the indices, so every exact half rounds as skimage rounds it.
    (``floor((i + 0.5) * n_in / n_out)`` agrees at every pair up to 400 x 400 and 3,000 random
    pairs up to 40,000 that were tried, but only the zoom is skimage by construction.)"""
    if n_in < 1 or n_out < 1:
        raise EventGemError(f"cannot resize {n_in} cells to {n_out}")
    idx = ndimage.zoom(np.arange(n_in, dtype=np.float64), 1 / (n_in / n_out), order=0, mode="mirror",
                       grid_mode=True)
    if idx.shape != (n_out,):
        raise EventGemError(f"cannot resize {n_in} cells to {n_out}")
    return idx.astype(np.int64)


def resize_nearest(gt: np.ndarray, shape: tuple[int, int]) -> np.ndarray:
    """Nearest-neighbour resize of a boolean matrix (see :func:`nearest_resize_index`)."""
    g = np.asarray(gt)
    return g[nearest_resize_index(g.shape[0], shape[0])][:, nearest_resize_index(g.shape[1], shape[1])]


def eventgem_ground_truth(ref_pose: Pose, qry_pose: Pose, *, n_ref: int, n_qry: int, window_s: float,
                          tol_m: float | None = 70.0, tol_places: int | None = None) -> tuple[np.ndarray, dict]:
    """The ground truth behind the paper's numbers (``eventgem-0.1.0``, module docstring).

    The virtual matrix is never built: its nearest-neighbour resize to (n_ref, n_qry) reads
    virtual cell (rows[i], cols[j]), so only those cells are evaluated (same result, a fraction
    of the memory at Brisbane's 50 ms).

    Returns:
      (gt (n_ref, n_qry) bool, info): the virtual shape, clamped virtual-frame counts (centres
      before the first kept fix read its position), route lengths and match counts.
    """
    _check_tolerance(tol_m, tol_places)
    if n_ref <= 0 or n_qry <= 0:
        raise EventGemError(f"{n_ref} x {n_qry} windows: nothing to evaluate")
    c_ref, c_qry = virtual_frame_centres(ref_pose, window_s), virtual_frame_centres(qry_pose, window_s)
    ref_perc, qry_perc = route_percentage(ref_pose, c_ref), route_percentage(qry_pose, c_qry)
    best = nearest_reference(ref_perc, qry_perc)
    ref_len = route_length_m(ref_pose)
    rows, cols = nearest_resize_index(len(c_ref), n_ref), nearest_resize_index(len(c_qry), n_qry)
    gt = _dilated(ref_perc, ref_len, best, rows, cols, tol_m, tol_places)
    info = {
        "rule": "eventgem-0.1.0",
        "description": "Event-LAB pose-only ground truth on virtual frames, resized nearest-neighbour to the "
                       "windows (EventGeM 0.1.0 analysis.recall)",
        "tolerance_m": tol_m, "tolerance_places": tol_places,
        "time_origin": "the first NMEA sentence (else the first pose sample)",
        "virtual_shape": [len(c_ref), len(c_qry)],
        "reference_route_m": ref_len, "query_route_m": route_length_m(qry_pose),
        "clamped": {"virtual_frames": {"reference": clamped_counts(ref_pose, c_ref),
                                       "query": clamped_counts(qry_pose, c_qry)}},
        "matches_per_query_mean": float(gt.sum(0).mean()),
        "num_matches": int(gt.sum()),
    }
    return gt, info




def positions_at(pose: Pose, times_s: np.ndarray) -> np.ndarray:
    """(N, D) positions linearly interpolated at ``times_s`` on ``pose.t`` (clamped to the ends)."""
    return np.column_stack([np.interp(times_s, pose.t, pose.pos[:, d]) for d in range(pose.pos.shape[1])])


def radius_ground_truth(ref_pose: Pose, qry_pose: Pose, *, n_ref: int, n_qry: int, window_s: float,
                        radius_m: float = 70.0, align: str = "pose-start", ref_origin_s: float | None = None,
                        qry_origin_s: float | None = None) -> tuple[np.ndarray, dict]:
    """Plain radius ground truth: a reference matches if its interpolated position is within
    ``radius_m`` of the query's (haversine for geo tracks, Euclidean for metric ones); windows
    outside a track are clamped to its ends and counted."""
    if ref_pose.kind != qry_pose.kind:
        raise EventGemError(f"reference pose is {ref_pose.kind} but query pose is {qry_pose.kind}")
    if not radius_m > 0:
        raise EventGemError(f"radius must be positive, got {radius_m}")
    kw = dict(align=align, max_extrapolation_s=np.inf)
    t_ref = frame_times(ref_pose, n_ref, window_s, origin_s=ref_origin_s, **kw)
    t_qry = frame_times(qry_pose, n_qry, window_s, origin_s=qry_origin_s, **kw)
    pr, pq = positions_at(ref_pose, t_ref), positions_at(qry_pose, t_qry)
    gt = np.zeros((n_ref, n_qry), bool)
    for j0 in range(0, n_qry, _CHUNK):
        q = pq[j0:j0 + _CHUNK]
        if ref_pose.kind == "geo":
            d = haversine_m(pr[:, None, 0], pr[:, None, 1], q[None, :, 0], q[None, :, 1])
        else:
            d = np.linalg.norm(pr[:, None, :] - q[None, :, :], axis=-1)
        gt[:, j0:j0 + _CHUNK] = d <= radius_m
    info = {"rule": "radius", "radius_m": radius_m, "align": align, "num_matches": int(gt.sum()),
            "clamped": {"reference": clamped_counts(ref_pose, t_ref - ref_pose.origin_s),
                        "query": clamped_counts(qry_pose, t_qry - qry_pose.origin_s)}}
    return gt, info


def check_overlap(gt: np.ndarray) -> None:
    """Error when no query has a true reference (the traverses do not overlap)."""
    if not np.asarray(gt).any():
        raise EventGemError("the ground truth has no match at all: the reference and query traverses "
                            "do not overlap (wrong traverse, wrong offset or tolerance?)")
