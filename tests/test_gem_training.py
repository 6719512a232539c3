"""Training GeM's exponent: gradients, losses, learning on synthetic grids, checkpoints and resume."""

from __future__ import annotations

import json
import os
import shutil

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import write_generic_recording

from eventgem_jax.errors import EventGemError
from eventgem_jax.metrics import recall_at_k
from eventgem_jax.models.gem import gem
from eventgem_jax.training.gem import TrainConfig, train
from eventgem_jax.training.gem_losses import ap_loss, epoch_plan, mine

N, H, W, C = 40, 7, 7, 32
EYE = np.eye(N, dtype=bool)
NEAR = np.abs(np.arange(N)[:, None] - np.arange(N)[None]) <= 1  # neighbours sit inside the negative margin


def _gem_np(x, p, eps=1e-6):
    return np.mean(np.maximum(x, eps) ** p, axis=(-3, -2)) ** (1.0 / p)


def synthetic(kind: str, *, seed: int = 0):
    """(ref, train query, val query) token grids, float16, one place per index.

    ``peaky``: a place is a sparse vector added at one random cell over |N(0,1)| clutter, so a
    max-like pool (high p) discriminates and the mean (p = 1) drowns it. ``spread``: the place
    vector is under strong noise at every cell, so averaging (low p) is best.
    """
    rng = np.random.default_rng(seed)
    sig = rng.random((N, C)) * (rng.random((N, C)) < 0.3)

    def make(s):
        r = np.random.default_rng([seed, s])
        if kind == "peaky":
            x = np.abs(r.normal(size=(N, H * W, C)))
            x[np.arange(N), r.integers(0, H * W, size=N)] += 4 * sig
            x = x.reshape(N, H, W, C)
        else:
            x = np.maximum(sig[:, None, None, :] + 2.0 * r.normal(size=(N, H, W, C)), 0)
        return x.astype(np.float16)

    return make(1), make(2), make(3)


def _recall_np(ref, val, p):
    def d(x):
        g = _gem_np(x.astype(np.float64), p)
        return g / np.linalg.norm(g, axis=-1, keepdims=True)

    return recall_at_k(d(ref) @ d(val).T, EYE)["recall_at"]


# --------------------------------------------------------------------------- gradients and losses


@pytest.mark.slow
@pytest.mark.parametrize("p", [1.0, 3.0, 5.0, 10.0])
def test_gem_grad_wrt_p_equals_finite_difference_float64(p):
    rng = np.random.default_rng(0)
    x = rng.random((2, 4, 4, 6)) * 3
    # entries below, at and just above the clamp eps = 1e-6
    x[0, 0, :, :3] = -1.0
    x[0, 1, :, :3] = 1e-6
    x[1, 2, :, 2:] = 3e-6
    x[1, 3, :, :] = 5e-7
    w = rng.normal(size=(2, 6))
    with jax.enable_x64(True):
        g = jax.grad(lambda q: jnp.sum(gem(jnp.asarray(x), q) * w))(jnp.float64(p))
        assert g.dtype == jnp.float64
    h = 1e-6
    fd = (np.sum(_gem_np(x, p + h) * w) - np.sum(_gem_np(x, p - h) * w)) / (2 * h)
    np.testing.assert_allclose(float(g), fd, rtol=1e-6, atol=1e-9)


