"""``eventgem evaluate --method eventgem-se / superevent-gem[+rerank]`` and the eventgem-se bank,
artefact and localiser: the registry rows, one shared SuperEvent forward and its cache entry,
the whitening stored with the run and with a bank, ``--match-filter``, the batch-1 paths.

Independent references: the GeM descriptors recomputed from the SuperEvent FPN map with the
authors' naive formula in float64 (``mean(clamp(x, 1e-6) ** 5) ** (1/5)``) and a float64 numpy
cosine (the whitening-off similarity; with N = 4 reference windows the whitened one is ill-posed,
see test_eventgem_se.py, so it is checked through its stored transform and its diagonal); the
re-rank of a traverse matched with itself (every valid keypoint is its own mutual nearest
neighbour and the identity homography fits them all: the bonus is alpha x valid keypoints).
"""

from __future__ import annotations

import json

import numpy as np
import pytest

from eventgem_jax.cli import main
from eventgem_jax.evaluation.methods import METHODS
from eventgem_jax.events.readers import open_events
from eventgem_jax.frames.build import KEYPOINT_SPEC, iter_frames
from eventgem_jax.models import superevent as S
from eventgem_jax.models.registry import write_random_weights
from eventgem_jax.pipeline.runners import Timed, superevent_sets
from eventgem_jax.rerank.whitening import Whitening, fit_whitening, whiten

pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def weights(tmp_path_factory):
    root = tmp_path_factory.mktemp("weights")
    write_random_weights(root, models=("superevent",))
    return root


@pytest.fixture(scope="module")
def feats(weights, uniform_traverse):
    return superevent_sets(lambda: open_events(uniform_traverse / "a.npz"), str(weights / "superevent"),
                           height=260, width=346, window_kw={"window_us": 50_000}, timer=Timed())


def _args(traverse, weights, out, *methods, extra=()):
    args = ["evaluate", "--dataset", "generic", "--reference", str(traverse / "a.npz"), "--query",
            str(traverse / "a.npz"), "--reference-pose", str(traverse / "a.csv"), "--query-pose",
            str(traverse / "a.csv"), "--tolerance-m", "5", "--weights", str(weights), "--top-k", "3",
            "--out", str(out), *extra]
    for m in methods:
        args += ["--method", m]
    return args


def test_registry_rows():
    assert METHODS["eventgem-se"].models == ("superevent",) and METHODS["superevent-gem"].models == ("superevent",)
    assert METHODS["superevent-gem+rerank"].base == "superevent-gem"
    assert "eventgem-se+rerank" not in METHODS


