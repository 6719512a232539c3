"""Per-query outputs of ``eventgem evaluate`` for studying failures and for a user's own index.

* ``QUERY/predictions_METHOD.csv`` (:func:`write_predictions`): one row per query window of the
  matrix Recall@K was computed on: its index and window time, the top ``--save-top`` references
  with their similarities, ``correct@1/5/10`` and, where both traverses have a pose track, the
  query's and the top-1 reference's positions and their distance in metres.
  ``--save-wrong-only`` keeps the evaluated rows whose top-1 is wrong.
* ``--save-descriptors`` (:func:`write_descriptors`): each traverse's global descriptors, float32
  and L2-normalised, one row per window, with the window times, as ``.npz``; one file per
  descriptor kind (``global``, ``eventgem``, ``eventgem-d`` and ``global+depth`` share ECDPT's).

Conventions: similarity (R, Q) refs x queries, higher = more similar; the ranking is Recall@K's
(a stable descending sort: among equal similarities the lower reference index first), so
the CSV's ``correct@K`` averaged over its evaluated rows is results.json's Recall@K. A query
is *evaluated* when it has a true reference and the method has a feature for it (eventvlad's
first and last windows have none); the other rows leave ``correct@K`` empty.
"""

from __future__ import annotations

import csv
import pathlib

import numpy as np

from eventgem_jax.errors import EventGemError
from eventgem_jax.evaluation.groundtruth import frame_times, positions_at
from eventgem_jax.geodesy import haversine_m

PREDICTION_KS = (1, 5, 10)
_POS_NAMES = {"geo": ("lat", "lon"), "xy": ("x_m", "y_m"), "xyz": ("x_m", "y_m", "z_m")}

NOTES = {
    "predictions": "QUERY/predictions_METHOD.csv: one row per query window of the matrix Recall@K was computed "
                   "on (the method's own protocol where it has one: lens and sparse-event-vpr score sequences, "
                   "column j the sequence starting at window j): query index, window start (seconds on the event "
                   "clock; frames datasets: the image file), evaluated (has a true reference and a feature), the "
                   "top --save-top reference indices and similarities in Recall@K's order, correct@1/5/10 (empty "
                   "when not evaluated; their mean over the evaluated rows is Recall@K) and, where both traverses "
                   "have a pose track, the query's and the top-1's positions (the track interpolated at the window "
                   "centres as --align places them) and their distance in metres (haversine for lat/lon). "
                   "--save-wrong-only keeps the evaluated rows whose top-1 is wrong",
    "descriptors": "--save-descriptors: reference_descriptors_KIND.npz and QUERY/descriptors_KIND.npz, one per "
                   "descriptor kind: descriptors (n, D) float32 L2-normalised (rows of windows without a feature "
                   "are zero, valid False), valid, window, t_start_us (or frame_files), traverse, kind",
}


def ranked(similarity, k: int, *, chunk: int = 512) -> tuple[np.ndarray, np.ndarray]:
    """(k, Q) reference indices and (k, Q) similarities of each query's k best references, best
    first, ties by lower index (Recall@K's rule); k is clipped to R. A stable sort per query
    chunk: an ``argpartition`` would not keep the index order among ties."""
    sim = np.asarray(similarity)
    k = min(int(k), sim.shape[0])
    idx = np.empty((k, sim.shape[1]), np.int64)
    for j in range(0, sim.shape[1], chunk):
        idx[:, j:j + chunk] = np.argsort(-sim[:, j:j + chunk], axis=0, kind="stable")[:k]
    return idx, np.take_along_axis(sim, idx, axis=0)


def window_positions(traverse, n: int, *, window_s: float, align: str, origin_s: float | None):
    """(n, D) positions of a traverse's windows (its pose track interpolated at the window centres,
    placed as the per-window ground truth places them), or None without a pose track."""
    if traverse.pose is None or n <= 0:
        return None
    t = frame_times(traverse.pose, n, window_s, align=align, origin_s=origin_s, max_extrapolation_s=np.inf)
    return positions_at(traverse.pose, t)


def traverse_positions(cfg, ref, qry, n_ref: int, n_qry: int, ref_start_us: int, qry_start_us: int):
    """``{"kind", "reference" (n_ref, D), "query" (n_qry, D)}`` for the CSV, or None unless both
    traverses have pose tracks of one kind. ``--align absolute`` takes each window 0 at the
    dataset offset (else the first window's start), as the ground truth does."""
    if ref.pose is None or qry.pose is None or ref.pose.kind != qry.pose.kind:
        return None
    org = {}
    if cfg.align == "absolute":
        org = dict(r=ref.offset_s if ref.offset_s is not None else ref_start_us / 1e6,
                   q=qry.offset_s if qry.offset_s is not None else qry_start_us / 1e6)
    w = cfg.window_ms / 1000
    return {"kind": ref.pose.kind,
            "reference": window_positions(ref, n_ref, window_s=w, align=cfg.align, origin_s=org.get("r")),
            "query": window_positions(qry, n_qry, window_s=w, align=cfg.align, origin_s=org.get("q"))}