@pytest.mark.slow
def test_ap_loss_equals_exact_average_precision_on_bin_centres():
    bins = 41
    centres = np.linspace(1.0, -1.0, bins)
    rng = np.random.default_rng(1)
    sims, labels = [], []
    for _ in range(3):
        idx = np.sort(rng.choice(bins, 12, replace=False))  # distinct centres: no ties, one bin each
        lab = (rng.random(12) < 0.4).astype(float)
        lab[0 if rng.random() < 0.5 else -1] = 1.0
        sims.append(centres[idx])
        labels.append(lab)
    sims, labels = np.array(sims), np.array(labels)

    def exact_ap(s, y):  # ranks by similarity, descending
        o = np.argsort(-s)
        y = y[o]
        prec = np.cumsum(y) / np.arange(1, len(y) + 1)
        return np.sum(prec * y) / y.sum()

    want = 1 - np.mean([exact_ap(s, y) for s, y in zip(sims, labels)])
    got = ap_loss(jnp.asarray(sims, jnp.float32), jnp.asarray(labels, jnp.float32), jnp.ones_like(jnp.asarray(sims)),
                  bins=bins)
    np.testing.assert_allclose(float(got), want, atol=1e-6)
    # padded entries are ignored; jit equals eager
    pad_s = np.concatenate([sims, np.zeros((3, 2))], axis=1)
    pad_y = np.concatenate([labels, np.ones((3, 2))], axis=1)
    valid = np.concatenate([np.ones_like(sims), np.zeros((3, 2))], axis=1)
    got_j = jax.jit(ap_loss, static_argnames="bins")(pad_s, pad_y, valid, bins=bins)
    np.testing.assert_allclose(float(got_j), want, atol=1e-6)


def test_mining_picks_best_positive_and_hardest_negatives_outside_margin():
    sim = np.random.default_rng(0).random((N, N))
    q, pos, pos_valid, neg = mine(sim, EYE, NEAR, n_neg=5, n_pos=2)
    assert len(q) == N
    np.testing.assert_array_equal(pos[:, 0], np.arange(N))
    assert pos_valid[:, 0].all() and not pos_valid[:, 1].any()  # one positive per query
    for j in range(N):
        allowed = np.flatnonzero(~NEAR[:, j])
        want = allowed[np.argsort(-sim[allowed, j])[:5]]
        np.testing.assert_array_equal(neg[j], want)
    plan_a = epoch_plan(sim, EYE, NEAR, cfg=TrainConfig(batch_size=16), epoch=3)
    plan_b = epoch_plan(sim, EYE, NEAR, cfg=TrainConfig(batch_size=16), epoch=3)
    assert len(plan_a["query"]) == 48  # padded to whole batches
    np.testing.assert_array_equal(plan_a["query"], plan_b["query"])


def test_bad_inputs_raise_clear_errors():
    with pytest.raises(EventGemError, match="loss must be one of"):
        TrainConfig(loss="hinge")
    with pytest.raises(EventGemError, match="p_min <= p_init"):
        TrainConfig(p_init=0.5)
    ref, q, v = synthetic("peaky")
    with pytest.raises(EventGemError, match="inside the negative margin"):
        train(ref, q, EYE, EYE & False, val_tokens=v, val_gt=EYE, cfg=TrainConfig(epochs=1))
    with pytest.raises(EventGemError, match="token grids"):
        train(ref[:, :3], q, EYE, NEAR, val_tokens=v, val_gt=EYE, cfg=TrainConfig(epochs=1))


# --------------------------------------------------------------------------- learning p


@pytest.mark.slow
@pytest.mark.parametrize("loss", ["triplet", "ap"])
def test_peaky_identity_moves_p_up_and_beats_mean_pooling(loss):
    ref, q, v = synthetic("peaky")
    base = _recall_np(ref, v, 1.0)
    cfg = TrainConfig(p_init=1.0, epochs=10, batch_size=10, loss=loss, learning_rate=0.2, patience=10)
    res = train(ref, q, EYE, NEAR, val_tokens=v, val_gt=EYE, cfg=cfg)
    assert res.p > 4.0, res.history
    # the learned p's recall, recomputed independently in numpy float64
    learned = _recall_np(ref, v, res.p)
    np.testing.assert_allclose(learned[1], res.best_recall[1], atol=1.5 / N)  # float16 grids, float32 GeM
    assert base[1] <= 0.2 and learned[1] >= base[1] + 0.4, (base, learned)


