"""Re-ranking: keypoint inliers vs OpenCV on real SuperPoint sets, fusion, depth SSIM vs
skimage / OpenCV / the golden EventGeM-D fixture, jit, bad input."""

from __future__ import annotations

import functools
import importlib.util
import pathlib

import cv2
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import shared_path
from scipy.stats import spearmanr

from eventgem_jax.errors import EventGemError
from eventgem_jax.frames.resize import area_resize
from eventgem_jax.rerank.fusion import (
    DepthRerankConfig,
    KeypointRerankConfig,
    depth_ssim,
    depth_ssim_thumb,
    depth_thumbnails,
    fuse_depth,
    fuse_inliers,
    masked_percentile,
    rerank_depth,
    rerank_depth_thumbs,
    rerank_keypoints,
    shortlist,
    ssim_map,
)
from eventgem_jax.rerank.pairs import KeypointSet, keypoint_inliers

EXP = pathlib.Path(__file__).resolve().parents[1] / "experiments" / "rerank_agreement.py"


@functools.lru_cache(maxsize=1)
def _exp():
    spec = importlib.util.spec_from_file_location("rerank_agreement", EXP)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


@functools.lru_cache(maxsize=1)
def _sets():
    return _exp().load_sets(str(shared_path()))


@functools.cache
def _pairs_fn(num_hypotheses=1000):
    return jax.jit(jax.vmap(functools.partial(keypoint_inliers, num_hypotheses=num_hypotheses)))


def _ours(qs, rs, seed=0, num_hypotheses=1000):
    q = [np.stack(a) for a in zip(*qs)]
    r = [np.stack(a) for a in zip(*rs)]
    keys = jax.random.split(jax.random.key(seed), len(qs))
    return np.asarray(_pairs_fn(num_hypotheses)(keys, *q, *r))


# --------------------------------------------------------------------------- keypoints


@pytest.mark.slow
def test_real_pairs_agree_with_opencv_usac_fast():
    """56 ordered pairs of the 8 real sets: 8 true (same sequence), 48 false."""
    e = _exp()
    sets = _sets()
    qs, rs, ref, same = [], [], [], []
    for i, a in enumerate(sets):
        for j, b in enumerate(sets):
            if i != j:
                qs.append(e.pad(a[1], a[2]))
                rs.append(e.pad(b[1], b[2]))
                ref.append(e.cv_inliers(a[1], a[2], b[1], b[2]))
                same.append(a[0] == b[0])
    ours, ref, same = _ours(qs, rs), np.array(ref), np.array(same)
    assert (ours[~same] == 0).all() and (ref[~same] == 0).all()
    assert (ours[same] >= 30).all()
    assert np.abs(ours - ref).mean() <= 1.0
    assert np.abs(ours[same] - ref[same]).max() <= 5
    assert spearmanr(ours, ref).statistic >= 0.95


@pytest.mark.slow
def test_shortlist_rerank_agrees_with_opencv():
    """A small version of experiments/rerank_agreement.py (8 queries x 50 candidates)."""
    e = _exp()
    sets = _sets()
    lists = e.build_shortlists(sets, 1, seed=5)
    qs, rs, ref = [], [], []
    for sl in lists:
        a = sets[sl["query"]]
        for c in sl["cands"]:
            qs.append(e.pad(a[1], a[2]))
            rs.append(e.pad(*c))
            ref.append(e.cv_inliers(a[1], a[2], c[0], c[1]))
    shape = (len(lists), 50)
    ours, ref = _ours(qs, rs).reshape(shape), np.array(ref).reshape(shape)
    truth = np.stack([sl["true"] for sl in lists])
    base = jnp.asarray(np.stack([sl["base"] for sl in lists]))
    top_ours = np.argmin(np.asarray(fuse_inliers(base, jnp.asarray(ours))), 1)
    top_ref = np.argmin(np.asarray(fuse_inliers(base, jnp.asarray(ref))), 1)
    rows = np.arange(shape[0])
    assert truth[rows, top_ours].all() and truth[rows, top_ref].all()
    assert np.abs(ours - ref)[truth].mean() <= 2.0
    assert spearmanr(ours[truth], ref[truth]).statistic >= 0.95


