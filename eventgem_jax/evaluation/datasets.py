"""Dataset adapters: find a traverse's events, pose track, hot pixels and window offset on disk.

Every adapter returns a :class:`Traverse`; :func:`open_traverse` dispatches on the dataset name
(:data:`DATASETS`). Event files are opened with :func:`eventgem_jax.events.readers.open_events`; pose
tracks become :class:`eventgem_jax.evaluation.groundtruth.Pose`. Layouts (facts from the dataset docs and
Event-LAB, ``datasets/*.yaml``, ``datasets/dataloader.py``, ``datasets/groundtruths.py``):

``brisbane`` (Brisbane-Event-VPR, DAVIS346 346x260, events in epoch ns)
    Event-LAB layout ``ROOT/NAME/NAME.hdf5`` (``events/{x,y,t,p}``), ``ROOT/NAME/NAME_ground_truth.nmea``,
    ``ROOT/NAME/NAME_hot_pixels.txt``; the release names are accepted too:
    ``ROOT/dvs_vpr_<date>.hdf5``, ``dvs_vpr_<date>.nmea`` or ``<yyyymmdd_hhmmss>-NAME_concat.nmea``,
    ``dvs_vpr_<date>_hot_pixels.txt``, and the release's own ROS 1 bags ``dvs_vpr_<date>.bag``
    (``dvs_msgs/EventArray`` on ``/dvs/events``, read directly by :mod:`eventgem_jax.events.bags`).
    Window offsets: :data:`BRISBANE_OFFSETS_S`.
``nsavp`` (NSAVP, DVXplorer 640x480, TAI ns)
    ``ROOT/[NAME/]NAME_dvxplorer_{left,right}.h5`` with group ``events`` holding ``x_coordinates``,
    ``y_coordinates``, ``timestamps`` (ns), ``polarities``; pose ``NAME_applanix.h5``, group
    ``pose_base_link`` with ``positions`` (N, 3) ECEF metres and ``timestamps`` (ns). Route
    distance (:data:`NSAVP_DISTANCES`, ``--nsavp-distance``): ``event-lab`` (default, the
    paper's) the planar distance of ECEF x and y, the two columns Event-LAB's HDF5 pose loader
    picks (see :func:`read_nsavp_pose`); ``ecef`` all three axes.
``fast-slow`` (QCR Fast-and-Slow, DAVIS346, indoor)
    Event-LAB layout ``ROOT/NAME/NAME.hdf5`` (events, microseconds) and
    ``ROOT/NAME/NAME_ground_truth.parquet`` (or a folder of parquet files): the authors'
    odometry export, columns ``t`` (s), ``x``, ``y`` (m, map frame). Tolerance 3 m.
``generic``
    any event file :func:`open_events` reads plus a pose CSV with a header: a time column
    (``t``/``time``/``timestamp``...) and ``lat``,``lon`` or ``x``,``y``.
``frames``
    ``ROOT/NAME/*.png`` sorted by name, ground truth ``ROOT/GT.npy`` (refs x queries) or a given
    file; see :func:`load_frames_traverse_pair`. The images are kept as read (RGB, gray, any
    bit depth; :attr:`Traverse.images`) for the image methods (``apgem``), and as count frames
    (channels summed) for the count-frame methods (:meth:`Traverse.count_frames`), which need
    every frame of both folders at one size; the image methods take any sizes.

Pose time units (parquet, CSV with ``time_unit="auto"``): Event-LAB's magnitude rule -- median
> 1e14 ns, > 1e11 us, > 1e10 ms, else seconds.
"""

from __future__ import annotations

import dataclasses
import glob
import pathlib

import cv2
import h5py
import numpy as np

from eventgem_jax.errors import EventGemError
from eventgem_jax.evaluation.groundtruth import (
    TOLERANCE_M,
    Pose,
    canonical_rule,
    eventgem_ground_truth,
    eventlab_ground_truth,
    radius_ground_truth,
    read_nmea,
)
from eventgem_jax.events.readers import open_events
from eventgem_jax.frames.windows import load_hot_pixels