@pytest.mark.slow
def test_spread_identity_does_not_run_p_away():
    ref, q, v = synthetic("spread")
    cfg = TrainConfig(p_init=3.0, epochs=8, batch_size=10, learning_rate=0.2, patience=8)
    res = train(ref, q, EYE, NEAR, val_tokens=v, val_gt=EYE, cfg=cfg)
    ps = [h["p"] for h in res.history]
    assert max(ps) <= 3.0 + 1e-6 and ps[-1] < 2.0, ps
    assert _recall_np(ref, v, 1.0)[1] > _recall_np(ref, v, 5.0)[1]  # averaging is what the data wants


# --------------------------------------------------------------------------- checkpoints


@pytest.mark.slow
def test_interrupted_run_resumes_to_the_uninterrupted_parameters(tmp_path):
    ref, q, v = synthetic("peaky", seed=2)
    cfg = TrainConfig(p_init=1.0, epochs=3, batch_size=10, learning_rate=0.2, whiten=True, save_every=3, keep=2)
    kw = {"val_tokens": v, "val_gt": EYE, "cfg": cfg}
    full = train(ref, q, EYE, NEAR, run_dir=tmp_path / "a", **kw)
    assert full.steps == 12
    part = train(ref, q, EYE, NEAR, run_dir=tmp_path / "b", max_steps=7, **kw)  # killed mid-epoch 1
    assert part.steps == 7
    ckdir = tmp_path / "b" / "checkpoints"
    steps = sorted(int(d) for d in os.listdir(ckdir) if d.isdigit())
    assert steps == [4, 6]  # epoch-end save at 4 and every 3 steps; last K = 2 kept
    resumed = train(ref, q, EYE, NEAR, run_dir=tmp_path / "b", **kw)
    assert resumed.steps == 12
    for k in full.params:
        np.testing.assert_allclose(resumed.params[k], full.params[k], rtol=0, atol=1e-6)
    assert [h["p"] for h in resumed.history] == pytest.approx([h["p"] for h in full.history], abs=1e-6)
    again = train(ref, q, EYE, NEAR, run_dir=tmp_path / "b", **kw)  # a finished run trains no further
    assert again.steps == 12 and again.p == resumed.p
    assert full.params["w"].shape == (C, C) and abs(full.p - 1.0) > 0.1


@pytest.mark.slow
def test_foreign_corrupt_and_mismatched_checkpoint_dirs_are_refused(tmp_path):
    ref, q, v = synthetic("peaky")
    cfg = TrainConfig(epochs=1, batch_size=20, save_every=1, keep=1)
    kw = {"val_tokens": v, "val_gt": EYE}
    foreign = tmp_path / "foreign" / "checkpoints"
    foreign.mkdir(parents=True)
    (foreign / "notes.txt").write_text("mine")
    with pytest.raises(EventGemError, match="not an eventgem training checkpoint directory"):
        train(ref, q, EYE, NEAR, run_dir=tmp_path / "foreign", cfg=cfg, **kw)
    train(ref, q, EYE, NEAR, run_dir=tmp_path / "run", cfg=cfg, **kw)
    with pytest.raises(EventGemError, match="different run"):
        train(ref, q, EYE, NEAR, run_dir=tmp_path / "run", cfg=TrainConfig(epochs=1, batch_size=20, save_every=1,
                                                                           keep=1, whiten=True), **kw)
    ck = tmp_path / "run" / "checkpoints"
    step = max(int(d) for d in os.listdir(ck) if d.isdigit())
    for root, _, files in os.walk(ck / str(step)):
        for f in files:
            with open(os.path.join(root, f), "wb") as fh:
                fh.write(b"garbage")
    with pytest.raises(EventGemError, match="corrupt"):
        train(ref, q, EYE, NEAR, run_dir=tmp_path / "run", cfg=cfg, **kw)


# --------------------------------------------------------------------------- command line


