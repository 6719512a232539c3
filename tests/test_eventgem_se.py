"""EventGeM as its authors run it today (HEAD 0611d85) against ``../shared/golden/eventgem_se``.

The fixture ran the authors' code (SuperEvent trunk -> GeM -> reference-only PCA whitening ->
cosine -> mutual-NN -> ``cv2.findHomography(USAC_FAST)`` -> distance - 0.05 x inliers) on a
10-window ("pair") and a 190-window ("bank") reference with a 7-window query traverse built from
real SuperEvent time surfaces, with the seeded SuperEvent checkpoint. Tolerances are the README's
"suggested test tolerances for an fp32 port", each a few times its measured fp32-vs-fp64 floor:

* GeM atol 2e-6 (floor 3.6e-7); whitening mean atol 1e-6; S rtol 2e-5 (floor 3.4e-6, bank);
  Vh up to sign atol 1e-3 (floor 6.2e-5: the smallest gap between consecutive S is 0.12 %);
  bank similarity atol 5e-5 (floor 5.0e-6); similarity without whitening atol 2e-6 (floor 5.3e-7);
  keypoint descriptors atol 1e-6 (floor 2.7e-7).
* The pair reference has N = 10 <= 128 windows: its last whitening direction is rounding
  noise and its whitened similarity is irreproducible (fp64 moves it by 0.13), so only its
  first 9 components are compared, and the whitening must warn.
* Exact: the distance 1 - sim, the bank shortlist sets (50th/51st gap >= 3.9e-5, 8x the sim
  floor), the mutual-NN match sets of all 70 pairs (numpy argmax semantics), and the fused
  distances given the authors' inlier counts.
* RANSAC is OpenCV's USAC_FAST sample for sample, which no port reproduces; as the README says,
  compared by rank agreement: every strong pair (>= 8 inliers) is its query's best-supported
  candidate here too and the re-ranked top-1 of its query is the authors', and no other pair
  reaches 8 (the authors' 4-6 counts are minimal-sample noise, "no geometric support").
"""

from __future__ import annotations

import importlib.util
import warnings

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import shared_path

from eventgem_jax.deploy.bank import Bank, bank_inputs
from eventgem_jax.models.gem import l2_normalize
from eventgem_jax.rerank import fusion as RR
from eventgem_jax.rerank.matching import mutual_nn_matches
from eventgem_jax.rerank.pairs import KeypointSet
from eventgem_jax.rerank.whitening import (
    Whitening,
    WhiteningWarning,
    apply_whitening,
    fit_whitening,
    whiten,
    whitened_similarity,
)

OFFSET = (10, 13)  # meta_crop_offsets_top_left
CROP = (slice(10, 250), slice(13, 333))
STRONG = 8  # the README's "strong pairs (>= 8 inliers) should be found"

pytestmark = pytest.mark.golden


@pytest.fixture(scope="module")
def golden():
    with np.load(shared_path("golden", "eventgem_se", "cases.npz"), allow_pickle=False) as d:
        return {k: d[k] for k in d.files}


def _first(case: str) -> slice:
    return slice(0, 9) if case == "pair" else slice(None)  # pair: N = 10, component 10 is noise


def _fit(golden, case):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", WhiteningWarning)
        return fit_whitening(golden[f"{case}_ref_gem"])


# --------------------------------------------------------------------------- whitening, similarity


@pytest.mark.parametrize("case", ["pair", "bank"])
def test_whitening_parameters(golden, case):
    w = _fit(golden, case)
    k = _first(case)
    assert w.components.shape == golden[f"{case}_white_Vh"].shape and w.n_fit == len(golden[f"{case}_ref_gem"])
    np.testing.assert_allclose(w.mean, golden[f"{case}_white_mean"], rtol=0, atol=1e-6)
    np.testing.assert_allclose(w.singular_values[k], golden[f"{case}_white_S"][k], rtol=2e-5, atol=0)
    np.testing.assert_allclose(w.scale[k], golden[f"{case}_white_scale"][k], rtol=2e-5, atol=0)
    sign = np.sign(np.sum(w.components * golden[f"{case}_white_Vh"], axis=1))[:, None]  # LAPACK's sign is free
    np.testing.assert_allclose((w.components * sign)[k], golden[f"{case}_white_Vh"][k], rtol=0, atol=1e-3)


