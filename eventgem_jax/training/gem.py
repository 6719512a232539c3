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
from eventgem_jax.training.gem_losses import ap_loss, check_ground_truth, contrastive_loss, epoch_plan, triplet_loss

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

    positives, near, shape = _check_inputs(ref_tokens, qry_tokens, positives, near, val_tokens, val_gt)
    R, Q = positives.shape
    head = GemHead(shape[-1], p=cfg.p_init, whiten=cfg.whiten, eps=cfg.gem_eps)
    graphdef, params_state, rest = nnx.split(head, nnx.Param, ...)
    params = _pure(params_state)
    tx = optax.adam(cfg.learning_rate)
    opt_state = jax.tree.map(np.asarray, tx.init(params))  # host copies: the checkpoint template
    step_fn = make_train_step(graphdef, rest, tx, cfg=cfg)
    dp = _DataParallel(cfg.batch_size) if distributed.current().count > 1 else None
    desc = _Descriptors(make_describe(graphdef, rest), lambda pure: _rebuild(params_state, pure),
                        ref_tokens, qry_tokens, val_tokens, np.asarray(val_gt, bool))
    state = {"params": params, "opt_state": opt_state, "step": np.int64(0), "epoch": np.int32(0),
             "best_params": params, "best_r1": np.float64(-1.0), "best_epoch": np.int32(-1),
             "bad_epochs": np.int32(0), "plan": None}

    def first_plan():  # the checkpoint template's plan
        plan = epoch_plan(np.zeros((R, Q), np.float32), positives, near, cfg=cfg, epoch=0)
        plan["start_step"] = np.int64(0)
        return plan

    state, history, mgr = _resume(run_dir, cfg, shape, data, state, first_plan)
    if dp is not None and run_dir is not None:  # process 0's checkpoint (or a fresh start) for all
        state, history = dp.share_state(state, history, like=dict(state, plan=first_plan()))
    # the train state lives on the device from here on; best_params stays a host copy
    # (copies: a donated buffer must never alias a host array still in use)
    to_device = dp.replicate if dp is not None else (lambda a: jnp.array(a, copy=True))
    state["params"] = jax.tree.map(to_device, state["params"])
    state["opt_state"] = jax.tree.map(to_device, state["opt_state"])
    loop = _Loop(cfg=cfg, step_fn=step_fn, dp=dp, ref_tokens=ref_tokens, qry_tokens=qry_tokens, mgr=mgr,
                 history=history, max_steps=max_steps,
                 bar=tqdm(total=None, unit="step", desc="train-gem", initial=int(state["step"])) if progress else None)
    stopped = int(state["bad_epochs"]) >= cfg.patience  # a resumed run that had already stopped early
    try:
        while int(state["epoch"]) < cfg.epochs and not stopped:
            epoch = int(state["epoch"])
            plan = state["plan"]
            if plan is None or int(plan["epoch"]) != epoch:
                plan = epoch_plan(desc.similarity(state["params"]), positives, near, cfg=cfg, epoch=epoch)
                plan["start_step"] = np.int64(state["step"])
                state["plan"] = plan
            t0 = time.perf_counter()
            losses, stopped = loop.steps(state, plan, epoch)
            if stopped:
                break
            stopped = loop.end_epoch(state, desc, epoch, losses, t0, log=log, run_dir=run_dir)
    finally:
        if loop.bar is not None:
            loop.bar.close()
        if mgr is not None:
            mgr.close()
    return _result(state, history)


def _check_inputs(ref_tokens, qry_tokens, positives, near, val_tokens, val_gt):
    """(positives, near, grid shape), or a one-line error for inputs that do not fit together."""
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
    return positives, near, shape


class _Descriptors:
    """The descriptors :func:`train` mines and validates with, checked finite; the references'
    are computed once per parameter value (mining at the start of epoch e uses the parameters
    validated at the end of e - 1)."""

    def __init__(self, describe, rebuild, ref_tokens, qry_tokens, val_tokens, val_gt):
        self.describe, self.rebuild = describe, rebuild
        self.ref_tokens, self.qry_tokens, self.val_tokens, self.val_gt = ref_tokens, qry_tokens, val_tokens, val_gt
        self.memo = {}

    def checked(self, p_pure, tokens, what):
        d = self.describe(self.rebuild(jax.device_get(p_pure)), tokens)
        bad = np.flatnonzero(~np.isfinite(d).all(axis=1))
        if len(bad):
            raise EventGemError(f"the {what} token grids give non-finite descriptors at windows "
                                f"{bad[:10].tolist()}{' ...' if len(bad) > 10 else ''} (p {float(p_pure['p']):.6g}): "
                                f"the token cache holds NaN or infinite values; delete it to recompute")
        return d

    def references(self, p_pure):
        key = b"".join(np.asarray(v).tobytes() for v in jax.tree.leaves(p_pure))
        if self.memo.get("key") != key:
            self.memo["key"], self.memo["desc"] = key, self.checked(p_pure, self.ref_tokens, "reference")
        return self.memo["desc"]

    def validation_recall(self, p_pure):
        dv = self.checked(p_pure, self.val_tokens, "validation")
        return recall_at_k(self.references(p_pure) @ dv.T, self.val_gt)["recall_at"]

    def similarity(self, p_pure):
        return self.references(p_pure) @ self.checked(p_pure, self.qry_tokens, "training query").T


