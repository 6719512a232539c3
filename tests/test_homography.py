"""Homography: DLT against OpenCV, RANSAC on synthetic data with known H, determinism, bad input."""

from __future__ import annotations

import functools

import cv2
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from eventgem_jax.rerank.homography import (
    homography_4pt,
    homography_lsq,
    ransac_homography,
    reprojection_error2,
    sample_indices,
    sample_is_good,
)


@functools.cache
def _ransac(num_hypotheses, batched=False):
    """One compiled RANSAC per budget (eager dispatch of its many small ops is slow on CPU)."""
    f = functools.partial(ransac_homography, num_hypotheses=num_hypotheses)
    return jax.jit(jax.vmap(f) if batched else f)


H_TRUE = np.array([[0.95, -0.12, 18.0], [0.10, 1.05, -9.0], [2e-4, -3e-4, 1.0]])


def _apply(h, p):
    q = np.c_[p, np.ones(len(p))] @ np.asarray(h, np.float64).T
    return q[:, :2] / q[:, 2:]


def _synthetic(seed, n=160, ratio=0.5, noise=0.5):
    rng = np.random.default_rng(seed)
    src = rng.uniform([0, 0], [320, 240], (n, 2))
    dst = _apply(H_TRUE, src)
    is_in = np.zeros(n, bool)
    is_in[rng.choice(n, int(ratio * n), replace=False)] = True
    dst = np.where(is_in[:, None], dst + rng.normal(0, noise, (n, 2)), rng.uniform([0, 0], [320, 240], (n, 2)))
    truth = np.linalg.norm(dst - _apply(H_TRUE, src), axis=1) <= 5.0
    return src.astype(np.float32), dst.astype(np.float32), truth


@pytest.mark.slow
def test_4pt_equals_opencv_perspective_transform():
    rng = np.random.default_rng(0)
    for _ in range(5):
        src = rng.uniform(0, 300, (4, 2)).astype(np.float32)
        dst = _apply(H_TRUE, src).astype(np.float32) + rng.normal(0, 3, (4, 2)).astype(np.float32)
        if not bool(sample_is_good(src, dst)):
            continue
        ref = cv2.getPerspectiveTransform(src, dst)
        h, ok = homography_4pt(jnp.asarray(src), jnp.asarray(dst))
        assert bool(ok)
        # Compared as maps (pixels), the meaningful scale: within 1e-2 px on the sample.
        np.testing.assert_allclose(_apply(np.asarray(h), src), _apply(ref, src), atol=1e-2)
        np.testing.assert_allclose(_apply(np.asarray(h), src), dst, atol=1e-2)


def test_lsq_equals_opencv_least_squares():
    rng = np.random.default_rng(1)
    src = rng.uniform(0, 300, (60, 2)).astype(np.float32)
    dst = (_apply(H_TRUE, src) + rng.normal(0, 1.0, (60, 2))).astype(np.float32)
    ref, _ = cv2.findHomography(src, dst, 0)
    h = np.asarray(jax.jit(homography_lsq)(jnp.asarray(src), jnp.asarray(dst), jnp.ones(60)))
    # OpenCV refines the DLT with Levenberg-Marquardt on the reprojection error, we stop at
    # the algebraic optimum: the two maps agree to a fraction of the 1 px noise.
    assert np.abs(_apply(h, src) - _apply(ref, src)).max() < 0.3


def test_sample_is_good_rejects_degenerate():
    sq = np.array([[0, 0], [100, 0], [100, 100], [0, 100]], np.float32)
    assert bool(sample_is_good(sq, sq + 5))
    collinear = np.array([[0, 0], [50, 0], [100, 0], [0, 100]], np.float32)
    assert not bool(sample_is_good(collinear, sq))
    assert not bool(sample_is_good(sq, collinear))
    dup = sq.copy()
    dup[3] = dup[0]
    assert not bool(sample_is_good(dup, sq))
    flipped = sq.copy()
    flipped[:, 0] *= -1  # mirror image: every triangle changes orientation
    assert not bool(sample_is_good(sq, flipped))


@pytest.mark.slow
def test_sample_indices_distinct_and_uniform():
    mask = np.zeros(30, bool)
    mask[[2, 5, 6, 11, 17, 23, 29]] = True
    idx, ok = sample_indices(jax.random.key(0), jnp.asarray(mask), 20000, 4)
    idx = np.asarray(idx)
    assert np.asarray(ok).all()
    assert set(idx.ravel()) <= set(np.flatnonzero(mask))
    assert all(len(set(r)) == 4 for r in idx)
    freq = np.bincount(idx.ravel(), minlength=30)[mask] / idx.size
    np.testing.assert_allclose(freq, 1 / 7, atol=0.01)