def test_whitened_similarity_bank(golden):
    """The similarity (the README's check). Single whitened components are not compared: each
    carries its direction's Vh difference (up to 6e-5 in fp64) times its scale (up to 1211)."""
    w = _fit(golden, "bank")
    ref = np.asarray(whiten(golden["bank_ref_gem"], w))
    np.testing.assert_allclose(np.linalg.norm(ref, axis=1), 1.0, rtol=0, atol=1e-6)
    np.testing.assert_allclose(whitened_similarity(golden["bank_ref_gem"], golden["bank_query_gem"], w),
                               golden["bank_sim"], rtol=0, atol=5e-5)


@pytest.mark.parametrize("case", ["pair", "bank"])
def test_similarity_without_whitening(golden, case):
    sim = whitened_similarity(golden[f"{case}_ref_gem"], golden[f"{case}_query_gem"], None)
    np.testing.assert_allclose(sim, golden[f"{case}_sim_nowhiten"], rtol=0, atol=2e-6)


def test_small_bank_warns_and_large_does_not(golden):
    with pytest.warns(WhiteningWarning, match=r"10 reference windows .*more than 128 windows"):
        w = fit_whitening(golden["pair_ref_gem"])
    assert w.dim == 10 and w.scale.max() == pytest.approx(1e4, rel=1e-6)  # the clamped noise direction
    with warnings.catch_warnings():
        warnings.simplefilter("error", WhiteningWarning)
        assert fit_whitening(golden["bank_ref_gem"]).dim == 128


def test_whitening_round_trips_through_arrays(golden):
    w = _fit(golden, "bank")
    back = Whitening.from_arrays(w.arrays())
    np.testing.assert_array_equal(np.asarray(whiten(golden["bank_query_gem"], back)),
                                  np.asarray(whiten(golden["bank_query_gem"], w)))


def test_deployed_whitening_is_the_authors(golden):
    """A bank as build-bank stores it (raw GeM + the fitted whitening) through bank_inputs (the
    bank whitened once, the transform padded to 128 components) and a query window's global
    stage (apply_whitening of the padded transform): the authors' bank similarity within its
    5e-5, and equal to the offline whitened similarity to 1e-6; with whitening off (the identity
    stored) exactly the L2-normalised descriptors."""
    g_ref, g_q = golden["bank_ref_gem"], golden["bank_query_gem"]
    w = _fit(golden, "bank")
    size = len(g_ref) + 3  # padded bank rows never count
    inp = bank_inputs(Bank({"method": "superevent-gem"}, {"descriptors": g_ref, **w.arrays()}), size)
    assert inp["whiten_components"].shape == (128, 128) and inp["bank"].shape == (size, 128)
    q = np.asarray(apply_whitening(jnp.asarray(g_q), *(jnp.asarray(inp[k]) for k in
                                                      ("whiten_mean", "whiten_components", "whiten_scale"))))
    sim = (inp["bank"] @ q.T)[:len(g_ref)]
    np.testing.assert_allclose(sim, golden["bank_sim"], rtol=0, atol=5e-5)
    np.testing.assert_allclose(sim, whitened_similarity(g_ref, g_q, w), rtol=0, atol=1e-6)
    pw = _fit(golden, "pair")  # 10 components padded with 118 zero rows: exact zeros past them
    pad = pw.padded()
    got = np.asarray(apply_whitening(jnp.asarray(g_q), *(jnp.asarray(pad[k]) for k in
                                                        ("whiten_mean", "whiten_components", "whiten_scale"))))
    assert not got[:, pw.dim:].any()
    ident = Whitening.identity(128)
    plain = np.asarray(g_q, np.float32) / np.linalg.norm(np.asarray(g_q, np.float64), axis=1, keepdims=True)
    np.testing.assert_allclose(np.asarray(whiten(g_q, ident)), plain, rtol=0, atol=1e-7)
    # bit for bit the compiled L2 normalisation of offline --no-whiten (whitened_similarity's)
    np.testing.assert_array_equal(np.asarray(whiten(g_q, ident)), np.asarray(jax.jit(l2_normalize)(jnp.asarray(g_q))))


