"""The figures ``eventgem evaluate`` writes (matplotlib, Agg backend: no display needed).

* :func:`plot_distance_matrix`: one method's refs x queries distance with the ground truth.
* :func:`plot_recall_curves`: Recall@K against K for every method, one panel per query.
* :func:`plot_runtime_vs_recall`: per-query Hz (log) against R@1 (or ``--summary-metric``)
  averaged over the queries (the paper's runtime figure).
* :func:`plot_pr_curves`: every method's precision-recall curve, one panel per query.
* :func:`plot_keypoint_matches`: example query / top-1 reference pairs with the keypoint re-rank's
  ratio-test matches drawn, RANSAC inliers green, outliers red.
* :func:`plot_depth_examples`: example pairs' depth maps and the 28x28 thumbnails SSIM compares.

:func:`example_queries` is the one rule choosing the example pairs, and
:func:`write_example_figures` assembles the example figures from what the methods computed:
the keypoint sets and depth maps are reused, never recomputed; only the MCTS images the
keypoints were found on are rebuilt from the events (:func:`eventgem_jax.frames.build.frames_at`).

Conventions: similarity matrices are (R, Q) refs x queries, higher = more similar; the
top-1 of a query is its highest-similarity reference, the lowest index among equals (the
rule Recall@K uses); keypoints are (x, y) pixels in the full sensor frame.
"""

from __future__ import annotations

import os

import jax.numpy as jnp
import matplotlib
import matplotlib.pyplot as plt
import numpy as np

from eventgem_jax.errors import EventGemError
from eventgem_jax.frames.build import KEYPOINT_SPEC, frame_offset, frames_at
from eventgem_jax.metrics import SUMMARY_METRICS, summary_value
from eventgem_jax.pipeline.runners import keypoint_pair
from eventgem_jax.rerank import fusion as RR

__all__ = [
    "EXAMPLES_PER_KIND",
    "example_queries",
    "plot_depth_examples",
    "plot_distance_matrix",
    "plot_keypoint_matches",
    "plot_pr_curves",
    "plot_recall_curves",
    "plot_runtime_vs_recall",
    "runtime_points",
    "write_example_figures",
]

EXAMPLES_PER_KIND = 2  # example queries with a correct top-1, and as many with a wrong one
INLIER_COLOUR, OUTLIER_COLOUR = "lime", "red"


def _pyplot():

    matplotlib.use("Agg")

    return plt