def distance_m(kind: str, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """(n,) metres between positions ``a`` and ``b`` (n, D): haversine for lat/lon, else Euclidean."""
    if kind == "geo":
        return haversine_m(a[:, 0], a[:, 1], b[:, 0], b[:, 1])
    return np.linalg.norm(a - b, axis=1)


def prediction_table(similarity, gt, *, evaluated, top: int = 10, times_s=None, files=None, positions=None,
                     wrong_only: bool = False) -> tuple[list[str], list[list]]:
    """The CSV's header and rows (module docstring).

    Args:
      similarity, gt: (R, Q) the matrix and ground truth Recall@K was computed on.
      evaluated: (Q,) bool, the queries Recall@K counts (a true reference, a feature).
      top: references listed per query (clipped to R).
      times_s: (>= Q,) window start seconds, or None; files: frame files (frames datasets), or ().
      positions: :func:`traverse_positions`' dict, or None.
      wrong_only: keep the evaluated rows whose top-1 is wrong.
    """
    sim, g = np.asarray(similarity), np.asarray(gt, bool)
    if sim.shape != g.shape or sim.ndim != 2:
        raise EventGemError(f"similarity {sim.shape} and ground truth {g.shape} must be the same (R, Q) shape")
    if int(top) < 1:
        raise EventGemError(f"--save-top must be positive, got {top}")
    R, Q = sim.shape
    ev = np.asarray(evaluated, bool) & g.any(axis=0)
    idx, val = ranked(sim, max(int(top), *PREDICTION_KS))
    hit = {k: g[idx[:min(k, R)], np.arange(Q)].any(axis=0) for k in PREDICTION_KS}
    n_top = min(int(top), R)
    head = ["query", "query_file" if files else "query_t_start_s", "evaluated",
            *(f"correct@{k}" for k in PREDICTION_KS), *(f"{c}_{i + 1}" for i in range(n_top) for c in ("ref", "sim"))]
    pos = None
    if positions is not None:
        names = _POS_NAMES[positions["kind"]]
        head += [f"query_{c}" for c in names] + [f"top1_{c}" for c in names] + ["top1_distance_m"]
        pq, pr = positions["query"][:Q], positions["reference"][idx[0]]
        pos = (pq, pr, distance_m(positions["kind"], pq, pr))
    rows = []
    for q in range(Q):
        if wrong_only and not (ev[q] and not hit[1][q]):
            continue
        when = files[q] if files else ("" if times_s is None else f"{times_s[q]:.6f}")
        row = [q, when, int(ev[q]), *((int(hit[k][q]) if ev[q] else "") for k in PREDICTION_KS)]
        for i in range(n_top):
            row += [int(idx[i, q]), f"{val[i, q]:.9g}"]
        if pos is not None:
            row += [f"{v:.9g}" for v in pos[0][q]] + [f"{v:.9g}" for v in pos[1][q]] + [f"{pos[2][q]:.3f}"]
        rows.append(row)
    return head, rows


def write_predictions(path, head: list[str], rows: list[list]) -> None:
    with open(path, "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(head)
        w.writerows(rows)


def normalised(descriptors, valid=None) -> tuple[np.ndarray, np.ndarray]:
    """(n, D) float32 L2-normalised rows (rows not ``valid`` or of zero norm set to zero) and
    the (n,) valid flags (False for those rows)."""
    d = np.asarray(descriptors, np.float32)
    if d.ndim != 2:
        raise EventGemError(f"descriptors must be (n, D), got shape {d.shape}")
    ok = np.ones(len(d), bool) if valid is None else np.asarray(valid, bool).copy()
    norm = np.linalg.norm(d, axis=1)
    ok &= norm > 0
    out = np.zeros_like(d)
    out[ok] = d[ok] / norm[ok, None]
    return out, ok


def write_descriptors(path, descriptors, *, valid=None, t_start_us=None, files=(), traverse: str, kind: str) -> dict:
    """Saves one traverse's descriptors (:func:`normalised`) with the window times as ``.npz``;
    returns what results.json records of it."""
    d, ok = normalised(descriptors, valid)
    arrays = {"descriptors": d, "valid": ok, "window": np.arange(len(d), dtype=np.int64),
              "traverse": np.array(traverse), "kind": np.array(kind)}
    if t_start_us is not None:
        arrays["t_start_us"] = np.asarray(t_start_us, np.int64)[:len(d)]
    elif files:
        arrays["frame_files"] = np.array([str(f) for f in files[:len(d)]])
    np.savez(path, **arrays)
    return {"file": pathlib.Path(path).name, "windows": len(d), "dim": int(d.shape[1]), "valid": int(ok.sum())}


def _frame_names(td) -> tuple:
    return tuple(pathlib.Path(f).name for f in td.traverse.frame_files) if td.traverse.events_path is None else ()


def write_query_outputs(root, sub: str, query: str, data: dict, doc: dict, ref_written: dict) -> dict:
    """Writes one query's ``predictions_METHOD.csv`` files and, with ``config.save_descriptors``,
    the descriptor files (the reference's once per run: ``ref_written`` maps the kinds written
    to their record); records each under ``doc["queries"][query]["methods"][METHOD]``
    (``predictions``, ``descriptors``). Returns ``{file: what it shows}``.

    ``data``: ``scored`` {method: (similarity, ground truth, kept queries) as Recall@K scored
    them}, ``positions`` (:func:`traverse_positions`), ``windows`` (the query's
    :class:`~eventgem_jax.evaluation.context.TraverseData`), ``descriptors`` {method:
    ``MethodResult.descriptors`` plus ``sides`` (reference, query TraverseData), or empty}.
    """
    root, cfg = pathlib.Path(root), doc["config"]
    methods = doc["queries"][query]["methods"]
    win = data["windows"]
    times = None if win.t_start_us is None else np.asarray(win.t_start_us) / 1e6
    top, wrong = int(cfg.get("save_top", 10)), bool(cfg.get("save_wrong_only", False))
    outputs = {}
    for name, (sim, gt, keep) in data["scored"].items():
        # A scored matrix larger than the window grid (e2vid-apgem's Event-LAB frames) has rows
        # that are no windows: no window times or positions for them.
        grid = times is None or sim.shape[1] <= len(times)
        pos = data["positions"]
        if pos is not None and (sim.shape[1] > len(pos["query"]) or sim.shape[0] > len(pos["reference"])):
            pos = None
        head, rows = prediction_table(sim, gt, evaluated=keep, top=top, times_s=times if grid else None,
                                      files=_frame_names(win), positions=pos, wrong_only=wrong)
        f = f"{sub}/predictions_{name}.csv"
        write_predictions(root / f, head, rows)
        methods[name]["predictions"] = {"file": f, "rows": len(rows), "top": min(top, sim.shape[0]),
                                        "wrong_only": wrong, "positions": pos is not None}
        outputs[f] = (f"{query}, {name}: per query window the top {top} references and similarities, correct@1/5/10"
                      + (", positions and the top-1's distance in metres" if pos is not None else "")
                      + ("; only the evaluated windows whose top-1 is wrong" if wrong else ""))
    if not cfg.get("save_descriptors"):
        return outputs
    for name, d in data["descriptors"].items():
        if not d:
            methods[name]["descriptors"] = f"{name} has no global descriptor (its similarity is not a descriptor " \
                                           f"comparison): nothing saved"
            continue
        kind, (ref_td, qry_td) = d["kind"], d["sides"]
        qf, rf = f"{sub}/descriptors_{kind}.npz", f"reference_descriptors_{kind}.npz"
        if qf not in outputs:
            rec = write_descriptors(root / qf, d["query"], valid=d.get("query_valid"), t_start_us=qry_td.t_start_us,
                                    files=_frame_names(qry_td), traverse=qry_td.traverse.name, kind=kind)
            outputs[qf] = (f"{query}: {kind} global descriptors, float32 L2-normalised, {rec['windows']} x "
                           f"{rec['dim']}, with the window times")
        if kind not in ref_written:
            ref_written[kind] = write_descriptors(root / rf, d["reference"], valid=d.get("reference_valid"),
                                                  t_start_us=ref_td.t_start_us, files=_frame_names(ref_td),
                                                  traverse=ref_td.traverse.name, kind=kind)
            outputs[rf] = (f"reference {ref_td.traverse.name}: {kind} global descriptors, float32 L2-normalised, "
                           f"{ref_written[kind]['windows']} x {ref_written[kind]['dim']}, with the window times")
        methods[name]["descriptors"] = {"kind": kind, "reference": rf, "query": qf}
    return outputs
