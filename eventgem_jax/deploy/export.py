"""``jax.export`` of the per-window query: the artefact a deployment runs with jax only.

:func:`export_query` lowers each stage of :func:`eventgem_jax.deploy.query.query_spec`'s chain
(its weights folded in as constants) for the requested platforms; :func:`save_artefact` writes
the directory :mod:`eventgem_jax.deploy.artefact` describes and loads, via a sibling temporary
directory renamed into place.
"""

from __future__ import annotations

import jax
import numpy as np

from eventgem_jax.checkpoint import weights_fingerprint
from eventgem_jax.deploy.artefact import ARTEFACT_FORMAT, FUSED_FILE
from eventgem_jax.deploy.common import check_method, flatbuffers, write_dir_atomic
from eventgem_jax.deploy.query import query_spec
from eventgem_jax.errors import EventGemError
from eventgem_jax.evaluation import pipeline as PL
from eventgem_jax.evaluation.methods import method_models
from eventgem_jax.provenance import versions

PLATFORMS = ("cpu", "cuda", "tpu", "rocm")


def _check_export_settings(method, platforms, capacity, bank_size, top_k, sensor_hw):
    check_method(method)
    unknown = [p for p in platforms if p not in PLATFORMS]
    if not platforms or unknown:
        raise EventGemError(f"--platforms: unknown {', '.join(unknown) or '(none given)'}; "
                            f"expected some of {', '.join(PLATFORMS)}")
    for name, v in (("capacity", capacity), ("bank size", bank_size), ("top-k", top_k)):
        if v <= 0:
            raise EventGemError(f"{name} must be positive, got {v}")
    if top_k > bank_size:
        raise EventGemError(f"top-k {top_k} exceeds the bank size {bank_size}")
    h, w = sensor_hw
    if max(h, w) >= 2**15:
        raise EventGemError(f"sensor {w}x{h} exceeds the int16 event coordinates")


def _export(fn, args, platforms, what):

    try:
        exp = jax.export.export(jax.jit(fn), platforms=platforms)(*args)
    except Exception as exc:  # noqa: BLE001 - lowering errors come in many types
        raise EventGemError(f"cannot lower {what} for {', '.join(platforms)}: {exc}") from None
    return exp, bytes(flatbuffers(exp.serialize))


def _sig_json(sig: dict) -> dict:
    return {k: [list(s), str(d)] for k, (s, d) in sig.items()}


def export_query(weights_root, *, method: str = "global", sensor_hw: tuple[int, int], capacity: int,
                 bank_size: int, top_k: int = 50, platforms=("cpu",), fused: bool = False,
                 compat: str | None = "eventgem-0.1.0") -> tuple[dict, dict]:
    """``jax.export`` of the per-window query as a chain of stage functions (and, with
    ``fused``, also as one function); returns ({file name: serialized bytes}, manifest)."""


    platforms = tuple(platforms)
    _check_export_settings(method, platforms, capacity, bank_size, top_k, sensor_hw)
    h, w = sensor_hw
    dirs = PL.weights_dirs(weights_root, method_models(method))
    spec = query_spec(dirs, method=method, sensor_hw=(h, w), top_k=top_k, compat=compat)
    sig = spec.signature(capacity=capacity, bank_size=bank_size)
    files, stages, exported = {}, [], []
    for st, (ins, outs) in zip(spec.stages, spec.stage_signatures(sig)):
        exp, blob = _export(st.fn, [jax.ShapeDtypeStruct(s, np.dtype(d)) for s, d in ins.values()], platforms,
                            f"the {method} {st.name} stage")
        name = f"{st.name}.jaxexport"
        files[name] = blob
        exported.append(exp)
        stages.append({"name": st.name, "file": name, "input_order": list(st.inputs), "inputs": _sig_json(ins),
                       "outputs": _sig_json(outs)})
    out_sig = {}
    for s in stages:
        out_sig.update(s["outputs"])
    fused_file = None
    if fused:
        exp, blob = _export(spec.fused(), [jax.ShapeDtypeStruct(s, np.dtype(d)) for s, d in sig.values()],
                            platforms, f"the fused {method} query")
        fused_file = FUSED_FILE
        files[FUSED_FILE] = blob
    manifest = {
        "kind": "artefact", "format": ARTEFACT_FORMAT, "method": method, "sensor_hw": [int(h), int(w)],
        "capacity": int(capacity), "bank_size": int(bank_size), "top_k": int(top_k), "descriptor_dim": spec.dim,
        "depth_compat": spec.depth_compat, "platforms": list(exported[0].platforms),
        "inputs": _sig_json(sig), "input_order": list(spec.input_names),
        "outputs": {k: out_sig[k] for k in spec.output_names}, "state": list(spec.state_inputs),
        "stages": stages, "fused": fused_file, "weights": weights_fingerprint(dirs), **versions(),
    }
    return files, manifest


def save_artefact(out, files: dict, manifest: dict, *, overwrite: bool = False) -> None:
    write_dir_atomic(out, files, manifest, overwrite=overwrite)


__all__ = ["PLATFORMS", "export_query", "save_artefact"]