BRISBANE_OFFSETS_S = {
    "sunset1": 1587452582.35, "sunset2": 1587540271.65, "daytime": 1587705130.80,
    "morning": 1588029265.73, "sunrise": 1588105232.91, "night": 1587975221.10,
}
# Release file stems (dvs_vpr_<local date-time>), from the dataset's Hugging Face / Zenodo listings.
BRISBANE_STEMS = {
    "sunset1": "dvs_vpr_2020-04-21-17-03-03", "sunset2": "dvs_vpr_2020-04-22-17-24-21",
    "daytime": "dvs_vpr_2020-04-24-15-12-03", "morning": "dvs_vpr_2020-04-28-09-14-11",
    "sunrise": "dvs_vpr_2020-04-29-06-20-23", "night": "dvs_vpr_2020-04-27-18-13-29",
}

_TIME_COLS = ("t", "time", "timestamp", "timestamps", "ts", "stamp", "time_s", "sec", "seconds",
              "time_ns", "time_us", "time_ms")
_LAT_COLS = ("lat", "latitude", "lat_deg")
_LON_COLS = ("lon", "longitude", "lng", "long", "lon_deg")
_X_COLS = ("x", "pos_x", "x_m", "east", "easting", "utm_e")
_Y_COLS = ("y", "pos_y", "y_m", "north", "northing", "utm_n")
_UNIT_SCALE = {"ns": 1e-9, "us": 1e-6, "ms": 1e-3, "s": 1.0}


@dataclasses.dataclass(frozen=True)
class Traverse:
    """One traverse on disk.

    Attributes:
      dataset, name: where it came from.
      events_path: the event file (None for a frames traverse).
      time_unit: raw timestamp unit for :func:`open_events` ("auto" = the reader's default).
      sensor_hw: (H, W) when the dataset fixes it, else None (from the file).
      offset_s: absolute start of window 0 in seconds (dataset table), None = first event.
      hot_pixels_path: hot-pixel list (Brisbane), or None.
      pose: the pose track, or None.
      environment: "outdoor" or "indoor" (picks the default tolerance, 70 m / 3 m).
      frames: (N, H, W) float32 count frames of a frames traverse whose frames share one size,
        else None (:meth:`count_frames` says why).
      frame_files: the frame files, in order.
      images: a frames traverse's images as read, in order: (H, W) gray or (H, W, 3) RGB (an
        alpha channel dropped, as ``PIL.convert("RGB")`` does), the file's dtype.
    """

    dataset: str
    name: str
    events_path: pathlib.Path | None = None
    time_unit: str = "auto"
    sensor_hw: tuple[int, int] | None = None
    offset_s: float | None = None
    hot_pixels_path: pathlib.Path | None = None
    pose: Pose | None = None
    environment: str = "outdoor"
    frames: np.ndarray | None = None
    frame_files: tuple = ()
    images: tuple = ()

    @property
    def offset_us(self) -> int | None:
        return None if self.offset_s is None else int(round(self.offset_s * 1e6))

    @property
    def default_tolerance_m(self) -> float:
        return TOLERANCE_M[self.environment]

    def open_events(self):
        """A streaming :class:`eventgem_jax.events.readers.EventSource` over the traverse's events."""

        if self.events_path is None:
            raise EventGemError(f"traverse {self.name!r} ({self.dataset}) has no event file")
        return open_events(self.events_path, sensor_hw=self.sensor_hw, time_unit=self.time_unit)

    def count_frames(self) -> np.ndarray:
        """(N, H, W) float32 count frames of a frames traverse; a clear error when its frames
        differ in size (the count-frame methods compare frames pixel by pixel)."""
        if self.frames is None:
            if not self.images:
                raise EventGemError(f"traverse {self.name!r} ({self.dataset}) holds events, not frames")
            shapes = sorted({im.shape[:2] for im in self.images})
            raise EventGemError(f"{self.name}: frames have different sizes {shapes}; the count-frame methods "
                                f"(sad, sparse-event-vpr) need one size (apgem takes any)")
        return self.frames

    def hot_pixels(self) -> np.ndarray | None:

        return None if self.hot_pixels_path is None else load_hot_pixels(self.hot_pixels_path)


@dataclasses.dataclass(frozen=True)
class FramesPair:
    """A reference/query pair of frame folders with their ground truth (refs x queries)."""

    reference: Traverse
    query: Traverse
    gt: np.ndarray
    gt_path: pathlib.Path


