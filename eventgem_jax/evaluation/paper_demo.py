"""Generated versions of the paper's three datasets, in their real layouts, for ``eventgem demo
--paper`` and the end-to-end test of ``eventgem paper``.

:func:`generate_paper_datasets` writes ``ROOT/{brisbane,nsavp,fast-slow}/NAME/`` in the layouts
:mod:`eventgem_jax.evaluation.datasets` reads, under the traverse names the protocol gives
(the paper's: Brisbane sunset2 / sunset1 / morning / daytime, NSAVP R0_FA0 / R0_FS0 / R0_FN0,
Fast-and-Slow R-med1 / Q-low1 / Q-med1 / Q-high1), with the events simulated by
:mod:`eventgem_jax.events.synthetic`:

``brisbane``
    the demo's street route seen by a DAVIS346 (346x260) at 14 m/s (Event-LAB's NMEA reader keeps
    a fix only 1e-4 deg from the last kept one: about 11 m, so a 1 Hz track needs that speed), each traverse written by
    :func:`eventgem_jax.events.synthetic.write_traverse` (``NAME.hdf5``, epoch ns; NMEA at 1 Hz;
    hot-pixel list). A traverse named in :data:`~eventgem_jax.evaluation.datasets.BRISBANE_OFFSETS_S`
    starts at that offset, so the windows start where the real dataset's do.
``nsavp``
    the same kind of street (its own seed) seen by a DVXplorer (640x480):
    ``NAME_dvxplorer_left.h5`` (``events/{x,y}_coordinates``, ``timestamps`` ns, ``polarities``)
    and ``NAME_applanix.h5`` (``pose_base_link/positions`` ECEF m on a sphere of
    :data:`~eventgem_jax.geodesy.EARTH_RADIUS_M`, ``timestamps`` ns, 20 Hz, no noise).
``fast-slow``
    an indoor route: the street generator's textures at room depths (a 12 m back wall, 4 m
    shelves, 1.8 m near objects), walked at 1 m/s by the reference and at the queries' own
    speeds (``Q-low`` 0.7x, ``Q-med`` 1x, ``Q-high`` 1.4x), a DAVIS346: ``NAME.hdf5`` (epoch us)
    and ``NAME_ground_truth.parquet`` odometry (``t`` s, ``x`` east, ``y`` north, m; 20 Hz).

Queries differ from their reference in speed profile, lighting (gain, contrast), noise and a small
lateral offset. :data:`SIZES` gives the route length per size: ``tiny`` (the test's, about 20
windows of 50 ms per traverse; ``demo --paper``'s default, the one measured) and ``small``
(about 50, not timed).
"""

from __future__ import annotations

import dataclasses
import datetime as _dt
import json
import pathlib
import sys
import time

import h5py
import numpy as np

from eventgem_jax.errors import EventGemError
from eventgem_jax.evaluation.datasets import BRISBANE_OFFSETS_S
from eventgem_jax.evaluation.methods import method_models
from eventgem_jax.evaluation.paper import PROTOCOL, TABLES, check_inputs, load_protocol, plan, run_paper
from eventgem_jax.events import synthetic as S
from eventgem_jax.events.scene import SceneConfig, build_scene
from eventgem_jax.fsutil import atomic_dir
from eventgem_jax.geodesy import EARTH_RADIUS_M
from eventgem_jax.models.registry import write_random_weights

GENERATOR_VERSION = 1  # bump when the output for a given seed and size changes
SENSORS = {"brisbane": (260, 346), "nsavp": (480, 640), "fast-slow": (260, 346)}
POSE_HZ = 20.0


@dataclasses.dataclass(frozen=True, kw_only=True)
class DemoSize:
    """How much is generated: the reference's drive in seconds per dataset (the route is that
    long at the reference's speed), the rendering rate, and the ground-truth tolerances the demo
    protocol uses instead of the paper's 70 m / 3 m (which would cover the whole of such short
    routes, every recall then 1)."""

    outdoor_s: float
    indoor_s: float
    fps: float = 120.0
    outdoor_tolerance_m: float = 5.0
    indoor_tolerance_m: float = 0.5


# tiny: the shortest that gives Event-LAB's NMEA reader two fixes (1 s apart, > 11 m) and LENS's
# and Sparse-Event-VPR's 10-window sequences room (about 20 windows of 50 ms per traverse).
SIZES = {"tiny": DemoSize(outdoor_s=1.2, indoor_s=1.0, fps=60.0),
         "small": DemoSize(outdoor_s=2.5, indoor_s=2.0, fps=90.0)}