@pytest.mark.slow
def test_train_gem_command_end_to_end(tmp_path, capsys):
    from eventgem_jax.cli import main
    from eventgem_jax.models.gem import load_gem
    from eventgem_jax.models.registry import write_random_weights

    write_random_weights(tmp_path / "w", small=True, models=("ecdpt",))
    for i, name in enumerate("abc"):
        write_generic_recording(tmp_path, name, i)
    args = ["train-gem", "--dataset", "generic", "--reference", str(tmp_path / "a.npz"),
            "--query", str(tmp_path / "b.npz"), "--val-query", str(tmp_path / "c.npz"),
            "--reference-pose", str(tmp_path / "a.csv"), "--query-pose", str(tmp_path / "b.csv"),
            "--val-query-pose", str(tmp_path / "c.csv"), "--tolerance-m", "5", "--weights", str(tmp_path / "w"),
            "--epochs", "2", "--batch-size", "8", "--negatives", "4", "--quiet", "--whiten", "--save-every", "2"]
    run = tmp_path / "run"
    assert main(args + ["--out", str(run)]) == 0
    lines = [json.loads(s) for s in (run / "log.jsonl").read_text().splitlines()]
    assert [r["epoch"] for r in lines] == [0, 1]
    assert set(lines[0]) >= {"loss", "p", "val_recall"} and set(lines[0]["val_recall"]) == {"1", "5", "10"}
    assert (run / "p_recall.png").stat().st_size > 0
    pairs = np.load(run / "tokens" / "ground_truth.npz")
    assert pairs["positives"].shape == pairs["val"].shape == (11, 11)
    assert (pairs["near"] >= pairs["positives"]).all() and pairs["near"].sum() > pairs["positives"].sum()
    tok = np.load(run / "tokens" / "reference.npy", mmap_mode="r")
    assert tok.dtype == np.float16 and tok.shape[0] == 11 and tok.shape[1:3] == (14, 14)
    p, wh = load_gem(run)
    best = max(lines, key=lambda r: r["val_recall"]["1"])
    assert p == pytest.approx(best["p"], abs=1e-6) and wh["w"].shape == (tok.shape[-1], tok.shape[-1])
    # the cached grids equal the backbone's features of the same windows recomputed directly
    from eventgem_jax.evaluation.datasets import generic_traverse
    from eventgem_jax.frames.build import GLOBAL_SPEC, iter_frames
    from eventgem_jax.models.ecdpt import load as load_model

    model, _ = load_model(tmp_path / "w" / "ecdpt")
    t = generic_traverse(tmp_path / "a.npz", tmp_path / "a.csv")
    b = next(iter_frames(t.open_events(), GLOBAL_SPEC, window_us=50_000, offset_us=t.offset_us, batch_size=4))
    np.testing.assert_allclose(tok[:4].astype(np.float32), np.asarray(model.backbone(b.frames)), rtol=2e-3, atol=2e-3)
    # describe --gem RUN_DIR: the trained head on the backbone, equal to GemHead on the cached grids
    from eventgem_jax.models.gem import GemHead

    assert main(["describe", str(tmp_path / "a.npz"), "--weights", str(tmp_path / "w" / "ecdpt"), "--gem", str(run),
                 "--batch-size", "4", "--quiet", "--out", str(tmp_path / "d.npz")]) == 0
    got = np.load(tmp_path / "d.npz")["descriptors"]
    head = GemHead(tok.shape[-1], p=p, whiten=True)
    head.w[...], head.b[...] = jnp.asarray(wh["w"]), jnp.asarray(wh["b"])
    np.testing.assert_allclose(got, np.asarray(head(jnp.asarray(tok))), atol=5e-3)  # float16 grid cache
    capsys.readouterr()
    (tmp_path / "junk").mkdir()
    (tmp_path / "junk" / "x.txt").write_text("x")
    assert main(args + ["--out", str(tmp_path / "junk")]) == 2
    assert "not a train-gem run directory" in capsys.readouterr().err


@pytest.mark.slow
def test_early_stopping_keeps_the_best_epoch():
    ref, q, v = synthetic("spread")
    cfg = TrainConfig(p_init=3.0, epochs=12, batch_size=20, learning_rate=0.3, patience=2)
    res = train(ref, q, EYE, NEAR, val_tokens=v, val_gt=EYE, cfg=cfg)
    r1 = [h["val_recall"]["1"] for h in res.history]
    assert len(r1) < 12  # stopped early
    best = int(np.argmax(r1))  # the first epoch reaching the maximum
    assert all(r <= r1[best] for r in r1[best + 1:]) and len(r1) - 1 - best == 2  # patience 2 epochs
    assert res.best_epoch == best and res.p == pytest.approx(res.history[best]["p"], abs=1e-7)
    assert res.best_recall[1] == r1[best]


