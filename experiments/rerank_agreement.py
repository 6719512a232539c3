"""Agreement of our keypoint re-rank with OpenCV, and what the RANSAC budget does.

Run from the repository root::

    PYTHONPATH=$PWD python experiments/rerank_agreement.py [--reps 25] [--out experiments/results]

Data (all from ``shared/data/superevent_examples/*/*/sg_matches/*.npz``, 4 sequences x 2
frames = 8 real SuperPoint keypoint sets, each cut to its 160 highest-scoring keypoints as
EventGeM keeps top k = 160):

* real pairs: every ordered pair of the 8 sets (same sequence = true, 4 x 2; across
  sequences = false, 48).
* a realistic shortlist test: each query (one of the 8 sets) gets 50 candidates:
  5 views of its true place (the other frame of its sequence, keeping a random 10-100 % of
  its keypoints, the rest of the 160 slots filled with keypoints of other sequences, like a
  partly overlapping view) and 45 false places (160 keypoints pooled from one or two sets of
  other sequences), with base distances uniform in [0.9, 1.3]. ``--reps`` shortlists per query.
* synthetic: 160 correspondences, a random perspective homography, Gaussian noise 1 px on
  the inliers, uniform outliers, inlier ratios 10-80 %.

Reported: mean absolute inlier-count difference and Spearman correlation against
``cv2.findHomography(..., cv2.USAC_FAST, 5.0, maxIters=100)`` (EventGeM) and ``cv2.RANSAC``
(2000 iterations), top-1 agreement after fusion, and on synthetic data the fraction of
true inliers recovered, for hypothesis budgets 100 / 300 / 1000.
"""

from __future__ import annotations

import argparse
import glob
import json
import os
import time

import cv2
import jax
import jax.numpy as jnp
import numpy as np
from scipy.stats import spearmanr

from eventgem_jax.rerank.fusion import fuse_inliers
from eventgem_jax.rerank.pairs import keypoint_inliers

SHARED = os.environ.get("EVENTGEM_SHARED", os.path.join(os.path.dirname(__file__), "..", "..", "shared"))
CAP = 160


def load_sets(shared=SHARED, cap=CAP):
    """The 8 real keypoint sets: list of (sequence, keypoints (m, 2), descriptors (m, 256)), top-cap by score."""
    out = []
    for f in sorted(glob.glob(os.path.join(shared, "data/superevent_examples/*/*/sg_matches/*.npz"))):
        seq = os.path.basename(os.path.dirname(os.path.dirname(f)))
        with np.load(f) as d:
            for s in "01":
                order = np.argsort(-d["scores" + s], kind="stable")[:cap]
                out.append((seq, d["keypoints" + s][order].astype(np.float32),
                            np.ascontiguousarray(d["descriptors" + s].T[order]).astype(np.float32)))
    return out


def pad(kp, desc, cap=CAP):
    n = len(kp)
    k = np.zeros((cap, 2), np.float32)
    d = np.zeros((cap, desc.shape[1]), np.float32)
    v = np.zeros((cap,), bool)
    k[:n], d[:n], v[:n] = kp, desc, True
    return k, d, v


def cv_inliers(kq, dq, kr, dr, method=cv2.USAC_FAST, iters=100, ratio=0.8, threshold=5.0):
    """EventGeM's per-candidate OpenCV scoring (reference facts, "Re-rank (offline)")."""
    if len(kq) < 4 or len(kr) < 4:
        return 0
    pairs = cv2.BFMatcher(cv2.NORM_L2).knnMatch(dq, dr, k=2)
    good = [p[0] for p in pairs if len(p) == 2 and p[0].distance < ratio * p[1].distance]
    if len(good) < 4:
        return 0
    src = np.float32([kq[m.queryIdx] for m in good])
    dst = np.float32([kr[m.trainIdx] for m in good])
    _, mask = cv2.findHomography(src, dst, method, threshold, maxIters=iters)
    return 0 if mask is None else int(mask.sum())