def _save(fig, path) -> None:
    plt = _pyplot()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def plot_distance_matrix(path, sim, gt, title, max_side: int = 1500) -> None:
    """Distance (-similarity) image with the ground truth outlined and top-1 matches marked."""
    plt = _pyplot()
    R, Q = sim.shape
    sr, sq = max(1, -(-R // max_side)), max(1, -(-Q // max_side))
    d = -sim[::sr, ::sq]
    g = gt[::sr, ::sq]
    fig, ax = plt.subplots(figsize=(7, 7 * min(2.0, max(0.5, d.shape[0] / max(d.shape[1], 1)))))
    ax.imshow(d, cmap="viridis", aspect="auto", interpolation="nearest")
    overlay = np.zeros((*g.shape, 4))
    overlay[g] = (1.0, 1.0, 1.0, 0.35)
    ax.imshow(overlay, aspect="auto", interpolation="nearest")
    best = np.argmax(sim, axis=0)
    ok = gt[best, np.arange(Q)]
    cols = np.arange(Q)
    ax.scatter(cols[ok] / sq, best[ok] / sr, s=4, c="lime", label="top-1 correct")
    ax.scatter(cols[~ok] / sq, best[~ok] / sr, s=4, c="red", label="top-1 wrong")
    ax.set_xlabel("query")
    ax.set_ylabel("reference")
    ax.set_title(f"{title}: distance (-similarity), ground truth in white")
    ax.legend(loc="upper right", fontsize=7, markerscale=3)
    fig.tight_layout()
    _save(fig, path)


def plot_recall_curves(path, doc) -> None:
    """Recall@K against K, one panel per query of ``doc["queries"]`` (evaluate's results.json),
    every method a line."""
    plt = _pyplot()
    queries = doc["queries"]
    fig, axes = plt.subplots(1, len(queries), figsize=(4.6 * len(queries), 3.5), squeeze=False)
    for ax, (q, d) in zip(axes[0], queries.items()):
        ticks = set()
        for name, r in d["methods"].items():
            ks = [int(k) for k in r["recall_curve"]]
            ticks.update(ks)
            ax.plot(ks, [r["recall_curve"][str(k)] for k in ks], marker="o", label=name)
        ax.set_xscale("log")
        ax.set_xticks(sorted(ticks), [str(k) for k in sorted(ticks)])
        ax.set_ylim(0, 1.02)
        ax.set_xlabel("K")
        ax.set_ylabel("Recall@K")
        ax.set_title(f"query {q}", fontsize=9)
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
    fig.tight_layout()
    _save(fig, path)


def _summary_metric(doc) -> str:
    return doc.get("config", {}).get("summary_metric", "recall@1")


def runtime_points(doc) -> tuple[list[tuple[str, float, float, bool]], list[str]]:
    """The runtime figure's points: ``(method, Hz, mean R@1 over the queries, latency?)`` and the
    methods without any rate. Hz is the latency Hz (batch 1, the paper's measure) where it was
    measured, else the mean batched Hz (``latency?`` False). ``doc["config"]["summary_metric"]``
    (:data:`~eventgem_jax.evaluation.metrics.SUMMARY_METRICS`) puts another mean in R@1's place."""
    metric = _summary_metric(doc)
    placed, missing = [], []
    for name, r in doc["summary"].items():
        lat, bat = r.get("hz_latency"), r.get("hz_batched_mean")
        hz, is_lat = (lat, True) if lat else (bat, False)
        if hz is None or not np.isfinite(hz) or hz <= 0:
            missing.append(name)
            continue
        placed.append((name, float(hz), summary_value(r, metric), is_lat))
    return placed, missing


def plot_runtime_vs_recall(path, doc) -> list[str]:
    """The paper's runtime figure: per-query Hz (log x) against Recall@1 (or the summary metric)
    averaged over the queries, one labelled point per method (:func:`runtime_points`; hollow: batched Hz, no
    latency measured). Methods without a rate are named in a note; returns their names."""
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(5.5, 4))
    placed, missing = runtime_points(doc)
    # Labels stagger above / below in rate order, so methods of similar speed stay readable.
    steps = ((5, 5), (5, -12), (5, 16), (5, -23))
    for i, (name, hz, r1, is_lat) in enumerate(sorted(placed, key=lambda p: p[1])):
        ax.scatter([hz], [r1], s=30, zorder=3, facecolors=None if is_lat else "none",
                   edgecolors=None if is_lat else f"C{i % 10}", c=f"C{i % 10}" if is_lat else None)
        ax.annotate(name if is_lat else f"{name} (batched)", (hz, r1), textcoords="offset points",
                    xytext=steps[i % len(steps)], fontsize=8)
    ax.set_xscale("log")
    if placed:
        lo, hi = min(p[1] for p in placed), max(p[1] for p in placed)
        ax.set_xlim(lo / 3, hi * 3)
    ax.set_ylim(0, 1.1)
    ax.set_xlabel("per-query Hz (latency, batch 1; log scale)")
    label = SUMMARY_METRICS[_summary_metric(doc)][0]
    ax.set_ylabel(f"{label}, mean over {len(doc['queries'])} queries")
    ax.grid(alpha=0.3, which="both")
    ax.set_title(f"runtime against {label}")
    if missing:
        ax.text(0.02, 0.02, "no rate measured, not shown: " + ", ".join(missing), transform=ax.transAxes,
                fontsize=7, color="0.3", va="bottom")
    fig.tight_layout()
    _save(fig, path)
    return missing


def plot_pr_curves(path, curves: dict) -> None:
    """Precision against recall, one panel per query, every method a line with its AUC-PR in the
    legend. ``curves``: ``{query: {method: dict with recall, precision (m,) and auc_pr}}``
    (:func:`~eventgem_jax.evaluation.metrics.precision_recall`). Drawn as the step function whose
    area is the AUC: precision P_n from R_(n-1) to R_n, starting at recall 0."""
    plt = _pyplot()
    fig, axes = plt.subplots(1, len(curves), figsize=(4.6 * len(curves), 3.8), squeeze=False)
    for ax, (q, methods) in zip(axes[0], curves.items()):
        for name, c in methods.items():
            r, p = np.asarray(c["recall"]), np.asarray(c["precision"])
            ax.plot(np.r_[0.0, r], np.r_[p[:1], p], drawstyle="steps-pre", label=f"{name} (AUC {c['auc_pr']:.3f})")
        ax.set_xlim(0, 1.02)
        ax.set_ylim(0, 1.02)
        ax.set_xlabel("recall")
        ax.set_ylabel("precision")
        ax.set_title(f"query {q}", fontsize=9)
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7, loc="best")
    fig.tight_layout()
    _save(fig, path)