# --------------------------------------------------------------------------- helpers


def _root(root) -> pathlib.Path:
    p = pathlib.Path(root)
    if not p.is_dir():
        raise EventGemError(f"data root {p} is not a folder")
    return p


def _first(candidates, what: str, name: str, root: pathlib.Path, required: bool = True):
    for c in candidates:
        for hit in sorted(glob.glob(str(c))):
            return pathlib.Path(hit)
    if required:
        shown = ", ".join(str(pathlib.Path(c).relative_to(root)) if str(c).startswith(str(root)) else str(c)
                          for c in candidates)
        raise EventGemError(f"{what} for traverse {name!r} not found under {root} (looked for {shown})")
    return None


def _pick_col(names, cands):
    low = {n.lower(): n for n in names}
    for c in cands:
        if c in low:
            return low[c]
    return None


def seconds_from(values, unit: str = "auto") -> np.ndarray:
    """Timestamps to float64 seconds; ``unit="auto"`` applies Event-LAB's magnitude rule."""
    v = np.asarray(values)
    if np.issubdtype(v.dtype, np.datetime64):
        return v.astype("datetime64[ns]").astype(np.int64).astype(np.float64) * 1e-9
    v = v.astype(np.float64)
    if unit == "auto":
        med = float(np.nanmedian(v)) if v.size else 0.0
        unit = "ns" if med > 1e14 else "us" if med > 1e11 else "ms" if med > 1e10 else "s"
    if unit not in _UNIT_SCALE:
        raise EventGemError(f"time unit must be one of auto, ns, us, ms, s; got {unit!r}")
    return v * _UNIT_SCALE[unit]


def pose_from_columns(columns: dict, *, source: str, time_unit: str = "auto") -> Pose:
    """A Pose from named columns (time + lat/lon or x/y), Event-LAB's column aliases."""
    names = list(columns)
    tcol = _pick_col(names, _TIME_COLS)
    if tcol is None:
        raise EventGemError(f"{source}: no time column (looked for {', '.join(_TIME_COLS)}; found {', '.join(names)})")
    lat, lon = _pick_col(names, _LAT_COLS), _pick_col(names, _LON_COLS)
    if lat and lon:
        kind, pos = "geo", np.column_stack([np.asarray(columns[lat], float), np.asarray(columns[lon], float)])
    else:
        x, y = _pick_col(names, _X_COLS), _pick_col(names, _Y_COLS)
        if not (x and y):
            raise EventGemError(f"{source}: no lat/lon or x/y columns (found {', '.join(names)})")
        kind, pos = "xy", np.column_stack([np.asarray(columns[x], float), np.asarray(columns[y], float)])
    t = seconds_from(columns[tcol], time_unit)
    ok = np.isfinite(t) & np.isfinite(pos).all(axis=1)
    absolute = bool(t.size and np.nanmedian(t) > 1e8)  # epoch-like seconds
    return Pose(t=t[ok], pos=pos[ok], kind=kind, absolute=absolute, source=source)


def read_pose_csv(path, *, time_unit: str = "auto") -> Pose:
    """Pose CSV with a header row: time + (lat, lon) or (x, y) columns, comma separated."""
    path = pathlib.Path(path)
    try:
        with open(path, encoding="utf-8") as f:
            header = [h.strip() for h in f.readline().strip().split(",")]
        data = np.loadtxt(path, delimiter=",", skiprows=1, ndmin=2)
    except (OSError, ValueError) as exc:
        raise EventGemError(f"{path}: cannot read pose CSV ({exc})") from None
    if data.shape[1] != len(header):
        raise EventGemError(f"{path}: header has {len(header)} columns but rows have {data.shape[1]}")
    return pose_from_columns({h: data[:, i] for i, h in enumerate(header)}, source=str(path), time_unit=time_unit)