def test_pair_losses_equal_their_numpy_formulas():
    from eventgem_jax.training.gem_losses import contrastive_loss, triplet_loss

    rng = np.random.default_rng(3)
    sp, sn = rng.uniform(-1, 1, 6), rng.uniform(-1, 1, (6, 4))
    want_t = np.mean(np.maximum(0.0, 0.1 - sp[:, None] + sn))
    want_c = 0.5 * np.mean((1 - sp) ** 2) + 0.5 * np.mean(np.maximum(0.0, sn - 0.1) ** 2)
    np.testing.assert_allclose(float(triplet_loss(jnp.asarray(sp), jnp.asarray(sn), margin=0.1)), want_t, rtol=1e-6)
    np.testing.assert_allclose(float(contrastive_loss(jnp.asarray(sp), jnp.asarray(sn), margin=0.1)), want_c,
                               rtol=1e-6)


# --------------------------------------------------------------------------- non-finite guard


class _PoisonedGrids:
    """Token grids whose batch gathers (fancy indexing, as the train step's ``_gather`` reads
    them) return NaN once ``poisoned`` is set; slices (the per-epoch describe passes) stay clean."""

    def __init__(self, grids):
        self.grids, self.poisoned = grids, False
        self.shape, self.dtype = grids.shape, grids.dtype

    def __len__(self):
        return len(self.grids)

    def __getitem__(self, idx):
        out = np.asarray(self.grids[idx])
        if self.poisoned and isinstance(idx, np.ndarray):
            out = np.full_like(out, np.nan)
        return out


@pytest.mark.slow
@pytest.mark.parametrize("whiten", [False, True])
def test_forced_nan_stops_at_the_step_and_keeps_the_best_epoch(tmp_path, whiten):
    from eventgem_jax.checkpoint import TrainCheckpoints
    from eventgem_jax.training.gem import TrainingDiverged

    ref, q, v = synthetic("peaky", seed=1)
    qp = _PoisonedGrids(q)
    cfg = TrainConfig(p_init=1.0, epochs=3, batch_size=10, learning_rate=0.2, whiten=whiten, save_every=2, keep=5)
    logged = []

    def log(rec):  # after epoch 0 the next gathered batch is NaN: step 5 = epoch 1, batch 1
        logged.append(rec)
        qp.poisoned = True

    with pytest.raises(TrainingDiverged, match=r"at step 5 \(epoch 1, batch 1/4\): loss nan") as info:
        train(ref, qp, EYE, NEAR, val_tokens=v, val_gt=EYE, cfg=cfg, run_dir=tmp_path, log=log)
    res = info.value.result
    assert "update was not applied" in str(info.value)
    assert [r["epoch"] for r in logged] == [0] and res.best_epoch == 0 and res.steps == 4
    assert res.p == pytest.approx(logged[0]["p"], abs=1e-7) and res.best_recall[1] == logged[0]["val_recall"]["1"]
    assert all(np.isfinite(a).all() for a in res.params.values())
    hist = json.loads((tmp_path / "history.json").read_text())
    assert [h["epoch"] for h in hist] == [0]
    # nothing was saved from the bad step on: the last checkpoint is the epoch-0 one, finite
    mgr = TrainCheckpoints(tmp_path / "checkpoints", keep=5, meta=json.loads(
        (tmp_path / "checkpoints" / "eventgem_run.json").read_text()))
    try:
        assert mgr.all_steps() == [2, 4]
    finally:
        mgr.close()


def test_non_finite_token_grids_are_named_not_trained_on():
    ref, q, v = synthetic("peaky")
    q = q.copy()
    q[7, 0, 0, 0] = np.inf
    with pytest.raises(EventGemError, match=r"training query token grids give non-finite descriptors at windows \[7\]"):
        train(ref, q, EYE, NEAR, val_tokens=v, val_gt=EYE, cfg=TrainConfig(epochs=1, batch_size=20))