def build_shortlists(sets, reps, seed=0, k=50, n_true=5):
    """Shortlists: list of dicts(query=i, cands=[(kp, desc)], true=[bool], base=(k,))."""
    rng = np.random.default_rng(seed)
    seqs = [s[0] for s in sets]
    out = []
    for rep in range(reps):
        for i, (seq, _, _) in enumerate(sets):
            partner = next(j for j in range(len(sets)) if j != i and seqs[j] == seq)
            others = [j for j in range(len(sets)) if seqs[j] != seq]
            pool_kp = np.concatenate([sets[j][1] for j in others])
            pool_d = np.concatenate([sets[j][2] for j in others])
            cands, truth = [], []
            for _ in range(n_true):
                pk, pd = sets[partner][1], sets[partner][2]
                keep = rng.choice(len(pk), max(4, int(rng.uniform(0.1, 1.0) * len(pk))), replace=False)
                fill = rng.choice(len(pool_kp), CAP - len(keep), replace=False)
                kp = np.concatenate([pk[keep], pool_kp[fill]])
                de = np.concatenate([pd[keep], pool_d[fill]])
                perm = rng.permutation(len(kp))
                cands.append((kp[perm], de[perm]))
                truth.append(True)
            for _ in range(k - n_true):
                srcs = rng.choice(others, rng.integers(1, 3), replace=False)
                ck = np.concatenate([sets[j][1] for j in srcs])
                cd = np.concatenate([sets[j][2] for j in srcs])
                sel = rng.choice(len(ck), min(CAP, len(ck)), replace=False)
                cands.append((ck[sel], cd[sel]))
                truth.append(False)
            order = rng.permutation(k)
            out.append(dict(query=i, cands=[cands[o] for o in order], true=np.array(truth)[order],
                            base=rng.uniform(0.9, 1.3, k).astype(np.float32)))
    return out


def ours_batch(pairs_q, pairs_r, num_hypotheses, seed=0, chunk=500):
    """Our inlier counts for lists of padded (kp, desc, valid) tuples."""
    f = jax.jit(jax.vmap(lambda key, kq, dq, vq, kr, dr, vr: keypoint_inliers(
        key, kq, dq, vq, kr, dr, vr, num_hypotheses=num_hypotheses)))
    out = []
    key = jax.random.key(seed)
    for s in range(0, len(pairs_q), chunk):
        q = [np.stack(a) for a in zip(*pairs_q[s:s + chunk])]
        r = [np.stack(a) for a in zip(*pairs_r[s:s + chunk])]
        n = len(q[0])
        if n < chunk:  # keep one compiled shape
            q = [np.concatenate([a, np.repeat(a[-1:], chunk - n, 0)]) for a in q]
            r = [np.concatenate([a, np.repeat(a[-1:], chunk - n, 0)]) for a in r]
        keys = jax.random.split(jax.random.fold_in(key, s), chunk)
        out.append(np.asarray(f(keys, *q, *r))[:n])
    return np.concatenate(out)


def random_homography(rng, w=320, h=240):
    """A plausible view change: rotation +-10 deg, scale 0.8-1.2, shift +-30 px, perspective."""
    a = np.deg2rad(rng.uniform(-10, 10))
    s = rng.uniform(0.8, 1.2)
    hm = np.array([[s * np.cos(a), -s * np.sin(a), rng.uniform(-30, 30)],
                   [s * np.sin(a), s * np.cos(a), rng.uniform(-30, 30)],
                   [rng.uniform(-4e-4, 4e-4), rng.uniform(-4e-4, 4e-4), 1.0]])
    c = np.array([[1, 0, -w / 2], [0, 1, -h / 2], [0, 0, 1.0]])
    return np.linalg.inv(c) @ hm @ c