def _db(rng, m, n=24, d=16):
    kp = rng.uniform(0, 200, (m, n, 2)).astype(np.float32)
    desc = rng.normal(size=(m, n, d)).astype(np.float32)
    desc /= np.linalg.norm(desc, axis=-1, keepdims=True)
    return kp, desc, np.ones((m, n), bool)


def _warp(kp, shift=(7.0, -4.0)):
    return (kp + np.float32(shift)).astype(np.float32)


CFG = KeypointRerankConfig(num_hypotheses=128)


def _planted_db():
    """8 references of 24 keypoints; reference 4 + r holds 6 + 4 r keypoints of query r, shifted."""
    rng = np.random.default_rng(1)
    kp, desc, valid = _db(rng, 8)
    for r in range(4):
        kp[4 + r, : 6 + 4 * r], desc[4 + r, : 6 + 4 * r] = _warp(kp[r, : 6 + 4 * r]), desc[r, : 6 + 4 * r]
    return KeypointSet(kp, desc, valid), KeypointSet(kp[:4], desc[:4], valid[:4])


@pytest.mark.slow
def test_rerank_keypoints_fuses_and_sorts():
    refs, query = _planted_db()
    idx = np.array([[0, 7, 5, 2], [4, 5, 6, 7], [6, 1, 3, 4], [7, 6, 5, 4]], np.int32)
    dist = np.random.default_rng(2).uniform(0.5, 1.0, (4, 4)).astype(np.float32)
    new_idx, new_dist, inl = rerank_keypoints(jax.random.key(0), idx, dist, query, refs, config=CFG,
                                              return_inliers=True)
    inl = np.asarray(inl)
    planted = np.where(idx == 4 + np.arange(4)[:, None], 6 + 4 * np.arange(4)[:, None], 0)
    planted[0, 0] = 24  # query 0 against itself
    np.testing.assert_array_equal(inl, planted)
    exp = np.where(inl > 0, dist - 0.05 * inl, dist)
    for q in range(4):
        order = np.argsort(exp[q], kind="stable")
        np.testing.assert_array_equal(np.asarray(new_idx)[q], idx[q, order])
        np.testing.assert_allclose(np.asarray(new_dist)[q], exp[q, order], rtol=1e-6)
    # Deterministic for a key.
    again = rerank_keypoints(jax.random.key(0), idx, dist, query, refs, config=CFG)
    np.testing.assert_array_equal(np.asarray(again[0]), np.asarray(new_idx))


@pytest.mark.slow
def test_batched_rerank_equals_per_pair():
    refs, query = _planted_db()
    idx = np.array([[4, 5, 6, 7]] * 4, np.int32)
    _, _, inl = rerank_keypoints(jax.random.key(2), idx, np.ones((4, 4), np.float32), query, refs, config=CFG,
                                 return_inliers=True)
    single = jax.jit(functools.partial(keypoint_inliers, num_hypotheses=CFG.num_hypotheses))
    for q in range(4):
        for c in range(4):
            r = idx[q, c]
            got = single(jax.random.key(9), query.keypoints[q], query.descriptors[q], query.valid[q],
                         refs.keypoints[r], refs.descriptors[r], refs.valid[r])
            assert int(got) == int(inl[q, c]) == (6 + 4 * q if c == q else 0)


def test_fuse_inliers_and_shortlist():
    d = jnp.array([[1.0, 0.7, 0.9]])
    np.testing.assert_allclose(np.asarray(fuse_inliers(d, jnp.array([[0, 10, 2]]))), [[1.0, 0.2, 0.8]], rtol=1e-6)
    np.testing.assert_allclose(np.asarray(fuse_inliers(d, jnp.array([[4, 0, 0]]), alpha=0.1)), [[0.6, 0.7, 0.9]],
                               rtol=1e-6)
    idx, dist = shortlist(jnp.array([[0.3, 0.1, 0.5, 0.2]]), 3)
    np.testing.assert_array_equal(np.asarray(idx), [[1, 3, 0]])
    with pytest.raises(EventGemError):
        shortlist(jnp.zeros(4), 2)


@pytest.mark.slow
@pytest.mark.parametrize("case", ["empty", "all_invalid", "nan_desc", "duplicates", "collinear", "three_kp",
                                  "nan_kp"])