@pytest.mark.slow
def test_whitening_at_a_high_learning_rate_stays_finite():
    """Whitening with lr 1 (20x the default) on grids with channels at or below eps everywhere
    (the GeM underflow case) and p driven up: every loss, p and parameter stays finite."""
    ref, q, v = synthetic("peaky", seed=3)
    for g in (ref, q, v):
        g[..., :4] = -1.0  # four channels negative at every token
    cfg = TrainConfig(p_init=6.0, epochs=4, batch_size=10, learning_rate=1.0, whiten=True, patience=4, loss="ap")
    res = train(ref, q, EYE, NEAR, val_tokens=v, val_gt=EYE, cfg=cfg)
    assert len(res.history) == 4
    assert all(np.isfinite(h["loss"]) and np.isfinite(h["p"]) for h in res.history), res.history
    assert max(h["p"] for h in res.history) > 6.4  # past the old float32 underflow point
    assert all(np.isfinite(a).all() for a in res.params.values())
    assert np.abs(res.params["w"] - np.eye(C)).max() > 0.1  # the whitening did move


# --------------------------------------------------------------------------- token-grid cache


@pytest.fixture(scope="module")
def recordings(tmp_path_factory):
    """Small random ECDPT weights and four generic recordings a, b, c, d (d: other events)."""
    from eventgem_jax.models.registry import write_random_weights

    d = tmp_path_factory.mktemp("recordings")
    write_random_weights(d / "w", small=True, models=("ecdpt",))
    for i, name in enumerate("abcd"):
        write_generic_recording(d, name, i, n_windows=6)
    return d


def _direct_grids(weights_dir, events, pose, n=4):
    """The backbone's token grids of the first n windows, computed directly (no cache)."""
    from flax import nnx

    from eventgem_jax.evaluation.datasets import generic_traverse
    from eventgem_jax.frames.build import GLOBAL_SPEC, iter_frames
    from eventgem_jax.models.ecdpt import load as load_model

    model, _ = load_model(weights_dir)
    t = generic_traverse(events, pose)
    b = next(iter_frames(t.open_events(), GLOBAL_SPEC, window_us=50_000, offset_us=t.offset_us, batch_size=n))
    return np.asarray(nnx.jit(lambda m, x: m.backbone(x))(model, b.frames))


@pytest.mark.slow
def test_token_cache_is_keyed_by_recording_and_weights(recordings, tmp_path):
    from eventgem_jax.checkpoint import load_weights, save_weights
    from eventgem_jax.evaluation.datasets import generic_traverse
    from eventgem_jax.training.tokens import token_grids

    d = recordings
    w = tmp_path / "w"
    shutil.copytree(d / "w", w)
    cache = tmp_path / "tokens" / "reference.npy"
    ta, td = (generic_traverse(d / f"{n}.npz", d / f"{n}.csv") for n in "ad")
    kw = {"window_us": 50_000, "cache_path": cache, "batch_size": 4}
    ga = np.array(token_grids(ta, w / "ecdpt", **kw))
    hit = token_grids(ta, w / "ecdpt", **kw)
    assert isinstance(hit, np.memmap)  # the same request is a cache hit
    np.testing.assert_array_equal(hit, ga)
    gd = np.array(token_grids(td, w / "ecdpt", **kw))  # another recording, same window settings
    np.testing.assert_allclose(gd[:4].astype(np.float32), _direct_grids(w / "ecdpt", d / "d.npz", d / "d.csv"),
                               rtol=2e-3, atol=2e-3)
    assert np.abs(gd.astype(np.float32) - ga.astype(np.float32)).max() > 0.1
    # a re-conversion into the same weights folder (other values, same metadata) invalidates it
    params, meta = load_weights(w / "ecdpt", model="ecdpt")
    params = jax.tree.map(lambda a: np.asarray(a) * 1.5, params)
    save_weights(w / "ecdpt", params, model="ecdpt", config=meta["config"], overwrite=True)
    gd1 = np.array(token_grids(td, w / "ecdpt", **kw))
    np.testing.assert_allclose(gd1[:4].astype(np.float32), _direct_grids(w / "ecdpt", d / "d.npz", d / "d.csv"),
                               rtol=2e-3, atol=2e-3)
    assert np.abs(gd1.astype(np.float32) - gd.astype(np.float32)).max() > 0.1
    # so do other window settings
    assert len(token_grids(td, w / "ecdpt", **dict(kw, window_us=100_000))) == len(gd) // 2


