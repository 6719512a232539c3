"""Training the GeM exponent ``p`` (and an optional whitening) on GPS-defined pairs.

Conventions (stated once):

* Token grids are the frozen ECDPT backbone's output, (n, h, w, c) channels-last
  (14 x 14 x 384 for the real model), computed once per traverse and cached on disk as
  float16 by :mod:`eventgem_jax.training.tokens`.
* Ground truth matrices are refs x queries (R, Q) booleans, as in :mod:`eventgem_jax.metrics`.
  ``positives`` = references within the tolerance; ``near`` = references within the negative
  margin (default 3x the tolerance); negatives are the references outside ``near``.
* Descriptor: ``l2(gem(tokens, p))``; with whitening ``l2(l2(gem) @ W + b)`` (W init identity,
  b init zero). Similarity = dot product (cosine).
* Only the :class:`GemHead` parameters train: the model is split with
  ``nnx.split(head, nnx.Param, ...)`` and the parameter state goes through a plain
  ``jax.jit`` train step with optax. The parameters and the optimiser state stay on the
  device between steps (donated to each step); they are copied to the host only for
  checkpoints and the per-epoch passes.
* ``p`` is constrained to ``[p_min, p_max]`` (``p_min`` >= 1) by projection after every
  update. :func:`eventgem_jax.models.gem.gem` is finite for every such p.
* Every step checks its loss, its gradients and the updated parameters: if any is not
  finite the update is not applied and :func:`train` raises :class:`TrainingDiverged`
  (naming the step and the values) with the best-validation result so far; the log and
  the checkpoints written until then stay as they were. Descriptors of the per-epoch passes
  are checked too (non-finite token grids).
* Hard negatives are mined once per epoch from the current similarities (the ``n_neg`` most
  similar negatives of each query); the positive is the most similar true reference.
* Several processes (:mod:`eventgem_jax.distributed`): data parallel. Each step's batch is a
  global array over a 1-D mesh of every device of every process, each process loading only
  its devices' rows; the parameters and optimiser state are replicated, so XLA averages the
  gradients over the mesh (the loss is a mean over the batch). The per-epoch passes (mining,
  validation) run whole on every process, on the host copy of the parameters, so every
  process takes the same decisions; process 0 alone writes checkpoints and hands a resumed
  state to the others.
* Data order is a pure function of ``(seed, epoch)``; the per-epoch plan (order, positive,
  negatives) is part of the checkpointed state, so a run resumed mid-epoch replays exactly
  the steps of an uninterrupted one.
"""

from __future__ import annotations

import dataclasses
import json
import os
import pathlib
import time

import jax
import jax.numpy as jnp
import matplotlib
import matplotlib.pyplot as plt
import numpy as np
import optax
from flax import nnx
from jax.sharding import Mesh, NamedSharding
from jax.sharding import PartitionSpec as P
from tqdm import tqdm

from eventgem_jax import checkpoint as ck
from eventgem_jax import distributed
from eventgem_jax.checkpoint import save_tree
from eventgem_jax.errors import EventGemError
from eventgem_jax.fsutil import atomic_dir, atomic_write_file
from eventgem_jax.metrics import recall_at_k
from eventgem_jax.models.gem import RUN_FORMAT, RUN_KIND, GemHead

LOSSES = ("triplet", "contrastive", "ap")


@dataclasses.dataclass(frozen=True, kw_only=True)
class TrainConfig:
    """Options of :func:`train`. Hashable (frozen) so it can be a static jit argument."""

    loss: str = "triplet"
    whiten: bool = False
    p_init: float = 5.0
    p_min: float = 1.0        # p is projected onto [p_min, p_max] after every update (p_min >= 1)
    p_max: float = 20.0
    learning_rate: float = 0.05
    epochs: int = 20
    batch_size: int = 32
    n_neg: int = 8            # mined negatives per query
    n_pos: int = 4            # positives per query in the AP list
    margin: float = 0.1       # triplet / contrastive margin on cosine similarity
    ap_bins: int = 25         # histogram bins of the AP loss over [-1, 1]
    patience: int = 5         # epochs without a better validation R@1 before stopping
    seed: int = 0
    gem_eps: float = 1e-6
    save_every: int = 50      # checkpoint every N steps
    keep: int = 3             # keep the last K step checkpoints

    def __post_init__(self):
        if self.loss not in LOSSES:
            raise EventGemError(f"loss must be one of {', '.join(LOSSES)}, got {self.loss!r}")
        if not (1.0 <= self.p_min <= self.p_init <= self.p_max):
            raise EventGemError(f"need 1 <= p_min <= p_init <= p_max, got {self.p_min}, {self.p_init}, {self.p_max}")
        for name in ("epochs", "batch_size", "n_neg", "n_pos", "ap_bins", "patience", "save_every", "keep"):
            if int(getattr(self, name)) < 1:
                raise EventGemError(f"{name} must be a positive integer, got {getattr(self, name)!r}")
        if self.learning_rate <= 0:
            raise EventGemError(f"learning rate must be positive, got {self.learning_rate}")

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)


