"""Method options: each group is one frozen dataclass of :func:`option` fields, from which the
CLI flags, their defaults, their checks and the settings recorded in results.json derive
(:func:`eventgem_jax.evaluation.methods.registry.add_option_arguments`)."""

from __future__ import annotations

import dataclasses
from typing import ClassVar

from eventgem_jax.errors import EventGemError


def option(default, help: str, *, choices: tuple | None = None, metavar: str | None = None,
           positive: bool = False, minimum: float | None = None, flag: str | None = None):
    """A field of an :class:`Options` dataclass: its default (written once), ``--help`` text and
    checks (``positive``: > 0; ``minimum``: >= it; ``choices``). ``flag``: the CLI flag when it
    is not ``--PREFIX-FIELD``."""
    return dataclasses.field(default=default, metadata={
        "help": help, "choices": choices, "metavar": metavar, "positive": positive, "minimum": minimum,
        "flag": flag})


@dataclasses.dataclass(frozen=True)
class Options:
    """A group of method options. Subclasses are frozen dataclasses of :func:`option` fields and
    set ``GROUP`` (the key in :attr:`EvalConfig.options` and the ``--help`` section) and
    ``PREFIX`` (the flags: ``--PREFIXFIELD-NAME``, e.g. ``lens-`` + ``frame_size`` ->
    ``--lens-frame-size``)."""

    GROUP: ClassVar[str] = ""
    PREFIX: ClassVar[str] = ""
    TITLE: ClassVar[str] = ""

    @classmethod
    def flags(cls) -> dict[str, tuple[str, str]]:
        """``{field: (flag, argparse dest)}``."""
        out = {}
        for f in dataclasses.fields(cls):
            flag = f.metadata.get("flag") or "--" + cls.PREFIX + f.name.replace("_", "-")
            out[f.name] = (flag, flag[2:].replace("-", "_"))
        return out

    def check(self) -> None:
        """One-line errors for values outside a field's declared range."""
        flags = self.flags()
        for f in dataclasses.fields(self):
            v, m = getattr(self, f.name), f.metadata
            if v is None:
                continue
            if m.get("choices") and v not in m["choices"]:
                raise EventGemError(f"{flags[f.name][0]} must be one of {', '.join(map(str, m['choices']))}, got {v!r}")
            if m.get("positive") and not v > 0:
                raise EventGemError(f"{flags[f.name][0]} must be positive, got {v}")
            if m.get("minimum") is not None and v < m["minimum"]:
                raise EventGemError(f"{flags[f.name][0]} must be >= {m['minimum']}, got {v}")

    def settings(self) -> dict:
        """The values as recorded in results.json."""
        return dataclasses.asdict(self)


@dataclasses.dataclass(frozen=True)
class HotPixelOptions(Options):
    """Whether an Event-LAB baseline's frames drop the dataset's hot pixels. Event-LAB v0.1.0
    passes the hot-pixel list into the wrong positional argument of its frame builder, so the
    paper's baseline frames likely keep them (unverified for dffdf71); EventGeM's histogram path
    removes them. E2VID differs: Event-LAB hands it the hot-pixel file, which it applies (the
    paper protocol's ``e2vid-apgem`` is ``remove``). ``--hot-pixels none`` (the run's) still turns
    them off for every method."""

    GROUP, PREFIX = "hot_pixels", "baseline-"
    TITLE = "hot pixels of the Event-LAB baselines (eventvlad, lens, sparse-event-vpr, e2vid-apgem)"

    hot_pixels: str = option("remove", "remove the dataset's hot pixels from these baselines' frames, or keep "
                                       "them as Event-LAB v0.1.0 does (the paper's protocol)",
                             choices=("remove", "keep"))