# Per query position (0 = the reference): speed, gain, contrast, noise scale, lateral offset (m).
_OUTDOOR_LOOKS = ((1.0, 1.0, 1.0, 1.0, 0.0), (1.15, 0.6, 0.85, 2.0, 0.4), (1.05, 1.3, 1.05, 1.0, 0.3),
                  (1.1, 1.6, 1.1, 1.5, 0.5))
_INDOOR_SPEEDS = {"low": 0.7, "med": 1.0, "high": 1.4}


def _iso(epoch_s: float) -> str:
    return _dt.datetime.fromtimestamp(epoch_s, _dt.timezone.utc).replace(tzinfo=None).isoformat()


def _traverses(dataset: str, names, seed: int) -> list[S.TraverseConfig]:
    """The traverse configs of one dataset, the reference first."""
    out = []
    for i, name in enumerate(names):
        if dataset == "fast-slow":
            kind = next((k for k in _INDOOR_SPEEDS if f"-{k}" in name), "med")
            speed, gain, contrast, noise, lateral = _INDOOR_SPEEDS[kind], 1.0 - 0.1 * (i % 3), 1.0, 1.0 + 0.5 * i, 0.1
            base, v0 = 1_700_000_000.0, 1.0
        else:
            speed, gain, contrast, noise, lateral = _OUTDOOR_LOOKS[i % len(_OUTDOOR_LOOKS)]
            base, v0 = (1_600_000_000.0 if dataset == "nsavp" else 1_590_000_000.0), 14.0
        start = BRISBANE_OFFSETS_S.get(name) if dataset == "brisbane" else None
        start = base + 86_400.0 * i if start is None else start
        out.append(S.TraverseConfig(name=name, start_utc=_iso(start), speed_mps=v0 * speed, gain=gain,
                                    contrast=contrast, noise_scale=noise, lateral_m=lateral * (i > 0),
                                    bump_px=1.5 if dataset != "fast-slow" else 0.8,
                                    seed=seed * 100 + 10 * list(SENSORS).index(dataset) + i + 1))
    return out


def _scene(dataset: str, size: DemoSize, seed: int, ref: S.TraverseConfig) -> SceneConfig:
    h, w = SENSORS[dataset]
    focal = 250.0 * w / 346
    if dataset == "fast-slow":
        return SceneConfig(route_m=size.indoor_s * ref.speed_mps, focal_px=focal, depth_m=(12.0, 4.0, 1.8),
                           turn_deg=60.0, fps=size.fps, seed=seed * 10 + 3)
    return SceneConfig(route_m=size.outdoor_s * ref.speed_mps, focal_px=focal, fps=size.fps,
                       seed=seed * 10 + (1 if dataset == "brisbane" else 2))


def _pose_times(drive: S.Drive) -> np.ndarray:
    return np.arange(0.0, drive.t[-1] + 1e-9, 1.0 / POSE_HZ)