def test_eventgem_se_end_to_end(tmp_path, weights, uniform_traverse, feats, capsys):
    out, cache = tmp_path / "o", tmp_path / "cache"
    rc = main(_args(uniform_traverse, weights, out, "superevent-gem", "superevent-gem+rerank", "eventgem-se",
                    extra=("--cache", str(cache), "--latency-windows", "2")))
    err = capsys.readouterr().err
    assert rc == 0
    assert "eventgem: warning: --method superevent-gem: whitening fitted on 4 reference windows" in err
    doc = json.loads((out / "results.json").read_text())
    recs = doc["queries"]["a"]["methods"]
    sim = np.load(out / "a" / "similarity_superevent-gem.npy")
    g = feats["gem"]
    assert g.shape == (4, 128)  # 250 ms of events: 4 whole 50 ms windows
    # The whitening stored with the run is the reference's fit and reproduces the similarity.
    with np.load(out / "a" / "arrays_superevent-gem.npz") as d:
        assert set(d.files) == {"whiten_mean", "whiten_components", "whiten_scale"}
        w = Whitening.from_arrays(dict(d))
        for k, v in fit_whitening(g, warn=False).arrays().items():
            np.testing.assert_array_equal(d[k], v)
    with np.load(out / "a" / "arrays_eventgem-se.npz") as d:
        np.testing.assert_array_equal(d["whiten_scale"], w.scale)
    wg = np.asarray(whiten(g, w))
    np.testing.assert_allclose(sim, wg @ wg.T, rtol=0, atol=1e-6)
    np.testing.assert_allclose(np.diag(sim), 1.0, atol=1e-6)  # the same windows on both sides
    info = recs["superevent-gem"]["info"]["whitening"]
    assert info["windows"] == 4 and info["components"] == 4 and "more than 128 windows" in info["warning"]
    # eventgem-se: that similarity re-ranked with mutual NN; a window matched with itself gains
    # alpha x its valid keypoints (all of them match themselves mutually).
    se = np.load(out / "a" / "similarity_eventgem-se.npy").astype(np.float64)
    np.testing.assert_array_equal(np.load(out / "a" / "similarity_eventgem-se_before_rerank.npy"), sim)
    n_valid = feats["keypoints"].valid.sum(1)
    assert (n_valid > 4).all()
    np.testing.assert_allclose(np.diag(se - sim), 0.05 * n_valid, atol=1e-4)
    assert recs["eventgem-se"]["info"]["match_filter"] == "mutual"
    assert recs["superevent-gem+rerank"]["info"]["base"] == "superevent-gem"
    # One forward per window: each row charges the keypoint stage (GeM and keypoints) once.
    ks = {m: recs[m]["stages"]["keypoints"]["total_s"] for m in ("superevent-gem", "superevent-gem+rerank",
                                                                  "eventgem-se")}
    assert len(set(ks.values())) == 1, ks
    assert recs["eventgem-se"]["features"]["query/keypoints"]["cache"] == "computed"
    # Batch-1 paths (eventgem-se: the deploy query chain; +rerank: the base forward's keypoints).
    for m in ("superevent-gem", "superevent-gem+rerank", "eventgem-se"):
        lat = doc["latency"][m]
        assert lat["windows"] == 2 and lat["hz"] > 0 and lat["top1_as_offline"] == "2 of 2", (m, lat)
    # Rerun from the cache (it holds the GeM beside the keypoints), without whitening, ratio filter.
    rc = main(_args(uniform_traverse, weights, tmp_path / "p", "superevent-gem", "eventgem-se",
                    extra=("--cache", str(cache), "--no-whiten", "--match-filter", "ratio", "--quiet",
                           "--latency-windows", "0")))
    assert rc == 0
    recs = json.loads((tmp_path / "p" / "results.json").read_text())["queries"]["a"]["methods"]
    assert recs["eventgem-se"]["features"]["query/keypoints"]["cache"] == "hit"
    assert recs["eventgem-se"]["info"]["match_filter"] == "ratio"
    assert not (tmp_path / "p" / "a" / "arrays_superevent-gem.npz").exists()
    plain = np.load(tmp_path / "p" / "a" / "similarity_superevent-gem.npy")
    # Against the naive float64 GeM of the FPN map and a float64 cosine.
    model, _ = S.load(weights / "superevent")
    frames = np.concatenate([b.frames for b in iter_frames(open_events(uniform_traverse / "a.npz"), KEYPOINT_SPEC,
                                                            window_us=50_000)])
    fpn = np.asarray(S.forward(model, frames, intermediates=True)["fpn"], np.float64)
    ref = np.mean(np.maximum(fpn, 1e-6) ** 5, axis=(1, 2)) ** 0.2
    np.testing.assert_allclose(g, ref, rtol=0, atol=2e-6)
    n = ref / np.linalg.norm(ref, axis=1, keepdims=True)
    np.testing.assert_allclose(plain, n @ n.T, rtol=0, atol=2e-6)


def test_bad_match_filter(tmp_path, weights, uniform_traverse, capsys):
    with pytest.raises(SystemExit):
        main(_args(uniform_traverse, weights, tmp_path / "o", "eventgem-se", extra=("--match-filter", "lowe")))
    assert "invalid choice: 'lowe'" in capsys.readouterr().err


def test_eventgem_se_bank_artefact_localize_equal_offline(tmp_path, weights, uniform_traverse, feats):
    """build-bank stores the GeM and the whitening fitted on it; the artefact (whitening a bank
    input) and the --weights chain localise each window as the offline eventgem-se ranks it."""
    from eventgem_jax.deploy.artefact import Artefact
    from eventgem_jax.deploy.bank import load_bank
    from eventgem_jax.deploy.localize import localize
    from eventgem_jax.deploy.query import live_query

    ev = str(uniform_traverse / "a.npz")
    assert main(["build-bank", ev, "--weights", str(weights), "--method", "eventgem-se", "--out",
                 str(tmp_path / "bank")]) == 0
    bank = load_bank(tmp_path / "bank")
    np.testing.assert_array_equal(bank.arrays["descriptors"], feats["gem"])
    for k, v in fit_whitening(feats["gem"], warn=False).arrays().items():
        np.testing.assert_array_equal(bank.arrays[k], v)
    assert bank.manifest["whitening"]["components"] == 4 and bank.manifest["whitening"]["warning"]
    assert main(["export", "--weights", str(weights), "--method", "eventgem-se", "--sensor", "346x260",
                 "--capacity", "16384", "--bank-size", "6", "--top-k", "3", "--out", str(tmp_path / "art")]) == 0
    assert main(_args(uniform_traverse, weights, tmp_path / "o", "eventgem-se",
                      extra=("--quiet", "--latency-windows", "0"))) == 0
    offline = np.load(tmp_path / "o" / "a" / "similarity_eventgem-se.npy")
    live, _ = live_query(weights, sensor_hw=(260, 346), top_k=3, method="eventgem-se")
    for query, size in ((Artefact(tmp_path / "art"), 6), (live, None)):
        recs = []
        localize(open_events(ev), bank, query, window_kw={"window_us": 50_000}, emit=recs.append, bank_size=size)
        recs = [r for r in recs if "place" in r]
        assert [r["place"] for r in recs] == list(np.argmax(offline, axis=0))
        np.testing.assert_allclose([r["score"] for r in recs], offline.max(axis=0), rtol=0, atol=1e-4)
