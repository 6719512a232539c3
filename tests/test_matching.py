"""Ratio-test matching: OpenCV BFMatcher reference on real SuperPoint sets, jit, bad input."""

from __future__ import annotations

import glob

import cv2
import jax
import numpy as np
import pytest
from conftest import shared_path

from eventgem_jax.rerank.matching import (
    crosscheck_distance,
    crosscheck_distances,
    crosscheck_matches,
    l2_distances,
    ratio_test_matches,
)


def _real_sets():
    root = shared_path("data", "superevent_examples")
    out = []
    for f in sorted(glob.glob(str(root / "*/*/sg_matches/*.npz"))):
        with np.load(f) as d:
            out.append((np.ascontiguousarray(d["descriptors0"].T), np.ascontiguousarray(d["descriptors1"].T)))
    assert out, "no sg_matches files"
    return out


def _pad(d, n):
    out = np.zeros((n, d.shape[1]), np.float32)
    out[: len(d)] = d
    v = np.zeros(n, bool)
    v[: len(d)] = True
    return out, v


def test_ratio_test_equals_opencv_bfmatcher_on_real_sets():
    """Same good set (and same nearest neighbour for every good match) as knnMatch k=2 + Lowe 0.8."""
    sets = _real_sets()
    cap = 400
    f = jax.jit(ratio_test_matches)
    for dq, dr in [(a, b) for a, b in sets] + [(sets[0][0], sets[1][1])]:
        pq, vq = _pad(dq, cap)
        pr, vr = _pad(dr, cap)
        nn, good = (np.asarray(a) for a in f(pq, vq, pr, vr))
        ref = {}
        for p in cv2.BFMatcher(cv2.NORM_L2).knnMatch(dq, dr, k=2):
            if len(p) == 2 and p[0].distance < 0.8 * p[1].distance:
                ref[p[0].queryIdx] = p[0].trainIdx
        assert set(np.flatnonzero(good)) == set(ref)
        assert all(nn[i] == j for i, j in ref.items())


@pytest.mark.slow
def test_mutual_matches_numpy_loop():
    rng = np.random.default_rng(1)
    dq = rng.normal(size=(30, 16)).astype(np.float32)
    dr = np.concatenate([dq[:20] + 0.05 * rng.normal(size=(20, 16)), rng.normal(size=(15, 16))]).astype(np.float32)
    vq, vr = np.ones(30, bool), np.ones(35, bool)
    nn, good = ratio_test_matches(dq, vq, dr, vr, mutual=True)
    d = np.linalg.norm(dq[:, None] - dr[None], axis=-1)
    exp = []
    for i in range(30):
        o = np.argsort(d[i])
        if d[i, o[0]] < 0.8 * d[i, o[1]] and np.argmin(d[:, o[0]]) == i:
            exp.append(i)
    assert list(np.flatnonzero(np.asarray(good))) == exp
    # The |q|^2 + |r|^2 - 2 q.r expansion loses ~1e-5 absolute on nearly equal rows of
    # norm ~4 (float32 cancellation); on unit-norm SuperPoint descriptors it is ~1e-7.
    np.testing.assert_allclose(np.asarray(l2_distances(dq, dr)), d, rtol=1e-5, atol=1e-4)


@pytest.mark.slow
def test_jit_equals_eager():
    rng = np.random.default_rng(2)
    dq, dr = rng.normal(size=(2, 50, 32)).astype(np.float32)
    v = rng.random(50) > 0.2
    eager = ratio_test_matches(dq, v, dr, v)
    jitted = jax.jit(ratio_test_matches)(dq, v, dr, v)
    for a, b in zip(eager, jitted):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))


@pytest.mark.slow
def test_vmap_over_candidates():
    rng = np.random.default_rng(3)
    dq = rng.normal(size=(20, 8)).astype(np.float32)
    drs = rng.normal(size=(5, 25, 8)).astype(np.float32)
    v = np.ones(20, bool)
    vr = np.ones((5, 25), bool)
    nn, good = jax.vmap(ratio_test_matches, in_axes=(None, None, 0, 0))(dq, v, drs, vr)
    for c in range(5):
        a, b = ratio_test_matches(dq, v, drs[c], vr[c])
        np.testing.assert_array_equal(np.asarray(nn[c]), np.asarray(a))
        np.testing.assert_array_equal(np.asarray(good[c]), np.asarray(b))


