"""Every orbax call of the package lives here, so an orbax API change touches one file.

A converted-weights directory holds::

    DIR/params/             orbax StandardCheckpointer tree: nested dict of float arrays
    DIR/eventgem_weights.json {"format": 1, "model": "...", "config": {...},
                               "source": "...", "source_sha256": "...", "eventgem_jax": "0.1.0"}

It is written atomically (to a sibling temporary directory, then renamed), so a failed
conversion never leaves a half-written directory behind.
"""

from __future__ import annotations

import hashlib
import json
import os

import jax
import jax.numpy as jnp
import numpy as np
import orbax.checkpoint as ocp
from flax import nnx

from eventgem_jax import __version__
from eventgem_jax.errors import EventGemError
from eventgem_jax.fsutil import atomic_dir, read_json_record

META_FILE = "eventgem_weights.json"
FORMAT_VERSION = 1


def _this_process_only():
    """orbax options that keep a save or restore to this process: orbax otherwise syncs every
    process of a distributed run (:mod:`eventgem_jax.distributed`) at each call, and here a
    process reads weights or writes a run on its own (a recurrent stream's owner loads a model
    the others never load; process 0 alone writes)."""
    i = jax.process_index()
    return ocp.options.MultiprocessingOptions(primary_host=i, active_processes={i},
                                              barrier_sync_key_prefix=f"eventgem-process-{i}")


def _checkpointer():
    return ocp.StandardCheckpointer(multiprocessing_options=_this_process_only())


def save_tree(directory, tree) -> None:
    """Saves a pytree of arrays with orbax at ``directory`` (which must not exist)."""
    ckpt = _checkpointer()
    ckpt.save(os.path.abspath(os.fspath(directory)), tree)
    ckpt.wait_until_finished()


def restore_tree(directory, like=None):
    """Restores a pytree saved by :func:`save_tree`; ``like`` (arrays or ShapeDtypeStructs)
    fixes the expected structure."""
    ckpt = _checkpointer()
    path = os.path.abspath(os.fspath(directory))
    if like is None:
        return ckpt.restore(path)
    abstract = jax.tree.map(lambda a: jax.ShapeDtypeStruct(np.shape(a), np.asarray(a).dtype)
                            if not isinstance(a, jax.ShapeDtypeStruct) else a, like)
    return ckpt.restore(path, abstract)


def save_weights(directory, params: dict, *, model: str, config: dict, source: str | None = None,
                 source_sha256: str | None = None, overwrite: bool = False,
                 extra: dict[str, dict[str, np.ndarray]] | None = None) -> None:
    """Writes converted weights (a nested dict of numpy arrays) and their metadata.

    ``extra``: ``{file name: {key: array}}`` written beside as plain ``.npz`` files, for arrays
    that must keep their dtype on the host (AP-GeM's float64 PCA), read by :func:`load_extra`.
    """

    directory = os.path.abspath(os.fspath(directory))
    if os.path.exists(directory) and not overwrite:
        raise EventGemError(f"{directory}: already exists; choose a new directory or pass --overwrite")
    with atomic_dir(directory) as tmp:
        save_tree(os.path.join(tmp, "params"), jax.tree.map(np.asarray, params))
        for name, arrays in (extra or {}).items():
            np.savez(os.path.join(tmp, name), **{k: np.asarray(v) for k, v in arrays.items()})
        meta = {
            "format": FORMAT_VERSION,
            "model": model,
            "config": config,
            "source": source,
            "source_sha256": source_sha256,
            "eventgem_jax": __version__,
        }
        with open(os.path.join(tmp, META_FILE), "w", encoding="utf-8") as f:
            json.dump(meta, f, indent=2, sort_keys=True)


def sha256_tree(root) -> str:
    """SHA-256 over every file under ``root`` (relative names and contents, in sorted order),
    so two trees hash alike only when they hold the same files with the same bytes."""

    h = hashlib.sha256()
    root = os.fspath(root)
    for base, subdirs, files in os.walk(root):
        subdirs.sort()
        for f in sorted(files):
            p = os.path.join(base, f)
            h.update(os.path.relpath(p, root).encode() + b"\0")
            with open(p, "rb") as fh:
                for block in iter(lambda: fh.read(1 << 20), b""):
                    h.update(block)
    return h.hexdigest()


def read_meta(directory) -> dict:
    directory = os.fspath(directory)
    if not os.path.isdir(directory):
        raise EventGemError(f"{directory}: no such weights directory (convert a checkpoint with "
                            f"'python -m weights_convert MODEL SRC DIR' first)")
    return read_json_record(directory, META_FILE, label="weights", fmt=FORMAT_VERSION, record="weights metadata",
                            missing="an eventgem weights directory")