def synthetic_case(rng, ratio, n=CAP, noise=1.0):
    hm = random_homography(rng)
    src = rng.uniform([0, 0], [320, 240], (n, 2))
    p = np.c_[src, np.ones(n)] @ hm.T
    dst = p[:, :2] / p[:, 2:]
    is_in = np.zeros(n, bool)
    is_in[rng.choice(n, int(round(ratio * n)), replace=False)] = True
    dst = np.where(is_in[:, None], dst + rng.normal(0, noise, (n, 2)), rng.uniform([0, 0], [320, 240], (n, 2)))
    # An outlier that lands within 5 px of its true image is a true inlier too.
    err = np.linalg.norm(dst - p[:, :2] / p[:, 2:], axis=1)
    return src.astype(np.float32), dst.astype(np.float32), err <= 5.0, hm


def synthetic_study(budgets, ratios=(0.1, 0.15, 0.2, 0.3, 0.5, 0.8), per=60, seed=0):
    from eventgem_jax.rerank.homography import ransac_homography

    rng = np.random.default_rng(seed)
    rows = []
    fns = {b: jax.jit(jax.vmap(lambda k, s, d, m, b=b: ransac_homography(k, s, d, m, num_hypotheses=b)))
           for b in budgets}
    for ratio in ratios:
        cases = [synthetic_case(rng, ratio) for _ in range(per)]
        src = np.stack([c[0] for c in cases])
        dst = np.stack([c[1] for c in cases])
        tru = np.stack([c[2] for c in cases])
        row = dict(inlier_ratio=ratio, true_inliers_mean=float(tru.sum(1).mean()))

        def score(found, hs=None):
            rec = (found & tru).sum(1) / np.maximum(tru.sum(1), 1)
            return dict(recall_mean=float(rec.mean()), success=float((rec >= 0.9).mean()),
                        count_mean=float(found.sum(1).mean()))

        for name, method, iters in (("usac_fast_100", cv2.USAC_FAST, 100), ("ransac_2000", cv2.RANSAC, 2000)):
            found = []
            for s, d in zip(src, dst):
                _, m = cv2.findHomography(s, d, method, 5.0, maxIters=iters)
                found.append(np.zeros(len(s), bool) if m is None else m.ravel().astype(bool))
            row[name] = score(np.stack(found))
        for b, f in fns.items():
            keys = jax.random.split(jax.random.key(seed), per)
            _, inl, _ = f(keys, src, dst, np.ones(src.shape[:2], bool))
            row[f"ours_{b}"] = score(np.asarray(inl))
        rows.append(row)
    return rows