# --------------------------------------------------------------------------- examples


def example_queries(sim, gt, *, per_kind: int = EXAMPLES_PER_KIND) -> list[tuple[int, int, bool]]:
    """The example pairs of one method: ``(query, top-1 reference, correct)``, in query order.

    Rule: among the queries with at least one ground-truth match (those Recall@K
    evaluates), the first ``per_kind`` whose top-1 is correct and the first ``per_kind``
    whose top-1 is wrong. Early queries keep the events streamed to rebuild their
    frames short.

    Args:
      sim: (R, Q) similarity after all re-ranks.
      gt: (R, Q) bool ground truth.
    """
    sim, gt = np.asarray(sim), np.asarray(gt, bool)
    if sim.shape != gt.shape or sim.ndim != 2:
        raise EventGemError(f"similarity {sim.shape} and ground truth {gt.shape} must be the same (R, Q) shape")
    top = np.argmax(sim, axis=0)
    correct = gt[top, np.arange(sim.shape[1])]
    evaluated = gt.any(axis=0)
    picked = [q for flag in (True, False) for q in np.flatnonzero(evaluated & (correct == flag))[:per_kind]]
    return [(int(q), int(top[q]), bool(correct[q])) for q in sorted(picked)]


def _surface(frame: np.ndarray) -> np.ndarray:
    """An MCTS frame (H, W, C) shown as its per-pixel maximum over the channels (recency)."""
    return np.asarray(frame, np.float32).max(axis=-1)


def _pair_label(ex) -> str:
    return f"query {ex['query']} -> reference {ex['ref']} ({'correct' if ex['correct'] else 'wrong'} top-1)"