# --------------------------------------------------------------------------- losses (pure)


def triplet_loss(s_pos: jax.Array, s_neg: jax.Array, *, margin: float) -> jax.Array:
    """Mean hinge ``max(0, margin - s_pos + s_neg)`` over (B,) positives and (B, k) negatives."""
    return jnp.mean(jax.nn.relu(margin - s_pos[:, None] + s_neg))


def contrastive_loss(s_pos: jax.Array, s_neg: jax.Array, *, margin: float) -> jax.Array:
    """Contrastive loss on cosine similarity: ``(1 - s_pos)^2/2 + relu(s_neg - margin)^2/2``."""
    return 0.5 * jnp.mean((1.0 - s_pos) ** 2) + 0.5 * jnp.mean(jax.nn.relu(s_neg - margin) ** 2)


def ap_loss(sims: jax.Array, labels: jax.Array, valid: jax.Array, *, bins: int) -> jax.Array:
    """``1 - mean AP`` with AP quantised by triangular histogram binning (Revaud et al. 2019, eq. 5-7).

    Args:
      sims: (B, L) similarities of each query to its list, in [-1, 1].
      labels: (B, L) 1 for a positive, 0 for a negative.
      valid: (B, L) 1 for list entries that exist (padding 0).
      bins: number of bin centres spread over [-1, 1], highest first.
    """
    centres = jnp.linspace(1.0, -1.0, bins)
    delta = 2.0 / (bins - 1)
    w = jax.nn.relu(1.0 - jnp.abs(sims[..., None] - centres) / delta) * valid[..., None]  # (B, L, M)
    pos = jnp.sum(w * labels[..., None], axis=1)  # (B, M)
    allb = jnp.sum(w, axis=1)
    prec = jnp.cumsum(pos, axis=1) / jnp.maximum(jnp.cumsum(allb, axis=1), 1e-9)
    rec = pos / jnp.maximum(jnp.sum(labels * valid, axis=1, keepdims=True), 1e-9)
    return 1.0 - jnp.mean(jnp.sum(prec * rec, axis=1))


# --------------------------------------------------------------------------- pairs and mining


def check_ground_truth(positives, near) -> tuple[np.ndarray, np.ndarray]:
    pos = np.asarray(positives, bool)
    nr = np.asarray(near, bool)
    if pos.ndim != 2 or pos.shape != nr.shape:
        raise EventGemError(f"positives {pos.shape} and near {nr.shape} must be refs x queries of one shape")
    if (pos & ~nr).any():
        raise EventGemError("every positive must lie inside the negative margin (near must contain positives)")
    return pos, nr


def _top(scores: np.ndarray, k: int) -> np.ndarray:
    """Indices of the k largest entries of each row, largest first (ties: lower index first)."""
    k = min(k, scores.shape[1])
    part = np.argpartition(-scores, k - 1, axis=1)[:, :k] if k < scores.shape[1] else np.tile(
        np.arange(scores.shape[1]), (len(scores), 1))
    vals = np.take_along_axis(scores, part, axis=1)
    order = np.lexsort((part, -vals), axis=1)
    return np.take_along_axis(part, order, axis=1)