def _write_other(root: pathlib.Path, dataset: str, scene, traverse: S.TraverseConfig,
                 camera: S.CameraConfig, progress: bool) -> dict:
    """An NSAVP or Fast-and-Slow traverse (their event and pose files)."""
    try:  # optional, as for reading the odometry (datasets.read_pose_parquet)
        import pyarrow as pa
        import pyarrow.parquet as pq
    except ImportError:
        raise EventGemError("writing Fast-and-Slow's parquet odometry needs pyarrow: pip install pyarrow") from None
    name, cfg = traverse.name, scene.config
    drive = S.plan_drive(cfg, traverse)
    t_us, x, y, p, hot = S.simulate_events(scene, drive, traverse, camera, progress=progress)
    t0_s = S.start_epoch_s(traverse.start_utc)
    t0_us = round(t0_s * 1e6)
    tp = _pose_times(drive)
    s_pose, lat_pose = np.interp(tp, drive.t, drive.s), np.interp(tp, drive.t, drive.lateral)
    with atomic_dir(root / name) as staging:
        tmp = pathlib.Path(staging)
        if dataset == "nsavp":
            ll = np.radians(S.route_latlon(cfg, s_pose, lat_pose))
            ecef = EARTH_RADIUS_M * np.column_stack([np.cos(ll[:, 0]) * np.cos(ll[:, 1]),
                                                     np.cos(ll[:, 0]) * np.sin(ll[:, 1]), np.sin(ll[:, 0])])
            with h5py.File(tmp / f"{name}_dvxplorer_left.h5", "w") as h5:
                g = h5.create_group("events")
                g.create_dataset("x_coordinates", data=x, chunks=True)
                g.create_dataset("y_coordinates", data=y, chunks=True)
                g.create_dataset("timestamps", data=((t_us + t0_us) * 1000).astype(np.int64), chunks=True)
                g.create_dataset("polarities", data=p, chunks=True)
            with h5py.File(tmp / f"{name}_applanix.h5", "w") as h5:
                h5["pose_base_link/positions"] = ecef
                h5["pose_base_link/timestamps"] = np.round((t0_s + tp) * 1e9).astype(np.int64)
        else:
            ne = S.route_xy(cfg, s_pose, lat_pose)
            with h5py.File(tmp / f"{name}.hdf5", "w") as h5:
                g = h5.create_group("events")
                g.attrs["height"], g.attrs["width"] = camera.sensor_hw
                for k, v in dict(x=x, y=y, t=(t_us + t0_us).astype(np.int64), p=p).items():
                    g.create_dataset(k, data=v, chunks=True)
            pq.write_table(pa.table({"t": t0_s + tp, "x": ne[:, 1], "y": ne[:, 0]}),
                           tmp / f"{name}_ground_truth.parquet")
    out = S.summary(traverse, camera, cfg, drive, t_us, p, hot, t0_s, len(tp))
    out["folder"] = str(root / name)
    return out


def generate_paper_datasets(root, traverses: dict, *, size: str | DemoSize = "tiny", seed: int = 0,
                            progress: bool = False, log=None) -> list[dict]:
    """Generates each dataset's traverses under ``ROOT/DATASET/NAME/`` (see the module docstring).

    Args:
      traverses: ``{dataset: [reference, query, ...]}``, datasets among :data:`SENSORS`.
      size: a :data:`SIZES` name or a :class:`DemoSize`.
      seed: seeds every scene, drive and noise (same seed, same bytes).
      progress: a progress bar per traverse.
      log: called with a line per traverse written (e.g. ``print``).

    Returns:
      the traverse summaries (:func:`eventgem_jax.events.synthetic.summary`, plus ``dataset``).
    """
    size = _size(size)
    root = pathlib.Path(root)
    out = []
    for dataset, names in traverses.items():
        if dataset not in SENSORS:
            raise EventGemError(f"no generator for dataset {dataset!r} (one of {', '.join(SENSORS)})")
        names = list(dict.fromkeys(names))
        configs = _traverses(dataset, names, seed)
        # the DVXplorer's 640x480 at the DAVIS's threshold would give 4x the events: a higher one
        camera = S.CameraConfig(sensor_hw=SENSORS[dataset], threshold=0.6 if dataset == "nsavp" else 0.35)
        scene = build_scene(_scene(dataset, size, seed, configs[0]), sensor_hw=camera.sensor_hw)
        for t in configs:
            if dataset == "brisbane":
                s = S.write_traverse(root / dataset, scene, t, camera, progress=progress)
            else:
                s = _write_other(root / dataset, dataset, scene, t, camera, progress)
            s["dataset"] = dataset
            if log is not None:
                log(f"  {dataset}/{t.name}: {s['duration_s']:.1f} s, {s['events']:,} events, "
                    f"route {s['route_m']:.0f} m")
            out.append(s)
    return out


def _size(size) -> DemoSize:
    if isinstance(size, DemoSize):
        return size
    if size not in SIZES:
        raise EventGemError(f"size must be one of {', '.join(SIZES)}, got {size!r}")
    return SIZES[size]


def protocol_traverses(proto: dict, tables=TABLES) -> dict:
    """``{dataset: [reference, query, ...]}`` of the protocol's ``tables``, in their order."""
    out: dict[str, list[str]] = {}
    for name in tables:
        t = proto["tables"][name]
        out.setdefault(t["dataset"], [])
        out[t["dataset"]] += [n for n in [t["reference"], *t["queries"]] if n not in out[t["dataset"]]]
    return out


