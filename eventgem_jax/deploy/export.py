"""``jax.export`` of the per-window query: the artefact a deployment runs with jax only.

:func:`export_query` lowers the stages of :func:`eventgem_jax.deploy.query.query_spec`'s chain
for the requested platforms: the ``representations`` stage, the only one whose inputs depend
on the event capacity and one that holds no weights, once per capacity of the ladder
(:func:`capacity_ladder`); every later stage once, its weights folded in as constants, so a
capacity more costs one small file and no copy of the weights. :func:`save_artefact` writes
the directory :mod:`eventgem_jax.deploy.artefact` describes and loads, via a sibling
temporary directory renamed into place.
"""

from __future__ import annotations

import jax
import numpy as np

from eventgem_jax.checkpoint import weights_fingerprint
from eventgem_jax.deploy.artefact import (
    ARTEFACT_FORMAT,
    CAPACITY,
    fused_file,
    representations_file,
    resolve_signature,
)
from eventgem_jax.deploy.common import CHAINS, check_method, flatbuffers, write_dir_atomic
from eventgem_jax.deploy.query import query_spec
from eventgem_jax.errors import EventGemError
from eventgem_jax.frames.windows import MIN_CAPACITY
from eventgem_jax.models import registry
from eventgem_jax.pipeline import runners as PL
from eventgem_jax.provenance import versions

PLATFORMS = ("cpu", "cuda", "tpu", "rocm")
DEFAULT_MAX_CAPACITY = 1 << 20


def capacity_ladder(*, max_capacity: int | None = None, capacities=None) -> tuple[int, ...]:
    """The event capacities to export, ascending: ``capacities`` as given (deduplicated), or
    the powers of two from 16,384 (the offline pipeline's smallest bucket) below
    ``max_capacity``, then ``max_capacity`` itself (default 1,048,576)."""
    if capacities is not None:
        caps = sorted({int(c) for c in capacities})
        if not caps or caps[0] <= 0:
            raise EventGemError(f"capacities must be positive event counts, got {list(capacities) or 'none'}")
        return tuple(caps)
    top = DEFAULT_MAX_CAPACITY if max_capacity is None else int(max_capacity)
    if top <= 0:
        raise EventGemError(f"the largest capacity must be positive, got {top}")
    caps, c = [], MIN_CAPACITY
    while c < top:
        caps.append(c)
        c *= 2
    return tuple(caps + [top])


def _check_export_settings(method, platforms, capacities, bank_size, top_k, sensor_hw):
    check_method(method)
    unknown = [p for p in platforms if p not in PLATFORMS]
    if not platforms or unknown:
        raise EventGemError(f"--platforms: unknown {', '.join(unknown) or '(none given)'}; "
                            f"expected some of {', '.join(PLATFORMS)}")
    for name, v in (("bank size", bank_size), ("top-k", top_k)):
        if v <= 0:
            raise EventGemError(f"{name} must be positive, got {v}")
    if top_k > bank_size:
        raise EventGemError(f"top-k {top_k} exceeds the bank size {bank_size}")
    if capacities[-1] >= 2**31:
        raise EventGemError(f"capacity {capacities[-1]:,} exceeds the int32 event index")
    h, w = sensor_hw
    if max(h, w) >= 2**15:
        raise EventGemError(f"sensor {w}x{h} exceeds the int16 event coordinates")


def _export(fn, sig: dict, platforms, what):

    args = [jax.ShapeDtypeStruct(s, np.dtype(d)) for s, d in sig.values()]
    try:
        exp = jax.export.export(jax.jit(fn), platforms=platforms)(*args)
    except Exception as exc:  # noqa: BLE001 - lowering errors come in many types
        raise EventGemError(f"cannot lower {what} for {', '.join(platforms)}: {exc}") from None
    return exp, bytes(flatbuffers(exp.serialize))


def _sig_json(sig: dict) -> dict:
    return {k: [list(s), str(d)] for k, (s, d) in sig.items()}