def load_weights(directory, *, model: str, expected=None) -> tuple[dict, dict]:
    """Loads converted weights for ``model``; returns (params, meta).

    ``expected``: a pytree of arrays/ShapeDtypeStructs (e.g. from ``nnx.state`` of a fresh
    model) the weights must match exactly in structure, shapes and dtypes; every
    difference is listed in the error.
    """
    meta = read_meta(directory)
    if meta.get("model") != model:
        raise EventGemError(f"{os.fspath(directory)}: holds weights for model {meta.get('model')!r}, "
                            f"not {model!r}")
    try:
        params = restore_tree(os.path.join(os.fspath(directory), "params"))
    except Exception as exc:  # noqa: BLE001 - orbax raises many types for damaged trees
        raise EventGemError(f"{os.fspath(directory)}: cannot read the parameter tree ({exc})") from None
    if expected is not None:
        check_tree(params, expected, what=os.fspath(directory))
    return params, meta


def load_extra(directory, name: str, *, keys) -> dict[str, np.ndarray]:
    """The ``.npz`` file ``name`` that :func:`save_weights` wrote beside the weights (no pickles)."""
    path = os.path.join(os.fspath(directory), name)
    if not os.path.isfile(path):
        raise EventGemError(f"{os.fspath(directory)}: no {name} (convert the checkpoint again)")
    try:
        with np.load(path, allow_pickle=False) as f:
            out = {k: f[k] for k in f.files}
    except (OSError, ValueError) as exc:
        raise EventGemError(f"{path}: unreadable ({exc})") from None
    missing = sorted(set(keys) - set(out))
    if missing:
        raise EventGemError(f"{path}: missing arrays {missing}")
    return out


def _flatten(tree):
    leaves = jax.tree_util.tree_flatten_with_path(tree)[0]
    return {jax.tree_util.keystr(p): leaf for p, leaf in leaves}


def check_tree(params, expected, *, what="weights") -> None:
    """Raises listing every missing, unexpected and mis-shaped leaf of ``params``."""
    got, want = _flatten(params), _flatten(expected)
    missing = sorted(set(want) - set(got))
    extra = sorted(set(got) - set(want))
    bad = [f"{k}: {tuple(np.shape(got[k]))} != {tuple(np.shape(want[k]))}"
           for k in sorted(set(got) & set(want)) if tuple(np.shape(got[k])) != tuple(np.shape(want[k]))]
    if missing or extra or bad:
        parts = []
        if missing:
            parts.append(f"missing {missing}")
        if extra:
            parts.append(f"unexpected {extra}")
        if bad:
            parts.append(f"shape mismatch {bad}")
        raise EventGemError(f"{what}: parameters do not fit the model: " + "; ".join(parts))


# --------------------------------------------------------------------------- models <-> weight trees
#
# orbax stores nested dicts with string keys; an NNX state's pure dict has int keys for
# nnx.List slots. These three helpers are the one conversion between the two, for every model.


def str_keys(tree):
    """A nested dict with every key a string (as orbax stores it)."""
    if isinstance(tree, dict):
        return {str(k): str_keys(v) for k, v in tree.items()}
    return tree


def model_tree(model) -> dict:
    """``model``'s state as a string-keyed nested dict of its leaves (arrays, or
    ShapeDtypeStructs for an abstract model): the layout a weights directory holds."""
    return str_keys(nnx.to_pure_dict(nnx.state(model)))


def fill_model(abstract, params: dict):
    """A copy of ``abstract`` (an ``nnx.eval_shape``-built model) holding ``params`` (a tree in
    :func:`model_tree`'s layout); no random initialiser runs."""
    graphdef, state = nnx.split(abstract)
    state = jax.tree.map(lambda a: a, state)  # a copy: the abstract model stays abstract
    pure = nnx.to_pure_dict(state)

    def rekey(tree, like):
        if isinstance(like, dict):
            return {k: rekey(tree[str(k)], v) for k, v in like.items()}
        return jnp.asarray(tree, like.dtype)

    nnx.replace_by_pure_dict(state, rekey(params, pure))
    return nnx.merge(graphdef, state)


def load_model(directory, *, model: str, build, convert: str):
    """The shared body of every model module's ``load(dir) -> (model, meta)``.

    Args:
      directory: a folder written by ``python -m weights_convert``.
      model: the model tag it must carry.
      build: ``config dict -> abstract model`` (``nnx.eval_shape`` of the module).
      convert: the converter command to name when the folder holds another model.
    """
    meta = read_meta(directory)
    if meta.get("model") != model:
        raise EventGemError(f"{os.fspath(directory)}: holds weights for model {meta.get('model')!r}, not {model!r} "
                            f"(convert with '{convert}')")
    abstract = build(meta.get("config") or {})
    params, meta = load_weights(directory, model=model, expected=model_tree(abstract))
    return fill_model(abstract, params), meta