@pytest.mark.slow
def test_train_gem_does_not_reuse_another_recordings_token_grids(recordings, capsys):
    """The issue-15 defect: rerunning train-gem into the same --out with another --reference
    (same window settings) took the first recording's cached grids and trained on them."""
    from eventgem_jax.cli import main

    d = recordings

    def args(ref):
        return ["train-gem", "--dataset", "generic", "--reference", str(d / f"{ref}.npz"), "--query", str(d / "b.npz"),
                "--val-query", str(d / "c.npz"), "--reference-pose", str(d / f"{ref}.csv"),
                "--query-pose", str(d / "b.csv"), "--val-query-pose", str(d / "c.csv"), "--tolerance-m", "5",
                "--weights", str(d / "w"), "--epochs", "1", "--batch-size", "4", "--negatives", "2", "--quiet",
                "--out", str(d / "run")]

    assert main(args("a")) == 0
    capsys.readouterr()
    rc = main(args("d"))
    tok = np.load(d / "run" / "tokens" / "reference.npy")
    np.testing.assert_allclose(tok[:4].astype(np.float32), _direct_grids(d / "w" / "ecdpt", d / "d.npz", d / "d.csv"),
                               rtol=2e-3, atol=2e-3)
    # ... and the run directory's checkpoints, trained on a, are not resumed on d
    assert rc == 2 and "checkpoints of a different run" in capsys.readouterr().err


@pytest.mark.slow
def test_train_gem_command_exits_2_on_divergence_and_keeps_the_best_epoch(recordings, tmp_path, monkeypatch,
                                                                           capsys):
    """A NaN forced into the batches after epoch 0's validation: exit 2, the message names the
    step, gem.json holds epoch 0's head, log.jsonl its line."""
    import eventgem_jax.training.gem as G
    from eventgem_jax.cli import main
    from eventgem_jax.models.gem import load_gem

    d = recordings
    poisoned = {"on": False}
    real_gather, real_recall = G._gather, G.recall_at_k

    def gather(tokens, idx):
        out = real_gather(tokens, idx)
        return np.full_like(out, np.nan) if poisoned["on"] else out

    def recall(*a, **k):
        poisoned["on"] = True
        return real_recall(*a, **k)

    monkeypatch.setattr(G, "_gather", gather)
    monkeypatch.setattr(G, "recall_at_k", recall)
    run = tmp_path / "run"
    rc = main(["train-gem", "--dataset", "generic", "--reference", str(d / "a.npz"), "--query", str(d / "b.npz"),
               "--val-query", str(d / "c.npz"), "--reference-pose", str(d / "a.csv"), "--query-pose", str(d / "b.csv"),
               "--val-query-pose", str(d / "c.csv"), "--tolerance-m", "5", "--weights", str(d / "w"), "--epochs", "3",
               "--batch-size", "4", "--negatives", "2", "--quiet", "--out", str(run)])
    err = capsys.readouterr().err
    assert rc == 2
    assert "training diverged at step" in err and "(epoch 1, batch 1/" in err and "loss nan" in err, err
    assert "the best epoch so far (epoch 0" in err
    lines = [json.loads(s) for s in (run / "log.jsonl").read_text().splitlines()]
    assert [r["epoch"] for r in lines] == [0]
    p, _ = load_gem(run)
    assert p == pytest.approx(lines[0]["p"], abs=1e-6) and np.isfinite(p)