def read_pose_parquet(path, *, time_unit: str = "auto") -> Pose:
    """Odometry from a parquet file or a folder of them (concatenated in name order)."""
    try:
        import pyarrow.parquet as pq
    except ImportError:
        raise EventGemError("reading parquet odometry needs pyarrow: pip install pyarrow") from None
    path = pathlib.Path(path)
    files = sorted(path.glob("*.parquet")) if path.is_dir() else [path]
    if not files or not files[0].exists():
        raise EventGemError(f"{path}: no parquet odometry found")
    cols: dict[str, list] = {}
    try:
        for f in files:
            table = pq.read_table(f)
            for n in table.column_names:
                cols.setdefault(n, []).append(table.column(n).to_numpy())
    except Exception as exc:  # pyarrow raises several types for corrupt files
        raise EventGemError(f"{path}: cannot read parquet ({exc})") from None
    return pose_from_columns({k: np.concatenate(v) for k, v in cols.items()}, source=str(path), time_unit=time_unit)


NSAVP_DISTANCES = ("event-lab", "ecef")


def read_nsavp_pose(path, *, distance: str = "event-lab") -> Pose:
    """NSAVP ``*_applanix.h5``: ``pose_base_link/positions`` (N, 3) ECEF m, ``timestamps`` ns.

    ``distance="event-lab"``: the route is measured as Event-LAB measures it, on ECEF x and y
    alone (kind ``"xy"``, planar ``hypot``). Its ``datasets/groundtruths.py::_load_hdf5_pose``
    visits the file's datasets (h5py's name order: ``positions``, ``quaternions``,
    ``timestamps``), names the three columns of the first N x 2 / N x 3 one (``positions``)
    ``x``, ``y``, ``z`` (``quaternions`` is N x 4 and skipped), finds no lat/lon column, and
    takes the first matches of its x and y patterns, ``x`` and ``y``; time: ``timestamps`` in ns
    (its magnitude rule), from the first sample. ``"ecef"``: all three axes (kind ``"xyz"``), the
    distance the vehicle travelled.
    """
    if distance not in NSAVP_DISTANCES:
        raise EventGemError(f"NSAVP route distance must be one of {', '.join(NSAVP_DISTANCES)}, got {distance!r}")

    try:
        with h5py.File(path, "r") as h5:
            g = h5["pose_base_link"]
            pos = np.asarray(g["positions"][...], np.float64)
            t = np.asarray(g["timestamps"][...]).astype(np.float64) / 1e9  # ns, as Event-LAB's _to_seconds
    except (OSError, KeyError) as exc:
        raise EventGemError(f"{path}: not an NSAVP applanix pose file (need pose_base_link/positions and "
                            f"timestamps; {exc})") from None
    if pos.ndim != 2 or pos.shape[1] != 3:
        raise EventGemError(f"{path}: pose_base_link/positions must be (N, 3), got {pos.shape}")
    if distance == "event-lab":
        return Pose(t=t, pos=pos[:, :2], kind="xy", absolute=True, source=str(path))
    return Pose(t=t, pos=pos, kind="xyz", absolute=True, source=str(path))


# --------------------------------------------------------------------------- adapters


def brisbane_traverse(root, name: str) -> Traverse:
    root = _root(root)
    stem = BRISBANE_STEMS.get(name, name)
    events = _first([root / name / f"{name}.hdf5", root / name / f"{name}.h5", root / f"{stem}.hdf5",
                     root / f"{stem}.h5", root / f"{name}.hdf5",
                     # the release as published: ROS 1 bags, dvs_msgs/EventArray on /dvs/events
                     root / f"{stem}.bag", root / name / f"{stem}.bag", root / name / f"{name}.bag"],
                    "HDF5 events or release bag", name, root)
    nmea = _first([root / name / f"{name}_ground_truth.nmea", root / f"{stem}.nmea",
                   root / f"*-{name}_concat.nmea", root / f"{name}.nmea", root / name / "*.nmea"],
                  "NMEA GPS track", name, root)
    hot = _first([root / name / f"{name}_hot_pixels.txt", root / f"{stem}_hot_pixels.txt",
                  root / f"{name}_hot_pixels.txt"], "hot-pixel list", name, root, required=False)
    unit = "us" if events.suffix == ".bag" else "ns"  # a bag's events carry (sec, nsec): read in us
    return Traverse(dataset="brisbane", name=name, events_path=events, time_unit=unit, sensor_hw=(260, 346),
                    offset_s=BRISBANE_OFFSETS_S.get(name), hot_pixels_path=hot, pose=read_nmea(nmea),
                    environment="outdoor")