def test_keypoint_inliers_bad_input(case):
    rng = np.random.default_rng(3)
    kp, desc, valid = _db(rng, 1, n=20)
    kq, dq, vq = kp[0], desc[0], valid[0]
    kr, dr, vr = _warp(kq), dq.copy(), vq.copy()
    if case == "empty":
        kq, dq, vq = kq[:0], dq[:0], vq[:0]
    elif case == "all_invalid":
        vr[:] = False
    elif case == "nan_desc":
        dq[:] = np.nan
    elif case == "duplicates":
        kq[:] = kq[0]
        kr[:] = kr[0]
    elif case == "collinear":
        kq[:, 1] = 0.5 * kq[:, 0] + 3
        kr = _warp(kq)
    elif case == "three_kp":
        vq[3:] = False
    elif case == "nan_kp":
        kq[:] = np.nan
    count = _single64(jax.random.key(0), kq, dq, vq, kr, dr, vr)
    assert int(count) == 0


_single64 = jax.jit(functools.partial(keypoint_inliers, num_hypotheses=64))


def test_rerank_keypoints_rejects_bad_shapes():
    rng = np.random.default_rng(5)
    kp, desc, valid = _db(rng, 3)
    refs = KeypointSet(kp, desc, valid)
    q = KeypointSet(kp[:1], desc[:1], valid[:1])
    key = jax.random.key(0)
    with pytest.raises(EventGemError, match="queries"):
        rerank_keypoints(key, np.zeros((2, 2), np.int32), np.zeros((2, 2), np.float32), q, refs)
    with pytest.raises(EventGemError, match=r"\(queries, k\)"):
        rerank_keypoints(key, np.zeros((1, 2), np.int32), np.zeros((1, 3), np.float32), q, refs)
    with pytest.raises(EventGemError, match="descriptor sizes"):
        rerank_keypoints(key, np.zeros((1, 2), np.int32), np.zeros((1, 2), np.float32),
                         KeypointSet(kp[:1], desc[:1, :, :8], valid[:1]), refs)
    with pytest.raises(EventGemError, match="lie in"):
        rerank_keypoints(key, np.array([[0, 3]], np.int32), np.zeros((1, 2), np.float32), q, refs)


# --------------------------------------------------------------------------- depth


@pytest.mark.parametrize("hw,out", [((240, 346), (28, 28)), ((260, 346), (28, 28)), ((100, 37), (28, 28)),
                                    ((56, 84), (28, 28)), ((240, 346), (60, 50))])
def test_area_resize_equals_opencv_inter_area(hw, out):
    x = np.random.default_rng(hw[0]).uniform(0.1, 80, hw).astype(np.float32)
    ref = cv2.resize(x, (out[1], out[0]), interpolation=cv2.INTER_AREA)
    ours = np.asarray(jax.jit(area_resize, static_argnums=1)(x, out))
    # Same weights; OpenCV sums in another order: float32 rounding only.
    np.testing.assert_allclose(ours, ref, rtol=2e-6, atol=0)


def test_masked_percentile_equals_numpy():
    rng = np.random.default_rng(0)
    x = rng.normal(size=(28, 28)).astype(np.float32)
    for frac in (1.0, 0.5, 0.2):
        m = rng.random((28, 28)) < frac
        for q in (1.0, 50.0, 99.0):
            np.testing.assert_allclose(float(masked_percentile(x, m, q)), np.percentile(x[m].astype(np.float64), q),
                                       rtol=1e-6, atol=1e-6)


def _skimage_depth_err(dq, dr):
    """EventGeM-D ``_compute_robust_depth_distance`` with the libraries it uses (float64 SSIM)."""
    from skimage.metrics import structural_similarity

    q = cv2.resize(dq.astype(np.float32), (28, 28), interpolation=cv2.INTER_AREA)
    r = cv2.resize(dr.astype(np.float32), (28, 28), interpolation=cv2.INTER_AREA)
    m = (q > 0) & (r > 0)
    if m.sum() < 100:
        return 1.0, None

    def norm(d):
        v1, v99 = np.percentile(d[m], [1, 99])
        return np.clip((d - v1) / (v99 - v1), 0, 1)

    _, s = structural_similarity(norm(r), norm(q), full=True, data_range=1.0, win_size=7)
    return 1.0 - s[m].mean(), s


