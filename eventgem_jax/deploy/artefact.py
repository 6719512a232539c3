"""Running an exported query: the artefact's format, its loader and the stage-chain runner.

An **artefact** (``eventgem export``, format 3) is a directory::

    ART/representations-{C}.jaxexport  the query's first stage, once per event capacity C of
                                       the ladder (``capacities``): it alone sees the window's
                                       events, and it holds no weights
    ART/global.jaxexport               the later stages, once each, their weights folded in
    ART/keypoints.jaxexport            as constants: global [-> keypoints [-> depth]] -> rank
    ART/depth.jaxexport                (keypoints: eventgem, eventgem-d; depth: eventgem-d, global+depth);
    ART/rank.jaxexport                 their inputs do not depend on the capacity
    ART/superevent.jaxexport           superevent-gem, eventgem-se: superevent -> global -> rank instead
                                       (one SuperEvent forward, then the bank's whitening, a bank input)
    ART/query-{C}.jaxexport            with ``--fused`` only: the whole chain as one function
                                       per capacity (each repeats the weights)
    ART/manifest.json                  format, method, sensor, capacities, bank size, top-k,
                                       Tencode compat, platforms, the query's input signature
                                       (a window input's length is the string "capacity") and
                                       order, its outputs, the recurrent state's names, per stage
                                       its file (``files`` per capacity for representations),
                                       input order and input / output signature, the fused
                                       files, every file's size in bytes, the weights
                                       fingerprint, versions (jax's among them), the compute
                                       precision and the jax.export calling convention

(the query's inputs and outputs: :mod:`eventgem_jax.deploy.query`; writing one:
:mod:`eventgem_jax.deploy.export`). :class:`QueryChain` runs a chain of stage calls, timing each;
:class:`Artefact` is one loaded from such a directory, running each window's representations
at the capacity its padded arrays have (one of the ladder's). This module imports jax and numpy
only (and flatbuffers, which ``jax.export`` deserialization imports): running an artefact needs
neither flax nor the model code.
"""

from __future__ import annotations

import itertools
import os
import time

import jax
import numpy as np

from eventgem_jax.deploy.common import flatbuffers, read_manifest
from eventgem_jax.errors import EventGemError

ARTEFACT_FORMAT = 3  # 1: one query.jaxexport; 2: a chain of stage functions; 3: 2 for a ladder of capacities
CAPACITY = "capacity"  # a window input's length in a signature, resolved per call
TIMINGS = ("stages", "fused")


def representations_file(capacity: int) -> str:
    return f"representations-{int(capacity)}.jaxexport"


def fused_file(capacity: int) -> str:
    return f"query-{int(capacity)}.jaxexport"


def resolve_signature(signature: dict, capacity: int) -> dict:
    """``signature`` with every ``"capacity"`` dimension replaced by ``capacity``."""
    return {k: (tuple(capacity if d == CAPACITY else d for d in shape), dtype)
            for k, (shape, dtype) in signature.items()}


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
                            f"(re-export with --capacities / --bank-size to match)")


class QueryChain:
    """A runnable query: ``chain(**inputs)`` runs the stages in order, each stage's outputs
    staying on the device as the next stage's inputs, and returns :attr:`output_names` (the
    recurrent state as device arrays, to feed back; the rest as numpy). With ``timings``
    (``{stage: [seconds]}``) each stage is waited for (``block_until_ready``) and timed.

    ``stages``: ``(name, call, input names)``, ``call(*arrays) -> {name: array}``.
    ``signature``: checked on every call when given (artefacts: fixed shapes but the window
    inputs' length, the capacity, which must be one of ``capacities``). ``capacities``: the
    event capacities the chain runs (None: any; each new one compiles the first stage anew).
    """

    def __init__(self, stages, *, method: str, output_names, state_signature: dict, signature: dict | None = None,
                 capacities=None, what: str = "query", depth_compat: str | None = None):
        self.stages = tuple(stages)
        self.method = method
        self.output_names = tuple(output_names)
        self.state_signature = dict(state_signature)
        self.signature = signature
        self.capacities = None if capacities is None else tuple(sorted(int(c) for c in capacities))
        self.what = what
        self.depth_compat = depth_compat

    @property
    def stage_names(self) -> tuple[str, ...]:
        return tuple(s[0] for s in self.stages)

    @property
    def capacity_stage(self) -> str:
        """The stage that sees the events, the one each new capacity compiles anew."""
        return self.stages[0][0]

    @property
    def needs_t_norm(self) -> bool:
        return self.depth_compat is not None

    def initial_state(self) -> dict:
        """The recurrent depth state before the first window: zeros, as the reference starts
        (on the device, as every later state is, so the first window compiles nothing new)."""

        return {k: jax.device_put(np.zeros(s, d)) for k, (s, d) in self.state_signature.items()}

    def __call__(self, *, timings: dict | None = None, clock=time.perf_counter, **inputs) -> dict:

        if self.signature is not None:
            x = inputs.get("x")
            cap = int(np.shape(x)[0]) if x is not None and np.ndim(x) == 1 else None
            if cap is not None and self.capacities is not None and cap not in self.capacities:
                raise EventGemError(f"{self.what}: a window padded to {cap} events, but it was exported for the "
                                    f"capacities {', '.join(map(str, self.capacities))}; pad to one of them")
            check_inputs(inputs, resolve_signature(self.signature, cap), what=self.what)
        env = dict(inputs)
        for name, call, names in self.stages:
            t0 = clock()
            out = call(*(env[k] for k in names))
            if timings is not None:
                jax.block_until_ready(out)
                timings.setdefault(name, []).append(clock() - t0)
            env.update(out)
        return {k: (env[k] if k in self.state_signature else np.asarray(env[k])) for k in self.output_names}