def plot_keypoint_matches(path, examples: list[dict], title: str) -> None:
    """Query and top-1 reference images side by side with the keypoint re-rank's matches.

    Each example: ``query``, ``ref``, ``correct``; ``image_q`` / ``image_r`` the (H, W)
    images the keypoints were found on, whose pixel (0, 0) is sensor pixel ``offset``
    (top, left); ``kp_q`` (nq, 2) / ``kp_r`` (nr, 2) keypoints in sensor (x, y) and
    ``valid_q`` / ``valid_r``; ``matches`` the pair's
    :class:`~eventgem_jax.rerank.pairs.KeypointMatches`, or None when the pair was not scored.
    Ratio-test matches are lines, green if a RANSAC inlier of the best homography, red if not.
    """
    plt = _pyplot()
    if not examples:
        raise EventGemError("plot_keypoint_matches needs at least one example")
    h, w = examples[0]["image_q"].shape
    gap = max(4, w // 40)
    fig, axes = plt.subplots(len(examples), 1, figsize=(9, 3.4 * len(examples)), squeeze=False)
    for ax, ex in zip(axes[:, 0], examples):
        top, left = ex["offset"]
        canvas = np.full((h, 2 * w + gap), np.nan, np.float32)
        canvas[:, :w], canvas[:, w + gap:] = ex["image_q"], ex["image_r"]
        ax.imshow(canvas, cmap="gray", vmin=0.0, vmax=1.0, interpolation="nearest")
        shift = np.array([left, top], np.float32)
        pq = np.asarray(ex["kp_q"], np.float32) - shift
        pr = np.asarray(ex["kp_r"], np.float32) - shift + np.array([w + gap, 0], np.float32)
        vq, vr = np.asarray(ex["valid_q"], bool), np.asarray(ex["valid_r"], bool)
        ax.scatter(pq[vq, 0], pq[vq, 1], s=3, c="gold", linewidths=0)
        ax.scatter(pr[vr, 0], pr[vr, 1], s=3, c="gold", linewidths=0)
        m = ex["matches"]
        if m is None:
            ax.set_title(f"{_pair_label(ex)}: outside the shortlist, not scored", fontsize=9)
        else:
            good, inl = np.asarray(m.good, bool), np.asarray(m.inliers, bool)
            for sel, colour in ((good & ~inl, OUTLIER_COLOUR), (inl, INLIER_COLOUR)):
                i = np.flatnonzero(sel)
                j = np.asarray(m.nn)[i]
                ax.plot(np.stack([pq[i, 0], pr[j, 0]]), np.stack([pq[i, 1], pr[j, 1]]), color=colour, lw=0.7)
            ax.set_title(f"{_pair_label(ex)}: {int(m.count)} inliers of {int(good.sum())} matches", fontsize=9)
        ax.set_xlim(-0.5, canvas.shape[1] - 0.5)
        ax.set_ylim(h - 0.5, -0.5)
        ax.set_axis_off()
    fig.suptitle(f"{title}: ratio-test matches, RANSAC inliers green, outliers red (keypoints gold)", fontsize=10)
    fig.tight_layout()
    _save(fig, path)


def plot_depth_examples(path, examples: list[dict], title: str) -> None:
    """Query and top-1 reference depth maps and the thumbnails the depth re-rank's SSIM compares.

    Each example: ``query``, ``ref``, ``correct``; ``depth_q`` / ``depth_r`` (H, W) metres;
    ``thumb_q`` / ``thumb_r`` (s, s) thumbnails; ``ssim`` and ``err`` (1 - SSIM, 1 when too
    few pixels are valid). Pixels <= 0 (invalid) are shown grey.
    """
    plt = _pyplot()
    if not examples:
        raise EventGemError("plot_depth_examples needs at least one example")
    fig = plt.figure(figsize=(12, 2.9 * len(examples)), layout="constrained")
    rows = fig.subfigures(len(examples), 1, squeeze=False)[:, 0]
    cmap = plt.get_cmap("magma_r").with_extremes(bad="0.6")
    for sub, ex in zip(rows, examples):
        axes = sub.subplots(1, 4, width_ratios=[1.4, 1.4, 1, 1])
        maps = [ex["depth_q"], ex["depth_r"], ex["thumb_q"], ex["thumb_r"]]
        valid = np.concatenate([np.asarray(a, np.float32)[np.asarray(a) > 0].ravel() for a in maps[:2]])
        vmax = float(np.percentile(valid, 99)) if valid.size else 1.0
        s = ex["thumb_q"].shape
        names = [f"query {ex['query']}", f"reference {ex['ref']}", f"query {s[0]}x{s[1]}",
                 f"reference {s[0]}x{s[1]}"]
        for ax, a, name in zip(axes, maps, names):
            a = np.asarray(a, np.float32)
            im = ax.imshow(np.ma.masked_less_equal(a, 0.0), cmap=cmap, vmin=0.0, vmax=max(vmax, 1e-6),
                           interpolation="nearest")
            ax.set_title(name, fontsize=8)
            ax.set_axis_off()
        sub.colorbar(im, ax=axes.tolist(), fraction=0.02, pad=0.01, label="depth (m)")
        sub.suptitle(f"{_pair_label(ex)}: SSIM {ex['ssim']:.3f} (err {ex['err']:.3f})", fontsize=9)
    fig.suptitle(f"{title}: depth maps (invalid grey) and the thumbnails compared by SSIM", fontsize=10)
    _save(fig, path)


def _keypoint_examples(pairs, data, frames, offset):

    kr, kq = data["kp_ref"], data["kp_qry"]
    out = []
    for q, r, ok in pairs:
        m = keypoint_pair(data["sim"], kr, kq, q, r, config=data["config"])
        out.append(dict(query=q, ref=r, correct=ok, image_q=_surface(frames["query"][q]),
                        image_r=_surface(frames["reference"][r]), offset=offset, kp_q=np.asarray(kq.keypoints[q]),
                        kp_r=np.asarray(kr.keypoints[r]), valid_q=np.asarray(kq.valid[q]),
                        valid_r=np.asarray(kr.valid[r]), matches=m))
    return out


def _depth_examples(pairs, data):


    cfg = RR.DepthRerankConfig()  # what eventgem_rank's depth re-rank uses
    out = []
    for q, r, ok in pairs:
        dq, dr = np.asarray(data["depth_qry"][q]), np.asarray(data["depth_ref"][r])
        tq, tr = (np.asarray(t) for t in RR.depth_thumbnails(jnp.stack([dq, dr]), config=cfg))
        ssim, err = RR.depth_ssim_thumb(tq, tr, config=cfg)
        out.append(dict(query=q, ref=r, correct=ok, depth_q=dq, depth_r=dr, thumb_q=tq, thumb_r=tr,
                        ssim=float(ssim), err=float(err)))
    return out


def write_example_figures(out_dir, gt, methods: dict, sources: dict, *, progress: bool = True) -> dict:
    """Writes ``matches_<method>.png`` and ``depth_<method>.png`` for the methods that carry examples.

    Args:
      out_dir: folder to write into.
      gt: (R, Q) bool ground truth.
      methods: ``{name: (similarity (R, Q) after all re-ranks, examples)}``; ``examples`` may
        hold ``keypoints``: {``sim`` (the similarity the keypoint re-rank started from),
        ``kp_ref``, ``kp_qry`` (:class:`~eventgem_jax.rerank.pairs.KeypointSet`), ``config``
        (:class:`~eventgem_jax.pipeline.runners.RankConfig`)} and ``depth``: {``depth_ref``,
        ``depth_qry`` (n, H, W) metres}.
      sources: ``{"reference" | "query": (event source factory, window keywords)}``, the
        keypoint stage's windowing; the example windows' MCTS images are rebuilt from them,
        one pass per traverse for all methods together.

    Returns:
      ``{"outputs": {file name: what it shows}, "examples": {method: [pair, ...]}}``, each
      pair ``{query, reference, correct}`` plus ``inliers`` and ``matches`` (ratio-test
      matches) as drawn, or ``ssim`` and ``err``, for results.json.
    """


    plans = {name: example_queries(sim, gt) for name, (sim, ex) in methods.items() if ex}
    need = {"query": set(), "reference": set()}
    for name, (_, ex) in methods.items():
        if "keypoints" in ex:
            for q, r, _ in plans[name]:
                need["query"].add(q)
                need["reference"].add(r)
    frames, offset = {}, None
    for side, wanted in need.items():
        if not wanted:
            continue
        factory, window_kw = sources[side]
        src = factory()
        offset = frame_offset(KEYPOINT_SPEC, src.height, src.width)
        idx = sorted(wanted)
        b = frames_at(src, KEYPOINT_SPEC, idx, progress=progress, **window_kw)
        frames[side] = dict(zip(idx, b.frames))
    written, record = {}, {}
    for name, (_, ex) in methods.items():
        if plans.get(name):
            record[name] = [dict(query=q, reference=r, correct=ok) for q, r, ok in plans[name]]
        if "keypoints" in ex and plans[name]:
            f = f"matches_{name}.png"
            drawn = _keypoint_examples(plans[name], ex["keypoints"], frames, offset)
            plot_keypoint_matches(os.path.join(out_dir, f), drawn, name)
            for rec, d in zip(record[name], drawn):
                m = d["matches"]
                rec.update(inliers=None if m is None else int(m.count),
                           matches=None if m is None else int(np.sum(m.good)))
            written[f] = (f"{name}: example queries (the first {EXAMPLES_PER_KIND} with a correct and the first "
                          f"{EXAMPLES_PER_KIND} with a wrong top-1) beside their top-1 reference: the MCTS images "
                          f"the keypoints were found on (maximum over channels), ratio-test keypoint matches, "
                          f"RANSAC inliers green, outliers red")
        if "depth" in ex and plans[name]:
            f = f"depth_{name}.png"
            drawn = _depth_examples(plans[name], ex["depth"])
            plot_depth_examples(os.path.join(out_dir, f), drawn, name)
            for rec, d in zip(record[name], drawn):
                rec.update(ssim=d["ssim"], err=d["err"])
            written[f] = (f"{name}: example queries (the first {EXAMPLES_PER_KIND} with a correct and the first "
                          f"{EXAMPLES_PER_KIND} with a wrong top-1): depth maps beside their top-1 reference's, and "
                          f"the 28x28 thumbnails whose masked SSIM the depth re-rank uses")
    return {"outputs": written, "examples": record}