def demo_protocol(size, path) -> pathlib.Path:
    """The packaged protocol with the tables' tolerances replaced by ``size``'s (outdoor 70 m and
    indoor 3 m lines), written to ``path``; every other setting is the paper's."""
    size = _size(size)
    text = PROTOCOL.read_text()
    text = text.replace("tolerance_m = 70.0", f"tolerance_m = {size.outdoor_tolerance_m!r}")
    text = text.replace("tolerance_m = 3.0", f"tolerance_m = {size.indoor_tolerance_m!r}")
    head = (f"# eventgem demo --paper: the packaged protocol ({PROTOCOL.name}) with the ground-truth tolerances\n"
            f"# scaled to the generated routes (outdoor {size.outdoor_tolerance_m} m, indoor "
            f"{size.indoor_tolerance_m} m); every other setting is the paper's.\n")
    path = pathlib.Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(head + text)
    proto = load_protocol(path)
    for name in TABLES:
        want = size.indoor_tolerance_m if proto["tables"][name]["dataset"] == "fast-slow" else size.outdoor_tolerance_m
        if proto["tables"][name].get("tolerance_m") != want:
            raise EventGemError(f"{PROTOCOL}: table {name}'s tolerance line is not the expected one; demo_protocol "
                                f"needs updating")
    return path


@dataclasses.dataclass(frozen=True, kw_only=True)
class DemoPaper:
    """Where ``eventgem demo --paper`` writes, and how: ``OUT/data`` (the generated datasets),
    ``OUT/weights`` (random init unless ``weights``), ``OUT/protocol.toml``, ``OUT/cache`` (the
    feature cache) and ``OUT/paper`` (``eventgem paper``'s output)."""

    out: pathlib.Path
    size: str = "tiny"
    seed: int = 0
    weights: str | None = None
    small_weights: bool = False
    quiet: bool = False

    def log(self, msg: str) -> None:
        if not self.quiet:
            print(msg, file=sys.stderr, flush=True)

    def data(self, traverses: dict) -> pathlib.Path:
        """Generates the datasets (or reuses them when the settings are unchanged)."""
        data = self.out / "data"
        stamp = data / "settings.json"
        settings = {"size": dataclasses.asdict(_size(self.size)), "seed": self.seed, "traverses": traverses,
                    "generator": S.GENERATOR_VERSION, "paper_demo": GENERATOR_VERSION}
        if stamp.is_file() and json.loads(stamp.read_text()) == settings:
            self.log(f"reusing the generated datasets in {data}")
            return data
        if stamp.exists():
            stamp.unlink()
        t0 = time.perf_counter()
        self.log(f"generating the three datasets ({self.size}) in {data}...")
        generate_paper_datasets(data, traverses, size=self.size, seed=self.seed, progress=not self.quiet,
                                log=self.log)
        stamp.write_text(json.dumps(settings))
        self.log(f"  done in {time.perf_counter() - t0:.0f} s")
        return data

    def weights_dir(self, methods) -> tuple[str | None, bool]:
        """(the weights folder, whether it is random init), writing the random weights missing."""
        if self.weights is not None:
            return self.weights, False
        root = self.out / ("weights-small" if self.small_weights else "weights")
        needed = list(dict.fromkeys(m for name in methods for m in method_models(name)))
        missing = [m for m in needed if not (root / m).is_dir()]
        if missing:
            t0 = time.perf_counter()
            self.log(f"writing random-init weights ({', '.join(missing)}) to {root}...")
            write_random_weights(root, seed=0, models=missing, small=self.small_weights, overwrite=True)
            self.log(f"  done in {time.perf_counter() - t0:.0f} s")
        return str(root), True

    def run(self) -> dict:
        """Generates the data and the weights, then runs ``eventgem paper`` over Tables I-III,
        all the protocol's rows. Returns paper.json's document."""
        self.out.mkdir(parents=True, exist_ok=True)
        proto_path = demo_protocol(self.size, self.out / "protocol.toml")
        proto = load_protocol(proto_path)
        data = self.data(protocol_traverses(proto))
        weights, _ = self.weights_dir(list(proto["methods"]))
        runs = plan(proto)
        check_inputs(runs, data, weights)
        self.log(f"eventgem paper --data-root {data} --weights {weights} --protocol {proto_path} "
                 f"--out {self.out / 'paper'}: {len(runs)} runs")
        return run_paper(proto, runs, out=self.out / "paper", data_root=data, weights=weights,
                         cache=self.out / "cache", quiet=self.quiet)