def shortlist_study(sets, reps, budgets, n_true):
    """Agreement statistics on the realistic shortlists (see the module docstring)."""
    lists = build_shortlists(sets, reps, n_true=n_true)
    qs, rs, truth, base = [], [], [], []
    for sl in lists:
        a = sets[sl["query"]]
        for c in sl["cands"]:
            qs.append(pad(a[1], a[2]))
            rs.append(pad(*c))
        truth.append(sl["true"])
        base.append(sl["base"])
    truth, base = np.array(truth), np.array(base)
    cand = [(sets[sl["query"]][1], sets[sl["query"]][2], c) for sl in lists for c in sl["cands"]]
    t0 = time.perf_counter()
    usac = np.array([cv_inliers(kq, dq, c[0], c[1]) for kq, dq, c in cand])
    t_usac = time.perf_counter() - t0
    ransac = np.array([cv_inliers(kq, dq, c[0], c[1], cv2.RANSAC, 2000) for kq, dq, c in cand])
    # OpenCV's own noise floor: USAC_FAST on the same pairs with the query keypoints (hence
    # the correspondences) in another order, i.e. another random sample sequence.
    rng = np.random.default_rng(1)
    perm = [rng.permutation(len(kq)) for kq, _, _ in cand]
    usac_perm = np.array([cv_inliers(kq[p], dq[p], c[0], c[1]) for (kq, dq, c), p in zip(cand, perm)])
    shape = truth.shape
    usac, ransac, usac_perm = usac.reshape(shape), ransac.reshape(shape), usac_perm.reshape(shape)
    rows = np.arange(shape[0])

    def top1(counts):
        return np.argmin(np.asarray(fuse_inliers(jnp.asarray(base), jnp.asarray(counts))), axis=1)

    def versus(o, ref):
        return dict(mad=float(np.abs(o - ref).mean()),
                    mad_true_places=float(np.abs(o - ref)[truth].mean()),
                    spearman=float(spearmanr(o.ravel(), ref.ravel()).statistic),
                    spearman_true_places=float(spearmanr(o[truth], ref[truth]).statistic),
                    top1_agree=float((top1(o) == top1(ref)).mean()))

    sh = dict(n_queries=int(shape[0]), k=int(shape[1]), n_true=n_true, opencv_usac_loop_s=t_usac,
              recall1_base=float(truth[rows, np.argmin(base, 1)].mean()),
              recall1_usac=float(truth[rows, top1(usac)].mean()),
              recall1_ransac2000=float(truth[rows, top1(ransac)].mean()),
              usac_true_place_mean=float(usac[truth].mean()),
              ransac2000_true_place_mean=float(ransac[truth].mean()),
              usac_vs_usac_permuted=versus(usac_perm, usac),
              ransac2000_vs_usac=versus(ransac, usac))
    for b in budgets:
        o = ours_batch(qs, rs, b).reshape(shape)
        sh[f"ours_{b}"] = dict(vs_usac=versus(o, usac), vs_ransac2000=versus(o, ransac),
                               recall1=float(truth[rows, top1(o)].mean()),
                               true_place_mean=float(o[truth].mean()))
    return sh


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--reps", type=int, default=25)
    ap.add_argument("--budgets", type=int, nargs="+", default=[100, 300, 1000])
    ap.add_argument("--out", default=os.path.join(os.path.dirname(__file__), "results"))
    args = ap.parse_args()
    os.makedirs(args.out, exist_ok=True)
    cv2.setRNGSeed(0)
    sets = load_sets()
    report = dict(budgets=args.budgets)

    # Real pairs (56 ordered pairs of the 8 sets).
    qs, rs, ref_u, ref_r, same = [], [], [], [], []
    for i, a in enumerate(sets):
        for j, b in enumerate(sets):
            if i == j:
                continue
            qs.append(pad(a[1], a[2]))
            rs.append(pad(b[1], b[2]))
            ref_u.append(cv_inliers(a[1], a[2], b[1], b[2]))
            ref_r.append(cv_inliers(a[1], a[2], b[1], b[2], cv2.RANSAC, 2000))
            same.append(a[0] == b[0])
    ref_u, ref_r, same = np.array(ref_u), np.array(ref_r), np.array(same)
    real = dict(n_pairs=len(same), n_true=int(same.sum()), usac_true=ref_u[same].tolist(),
                ransac_true=ref_r[same].tolist(), usac_false_max=int(ref_u[~same].max()))
    for b in args.budgets:
        o = ours_batch(qs, rs, b, chunk=56)
        real[f"ours_{b}"] = dict(true=o[same].tolist(), false_max=int(o[~same].max()),
                                 mad_vs_usac=float(np.abs(o - ref_u).mean()),
                                 spearman_vs_usac=float(spearmanr(o, ref_u).statistic))
    report["real_pairs"] = real

    report["shortlists_5_true_views"] = shortlist_study(sets, args.reps, args.budgets, 5)
    report["shortlists_1_true_view"] = shortlist_study(sets, args.reps, args.budgets, 1)

    report["synthetic"] = synthetic_study(args.budgets)
    path = os.path.join(args.out, "rerank_agreement.json")
    with open(path, "w") as f:
        json.dump(report, f, indent=1)
    print(json.dumps(report, indent=1))
    print("wrote", path)


if __name__ == "__main__":
    main()