def export_query(weights_root, *, method: str = "global", sensor_hw: tuple[int, int], capacities,
                 bank_size: int, top_k: int = 50, platforms=("cpu",), fused: bool = False,
                 compat: str | None = "eventgem-0.1.0") -> tuple[dict, dict]:
    """``jax.export`` of the per-window query as a chain of stage functions for each event
    capacity in ``capacities`` (see the module docstring; with ``fused`` also the whole chain
    as one function per capacity); returns ({file name: serialized bytes}, manifest)."""

    platforms = tuple(platforms)
    caps = capacity_ladder(capacities=capacities)
    _check_export_settings(method, platforms, caps, bank_size, top_k, sensor_hw)
    h, w = sensor_hw
    dirs = PL.weights_dirs(weights_root, CHAINS[method].models)
    spec = query_spec(dirs, method=method, sensor_hw=(h, w), top_k=top_k, compat=compat)
    sig = spec.signature(capacity=CAPACITY, bank_size=bank_size)  # window lengths left as "capacity"
    per_cap = {c: spec.stage_signatures(resolve_signature(sig, c)) for c in caps}
    files, stages, platforms_done = {}, [], None
    for i, st in enumerate(spec.stages):
        ins, outs = per_cap[caps[0]][i]
        if any(per_cap[c][i][1] != outs for c in caps):  # only the first stage's inputs may change with it
            raise EventGemError(f"the {st.name} stage's outputs depend on the event capacity")
        entry = {"name": st.name, "input_order": list(st.inputs), "outputs": _sig_json(outs)}
        if i == 0:  # representations: one function per capacity, its inputs' length "capacity"
            entry.update(inputs=_sig_json({k: sig[k] for k in st.inputs}), files={})
            for c in caps:
                exp, files[representations_file(c)] = _export(st.fn, per_cap[c][i][0], platforms,
                                                              f"the {method} {st.name} stage at capacity {c:,}")
                entry["files"][str(c)] = representations_file(c)
        else:
            if any(per_cap[c][i][0] != ins for c in caps):
                raise EventGemError(f"the {st.name} stage's inputs depend on the event capacity")
            entry.update(inputs=_sig_json(ins), file=f"{st.name}.jaxexport")
            exp, files[entry["file"]] = _export(st.fn, ins, platforms, f"the {method} {st.name} stage")
        platforms_done = list(exp.platforms)
        stages.append(entry)
    out_sig = {}
    for s in stages:
        out_sig.update(s["outputs"])
    fused_files = None
    if fused:
        fused_files = {}
        for c in caps:
            _, files[fused_file(c)] = _export(spec.fused(), resolve_signature(sig, c), platforms,
                                              f"the fused {method} query at capacity {c:,}")
            fused_files[str(c)] = fused_file(c)
    manifest = {
        "kind": "artefact", "format": ARTEFACT_FORMAT, "method": method, "sensor_hw": [int(h), int(w)],
        "capacities": list(caps), "bank_size": int(bank_size), "top_k": int(top_k), "descriptor_dim": spec.dim,
        "depth_compat": spec.depth_compat, "platforms": platforms_done,
        "inputs": _sig_json(sig), "input_order": list(spec.input_names),
        "outputs": {k: out_sig[k] for k in spec.output_names}, "state": list(spec.state_inputs),
        "stages": stages, "fused": fused_files, "bytes": {k: len(v) for k, v in files.items()},
        "weights": weights_fingerprint(dirs), **versions(),
        # the networks' compute precision (eventgem_jax.precision) and the jax.export calling
        # convention the functions were serialized with (localize checks both against its jax)
        "precision": registry.precision_record(), "jax_export_calling_convention": int(exp.calling_convention_version),
    }
    return files, manifest


def save_artefact(out, files: dict, manifest: dict, *, overwrite: bool = False) -> None:
    write_dir_atomic(out, files, manifest, overwrite=overwrite)


__all__ = ["DEFAULT_MAX_CAPACITY", "PLATFORMS", "capacity_ladder", "export_query", "save_artefact"]
