"""The methods of ``eventgem evaluate``, one module each, found and registered on import.

Every module of this package that defines ``METHOD`` (a
:class:`~eventgem_jax.evaluation.methods.registry.Method`) is imported and registered, in
alphabetical order of the module names; the others are what several methods share
(:mod:`~eventgem_jax.evaluation.methods.network`: the EventGeM networks' per-traverse features
and chains; :mod:`~eventgem_jax.evaluation.methods.counts`: the count-frame baselines;
:mod:`~eventgem_jax.evaluation.methods.rerank_rows`: the derived ``NAME+rerank`` rows;
:mod:`~eventgem_jax.evaluation.methods.options`: option groups). Adding a method is adding one
module here (README, "Adding a method").

The registry (:mod:`~eventgem_jax.evaluation.methods.registry`) derives from the declarations
the ``--method`` choices and ``eventgem evaluate --help``, each option group's flags and
defaults, the ``+rerank`` rows, the latency paths and the demo's default methods.
"""

from __future__ import annotations

import importlib
import pkgutil

from eventgem_jax.evaluation.context import EvalConfig
from eventgem_jax.evaluation.methods.registry import (
    METHODS,
    Method,
    add_option_arguments,
    get,
    method_models,
    option_groups,
    options_from_flat,
    options_from_namespace,
    register,
    unregister,
)
from eventgem_jax.evaluation.methods.rerank_rows import RERANK_SUFFIX

__all__ = ["METHODS", "Method", "RERANK_SUFFIX", "add_option_arguments", "config_from_namespace", "demo_methods",
           "get", "make_config", "method_models", "option_groups", "register", "unregister"]


def _register_package() -> None:
    for info in sorted(pkgutil.iter_modules(__path__), key=lambda i: i.name):
        module = importlib.import_module(f"{__name__}.{info.name}")
        if isinstance(getattr(module, "METHOD", None), Method):
            register(module.METHOD)


def make_config(**kw) -> EvalConfig:
    """An :class:`~eventgem_jax.evaluation.context.EvalConfig` from flat keywords: the fields of
    EvalConfig, and any option by its flag's name (``top_k=10``, ``lens_epochs=4``,
    ``sparse_pixels=80``), gathered into their groups."""
    groups, rest = options_from_flat(kw)
    unknown = set(rest) - set(EvalConfig.general_fields(rest))
    if unknown:
        raise TypeError(f"make_config: unknown settings {sorted(unknown)}")
    given = rest.pop("options", {})
    return EvalConfig(**rest, options={**given, **groups})


def config_from_namespace(ns) -> EvalConfig:
    """The config of an ``eventgem evaluate`` argparse namespace."""
    return EvalConfig(**EvalConfig.general_fields(vars(ns)), options=options_from_namespace(ns))


def demo_methods() -> tuple[str, ...]:
    """The methods ``eventgem demo`` runs by default (declared with ``demo=True``)."""
    return tuple(m.name for m in METHODS.values() if m.demo)


_register_package()