@pytest.mark.parametrize("bad,match", [(np.zeros((1, 128)), r"\(N >= 2, D\)"), (np.zeros(5), r"\(N >= 2, D\)"),
                                       (np.full((4, 3), np.nan), "NaN")])
def test_fit_whitening_bad_input(bad, match):
    from eventgem_jax.errors import EventGemError

    with pytest.raises(EventGemError, match=match):
        fit_whitening(bad)


def test_whiten_wrong_width(golden):
    from eventgem_jax.errors import EventGemError

    with pytest.raises(EventGemError, match="do not fit a whitening of 128-d"):
        whiten(np.zeros((2, 64), np.float32), _fit(golden, "bank"))


@pytest.mark.parametrize("case", ["pair", "bank"])
def test_distance_and_shortlist(golden, case):
    """D = float32(1 - sim) exactly; the top-50 sets (eventgem_rank's shortlist) are the authors'."""
    dist = np.float32(1.0) - golden[f"{case}_sim"]
    np.testing.assert_array_equal(dist, golden[f"{case}_dist"])
    idx, d = (np.asarray(a) for a in RR.shortlist(dist.T, 50))
    for q in range(idx.shape[0]):
        assert set(idx[q].tolist()) == set(golden[f"{case}_shortlist"][q].tolist())
        np.testing.assert_array_equal(d[q], dist[idx[q], q])


# --------------------------------------------------------------------------- mutual NN, fusion, RANSAC


def _pair_sets(golden):
    qd, rd = golden["query_desc"], golden["pair_ref_desc"]
    kq = KeypointSet(golden["query_kpts_xy"], qd, np.arange(160)[None] < golden["query_counts"][:, None])
    kr = KeypointSet(golden["pair_ref_kpts_xy"], rd, np.arange(160)[None] < golden["pair_ref_counts"][:, None])
    return kq, kr


def test_mutual_matches_exact(golden):
    """All 70 (query, reference) pairs: the same (src, dst) index pairs in the same order."""
    kq, kr = _pair_sets(golden)
    per_ref = jax.vmap(mutual_nn_matches, in_axes=(None, None, 0, 0))
    nn, good = (np.asarray(a) for a in jax.jit(jax.vmap(per_ref, in_axes=(0, 0, None, None)))(
        kq.descriptors, kq.valid, kr.descriptors, kr.valid))
    for q in range(7):
        for r in range(10):
            n = golden["pair_n_mutual"][r, q]
            src = np.flatnonzero(good[q, r])
            np.testing.assert_array_equal(src, golden["pair_mnn_src"][q, r][:n], err_msg=f"q{q} r{r}")
            np.testing.assert_array_equal(nn[q, r][src], golden["pair_mnn_dst"][q, r][:n], err_msg=f"q{q} r{r}")
            assert (golden["pair_mnn_src"][q, r][n:] == -1).all()


def test_mutual_matches_ignore_invalid_rows():
    """Padding rows never match, even where they would win the argmax (authors: sliced to the count)."""
    rng = np.random.default_rng(0)
    d = rng.normal(size=(6, 8)).astype(np.float32)
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    valid = np.array([1, 1, 1, 1, 0, 0], bool)
    nn, good = (np.asarray(a) for a in mutual_nn_matches(d, valid, d, valid))
    np.testing.assert_array_equal(good, valid)
    np.testing.assert_array_equal(nn[:4], np.arange(4))


@pytest.mark.parametrize("case", ["pair", "bank"])
def test_fusion_exact_given_inliers(golden, case):
    """distance - 0.05 x inliers as the authors' float32 numpy forms it, bit for bit."""
    dist, inl = golden[f"{case}_dist"], np.maximum(golden[f"{case}_inliers"], 0)
    got = np.asarray(RR.fuse_inliers(jnp.asarray(dist), jnp.asarray(inl), alpha=0.05, max_count=160))
    np.testing.assert_array_equal(got, golden[f"{case}_reranked_dist"])