@pytest.mark.slow
@pytest.mark.parametrize("ratio", [0.3, 0.5, 0.8])
def test_ransac_recovers_known_homography(ratio):
    src, dst, truth = _synthetic(int(ratio * 10), ratio=ratio)
    h, inl, count = _ransac(1000)(jax.random.key(0), src, dst, np.ones(len(src), bool))
    inl = np.asarray(inl)
    assert int(count) == inl.sum()
    assert (inl & truth).sum() >= 0.97 * truth.sum() and (inl & ~truth).sum() <= 2
    # The refined model maps the image within a pixel of the true homography.
    grid = np.stack(np.meshgrid(np.linspace(0, 320, 9), np.linspace(0, 240, 7)), -1).reshape(-1, 2)
    assert np.abs(_apply(np.asarray(h), grid) - _apply(H_TRUE, grid)).max() < 1.0
    # OpenCV's RANSAC and USAC_FAST find the same inlier set up to a couple of points.
    for method, iters in ((cv2.RANSAC, 2000), (cv2.USAC_FAST, 100)):
        _, m = cv2.findHomography(src, dst, method, 5.0, maxIters=iters)
        if ratio >= 0.5 or method == cv2.RANSAC:
            assert abs(int(m.sum()) - int(count)) <= 2


@pytest.mark.slow
def test_low_inlier_ratio_needs_budget():
    """At 20 % inliers 100 hypotheses rarely find the model; 1000 usually do."""
    cases = [_synthetic(100 + seed, ratio=0.2) for seed in range(10)]
    src, dst, truth = (np.stack(a) for a in zip(*cases))
    keys = jax.random.split(jax.random.key(0), 10)
    found = {}
    for b in (100, 1000):
        _, inl, _ = _ransac(b, True)(keys, src, dst, np.ones(src.shape[:2], bool))
        found[b] = int(((np.asarray(inl) & truth).sum(1) >= 0.9 * truth.sum(1)).sum())
    assert found[1000] >= 5 and found[1000] > found[100], found


@pytest.mark.slow
def test_deterministic_and_jit_equals_eager():
    src, dst, _ = _synthetic(7, ratio=0.4)
    mask = np.ones(len(src), bool)
    args = (jax.random.key(3), src, dst, mask)
    a = ransac_homography(*args, num_hypotheses=200)  # eager
    b = _ransac(200)(*args)
    c = _ransac(200)(*args)
    assert int(a[2]) == int(b[2]) == int(c[2])
    np.testing.assert_array_equal(np.asarray(a[1]), np.asarray(c[1]))
    np.testing.assert_allclose(np.asarray(a[0]), np.asarray(c[0]), rtol=1e-4, atol=1e-6)


def test_reprojection_error():
    src = np.array([[10.0, 20.0], [0.0, 0.0]], np.float32)
    dst = _apply(H_TRUE, src).astype(np.float32) + np.array([[3.0, 4.0], [0.0, 0.0]], np.float32)
    np.testing.assert_allclose(np.asarray(reprojection_error2(jnp.asarray(H_TRUE, jnp.float32), src, dst)),
                               [25.0, 0.0], atol=1e-3)


@pytest.mark.slow
@pytest.mark.parametrize("case", ["empty_mask", "three_points", "collinear", "duplicates", "nan_points"])
def test_bad_input_gives_zero_inliers(case):
    rng = np.random.default_rng(9)
    src = rng.uniform(0, 300, (40, 2)).astype(np.float32)
    dst = (src + 3).astype(np.float32)
    mask = np.ones(40, bool)
    if case == "empty_mask":
        mask[:] = False
    elif case == "three_points":
        mask[3:] = False
    elif case == "collinear":
        src[:, 1] = 2 * src[:, 0] + 1
        dst = src + 3
    elif case == "duplicates":
        src[:] = src[0]
        dst[:] = dst[0]
    elif case == "nan_points":
        src[:] = np.nan
    h, inl, count = _ransac(64)(jax.random.key(0), src, dst, mask)
    assert int(count) == 0 and not np.asarray(inl).any()
    assert np.isfinite(np.asarray(h)).all()


@pytest.mark.slow
def test_vmap_over_pairs_matches_single():
    pairs = [_synthetic(20 + i, ratio=0.5) for i in range(3)]
    src = np.stack([p[0] for p in pairs])
    dst = np.stack([p[1] for p in pairs])
    keys = jax.random.split(jax.random.key(1), 3)
    mask = np.ones(src.shape[:2], bool)
    _, _, counts = _ransac(128, True)(keys, src, dst, mask)
    for i in range(3):
        _, _, c = _ransac(128)(keys[i], src[i], dst[i], mask[i])
        assert int(c) == int(counts[i])
