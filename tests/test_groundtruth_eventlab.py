"""The ground truth behind the paper's numbers (``eventgem-0.1.0``) against an independent
re-computation of Event-LAB's pose-only rule and EventGeM's resize, on the real Brisbane tracks.

The reference here restates Event-LAB (``datasets/groundtruths.py``: ``_load_nmea_gps``,
``_percent_route_over_time``, ``_frame_centers_by_dt``, ``_percent_at_times`` with scipy
``interp1d``, ``_nearest_indices_monotonic``, ``create_GTtol_by_distance``, a loop per query) and
EventGeM 0.1.0 ``analysis.recall`` (skimage ``resize(order=0)``) in plain numpy / scipy / skimage,
building the whole virtual matrix as they do.
"""

import numpy as np
import pytest
from conftest import shared_path

from eventgem_jax.evaluation.groundtruth import eventgem_ground_truth, read_nmea

pynmea2 = pytest.importorskip("pynmea2")


def eventlab_nmea(path):
    """Event-LAB's NMEA reader restated: (lat, lon, seconds after the first sentence)."""
    out, first, prev = [], None, (0.0, 0.0)
    with open(path, encoding="utf-8") as f:
        for line in f:
            try:
                msg = pynmea2.parse(line)
            except pynmea2.ParseError:
                continue
            if msg.sentence_type in ("GSV", "VTG", "GSA"):
                continue
            if first is None:
                first = msg.timestamp
            lat, lon = msg.latitude, msg.longitude
            step = np.linalg.norm(np.array([lat, lon]) - np.array(prev))
            if lat != 0 and lon != 0 and lat != prev[0] and lon != prev[1] and step > 0.0001:
                t = msg.timestamp
                dt = ((t.hour - first.hour) * 3600 + (t.minute - first.minute) * 60 + (t.second - first.second)
                      + (t.microsecond - first.microsecond) / 1e6)
                out.append((lat, lon, dt))
                prev = (lat, lon)
    gps = np.array(out, np.float64)
    for k in range(1, len(gps)):
        if gps[k, 2] <= gps[k - 1, 2]:
            gps[k, 2] = gps[k - 1, 2] + 1e-6
    return gps


def eventlab_eventgem_gt(ref_gps, qry_gps, window_s, tol_m, shape):
    from scipy.interpolate import interp1d
    from skimage.transform import resize

    def perc_over_time(g):
        d = [0.0]
        for i in range(1, len(g)):
            lat1, lon1, lat2, lon2 = map(np.radians, (g[i - 1, 0], g[i - 1, 1], g[i, 0], g[i, 1]))
            a = np.sin((lat2 - lat1) / 2) ** 2 + np.cos(lat1) * np.cos(lat2) * np.sin((lon2 - lon1) / 2) ** 2
            d.append(6371.0 * (2 * np.arctan2(np.sqrt(a), np.sqrt(1 - a))) * 1000.0)
        d = np.cumsum(d)
        return g[:, 2], np.clip(d / d[-1] * 100.0, 0, 100), d[-1]

    def centres(t_end):
        n = int(np.floor(t_end / window_s))
        return np.clip((np.arange(n) + 0.5) * window_s, 0.0, t_end)

    (rt, rp, rlen), (qt, qp, _) = perc_over_time(ref_gps), perc_over_time(qry_gps)
    rc, qc = centres(rt[-1]), centres(qt[-1])
    rpf = np.maximum.accumulate(np.clip(interp1d(rt, rp, bounds_error=False, fill_value=(rp[0], rp[-1]))(rc), 0, 100))
    qpf = np.maximum.accumulate(np.clip(interp1d(qt, qp, bounds_error=False, fill_value=(qp[0], qp[-1]))(qc), 0, 100))
    idx = np.searchsorted(rpf, qpf, side="left")
    left, right = np.clip(idx - 1, 0, len(rpf) - 1), np.clip(idx, 0, len(rpf) - 1)
    best = np.where(np.abs(rpf[right] - qpf) <= np.abs(rpf[left] - qpf), right, left)
    dist = rpf / 100.0 * rlen
    gt = np.zeros((len(rpf), len(qpf)), np.uint8)
    for j in range(len(qpf)):
        gt[np.abs(dist - dist[best[j]]) <= tol_m, j] = 1
    return resize(gt, shape, order=0, preserve_range=True, anti_aliasing=False).astype(bool), gt.shape