def _depth_pair(seed, holes=0.0, shape=(240, 346)):
    rng = np.random.default_rng(seed)
    yy, xx = np.mgrid[: shape[0], : shape[1]] / 40.0
    base = 5 + 3 * np.sin(xx + rng.uniform(0, 6)) * np.cos(yy)
    dq = (base + rng.normal(0, 0.3, shape)).astype(np.float32)
    dr = (base + 0.8 * np.sin(2 * xx) + rng.normal(0, 0.3, shape)).astype(np.float32)
    if holes:
        dq[rng.random(shape) < holes] = 0
        dr[:, : int(holes * shape[1])] = 0
    return dq, dr


def test_ssim_map_equals_skimage():
    from skimage.metrics import structural_similarity

    rng = np.random.default_rng(1)
    for _ in range(3):
        x = rng.random((28, 28))
        y = np.clip(x + rng.normal(0, 0.2, (28, 28)), 0, 1)
        _, ref = structural_similarity(x, y, full=True, data_range=1.0, win_size=7)
        ours = np.asarray(jax.jit(ssim_map)(x.astype(np.float32), y.astype(np.float32)))
        assert np.abs(ours - ref).max() < 5e-6


@pytest.mark.parametrize("seed,holes", [(0, 0.0), (1, 0.3), (2, 0.6)])
def test_depth_ssim_equals_reference_pipeline(seed, holes):
    dq, dr = _depth_pair(seed, holes)
    ref_err, _ = _skimage_depth_err(dq, dr)
    ssim, err = jax.jit(depth_ssim)(dq, dr)
    assert abs(float(err) - ref_err) < 2e-5
    assert abs(float(ssim) - (1 - ref_err)) < 2e-5


@pytest.mark.golden
def test_depth_golden_fixture():
    p = shared_path("golden", "depthanyevent", "cases.npz")
    with np.load(p) as g:
        g = {k: g[k] for k in g.files}
    d28 = np.asarray(area_resize(g["depth_u16_w1"].astype(np.float32), (28, 28)))
    np.testing.assert_allclose(d28, g["depth28_w1"], rtol=2e-6)
    m = g["ssim_mask"]
    for name, i in (("depth28_w1", 0), ("depth28_w2", 2)):
        np.testing.assert_allclose([float(masked_percentile(g[name], m, 1.0)), float(masked_percentile(g[name], m, 99.0))],
                                   g["ssim_percentiles"][i:i + 2], rtol=1e-6)
    s = np.asarray(ssim_map(g["ssim_norm_w1"].astype(np.float32), g["ssim_norm_w2"].astype(np.float32)))
    assert np.abs(s - g["ssim_map"]).max() < 1e-6
    ssim_t, err_t = depth_ssim_thumb(g["depth28_w1"], g["depth28_w2"])
    ssim, err = depth_ssim(g["depth_u16_w1"].astype(np.float32), g["depth_u16_w2"].astype(np.float32))
    for sv, ev in ((ssim_t, err_t), (ssim, err)):
        assert abs(float(sv) - float(g["ssim_masked_mean"])) < 1e-6
        assert abs(float(ev) - float(g["ssim_err"])) < 1e-6
    adj = float(fuse_depth(jnp.float32(0.0), err))
    assert abs(adj - float(g["ssim_adjustment"])) < 1e-6


@pytest.mark.parametrize("case", ["constant", "few_valid", "all_zero", "nan", "inf"])
def test_depth_bad_input(case):
    dq, dr = _depth_pair(4)
    if case == "constant":
        dq[:] = 3.0
    elif case == "few_valid":
        dq[:] = 0
        dq[:60, :60] = 5  # ~ 7x5 valid thumbnail pixels < 100
    elif case == "all_zero":
        dq[:] = 0
    elif case == "nan":
        dq[:] = np.nan
    elif case == "inf":
        dr[:] = np.inf
    ssim, err = depth_ssim(dq, dr, config=DepthRerankConfig(constant="invalid"))
    assert float(err) == 1.0 and float(ssim) == 0.0
    if case != "constant":  # the authors' rule differs only for a constant map
        assert float(depth_ssim(dq, dr)[1]) == 1.0