@pytest.mark.slow
@pytest.mark.parametrize("case", ["all_invalid_query", "all_invalid_ref", "nan_desc", "one_ref"])
def test_bad_input_is_defined(case):
    rng = np.random.default_rng(4)
    dq, dr = rng.normal(size=(2, 10, 8)).astype(np.float32)
    dr[:5] = dq[:5]
    vq, vr = np.ones(10, bool), np.ones(10, bool)
    if case == "all_invalid_query":
        vq[:] = False
    elif case == "all_invalid_ref":
        vr[:] = False
    elif case == "nan_desc":
        dq[:] = np.nan
        dr[0] = np.nan
    elif case == "one_ref":
        vr[1:] = False
    nn, good = ratio_test_matches(dq, vq, dr, vr)
    assert not np.asarray(good).any()
    assert np.all((np.asarray(nn) >= 0) & (np.asarray(nn) < 10))


@pytest.mark.slow
def test_nan_reference_row_is_skipped():
    rng = np.random.default_rng(5)
    dq = rng.normal(size=(6, 8)).astype(np.float32)
    dr = np.concatenate([dq, rng.normal(size=(4, 8))]).astype(np.float32)
    dr[0] = np.nan
    nn, good = ratio_test_matches(dq, np.ones(6, bool), dr, np.ones(10, bool))
    assert not bool(good[0]) or int(nn[0]) != 0
    assert np.asarray(good)[1:].all() and list(np.asarray(nn)[1:]) == [1, 2, 3, 4, 5]


# --------------------------------------------------------------------------- SuperEvent alone (cross-check)


def _real_descriptor_sets():
    """The real keypoint descriptor sets of ../shared/data/superevent_examples (256-d, unit L2)."""
    root = shared_path("data", "superevent_examples")
    sets = []
    for f in sorted(glob.glob(str(root / "*" / "*" / "sg_matches" / "*.npz"))):
        with np.load(f) as d:
            sets += [np.ascontiguousarray(d["descriptors0"].T, np.float32),
                     np.ascontiguousarray(d["descriptors1"].T, np.float32)]
    assert len(sets) >= 8
    return sets


def _pad_far(desc, n):
    out = np.full((n, desc.shape[1]), 7.0, np.float32)  # padding rows that would match if counted
    out[:len(desc)] = desc
    return out, np.arange(n) < len(desc)


@pytest.mark.slow
def test_crosscheck_matches_opencv_bfmatcher_on_real_descriptors():
    sets = _real_descriptor_sets()
    cap = max(len(s) for s in sets) + 5
    padded = [_pad_far(s, cap) for s in sets]
    bf = cv2.BFMatcher(cv2.NORM_L2, crossCheck=True)
    match = jax.jit(crosscheck_matches)
    worst = 0.0
    ref_d = np.empty((len(sets), len(sets)), np.float64)
    for i, q in enumerate(sets):
        for j, r in enumerate(sets):
            cv = bf.match(q, r)
            nn, ok, dist = (np.asarray(a) for a in match(*padded[i], *padded[j]))
            assert sorted((m.queryIdx, m.trainIdx) for m in cv) == [(a, int(nn[a])) for a in np.flatnonzero(ok)]
            got = {a: dist[a] for a in np.flatnonzero(ok)}
            worst = max(worst, max(abs(got[m.queryIdx] - m.distance) for m in cv))
            ref_d[j, i] = np.mean([m.distance for m in cv])  # EventGeM's bruteforce()
            d, n = crosscheck_distance(*padded[i], *padded[j])
            assert int(n) == len(cv)
            np.testing.assert_allclose(float(d), ref_d[j, i], rtol=0, atol=2e-6)
    assert worst < 2e-6
    # Batched over references (lax.map, the last step padded) = the pair function.
    dr = np.stack([p[0] for p in padded])
    vr = np.stack([p[1] for p in padded])
    for i in range(len(sets)):
        d, n = crosscheck_distances(*padded[i], dr, vr, refs_per_step=3)
        np.testing.assert_allclose(np.asarray(d), ref_d[:, i], rtol=0, atol=2e-6)
    # Nothing valid on one side: the authors' 1.0; non-finite rows count as invalid.
    none = np.zeros(cap, bool)
    assert float(crosscheck_distance(padded[0][0], none, *padded[1])[0]) == 1.0
    q = padded[0][0].copy()
    q[0] = np.nan
    _, ok, _ = crosscheck_matches(q, padded[0][1], *padded[1])
    assert not bool(ok[0])
