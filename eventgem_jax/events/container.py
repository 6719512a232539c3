"""The host-side event container and its normalisation rules.

Every reader produces :class:`Events`: x, y as int32 pixel coordinates, t as int64
microseconds (whatever the source unit), p as uint8 with 0 = negative and 1 = positive,
plus the sensor size. It is plain numpy: events are streamed from disk in chunks and only
become JAX arrays as fixed-capacity padded windows (see :mod:`eventgem_jax.frames.windows`).
"""

from __future__ import annotations

import dataclasses

import numpy as np

from eventgem_jax.errors import EventGemError

TIME_UNITS = ("auto", "ns", "us", "ms", "s")
_PER_US = {"ns": 1e-3, "us": 1.0, "ms": 1e3, "s": 1e6}


@dataclasses.dataclass(frozen=True, eq=False)
class Events:
    """A time-ordered run of events from one sensor.

    Attributes:
      x, y: int32 pixel coordinates (column, row).
      t: int64 timestamps in microseconds.
      p: uint8 polarity, 0 = negative (OFF), 1 = positive (ON).
      height, width: the sensor size in pixels.
    """

    x: np.ndarray
    y: np.ndarray
    t: np.ndarray
    p: np.ndarray
    height: int
    width: int

    def __post_init__(self):
        n = len(self.t)
        for name in ("x", "y", "p"):
            if len(getattr(self, name)) != n:
                raise EventGemError(
                    f"event fields have different lengths: t has {n}, {name} has {len(getattr(self, name))}"
                )
        if self.height <= 0 or self.width <= 0:
            raise EventGemError(f"sensor size must be positive, got {self.height}x{self.width} (HxW)")

    def __len__(self) -> int:
        return len(self.t)

    def __getitem__(self, idx) -> "Events":
        return Events(self.x[idx], self.y[idx], self.t[idx], self.p[idx], self.height, self.width)

    @property
    def sensor_hw(self) -> tuple[int, int]:
        return (self.height, self.width)

    @classmethod
    def empty(cls, height: int, width: int) -> "Events":
        return cls(
            np.zeros(0, np.int32), np.zeros(0, np.int32), np.zeros(0, np.int64), np.zeros(0, np.uint8),
            height, width,
        )

    @classmethod
    def concatenate(cls, parts: "list[Events]", height: int, width: int) -> "Events":
        if not parts:
            return cls.empty(height, width)
        return cls(
            np.concatenate([e.x for e in parts]),
            np.concatenate([e.y for e in parts]),
            np.concatenate([e.t for e in parts]),
            np.concatenate([e.p for e in parts]),
            height,
            width,
        )


def detect_time_unit(t_sample: np.ndarray, default_int_unit: str) -> str:
    """Picks the unit of raw timestamps: float -> seconds; integers -> ``default_int_unit``,
    except that values beyond 1e17 can only be epoch nanoseconds (epoch us is ~1.6e15)."""
    if np.issubdtype(t_sample.dtype, np.floating):
        return "s"
    if t_sample.size and np.abs(t_sample.astype(np.float64)).max() > 1e17:
        return "ns"
    return default_int_unit


def to_microseconds(t: np.ndarray, unit: str) -> np.ndarray:
    """Converts raw timestamps to int64 microseconds (ns are floored, s/ms rounded to 1 us).

    NaN or infinite timestamps are rejected with a clear message.
    """
    if unit not in _PER_US:
        raise EventGemError(f"unknown time unit {unit!r}; expected one of {', '.join(TIME_UNITS[1:])}")
    if np.issubdtype(t.dtype, np.floating):
        if not np.all(np.isfinite(t)):
            bad = int(np.count_nonzero(~np.isfinite(t)))
            raise EventGemError(f"{bad} timestamp(s) are NaN or infinite")
        return np.round(t.astype(np.float64) * _PER_US[unit]).astype(np.int64)
    if not (np.issubdtype(t.dtype, np.integer) or t.dtype == np.bool_):
        raise EventGemError(f"timestamps must be numeric, got dtype {t.dtype}")
    t = t.astype(np.int64)
    if unit == "ns":
        return np.floor_divide(t, 1000)
    if unit == "us":
        return t
    return t * int(_PER_US[unit])


def normalise_polarity(p: np.ndarray) -> np.ndarray:
    """Maps bool, {0, 1} and {-1, +1} polarities to uint8 {0 = negative, 1 = positive}."""
    if p.dtype == np.bool_:
        return p.astype(np.uint8)
    if np.issubdtype(p.dtype, np.floating) and not np.all(np.isfinite(p)):
        raise EventGemError("polarity contains NaN or infinite values")
    return (p > 0).astype(np.uint8)


def make_events(x, y, t, p, *, height: int, width: int, time_unit: str) -> Events:
    """Builds :class:`Events` from raw field arrays in any supported dtype and time unit."""
    x = np.asarray(x)
    y = np.asarray(y)
    for name, a in (("x", x), ("y", y)):
        if not (np.issubdtype(a.dtype, np.integer) or np.issubdtype(a.dtype, np.floating)):
            raise EventGemError(f"field {name!r} must be numeric, got dtype {a.dtype}")
        if np.issubdtype(a.dtype, np.floating) and not np.all(np.isfinite(a)):
            raise EventGemError(f"field {name!r} contains NaN or infinite values")
    return Events(
        x=x.astype(np.int32),
        y=y.astype(np.int32),
        t=to_microseconds(np.asarray(t), time_unit),
        p=normalise_polarity(np.asarray(p)),
        height=int(height),
        width=int(width),
    )