def test_constant_depth_maps_as_the_authors_normalise_them():
    """normalize_depth divides by 1 when p99 <= p1: two constant maps are finite, err 0; a constant
    against a varying map gets the SSIM of its (all-zero) normalisation, as skimage computes it."""
    from skimage.metrics import structural_similarity

    _, dr = _depth_pair(4, shape=(224, 224))
    # 224 = 8 x 28: OpenCV's INTER_AREA keeps a constant map exactly constant (at 240x346 its float32
    # weights leave a few-ulp ripple, which the authors' code would divide by its own span).
    c2, c4 = np.full((224, 224), 2.0, np.float32), np.full((224, 224), 4.0, np.float32)
    for a, b in ((c2, c4), (c2, dr)):
        ssim, err = depth_ssim(a, b)
        q = cv2.resize(a, (28, 28), interpolation=cv2.INTER_AREA)
        r = cv2.resize(b, (28, 28), interpolation=cv2.INTER_AREA)
        m = (q > 0) & (r > 0)

        def norm(d):
            v1, v99 = np.percentile(d[m], [1, 99])
            return np.clip((d - v1) / (v99 - v1 if v99 > v1 else 1.0), 0, 1)

        _, s = structural_similarity(norm(r), norm(q), full=True, data_range=1.0, win_size=7)
        assert np.isfinite(float(err)) and abs(float(err) - (1.0 - s[m].mean())) < 1e-5
    assert float(depth_ssim(c2, c4)[1]) == pytest.approx(0.0, abs=1e-6)
    assert float(depth_ssim(c2, c4, config=DepthRerankConfig(constant="invalid"))[1]) == 1.0


@pytest.mark.slow
def test_rerank_depth_fuses_and_sorts():
    maps = np.stack([_depth_pair(s)[k] for s in range(3) for k in range(2)])
    thumbs_err = []
    idx = np.array([[1, 2, 3], [0, 4, 5]], np.int32)
    dist = np.array([[0.5, 0.45, 0.52], [0.3, 0.31, 0.32]], np.float32)
    q = maps[[0, 1]]
    new_idx, new_dist, err = rerank_depth(idx, dist, q, maps, return_err=True)
    err = np.asarray(err)
    for a in range(2):
        for b in range(3):
            e_ref, _ = _skimage_depth_err(q[a], maps[idx[a, b]])
            thumbs_err.append(abs(err[a, b] - e_ref))
    assert max(thumbs_err) < 2e-5
    exp = np.where(err < 0.7, dist - 0.15 * np.exp(-err / 0.3), dist)
    for a in range(2):
        order = np.argsort(exp[a], kind="stable")
        np.testing.assert_array_equal(np.asarray(new_idx)[a], idx[a, order])
        np.testing.assert_allclose(np.asarray(new_dist)[a], exp[a, order], rtol=1e-5)
    # The thumbnails path gives the very same result as the maps.
    t = rerank_depth_thumbs(idx, dist, depth_thumbnails(q), depth_thumbnails(maps), return_err=True)
    for got, want in zip(t, (new_idx, new_dist, err)):
        np.testing.assert_array_equal(np.asarray(got), np.asarray(want))


def test_depth_jit_equals_eager_and_bad_shapes():
    dq, dr = _depth_pair(5, 0.2)
    e = depth_ssim(dq, dr)
    j = jax.jit(depth_ssim)(dq, dr)
    np.testing.assert_allclose(np.asarray(e), np.asarray(j), atol=1e-6)
    with pytest.raises(EventGemError):
        rerank_depth(np.zeros((1, 2), np.int32), np.zeros((1, 2), np.float32), dq, np.stack([dr, dr]))
    with pytest.raises(EventGemError, match="lie in"):
        rerank_depth(np.array([[0, 2]], np.int32), np.zeros((1, 2), np.float32), dq[None], np.stack([dr, dr]))
    with pytest.raises(EventGemError, match=r"\(q, 28, 28\) query"):  # maps, not thumbnails
        rerank_depth_thumbs(np.zeros((1, 2), np.int32), np.zeros((1, 2), np.float32), dq[None], np.stack([dr, dr]))
    with pytest.raises(EventGemError):
        area_resize(jnp.zeros((10, 10)), (28, 28))
    assert DepthRerankConfig() == DepthRerankConfig() and hash(DepthRerankConfig())
