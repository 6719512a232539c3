"""The method registry of ``eventgem evaluate``: each method is one :class:`Method`, declared once
in its own module of this package, and everything else is derived from the declarations.

A :class:`Method` states its name and the paper's label, its option groups (:class:`Options`
dataclasses: the CLI flags, their defaults and the settings recorded in results.json all come
from the dataclass fields), the converted models it needs, its compute (``EvalContext ->
MethodResult``), its batch-1 latency path (``(EvalContext, MethodResult) -> LatencyPath``),
whether it keeps something in the feature cache without a converted model, whether it reads
events or images, and whether its shortlist can be re-ranked. :func:`register` adds it to
:data:`METHODS` and, unless ``rerank=False``, the derived ``NAME+rerank`` row
(:mod:`eventgem_jax.evaluation.methods.rerank_rows`).

:func:`add_option_arguments` adds every registered method's option groups to a parser, and
:func:`options_from_namespace` reads them back; ``eventgem evaluate --help`` lists the methods
from :data:`METHODS`; the demo's default methods are those declared with ``demo=True``.
"""

from __future__ import annotations

import dataclasses
import typing
from typing import Callable

from eventgem_jax.errors import EventGemError
from eventgem_jax.evaluation.methods.options import Options
from eventgem_jax.evaluation.methods.rerank_rows import RERANK_SUFFIX, rerank_row


@dataclasses.dataclass(frozen=True, kw_only=True)
class Method:
    """One method of ``eventgem evaluate`` (module docstring).

    name: the ``--method`` name; label: the paper's row label (or this project's name for it).
    compute: ``EvalContext -> MethodResult``.
    models: the converted models it needs (folders under ``--weights``).
    options: the :class:`Options` groups it reads (``ctx.options(Group)``).
    latency: ``(EvalContext, MethodResult) -> LatencyPath``: its batch-1 path, or None.
    inputs: "events" (built from event traverses), "images" (a frames dataset's images) or "any".
    uses_cache: keeps something in the feature cache without a converted model (a trained LENS).
    rerank: derive ``NAME+rerank`` (needs event traverses and an (R, Q) similarity).
    demo: one of ``eventgem demo``'s default methods.
    base: for derived ``NAME+rerank`` rows, NAME.
    """

    name: str
    label: str
    help: str
    compute: Callable
    models: tuple[str, ...] = ()
    options: tuple[type, ...] = ()
    latency: Callable | None = None
    inputs: str = "events"
    uses_cache: bool = False
    rerank: bool = True
    demo: bool = False
    base: str | None = None

    def __post_init__(self):
        if self.inputs not in ("events", "images", "any"):
            raise EventGemError(f"method {self.name}: inputs must be events, images or any, got {self.inputs!r}")


METHODS: dict[str, Method] = {}


def register(method: Method) -> Method:
    """Adds (or replaces) ``method`` in :data:`METHODS`, with its derived ``NAME+rerank`` row
    unless ``method.rerank`` is False. Returns it."""
    if method.name.endswith(RERANK_SUFFIX):
        raise EventGemError(f"method names may not end in {RERANK_SUFFIX!r} (that row is derived by register)")
    method = dataclasses.replace(method, compute=_once_per_run(method.name, method.compute))
    METHODS[method.name] = method
    row = method.name + RERANK_SUFFIX
    METHODS.pop(row, None)
    if method.rerank:
        METHODS[row] = rerank_row(method)
    return method


def _traverse_key(t) -> tuple:
    return (t.dataset, t.name, None if t.events_path is None else str(t.events_path))


def _once_per_run(name: str, compute):
    """``compute`` run at most once per run and pair of traverses: its result (and the window
    counts it set) kept in ``RunContext.results``, so ``NAME`` and ``NAME+rerank`` share it."""

    def run(ctx):
        key = (name, *(_traverse_key(td.traverse) for td in (ctx.reference, ctx.query)))
        sides = (ctx.reference, ctx.query)
        if key not in ctx.run.results:
            res = compute(dataclasses.replace(ctx, method=name))
            ctx.run.results[key] = (res, tuple((td.n, td.t_start_us) for td in sides))
        res, counts = ctx.run.results[key]
        for td, (n, starts) in zip(sides, counts):
            td.n, td.t_start_us = n, starts
        return res

    return run


def unregister(name: str) -> None:
    """Removes a method and its +rerank row."""
    METHODS.pop(name, None)
    METHODS.pop(name + RERANK_SUFFIX, None)


def get(name: str) -> Method:
    if name not in METHODS:
        raise EventGemError(f"unknown method {name!r}; expected one of {', '.join(METHODS)}")
    return METHODS[name]


def method_models(name: str) -> tuple[str, ...]:
    """The converted models method ``name`` needs (the folders under ``--weights``)."""
    return get(name).models


def option_groups(names=None) -> list[type[Options]]:
    """The :class:`Options` classes of the methods ``names`` (default: all registered), each once,
    in registration order."""
    out = []
    for m in (METHODS.values() if names is None else (get(n) for n in names)):
        for cls in m.options:
            if cls not in out:
                out.append(cls)
    return out


def _argparse_type(cls, name: str):
    hint = typing.get_type_hints(cls)[name]
    args = [a for a in typing.get_args(hint) if a is not type(None)]
    return args[0] if args else hint


def add_option_arguments(parser) -> None:
    """Adds every registered method's option groups to ``parser`` (one argument group each)."""
    for cls in option_groups():
        group = parser.add_argument_group(cls.TITLE or cls.GROUP)
        for f in dataclasses.fields(cls):
            flag, dest = cls.flags()[f.name]
            m, typ = f.metadata, _argparse_type(cls, f.name)
            default_text = "" if f.default is None or typ is bool else f" (default {f.default})"
            if typ is bool:
                group.add_argument(flag, dest=dest, action="store_true", default=f.default, help=m["help"])
            else:
                group.add_argument(flag, dest=dest, type=typ, default=f.default, choices=m.get("choices"),
                                   metavar=m.get("metavar"), help=m["help"] + default_text)


def options_from_namespace(ns) -> dict:
    """``{group: Options}`` of every registered group, read from an argparse namespace (a group
    whose flags are absent keeps its defaults)."""
    out = {}
    for cls in option_groups():
        kw = {name: getattr(ns, dest) for name, (_, dest) in cls.flags().items() if hasattr(ns, dest)}
        out[cls.GROUP] = cls(**kw)
    return out


def options_from_flat(kw: dict) -> tuple[dict, dict]:
    """Splits ``{argparse dest: value}`` into (``{group: Options}`` for the dests that belong to a
    registered group, the rest)."""
    rest, groups = dict(kw), {}
    for cls in option_groups():
        mine = {name: rest.pop(dest) for name, (_, dest) in cls.flags().items() if dest in rest}
        if mine:
            groups[cls.GROUP] = cls(**mine)
    return groups, rest