def _resume(run_dir, cfg, shape, data, state, first_plan):
    """(state, history, checkpoint manager or None): a run directory's latest checkpoint and
    history (process 0 only), or the fresh ``state``."""
    mgr, history = None, []
    if run_dir is None or not distributed.current().writer:
        return state, history, mgr
    meta = {"kind": RUN_KIND, "format": RUN_FORMAT, "config": cfg.to_dict(), "grid": list(shape)}
    if data is not None:
        meta["data"] = data
    mgr = ck.TrainCheckpoints(os.path.join(os.fspath(run_dir), "checkpoints"), keep=cfg.keep, meta=meta)
    if mgr.latest_step() is not None:
        state = mgr.restore(dict(state, plan=first_plan()))
    hist_path = os.path.join(os.fspath(run_dir), "history.json")
    if os.path.isfile(hist_path) and int(state["step"]) > 0:
        with open(hist_path, encoding="utf-8") as f:
            history = [h for h in json.load(f) if h["epoch"] < int(state["epoch"])]
    return state, history, mgr


@dataclasses.dataclass
class _Loop:
    """One epoch's optimisation steps and its end (validation, best, log, checkpoints) in :func:`train`."""

    cfg: TrainConfig
    step_fn: object
    dp: object
    ref_tokens: object
    qry_tokens: object
    mgr: object
    history: list
    max_steps: int | None
    bar: object

    def steps(self, state, plan, epoch) -> tuple[list, bool]:
        """The epoch's remaining steps; (losses, stopped at max_steps)."""
        cfg, dp = self.cfg, self.dp
        n_steps = len(plan["query"]) // cfg.batch_size
        done = min(int(state["step"]) - int(plan["start_step"]), n_steps)
        losses = []
        for i in range(done, n_steps):
            if self.max_steps is not None and int(state["step"]) >= self.max_steps:
                return losses, True
            sl = slice(i * cfg.batch_size, (i + 1) * cfg.batch_size)
            rows = plan["query"][sl], plan["pos"][sl], plan["neg"][sl], plan["pos_valid"][sl]
            if dp is not None:  # this process's rows of the batch only
                rows = tuple(r[dp.rows] for r in rows)
            q, pos, neg = (_gather(self.qry_tokens, rows[0]), _gather(self.ref_tokens, rows[1]),
                           _gather(self.ref_tokens, rows[2]))
            pos_valid = rows[3]
            if dp is not None:
                q, pos, neg, pos_valid = (dp.batch(a) for a in (q, pos, neg, pos_valid))
            state["params"], state["opt_state"], loss, finite = self.step_fn(
                state["params"], state["opt_state"], q, pos, pos_valid, neg)
            loss, finite = jax.device_get((loss, finite))
            if not all(jax.tree.leaves(finite)):
                result = _result(state, self.history)
                raise TrainingDiverged(_diverged_message(int(state["step"]) + 1, epoch, i + 1, n_steps,
                                                         float(loss), finite, state["params"]), result)
            state["step"] = np.int64(int(state["step"]) + 1)
            losses.append(float(loss))
            if self.bar is not None:
                self.bar.update(1)
                self.bar.set_postfix(epoch=epoch, loss=f"{float(loss):.4f}", p=f"{float(state['params']['p']):.3f}")
            if self.mgr is not None and int(state["step"]) % cfg.save_every == 0:
                self.mgr.save(int(state["step"]), state)
        return losses, False

    def end_epoch(self, state, desc: _Descriptors, epoch: int, losses: list, t0: float, *, log, run_dir) -> bool:
        """Validation, the best parameters, the epoch's record and checkpoint; True when early stopping."""
        cfg, plan = self.cfg, state["plan"]
        rec = desc.validation_recall(state["params"])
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
        self.history.append(record)
        if log is not None:
            log(record)
        state["epoch"] = np.int32(epoch + 1)
        stopped = int(state["bad_epochs"]) >= cfg.patience
        if self.mgr is not None:
            _write_json(os.path.join(os.fspath(run_dir), "history.json"), self.history)
            if improved or int(state["step"]) % cfg.save_every == 0 or stopped or epoch + 1 == cfg.epochs:
                self.mgr.save(int(state["step"]), state, overwrite=True)
        return stopped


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