def nsavp_traverse(root, name: str, *, camera: str = "left", distance: str = "event-lab") -> Traverse:
    root = _root(root)
    if camera not in ("left", "right"):
        raise EventGemError(f"NSAVP camera must be left or right, got {camera!r}")
    events = _first([root / name / f"{name}_dvxplorer_{camera}.h5", root / f"{name}_dvxplorer_{camera}.h5",
                     root / name / f"{name}.hdf5"], "DVXplorer events", name, root)
    pose = _first([root / name / f"{name}_applanix.h5", root / f"{name}_applanix.h5",
                   root / name / f"{name}_ground_truth.hdf5"], "applanix pose", name, root)
    return Traverse(dataset="nsavp", name=name, events_path=events, time_unit="ns", sensor_hw=(480, 640),
                    pose=read_nsavp_pose(pose, distance=distance), environment="outdoor")


def fast_slow_traverse(root, name: str) -> Traverse:
    root = _root(root)
    events = _first([root / name / f"{name}.hdf5", root / name / f"{name}.h5", root / f"{name}.hdf5"],
                    "HDF5 events", name, root)
    odom = _first([root / name / f"{name}_ground_truth.parquet", root / name / f"{name}.parquet",
                   root / f"{name}.parquet"], "parquet odometry", name, root)
    return Traverse(dataset="fast-slow", name=name, events_path=events, time_unit="us", sensor_hw=(260, 346),
                    pose=read_pose_parquet(odom), environment="indoor")


def generic_traverse(events, pose_csv, *, name: str | None = None, time_unit: str = "auto",
                     pose_time_unit: str = "auto", sensor_hw=None, offset_s: float | None = None,
                     environment: str = "outdoor") -> Traverse:
    events = pathlib.Path(events)
    if not events.exists():
        raise EventGemError(f"event file {events} not found")
    if environment not in TOLERANCE_M:
        raise EventGemError(f"environment must be outdoor or indoor, got {environment!r}")
    return Traverse(dataset="generic", name=name or events.stem, events_path=events, time_unit=time_unit,
                    sensor_hw=sensor_hw, offset_s=offset_s,
                    pose=read_pose_csv(pose_csv, time_unit=pose_time_unit), environment=environment)


def _read_image(path: pathlib.Path) -> tuple[np.ndarray, np.ndarray]:
    """(the image as an image method sees it, its count frame) of one PNG."""
    im = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if im is None:
        raise EventGemError(f"{path}: not a readable image")
    counts = (im.sum(axis=-1) if im.ndim == 3 else im).astype(np.float32)
    if im.ndim == 3:
        # OpenCV reads B, G, R(, A); gray + alpha comes back as BGR(A) too. Alpha is dropped.
        im = np.ascontiguousarray(im[..., 2::-1]) if im.shape[-1] >= 3 else im[..., 0]
    return im, counts


def frames_traverse(root, name: str) -> Traverse:
    root = _root(root)
    folder = root / name
    if not folder.is_dir():
        have = sorted(p.name for p in root.iterdir() if p.is_dir())
        raise EventGemError(f"traverse folder {folder} not found (folders here: {', '.join(have) or 'none'})")
    files = tuple(sorted(folder.glob("*.png")))
    if not files:
        raise EventGemError(f"{folder} has no .png frames: the traverse is empty")
    read = [_read_image(f) for f in files]
    counts = [c for _, c in read]
    frames = np.stack(counts) if len({c.shape for c in counts}) == 1 else None
    return Traverse(dataset="frames", name=name, frames=frames, frame_files=files,
                    images=tuple(im for im, _ in read), environment="indoor")


def load_frames_traverse_pair(root, *, reference: str, query: str, gt=None) -> FramesPair:
    """Two frame folders and their ground truth (``ROOT/GT.npy`` unless ``gt`` names a file).
    Frame sizes are checked by the methods that need them to agree
    (:func:`check_count_frames`), not here: the image methods take any sizes."""
    root = _root(root)
    ref = frames_traverse(root, reference)
    qry = frames_traverse(root, query)
    gt_path = pathlib.Path(gt) if gt is not None else root / "GT.npy"
    if not gt_path.exists():
        raise EventGemError(f"ground truth {gt_path} not found (pass --gt FILE)")
    try:
        g = np.load(gt_path, allow_pickle=False)
    except (OSError, ValueError) as exc:
        raise EventGemError(f"{gt_path}: not a readable .npy array ({exc})") from None
    want = (len(ref.frame_files), len(qry.frame_files))
    if g.shape != want:
        raise EventGemError(f"{gt_path}: ground truth is {g.shape} but the traverses have {want[0]} reference x "
                            f"{want[1]} query frames (refs x queries expected)")
    return FramesPair(reference=ref, query=qry, gt=g.astype(bool), gt_path=gt_path)


