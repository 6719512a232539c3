"""Every network a weights folder can hold, by its model tag: each model module's
:class:`~eventgem_jax.checkpoint.ModelSpec`, and what is derived from the whole set (loading any
folder by its tag, random-init folders for demos and tests)."""

from __future__ import annotations

import dataclasses
import os

from eventgem_jax import precision
from eventgem_jax.checkpoint import ModelSpec, read_meta
from eventgem_jax.errors import EventGemError
from eventgem_jax.models import apgem, depthanyevent, e2vid, ecdpt, eventvlad, eventvlad_denoiser, lens, superevent

__all__ = ["SPECS", "load", "precision_record", "spec", "specs_by_tag", "write_random_weights"]


def specs_by_tag(specs) -> dict[str, ModelSpec]:
    """``{tag: spec}`` of ``specs``; refuses two specs with one tag (the second would silently
    replace the first, and its loader, config and precision policy with it)."""
    out: dict[str, ModelSpec] = {}
    for s in specs:
        if s.name in out:
            raise EventGemError(f"model {s.name!r}: declared twice ({out[s.name].label} and {s.label})")
        out[s.name] = s
    return out


SPECS: dict[str, ModelSpec] = specs_by_tag((
    ecdpt.SPEC, superevent.SPEC, depthanyevent.SPEC, e2vid.SPEC, apgem.SPEC, eventvlad_denoiser.SPEC,
    eventvlad.SPEC, lens.SPEC))


def precision_record(p: precision.Precision | None = None) -> dict:
    """What results, caches, banks and artefacts record of a compute precision (``p``, default
    the one in force): its name and the dtype of every network of :data:`SPECS` it casts."""
    return (p or precision.current()).record({name: s.bfloat16 for name, s in SPECS.items()})


def spec(model: str) -> ModelSpec:
    """The declaration of the model tagged ``model``."""
    if model not in SPECS:
        raise EventGemError(f"unknown model {model!r}; expected one of {sorted(SPECS)}")
    return SPECS[model]


def load(directory, model: str | None = None):
    """(model, meta) from any weights folder, by the tag it records; ``model``: the tag it must hold."""
    return spec(model if model is not None else read_meta(directory).get("model")).load(directory)


def write_random_weights(root, *, models, seed: int = 0, small: bool = False, configs=None,
                         overwrite: bool = False) -> dict[str, str]:
    """Random-init weight folders ``ROOT/<model>`` in the converted format (for demos and tests
    only: they carry no knowledge of places). Returns ``{model: dir}``.

    Args:
      models: the model tags to write (any of :data:`SPECS`).
      small: each model's small test config (:attr:`ModelSpec.small`) instead of its default.
      configs: ``{model: config}``, or ``{model: {field: value}}`` overriding fields of the
        default (or small) config, e.g. ``{"depthanyevent": {"recurrent": True}}`` for a RecDAv2
        or a small ``input_size_height`` / ``input_size_width`` so it runs on few tokens. An
        entry for a model not in ``models`` is not used (callers pass one map whatever they write).
    """
    configs = dict(configs or {})
    for m in configs:
        spec(m)  # a misspelt tag is an error; settings for a registered model not asked for are unused
    out = {}
    for m in models:
        s = spec(m)
        cfg = configs.get(m)
        if not isinstance(cfg, s.config):
            cfg = dataclasses.replace(s.small if small else s.config(), **(cfg or {}))
        d = os.path.join(os.fspath(root), m)
        s.write_random(d, cfg, seed=seed, overwrite=overwrite)
        out[m] = d
    return out