def _release(version: str) -> tuple[int, ...]:
    """``"0.10.2"`` -> (0, 10, 2); a suffix (``"0.10.2.dev1"``, ``"0.10.2rc1"``) is dropped."""
    out = []
    for part in str(version).split("."):
        digits = "".join(itertools.takewhile(str.isdigit, part))
        if not digits:
            break
        out.append(int(digits))
        if len(digits) < len(part):
            break
    return tuple(out)


def check_jax(manifest: dict, what: str) -> None:
    """Refuses an artefact this jax cannot be trusted to run, in one line naming both versions:
    one exported by a newer jax (``jax.export`` keeps backward compatibility only: an old jax
    may misread a newer serialization), or one whose calling convention this jax no longer (or
    does not yet) supports (``jax.export``'s supported range, e.g. an artefact older than its
    backward-compatibility window)."""
    theirs, ours = manifest.get("jax"), jax.__version__
    if theirs is None:
        raise EventGemError(f"{what}: the manifest does not say which jax exported it; re-export it with this "
                            f"jax {ours}")
    if _release(theirs) > _release(ours):
        raise EventGemError(f"{what}: exported with jax {theirs}, newer than this jax {ours} (jax.export is only "
                            f"backward compatible): upgrade jax to {theirs} or re-export with jax {ours}")
    cc = manifest.get("jax_export_calling_convention")
    lo, hi = jax.export.minimum_supported_calling_convention_version, jax.export.maximum_supported_calling_convention_version
    if cc is not None and not lo <= int(cc) <= hi:
        raise EventGemError(f"{what}: exported with jax {theirs} (jax.export calling convention {cc}), which this jax "
                            f"{ours} cannot run (it supports {lo}..{hi}): re-export with jax {ours}")


class _ByCapacity:
    """One exported function per capacity; a call runs the one for its first input's length
    (the window's ``x``), each compiled on its first call."""

    def __init__(self, calls: dict):
        self.calls = calls

    def __call__(self, *args):
        return self.calls[int(np.shape(args[0])[0])](*args)


class Artefact(QueryChain):
    """A loaded artefact (see the module docstring); ``timing``: ``"stages"`` runs the chain
    of stage functions, ``"fused"`` the fused function (exported with ``--fused``). Every
    call checks each input's shape and dtype against the manifest and the window's capacity
    against the ladder. Needs jax only."""

    def __init__(self, directory, *, timing: str = "stages"):

        if timing not in TIMINGS:
            raise EventGemError(f"unknown timing {timing!r}; expected one of {', '.join(TIMINGS)}")
        man = read_manifest(directory, "artefact", ARTEFACT_FORMAT)
        self.manifest = man
        self.directory = os.fspath(directory)
        check_jax(man, self.directory)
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
            parts = [(s["name"], s.get("files") or s["file"], s["input_order"]) for s in man["stages"]]
        stages = []
        for name, file, ins in parts:
            if isinstance(file, dict):  # one function per capacity, dispatched on the window's length
                if ins[0] != "x":
                    raise EventGemError(f"{self.directory}: stage {name} takes {ins[0]} first, not the window's x")
                call = _ByCapacity({int(c): jax.jit(self._load(f).call) for c, f in file.items()})
            else:
                call = jax.jit(self._load(file).call)
            stages.append((name, call, tuple(ins)))
        sig = {k: (tuple(s), d) for k, (s, d) in man["inputs"].items()}
        super().__init__(stages, method=man["method"], output_names=list(man["outputs"]),
                         state_signature={k: sig[k] for k in man["state"]}, signature=sig,
                         capacities=man["capacities"], what=self.directory, depth_compat=man["depth_compat"])

    def _load(self, file):

        path = os.path.join(self.directory, file)
        try:
            with open(path, "rb") as f:
                return flatbuffers(jax.export.deserialize, bytearray(f.read()))
        except EventGemError:
            raise
        except Exception as exc:  # noqa: BLE001 - a missing or damaged blob fails deep inside jax
            raise EventGemError(f"{path}: unreadable exported function ({exc})") from None


__all__ = ["ARTEFACT_FORMAT", "CAPACITY", "Artefact", "QueryChain", "check_inputs", "check_jax", "resolve_signature"]