def mine(sim: np.ndarray, positives: np.ndarray, near: np.ndarray, *, n_neg: int, n_pos: int,
         chunk: int = 1024):
    """Per query: best positives and hardest negatives from a refs x queries similarity.

    Processed ``chunk`` queries at a time (memory O(R x chunk)). Returns (queries (m,),
    pos (m, n_pos), pos_valid (m, n_pos), neg (m, n_neg)) for the m queries that have a
    positive and at least ``n_neg`` negatives; indices are references.
    """
    keep = positives.any(axis=0) & ((~near).sum(axis=0) >= n_neg)
    q = np.flatnonzero(keep)
    if len(q) == 0:
        raise EventGemError(f"no query has both a positive and {n_neg} negatives outside the margin")
    kp = min(n_pos, sim.shape[0])
    pos = np.zeros((len(q), kp), np.int32)
    pos_valid = np.zeros((len(q), kp), bool)
    neg = np.zeros((len(q), n_neg), np.int32)
    for a in range(0, len(q), chunk):
        qq = q[a:a + chunk]
        s = np.asarray(sim[:, qq], np.float32).T  # (m, R)
        sp = np.where(positives[:, qq].T, s, -np.inf)
        top = _top(sp, kp)
        pos[a:a + chunk] = top
        pos_valid[a:a + chunk] = np.isfinite(np.take_along_axis(sp, top, axis=1))
        neg[a:a + chunk] = _top(np.where(~near[:, qq].T, s, -np.inf), n_neg)
    return q, pos, pos_valid, neg