def check_count_frames(reference: Traverse, query: Traverse) -> None:
    """Refuses frames traverses whose count frames the count-frame methods cannot compare:
    frames of several sizes in one folder, or of different sizes in the two."""
    if reference.events_path is None and query.events_path is None:
        a, b = reference.count_frames(), query.count_frames()
        if a.shape[1:] != b.shape[1:]:
            raise EventGemError(f"reference frames are {a.shape[1:]} but query frames {b.shape[1:]}; the count-frame "
                                f"methods (sad, sparse-event-vpr) need one size (apgem takes any)")


DATASETS = {
    "brisbane": brisbane_traverse,
    "nsavp": nsavp_traverse,
    "fast-slow": fast_slow_traverse,
    "frames": frames_traverse,
}


def open_traverse(dataset: str, root, name: str, **kw) -> Traverse:
    """The traverse ``name`` of ``dataset`` under ``root`` (``generic``: use :func:`generic_traverse`)."""
    if dataset == "generic":
        raise EventGemError("the generic dataset takes an event file and a pose CSV: use generic_traverse()")
    if dataset not in DATASETS:
        raise EventGemError(f"unknown dataset {dataset!r} (choose from {', '.join([*DATASETS, 'generic'])})")
    return DATASETS[dataset](root, name, **kw)


def ground_truth(ref: Traverse, qry: Traverse, *, n_ref: int, n_qry: int, window_s: float,
                 rule: str = "eventgem-0.1.0", tol_m: float | None = None, radius_m: float | None = None,
                 align: str = "pose-start", ref_origin_s: float | None = None,
                 qry_origin_s: float | None = None) -> tuple[np.ndarray, dict]:
    """Ground truth (refs x queries) for two event traverses from their pose tracks.

    Args:
      rule: ``"eventgem-0.1.0"`` (Event-LAB's virtual frames resized nearest-neighbour to the
        windows, the paper's rule; default), ``"per-window"`` (alias ``"eventlab"``: route
        percentage at each window + +-tol along the reference route) or ``"radius"``.
      tol_m / radius_m: default the traverse's environment tolerance (70 m outdoor, 3 m indoor).
      align: per-window / radius: ``"pose-start"`` (Event-LAB: from the track's time origin, the
        first NMEA sentence) or ``"absolute"``: windows on the pose clock from ``*_origin_s``
        (default: the traverse's dataset offset). The eventgem-0.1.0 rule places no window in time.
    """
    if ref.pose is None or qry.pose is None:
        raise EventGemError("both traverses need a pose track to build the ground truth")
    rule = canonical_rule(rule)
    tol = ref.default_tolerance_m
    if rule == "eventgem-0.1.0":
        if align != "pose-start":
            raise EventGemError("--align applies to the per-window and radius rules; the eventgem-0.1.0 rule "
                                "places virtual frames from each track's first NMEA sentence (pass --gt-rule "
                                "per-window to align windows on the absolute clock)")
        return eventgem_ground_truth(ref.pose, qry.pose, n_ref=n_ref, n_qry=n_qry, window_s=window_s,
                                     tol_m=tol if tol_m is None else tol_m)
    if align == "absolute":
        ref_origin_s = ref.offset_s if ref_origin_s is None else ref_origin_s
        qry_origin_s = qry.offset_s if qry_origin_s is None else qry_origin_s
    kw = dict(n_ref=n_ref, n_qry=n_qry, window_s=window_s, align=align, ref_origin_s=ref_origin_s,
              qry_origin_s=qry_origin_s)
    if rule == "per-window":
        return eventlab_ground_truth(ref.pose, qry.pose, tol_m=tol if tol_m is None else tol_m, **kw)
    return radius_ground_truth(ref.pose, qry.pose, radius_m=tol if radius_m is None else radius_m, **kw)
