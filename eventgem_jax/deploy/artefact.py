"""Running an exported query: the artefact's format, its loader and the stage-chain runner.

An **artefact** (``eventgem export``, format 2) is a directory::

    ART/representations.jaxexport   one ``jax.export`` serialization per stage of the query
    ART/global.jaxexport            chain, the stage's weights folded in as constants:
    ART/keypoints.jaxexport         representations -> global [-> keypoints [-> depth]] -> rank
    ART/depth.jaxexport             (keypoints: eventgem, eventgem-d; depth: eventgem-d)
    ART/rank.jaxexport
    ART/query.jaxexport             with ``--fused`` only: the whole chain as one function
    ART/manifest.json               format, method, sensor, capacity, bank size, top-k, Tencode
                                    compat, platforms, the query's input signature and order,
                                    its outputs, the recurrent state's names, per stage its file,
                                    input order and input / output signature, the weights
                                    fingerprint, versions

(the query's inputs and outputs: :mod:`eventgem_jax.deploy.query`; writing one:
:mod:`eventgem_jax.deploy.export`). :class:`QueryChain` runs a chain of stage calls, timing each;
:class:`Artefact` is one loaded from such a directory. This module imports jax and numpy only
(and flatbuffers, which ``jax.export`` deserialization imports): running an artefact needs
neither flax nor the model code.
"""

from __future__ import annotations

import os
import time

import jax
import numpy as np

from eventgem_jax.deploy.common import flatbuffers, read_manifest
from eventgem_jax.errors import EventGemError

ARTEFACT_FORMAT = 2  # 1: one query.jaxexport (global, eventgem); 2: a chain of stage functions
FUSED_FILE = "query.jaxexport"
TIMINGS = ("stages", "fused")


def check_inputs(inputs: dict, signature: dict, *, what: str = "artefact") -> None:
    """Raises one line naming every input whose shape or dtype differs from ``signature``."""
    missing = [k for k in signature if k not in inputs]
    if missing:
        raise EventGemError(f"{what}: missing inputs {', '.join(missing)}")
    unknown = [k for k in inputs if k not in signature]
    if unknown:
        raise EventGemError(f"{what}: unknown inputs {', '.join(unknown)} (it takes {', '.join(signature)})")
    bad = []
    for k, (shape, dtype) in signature.items():
        a = inputs[k]
        if tuple(np.shape(a)) != tuple(shape) or np.dtype(a.dtype) != np.dtype(dtype):
            bad.append(f"{k} {tuple(np.shape(a))} {np.dtype(a.dtype)} (expected {tuple(shape)} {dtype})")
    if bad:
        raise EventGemError(f"{what}: inputs of another shape or dtype than it was exported for: {'; '.join(bad)} "
                            f"(re-export with --capacity / --bank-size to match)")


class QueryChain:
    """A runnable query: ``chain(**inputs)`` runs the stages in order, each stage's outputs
    staying on the device as the next stage's inputs, and returns :attr:`output_names` (the
    recurrent state as device arrays, to feed back; the rest as numpy). With ``timings``
    (``{stage: [seconds]}``) each stage is waited for (``block_until_ready``) and timed.

    ``stages``: ``(name, call, input names)``, ``call(*arrays) -> {name: array}``.
    ``signature``: checked on every call when given (artefacts: fixed shapes).
    """

    def __init__(self, stages, *, method: str, output_names, state_signature: dict, signature: dict | None = None,
                 what: str = "query", depth_compat: str | None = None):
        self.stages = tuple(stages)
        self.method = method
        self.output_names = tuple(output_names)
        self.state_signature = dict(state_signature)
        self.signature = signature
        self.what = what
        self.depth_compat = depth_compat

    @property
    def stage_names(self) -> tuple[str, ...]:
        return tuple(s[0] for s in self.stages)

    @property
    def needs_t_norm(self) -> bool:
        return self.depth_compat is not None

    def initial_state(self) -> dict:
        """The recurrent depth state before the first window: zeros, as the reference starts
        (on the device, as every later state is, so the first window compiles nothing new)."""

        return {k: jax.device_put(np.zeros(s, d)) for k, (s, d) in self.state_signature.items()}

    def __call__(self, *, timings: dict | None = None, clock=time.perf_counter, **inputs) -> dict:

        if self.signature is not None:
            check_inputs(inputs, self.signature, what=self.what)
        env = dict(inputs)
        for name, call, names in self.stages:
            t0 = clock()
            out = call(*(env[k] for k in names))
            if timings is not None:
                jax.block_until_ready(out)
                timings.setdefault(name, []).append(clock() - t0)
            env.update(out)
        return {k: (env[k] if k in self.state_signature else np.asarray(env[k])) for k in self.output_names}


class Artefact(QueryChain):
    """A loaded artefact (see the module docstring); ``timing``: ``"stages"`` runs the chain
    of stage functions, ``"fused"`` the one fused function (exported with ``--fused``).
    Every call checks each input's shape and dtype against the manifest. Needs jax only."""

    def __init__(self, directory, *, timing: str = "stages"):

        if timing not in TIMINGS:
            raise EventGemError(f"unknown timing {timing!r}; expected one of {', '.join(TIMINGS)}")
        man = read_manifest(directory, "artefact", ARTEFACT_FORMAT)
        self.manifest = man
        self.directory = os.fspath(directory)
        backend = jax.default_backend()
        if backend not in man["platforms"]:
            raise EventGemError(f"{self.directory}: exported for {', '.join(man['platforms'])}, "
                                f"not this {backend} backend (re-export with --platforms {backend})")
        if timing == "fused":
            if not man.get("fused"):
                raise EventGemError(f"{self.directory}: holds no fused function (export it with --fused), "
                                    f"or use --timing stages")
            parts = [("query", man["fused"], man["input_order"])]
        else:
            parts = [(s["name"], s["file"], s["input_order"]) for s in man["stages"]]
        stages = []
        for name, file, ins in parts:
            exp = self._load(file)
            stages.append((name, jax.jit(exp.call), tuple(ins)))
        sig = {k: (tuple(s), d) for k, (s, d) in man["inputs"].items()}
        super().__init__(stages, method=man["method"], output_names=list(man["outputs"]),
                         state_signature={k: sig[k] for k in man["state"]}, signature=sig, what=self.directory,
                         depth_compat=man["depth_compat"])

    def _load(self, file):

        path = os.path.join(self.directory, file)
        try:
            with open(path, "rb") as f:
                return flatbuffers(jax.export.deserialize, bytearray(f.read()))
        except EventGemError:
            raise
        except Exception as exc:  # noqa: BLE001 - a missing or damaged blob fails deep inside jax
            raise EventGemError(f"{path}: unreadable exported function ({exc})") from None


__all__ = ["ARTEFACT_FORMAT", "Artefact", "QueryChain", "check_inputs"]