def _head(src, dst, seconds):
    """The first ``seconds`` of an NMEA file (its lines up to that time of day after the first)."""
    lines, t0 = [], None
    for line in src.read_text().splitlines(keepends=True):
        f = line.split(",")
        if f[0] in ("$GPRMC", "$GPGGA") and f[1]:
            t = int(f[1][:2]) * 3600 + int(f[1][2:4]) * 60 + float(f[1][4:])
            t0 = t if t0 is None else t0
            if t - t0 > seconds:
                break
        lines.append(line)
    dst.write_text("".join(lines))
    return dst


@pytest.mark.parametrize("seconds, window_s, shape", [(90, 0.05, (1700, 1900)), (None, 1.0, (630, 640))])
def test_eventgem_rule_equals_event_lab_on_real_tracks(tmp_path, seconds, window_s, shape):
    s1 = shared_path("data", "brisbane_gps", "sunset1.nmea")
    s2 = shared_path("data", "brisbane_gps", "sunset2.nmea")
    if seconds is not None:  # the first 90 s of both drives at the paper's 50 ms
        s1, s2 = _head(s1, tmp_path / "s1.nmea", seconds), _head(s2, tmp_path / "s2.nmea", seconds)
    ref, qry = read_nmea(s2), read_nmea(s1)
    g_ref, g_qry = eventlab_nmea(s2), eventlab_nmea(s1)
    np.testing.assert_array_equal(ref.pos, g_ref[:, :2])
    np.testing.assert_array_equal(ref.t_rel, g_ref[:, 2])
    np.testing.assert_array_equal(qry.t_rel, g_qry[:, 2])
    want, vshape = eventlab_eventgem_gt(g_ref, g_qry, window_s, 70.0, shape)
    got, info = eventgem_ground_truth(ref, qry, n_ref=shape[0], n_qry=shape[1], window_s=window_s, tol_m=70.0)
    assert info["virtual_shape"] == list(vshape) and got.shape == shape
    np.testing.assert_array_equal(got, want)
    assert got.any(axis=0).mean() > 0.95


def test_origin_is_the_first_sentence_not_the_first_fix(tmp_path):
    # Three sentences without a fix (empty position) precede the first fix by 7 s: Event-LAB's
    # t = 0 is the first of them, so T_end and the virtual frame count grow by 7 s.
    real = shared_path("data", "brisbane_gps", "sunset2.nmea")
    head = _head(real, tmp_path / "h.nmea", 40).read_text()
    nofix = "".join(f"$GPGGA,0724{s:02d}.00,,,,,0,00,99.99,,,,,,*" for s in (27, 28, 30))
    lines = []
    for body in nofix.split("*")[:-1]:
        cs = 0
        for ch in body[1:]:
            cs ^= ord(ch)
        lines.append(f"{body}*{cs:02X}\n")
    path = tmp_path / "late.nmea"
    path.write_text("".join(lines) + head)
    pose = read_nmea(path)
    ref = eventlab_nmea(path)
    np.testing.assert_array_equal(pose.t_rel, ref[:, 2])
    assert pose.t_rel[0] == pytest.approx(7.0) and pose.t[0] - pose.origin_s == pytest.approx(7.0)
    want, vshape = eventlab_eventgem_gt(ref, ref, 0.05, 70.0, (700, 800))
    got, info = eventgem_ground_truth(pose, pose, n_ref=700, n_qry=800, window_s=0.05, tol_m=70.0)
    assert info["virtual_shape"] == list(vshape) == [int(np.floor(ref[-1, 2] / 0.05))] * 2
    # The 140 virtual frames in the first 7 s read the first fix's position (clamped) and are counted.
    assert info["clamped"]["virtual_frames"]["reference"] == {"before_track": 140, "after_track": 0}
    np.testing.assert_array_equal(got, want)