def epoch_plan(sim, positives, near, *, cfg: TrainConfig, epoch: int) -> dict:
    """The epoch's batches: a seeded permutation of the mined queries, padded to whole batches."""
    # the list losses use several positives; the pair losses only the most similar one
    q, pos, pos_valid, neg = mine(sim, positives, near, n_neg=cfg.n_neg, n_pos=cfg.n_pos if cfg.loss == "ap" else 1)
    rng = np.random.default_rng([cfg.seed, epoch])
    order = rng.permutation(len(q))
    n_steps = -(-len(q) // cfg.batch_size)
    pad = n_steps * cfg.batch_size - len(q)
    order = np.concatenate([order, rng.choice(len(q), pad, replace=True)]) if pad else order
    return {"query": q[order].astype(np.int32), "pos": pos[order], "pos_valid": pos_valid[order],
            "neg": neg[order], "epoch": np.int32(epoch)}


# --------------------------------------------------------------------------- jit pieces


def make_describe(graphdef, rest, *, batch_size: int = 256):
    """``fn(params, tokens (n, h, w, c)) -> (n, c)`` numpy descriptors, batched under one jit."""

    @jax.jit
    def f(params, x):
        return nnx.merge(graphdef, params, rest)(x)

    def describe(params, tokens):
        out = []
        for i in range(0, len(tokens), batch_size):
            x = np.asarray(tokens[i:i + batch_size])
            n = len(x)
            if n < batch_size and len(tokens) > batch_size:
                x = np.concatenate([x, np.repeat(x[-1:], batch_size - n, axis=0)])
            out.append(np.asarray(f(params, x))[:n])
        return np.concatenate(out)

    return describe


def make_train_step(graphdef, rest, tx, *, cfg: TrainConfig):
    """A plain ``jax.jit`` step ``(params, opt_state, q, pos, pos_valid, neg) -> (params, opt_state, loss, finite)``.

    ``q`` (B, h, w, c) query grids, ``pos`` (B, P, h, w, c), ``neg`` (B, K, h, w, c).
    ``params`` and ``opt_state`` are donated. ``finite``: ``{"loss": bool, "grad": {name: bool},
    "params": {name: bool}}`` (the updated parameters); when any is False the returned
    parameters and optimiser state are the inputs, unchanged.
    """

    def loss_fn(params, q, pos, pos_valid, neg):
        head = nnx.merge(graphdef, params, rest)
        B, P, K = pos.shape[0], pos.shape[1], neg.shape[1]
        dq = head(q)
        dp = head(pos.reshape(B * P, *pos.shape[2:])).reshape(B, P, -1)
        dn = head(neg.reshape(B * K, *neg.shape[2:])).reshape(B, K, -1)
        sp = jnp.einsum("bd,bpd->bp", dq, dp)
        sn = jnp.einsum("bd,bkd->bk", dq, dn)
        if cfg.loss == "ap":
            sims = jnp.concatenate([sp, sn], axis=1)
            labels = jnp.concatenate([jnp.ones_like(sp), jnp.zeros_like(sn)], axis=1)
            valid = jnp.concatenate([pos_valid.astype(sp.dtype), jnp.ones_like(sn)], axis=1)
            return ap_loss(sims, labels, valid, bins=cfg.ap_bins)
        best = sp[:, 0]  # the most similar positive (mined order)
        if cfg.loss == "contrastive":
            return contrastive_loss(best, sn, margin=cfg.margin)
        return triplet_loss(best, sn, margin=cfg.margin)

    def step(params, opt_state, q, pos, pos_valid, neg):
        loss, grads = jax.value_and_grad(loss_fn)(params, q, pos, pos_valid, neg)
        updates, new_opt = tx.update(grads, opt_state, params)
        new = optax.apply_updates(params, updates)
        new["p"] = jnp.clip(new["p"], cfg.p_min, cfg.p_max)  # clip(nan) is nan: the check below sees it
        finite = {"loss": jnp.isfinite(loss),
                  "grad": {k: jnp.all(jnp.isfinite(g)) for k, g in grads.items()},
                  "params": {k: jnp.all(jnp.isfinite(v)) for k, v in new.items()}}
        ok = jnp.all(jnp.stack(jax.tree.leaves(finite)))
        keep = lambda n, o: jnp.where(ok, n, o)  # noqa: E731 - never step on a non-finite value
        return jax.tree.map(keep, new, params), jax.tree.map(keep, new_opt, opt_state), loss, finite

    return jax.jit(step, donate_argnums=(0, 1))


def _pure(state) -> dict:
    return jax.tree.map(np.asarray, nnx.to_pure_dict(state))


class TrainingDiverged(EventGemError):
    """A step met a non-finite loss, gradient or parameter; ``result`` is the best so far."""

    def __init__(self, message: str, result: "TrainResult"):
        super().__init__(message)
        self.result = result


def _diverged_message(step: int, epoch: int, batch: int, n_batches: int, loss: float, finite: dict,
                      params: dict) -> str:
    bad = []
    if not finite["loss"]:
        bad.append(f"loss {loss}")
    grads = sorted(k for k, v in finite["grad"].items() if not v)
    if grads:
        bad.append(f"non-finite gradient of {', '.join(grads)}")
    new = sorted(k for k, v in finite["params"].items() if not v)
    if new:
        bad.append(f"the update would make {', '.join(new)} non-finite")
    return (f"training diverged at step {step} (epoch {epoch}, batch {batch}/{n_batches}): {'; '.join(bad)} "
            f"(loss {loss}, p {float(params['p']):.6g} before the step); the update was not applied")


# --------------------------------------------------------------------------- the loop


@dataclasses.dataclass
class TrainResult:
    p: float                   # the best-validation exponent
    params: dict               # best-validation head parameters (pure dict of numpy arrays)
    best_recall: dict          # {K: recall} at the best epoch
    best_epoch: int
    history: list              # per-epoch log records
    steps: int


def train(ref_tokens, qry_tokens, positives, near, *, val_tokens, val_gt, cfg: TrainConfig,
          run_dir=None, max_steps: int | None = None, progress: bool = False, log=None,
          data: dict | None = None) -> TrainResult:
    """Trains :class:`GemHead` on cached token grids.

    Args:
      ref_tokens: (R, h, w, c) reference token grids (float16 or float32, numpy or memmap).
      qry_tokens: (Q, h, w, c) training-query token grids.
      positives, near: (R, Q) booleans (see the module docstring).
      val_tokens: (V, h, w, c) held-out query grids; val_gt: (R, V) booleans.
      cfg: the options.
      run_dir: if given, orbax checkpoints go to ``run_dir/checkpoints`` (every ``cfg.save_every``
        steps and at each new best validation; last ``cfg.keep`` kept) and an existing run there
        is resumed from its latest checkpoint.
      max_steps: stop after this many steps in total (for interruption tests); None: no limit.
      progress: show a tqdm bar over steps.
      log: callable receiving each epoch's record (a JSON-serialisable dict).
      data: what the token grids are (e.g. :func:`eventgem_jax.training.tokens.token_inputs` of
        each traverse); stored with the checkpoints, so a run directory is resumed only on
        the same data.

    Returns:
      :class:`TrainResult`.

    Raises:
      TrainingDiverged: at the first step whose loss, gradient or updated parameters are not
        finite (nothing is applied or saved from that step on).
    """

    positives, near = check_ground_truth(positives, near)
    R, Q = positives.shape
    if len(ref_tokens) != R or len(qry_tokens) != Q:
        raise EventGemError(f"ground truth is {R} refs x {Q} queries but got {len(ref_tokens)} reference and "
                            f"{len(qry_tokens)} query token grids")
    val_gt = np.asarray(val_gt, bool)
    if val_gt.shape != (R, len(val_tokens)):
        raise EventGemError(f"validation ground truth {val_gt.shape} must be ({R}, {len(val_tokens)})")
    shape = tuple(ref_tokens.shape[1:])
    if len(shape) != 3 or tuple(qry_tokens.shape[1:]) != shape or tuple(val_tokens.shape[1:]) != shape:
        raise EventGemError(f"token grids must all be (n, h, w, c) of one grid shape, got {ref_tokens.shape}, "
                            f"{qry_tokens.shape}, {val_tokens.shape}")

    head = GemHead(shape[-1], p=cfg.p_init, whiten=cfg.whiten, eps=cfg.gem_eps)
    graphdef, params_state, rest = nnx.split(head, nnx.Param, ...)
    params = _pure(params_state)
    tx = optax.adam(cfg.learning_rate)
    opt_state = jax.tree.map(np.asarray, tx.init(params))  # host copies: the checkpoint template
    rebuild = lambda pure: _rebuild(params_state, pure)
    describe = make_describe(graphdef, rest)
    step_fn = make_train_step(graphdef, rest, tx, cfg=cfg)
    dp = _DataParallel(cfg.batch_size) if distributed.current().count > 1 else None

    memo = {}

    def checked(p_pure, tokens, what):
        d = describe(rebuild(jax.device_get(p_pure)), tokens)
        bad = np.flatnonzero(~np.isfinite(d).all(axis=1))
        if len(bad):
            raise EventGemError(f"the {what} token grids give non-finite descriptors at windows "
                                f"{bad[:10].tolist()}{' ...' if len(bad) > 10 else ''} (p {float(p_pure['p']):.6g}): "
                                f"the token cache holds NaN or infinite values; delete it to recompute")
        return d

    def ref_descriptors(p_pure):
        # mining at the start of epoch e uses the parameters validated at the end of e - 1
        key = b"".join(np.asarray(v).tobytes() for v in jax.tree.leaves(p_pure))
        if memo.get("key") != key:
            memo["key"], memo["desc"] = key, checked(p_pure, ref_tokens, "reference")
        return memo["desc"]

    def evaluate(p_pure):
        dv = checked(p_pure, val_tokens, "validation")
        return recall_at_k(ref_descriptors(p_pure) @ dv.T, val_gt)["recall_at"]

    def similarity(p_pure):
        return ref_descriptors(p_pure) @ checked(p_pure, qry_tokens, "training query").T

    state = {"params": params, "opt_state": opt_state, "step": np.int64(0), "epoch": np.int32(0),
             "best_params": params, "best_r1": np.float64(-1.0), "best_epoch": np.int32(-1),
             "bad_epochs": np.int32(0), "plan": None}
    mgr = None
    history = []
    writer = distributed.current().writer
    if run_dir is not None and writer:
        meta = {"kind": RUN_KIND, "format": RUN_FORMAT, "config": cfg.to_dict(), "grid": list(shape)}
        if data is not None:
            meta["data"] = data
        mgr = ck.TrainCheckpoints(os.path.join(os.fspath(run_dir), "checkpoints"), keep=cfg.keep, meta=meta)
        if mgr.latest_step() is not None:
            first_plan = epoch_plan(np.zeros((R, Q), np.float32), positives, near, cfg=cfg, epoch=0)
            first_plan["start_step"] = np.int64(0)
            like = dict(state, plan=first_plan)
            state = mgr.restore(like)
        hist_path = os.path.join(os.fspath(run_dir), "history.json")
        if os.path.isfile(hist_path) and int(state["step"]) > 0:
            with open(hist_path, encoding="utf-8") as f:
                history = [h for h in json.load(f) if h["epoch"] < int(state["epoch"])]
    if dp is not None and run_dir is not None:  # process 0's checkpoint (or a fresh start) for all
        state, history = dp.share_state(state, history, like=dict(state, plan=epoch_plan(
            np.zeros((R, Q), np.float32), positives, near, cfg=cfg, epoch=0) | {"start_step": np.int64(0)}))
    # the train state lives on the device from here on; best_params stays a host copy
    # (copies: a donated buffer must never alias a host array still in use)
    to_device = dp.replicate if dp is not None else (lambda a: jnp.array(a, copy=True))
    state["params"] = jax.tree.map(to_device, state["params"])
    state["opt_state"] = jax.tree.map(to_device, state["opt_state"])

    bar = None
    if progress:

        bar = tqdm(total=None, unit="step", desc="train-gem", initial=int(state["step"]))
    stopped = int(state["bad_epochs"]) >= cfg.patience  # a resumed run that had already stopped early
    try:
        while int(state["epoch"]) < cfg.epochs and not stopped:
            epoch = int(state["epoch"])
            plan = state["plan"]
            if plan is None or int(plan["epoch"]) != epoch:
                plan = epoch_plan(similarity(state["params"]), positives, near, cfg=cfg, epoch=epoch)
                plan["start_step"] = np.int64(state["step"])
                state["plan"] = plan
            n_steps = len(plan["query"]) // cfg.batch_size
            done = min(int(state["step"]) - int(plan["start_step"]), n_steps)
            t0 = time.perf_counter()
            losses = []
            for i in range(done, n_steps):
                if max_steps is not None and int(state["step"]) >= max_steps:
                    stopped = True
                    break
                sl = slice(i * cfg.batch_size, (i + 1) * cfg.batch_size)
                rows = plan["query"][sl], plan["pos"][sl], plan["neg"][sl], plan["pos_valid"][sl]
                if dp is not None:  # this process's rows of the batch only
                    rows = tuple(r[dp.rows] for r in rows)
                q, pos, neg = _gather(qry_tokens, rows[0]), _gather(ref_tokens, rows[1]), _gather(ref_tokens, rows[2])
                pos_valid = rows[3]
                if dp is not None:
                    q, pos, neg, pos_valid = (dp.batch(a) for a in (q, pos, neg, pos_valid))
                state["params"], state["opt_state"], loss, finite = step_fn(
                    state["params"], state["opt_state"], q, pos, pos_valid, neg)
                loss, finite = jax.device_get((loss, finite))
                if not all(jax.tree.leaves(finite)):
                    result = _result(state, history)
                    raise TrainingDiverged(_diverged_message(int(state["step"]) + 1, epoch, i + 1, n_steps,
                                                             float(loss), finite, state["params"]), result)
                state["step"] = np.int64(int(state["step"]) + 1)
                losses.append(float(loss))
                if bar is not None:
                    bar.update(1)
                    bar.set_postfix(epoch=epoch, loss=f"{float(loss):.4f}", p=f"{float(state['params']['p']):.3f}")
                if mgr is not None and int(state["step"]) % cfg.save_every == 0:
                    mgr.save(int(state["step"]), state)
            if stopped:
                break
            rec = evaluate(state["params"])
            r1 = float(rec[1])
            improved = r1 > float(state["best_r1"])
            if improved:
                state["best_params"] = jax.device_get(state["params"])  # a host copy: the device ones are donated
                state["best_r1"] = np.float64(r1)
                state["best_epoch"] = np.int32(epoch)
                state["bad_epochs"] = np.int32(0)
            else:
                state["bad_epochs"] = np.int32(int(state["bad_epochs"]) + 1)
            record = {"epoch": epoch, "step": int(state["step"]), "loss": float(np.mean(losses)) if losses else None,
                      "p": float(state["params"]["p"]), "val_recall": {str(k): float(v) for k, v in rec.items()},
                      "best": bool(improved), "seconds": time.perf_counter() - t0,
                      "steps": int(state["step"]) - int(plan["start_step"])}
            history.append(record)
            if log is not None:
                log(record)
            state["epoch"] = np.int32(epoch + 1)
            if int(state["bad_epochs"]) >= cfg.patience:
                stopped = True
            if mgr is not None:
                _write_json(os.path.join(os.fspath(run_dir), "history.json"), history)
                if improved or int(state["step"]) % cfg.save_every == 0 or stopped or epoch + 1 == cfg.epochs:
                    mgr.save(int(state["step"]), state, overwrite=True)
    finally:
        if bar is not None:
            bar.close()
        if mgr is not None:
            mgr.close()
    return _result(state, history)


class _DataParallel:
    """A distributed run's batch layout: a 1-D mesh over every device of every process, the
    batch split over it, the state replicated (see the module docstring)."""

    def __init__(self, batch_size: int):
        self.mesh = Mesh(np.array(jax.devices()), ("batch",))
        n = self.mesh.devices.size
        if batch_size % n:
            raise EventGemError(f"--batch-size {batch_size} must be a multiple of the run's {n} devices "
                                f"(data parallel: each device takes the same number of triplets)")
        self.split, self.rep = NamedSharding(self.mesh, P("batch")), NamedSharding(self.mesh, P())
        got = self.split.addressable_devices_indices_map((batch_size,)).values()
        self.rows = slice(min(ix[0].start or 0 for ix in got), max(ix[0].stop or batch_size for ix in got))
        self.batch_size = batch_size

    def batch(self, local: np.ndarray) -> jax.Array:
        """This process's rows -> the global (batch, ...) array."""
        return jax.make_array_from_process_local_data(self.split, np.asarray(local),
                                                      (self.batch_size, *np.shape(local)[1:]))

    def replicate(self, a) -> jax.Array:
        a = np.array(a, copy=True)
        return jax.make_array_from_callback(a.shape, self.rep, lambda idx: a[idx])

    def share_state(self, state: dict, history: list, *, like: dict) -> tuple[dict, list]:
        """Process 0's state and history (resumed from its checkpoints, or fresh) on every
        process; ``like``: the structure of a resumed state (with an epoch plan)."""
        mine = {}
        if distributed.current().writer:
            mine = {**ck.flat_leaves(state), "__history__": np.frombuffer(json.dumps(history).encode(), np.uint8)}
        got = distributed.gather_arrays(mine, what="train-gem resume")[0]
        history = json.loads(got.pop("__history__").tobytes())
        template = like if any(k.startswith("['plan']") for k in got) else state
        paths, treedef = jax.tree_util.tree_flatten_with_path(template)
        return treedef.unflatten([got[jax.tree_util.keystr(p)] for p, _ in paths]), history


def _result(state, history) -> TrainResult:
    best = state["best_params"] if int(state["best_epoch"]) >= 0 else state["params"]
    best_rec = next((h["val_recall"] for h in history if h["epoch"] == int(state["best_epoch"])), {})
    return TrainResult(p=float(best["p"]), params=jax.tree.map(np.asarray, best),
                       best_recall={int(k): v for k, v in best_rec.items()}, best_epoch=int(state["best_epoch"]),
                       history=list(history), steps=int(state["step"]))


def _gather(tokens, idx: np.ndarray) -> np.ndarray:
    flat = idx.reshape(-1)
    uniq, inv = np.unique(flat, return_inverse=True)
    return np.asarray(tokens[uniq])[inv].reshape(*idx.shape, *tokens.shape[1:])


def _rebuild(template, pure):
    st = jax.tree.map(lambda x: x, template)
    nnx.replace_by_pure_dict(st, jax.tree.map(jnp.asarray, pure))
    return st


def _write_json(path, obj) -> None:
    text = json.dumps(obj, indent=1)
    atomic_write_file(path, lambda tmp: pathlib.Path(tmp).write_text(text, encoding="utf-8"))


# --------------------------------------------------------------------------- results


def save_result(run_dir, result: TrainResult, *, cfg: TrainConfig) -> None:
    """Writes ``run_dir/gem.json`` (p, whitening flag, recall) and ``run_dir/gem_params`` (orbax)."""

    run_dir = os.fspath(run_dir)
    with atomic_dir(os.path.join(run_dir, "gem_params"), create=False) as tmp:
        save_tree(tmp, {k: np.asarray(v) for k, v in result.params.items()})
    _write_json(os.path.join(run_dir, "gem.json"),
                       {"kind": RUN_KIND, "format": RUN_FORMAT, "p": result.p, "whiten": cfg.whiten,
                        "best_epoch": result.best_epoch, "best_val_recall": {str(k): v for k, v in
                                                                             result.best_recall.items()},
                        "steps": result.steps, "config": cfg.to_dict()})


def plot_history(history: list, path) -> None:
    """p and validation R@1 over epochs, two axes, saved to ``path`` (PNG)."""

    matplotlib.use("Agg")

    ep = [h["epoch"] for h in history]
    fig, ax = plt.subplots(figsize=(6, 3.5))
    ax.plot(ep, [h["p"] for h in history], "o-", color="tab:blue", label="p")
    ax.set_xlabel("epoch")
    ax.set_ylabel("GeM p", color="tab:blue")
    ax2 = ax.twinx()
    ax2.plot(ep, [h["val_recall"]["1"] for h in history], "s--", color="tab:red", label="val R@1")
    ax2.set_ylabel("validation Recall@1", color="tab:red")
    ax2.set_ylim(0, 1.02)
    fig.tight_layout()
    try:
        atomic_write_file(path, lambda tmp: fig.savefig(tmp, dpi=100), suffix=".png")
    finally:
        plt.close(fig)