def test_rerank_rank_agreement(golden):
    """The mutual-NN re-rank of the pair case (authors' keypoint stores) by the README's RANSAC rule."""
    kq, kr = _pair_sets(golden)
    dist = golden["pair_dist"]
    idx = np.tile(np.arange(10, dtype=np.int32), (7, 1))
    cfg = RR.KeypointRerankConfig(match_filter="mutual", top_k=10)
    i2, d2, inl = RR.rerank_keypoints(jax.random.key(0), idx, dist.T, kq, kr, config=cfg, return_inliers=True)
    ours, theirs = np.asarray(inl).T, golden["pair_inliers"]  # (R, Q)
    strong = theirs >= STRONG
    assert strong.sum() == 4  # 159, 12, 10 and 8 (README)
    for r, q in zip(*np.nonzero(strong)):
        assert ours[r, q] == ours[:, q].max() and ours[r, q] > np.sort(ours[:, q])[-2], f"q{q} r{r}: {ours[:, q]}"
    assert (ours[~strong] < STRONG).all(), ours
    top_theirs = np.argmin(golden["pair_reranked_dist"], axis=0)
    for q in np.unique(np.nonzero(strong)[1]):
        assert int(np.asarray(i2)[q, 0]) == top_theirs[q]
    # The pairs the authors could not score (fewer than 4 mutual matches) score 0 here too.
    few = golden["pair_n_mutual"] < 4
    assert few.any() and (ours[few] == 0).all()


def test_match_filter_is_checked():
    from eventgem_jax.errors import EventGemError

    with pytest.raises(EventGemError, match="unknown match filter 'lowe'"):
        RR.KeypointRerankConfig(match_filter="lowe")


# --------------------------------------------------------------------------- the shared forward


def _make_inputs():
    spec = importlib.util.spec_from_file_location("eventgem_se_inputs",
                                                  shared_path("golden", "eventgem_se", "make_inputs.py"))
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


@pytest.fixture(scope="module")
def frames(golden):
    """The pair references and the queries, rebuilt from their recipes (sha256 checked), NHWC crop."""
    mi = _make_inputs()
    out = {}
    for seq in ("pair_ref", "query"):
        got = []
        for recipe, sha in zip(golden[f"{seq}_recipes"], golden[f"{seq}_sha256"]):
            f = mi.build_frame(str(recipe))
            assert mi.sha256(f) == str(sha), recipe
            got.append(f.transpose(1, 2, 0)[CROP])
        out[seq] = np.stack(got)
    return out


@pytest.fixture(scope="module")
def features(superevent_model, frames):
    from eventgem_jax.stages.superevent_global import SuperEventGlobal

    ex = SuperEventGlobal(superevent_model, offset=OFFSET)
    return {seq: ex(x) for seq, x in frames.items()}


@pytest.mark.slow
@pytest.mark.torch
def test_gem_from_the_shared_forward(features, golden):
    for seq, key in (("pair_ref", "pair_ref_gem"), ("query", "pair_query_gem")):
        gem = features[seq]["gem"]
        assert gem.shape == (len(golden[key]), 128) and gem.dtype == np.float32
        np.testing.assert_allclose(gem, golden[key], rtol=0, atol=2e-6)
    np.testing.assert_array_equal(golden["pair_query_gem"], golden["bank_query_gem"])


@pytest.mark.slow
@pytest.mark.torch
def test_keypoints_from_the_shared_forward(features, golden, frames, superevent_model):
    """The same forward's keypoints: (x, y) sets equal (every cut-off gap >= 2.3e-7, 13x the prob
    floor), descriptors aligned by position within 1e-6, as the keypoint stage alone gives them."""
    from eventgem_jax.stages.keypoints import KeypointExtractor

    for seq, pre in (("pair_ref", "pair_ref"), ("query", "query")):
        out = features[seq]
        for i in range(len(out["valid"])):
            assert out["valid"][i].all()
            want = golden[f"{pre}_kpts_xy"][i]
            assert set(map(tuple, out["keypoints"][i].tolist())) == set(map(tuple, want.tolist()))
            mine, ref = np.lexsort(out["keypoints"][i].T), np.lexsort(want.T)
            desc = golden["query_desc" if seq == "query" else "pair_ref_desc"][i]
            np.testing.assert_allclose(out["descriptors"][i][mine], desc[ref], rtol=0, atol=1e-6)
    # The GeM output changes nothing in the keypoint outputs of the graph.
    alone = KeypointExtractor(superevent_model, offset=OFFSET)(frames["query"])
    for k in ("keypoints", "scores", "descriptors", "valid"):
        np.testing.assert_array_equal(alone[k], features["query"][k])