# --------------------------------------------------------------------------- training runs

RUN_META_FILE = "eventgem_run.json"


def flat_leaves(tree) -> dict:
    """``{keystr: numpy leaf}``: a flat, string-keyed tree orbax stores without custom nodes."""
    leaves = jax.tree_util.tree_flatten_with_path(tree)[0]
    return {jax.tree_util.keystr(p): np.asarray(leaf) for p, leaf in leaves}


class TrainCheckpoints:
    """An orbax ``CheckpointManager`` over a training state (any pytree of arrays).

    ``directory`` holds ``RUN_META_FILE`` (``meta``: what the run is) and one orbax step folder
    per saved step; the last ``keep`` are kept. A directory that exists but has no marker
    (foreign), a marker for another kind of run or config, or a step that does not restore
    (corrupt) raises a one-line :class:`EventGemError`.
    """

    def __init__(self, directory, *, keep: int, meta: dict):

        self.directory = os.path.abspath(os.fspath(directory))
        marker = os.path.join(self.directory, RUN_META_FILE)
        if os.path.isdir(self.directory) and os.listdir(self.directory):
            if not os.path.isfile(marker):
                raise EventGemError(f"{self.directory}: not an eventgem training checkpoint directory "
                                    f"(no {RUN_META_FILE}); choose a new --out")
            try:
                with open(marker, encoding="utf-8") as f:
                    found = json.load(f)
            except (OSError, json.JSONDecodeError) as exc:
                raise EventGemError(f"{marker}: unreadable checkpoint metadata ({exc})") from None
            if found != json.loads(json.dumps(meta)):
                diff = sorted(k for k in set(found) | set(meta) if found.get(k) != json.loads(json.dumps(meta)).get(k))
                raise EventGemError(f"{self.directory}: checkpoints of a different run (differs in {diff}); "
                                    f"choose a new --out or the same options")
        else:
            os.makedirs(self.directory, exist_ok=True)
            tmp = marker + ".tmp"
            with open(tmp, "w", encoding="utf-8") as f:
                json.dump(meta, f, indent=2, sort_keys=True)
            os.replace(tmp, marker)
        self._ocp = ocp
        try:
            self._mgr = ocp.CheckpointManager(
                self.directory,
                options=ocp.CheckpointManagerOptions(max_to_keep=keep, create=True,
                                                     enable_async_checkpointing=False,
                                                     multiprocessing_options=_this_process_only()))
        except Exception as exc:  # noqa: BLE001 - orbax raises many types for damaged directories
            raise EventGemError(f"{self.directory}: cannot open the checkpoint directory ({exc})") from None

    def latest_step(self) -> int | None:
        return self._mgr.latest_step()

    def all_steps(self) -> list[int]:
        return sorted(self._mgr.all_steps())

    def save(self, step: int, state, *, overwrite: bool = False) -> None:
        """Saves ``state`` at ``step``; ``overwrite``: replace a checkpoint already at ``step``."""
        if step in self._mgr.all_steps():
            if not overwrite:
                return
            self._mgr.delete(step)
        self._mgr.save(step, args=self._ocp.args.StandardSave(flat_leaves(state)), force=True)
        self._mgr.wait_until_finished()

    def restore(self, like, *, step: int | None = None):
        """The state saved at ``step`` (default latest), in the structure of ``like``."""
        step = self._mgr.latest_step() if step is None else step
        if step is None:
            raise EventGemError(f"{self.directory}: no checkpoint to resume from")
        flat_like = flat_leaves(like)
        abstract = {k: jax.ShapeDtypeStruct(v.shape, v.dtype) for k, v in flat_like.items()}
        try:
            got = self._mgr.restore(step, args=self._ocp.args.StandardRestore(abstract))
        except Exception as exc:  # noqa: BLE001
            msg = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
            raise EventGemError(f"{self.directory}: checkpoint step {step} is corrupt or does not fit this "
                                f"run ({msg})") from None
        check_tree(got, abstract, what=f"{self.directory} step {step}")
        treedef = jax.tree_util.tree_structure(like)
        return jax.tree_util.tree_unflatten(treedef, [np.asarray(got[k]) for k in flat_like])

    def close(self) -> None:
        self._mgr.close()


def weights_fingerprint(dirs: dict) -> dict:
    """``{model: {"source_sha256", "params_sha256"}}``: the converter's record of the source
    checkpoint (None for random-init weights) and a SHA-256 over the parameter files, so two
    different conversions never pass for the same weights."""
    out = {}
    for model, d in sorted(dirs.items()):
        meta = read_meta(d)
        out[model] = {"source_sha256": meta.get("source_sha256"),
                      "params_sha256": sha256_tree(os.path.join(os.fspath(d), "params"))}
    return out
