"""Every orbax call of the package lives here, so an orbax API change touches one file; and
:class:`ModelSpec`, the one loader every network's weights go through.

A converted-weights directory holds::

    DIR/params/             orbax StandardCheckpointer tree: nested dict of float arrays
    DIR/eventgem_weights.json {"format": 1, "model": "...", "config": {...},
                               "source": "...", "source_sha256": "...", "eventgem_jax": "0.1.0"}

It is written atomically (to a sibling temporary directory, then renamed), so a failed
conversion never leaves a half-written directory behind.
"""

from __future__ import annotations

import dataclasses
import functools
import hashlib
import json
import os
from collections.abc import Callable

import jax
import jax.numpy as jnp
import numpy as np
import orbax.checkpoint as ocp
from flax import nnx

from eventgem_jax import __version__, precision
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


def model_params(model) -> dict:
    """``model``'s weights as a string-keyed nested dict of numpy arrays: what :func:`save_weights` takes."""
    return jax.tree.map(np.asarray, model_tree(model))


# --------------------------------------------------------------------------- model declarations
#
# Each model module declares one ModelSpec: its tag, its config (a ModelConfig), its random init
# (the module class), a small test config, its converter command and its bfloat16 policy.
# Everything a weights folder needs (abstract model, parameter shapes, loading, saving, random
# init) is derived here, once.


def _to_json(v):
    return [_to_json(x) for x in v] if isinstance(v, (tuple, list)) else v


def _from_json(v):
    return tuple(_from_json(x) for x in v) if isinstance(v, list) else v


class ModelConfig:
    """The one JSON form of every model config (a frozen dataclass that inherits this): a dict
    of its fields, tuples as lists; :meth:`from_dict` turns lists back into tuples and refuses
    unknown entries. A folder's ``config`` record keeps this form (the converter's format 1)."""

    def to_dict(self) -> dict:
        return {f.name: _to_json(getattr(self, f.name)) for f in dataclasses.fields(self)}

    @classmethod
    def from_dict(cls, d: dict):
        if not isinstance(d, dict):
            raise EventGemError(f"a {cls.__name__} record must be a dict, got {type(d).__name__}")
        unknown = sorted(set(d) - {f.name for f in dataclasses.fields(cls)})
        if unknown:
            raise EventGemError(f"unknown {cls.__name__} entries {unknown}")
        return cls(**{k: _from_json(v) for k, v in d.items()})


@dataclasses.dataclass(frozen=True)
class HostArrays:
    """Arrays a weights folder keeps beside its parameter tree, in their own dtype on the host
    (AP-GeM's float64 PCA, which jax without x64 would round to float32): one ``.npz`` file.

    ``shapes(cfg)``: ``{key: shape}`` the file must hold; ``attach(model, arrays)``: hands them
    to the loaded model; ``random(cfg, rng)``: valid random arrays for random-init folders."""

    file: str
    shapes: Callable
    attach: Callable
    random: Callable


@functools.lru_cache(maxsize=32)
def _abstract_split(build, cfg):
    # Tracing every initialiser takes seconds for the larger models: once per (model, config).
    return nnx.split(nnx.eval_shape(lambda: build(cfg, rngs=nnx.Rngs(0))))


@dataclasses.dataclass(frozen=True)
class ModelSpec:
    """One network as a weights folder holds it.

    Attributes:
      name: the folder's model tag (``eventgem_weights.json`` ``model``).
      config: its :class:`ModelConfig` dataclass (every field has a default).
      build: ``build(cfg, rngs=nnx.Rngs)`` -> the module: the random init.
      small: a small config for tests and demos (where the default is small already, it).
      label: the network's name in messages.
      convert: the command that writes such a folder, named when a folder holds another model.
      bfloat16: what ``--precision bfloat16`` does to it, one of
        :data:`eventgem_jax.precision.POLICIES` (``"cast"``: computes in bfloat16, parameters
        float32; ``"float32"``: no ``--precision`` network). Required (checked when the spec is
        constructed); the registry's specs are the one list of networks records name.
      host: arrays kept beside the tree (:class:`HostArrays`), or None.
    """

    name: str
    config: type
    build: Callable
    small: ModelConfig
    label: str
    convert: str
    bfloat16: str
    host: HostArrays | None = None

    def __post_init__(self):
        precision.check_policy(self.name, self.bfloat16)

    def _cfg(self, cfg):
        return self.config() if cfg is None else cfg

    def abstract(self, cfg=None):
        """The model with ShapeDtypeStructs in place of arrays (a fresh copy each call; no initialiser runs)."""
        graphdef, state = _abstract_split(self.build, self._cfg(cfg))
        return nnx.merge(graphdef, jax.tree.map(lambda a: a, state))

    def param_shapes(self, cfg=None) -> dict:
        """Every array the model holds, as a string-keyed nested dict (as saved) of ShapeDtypeStructs."""
        return model_tree(self.abstract(cfg))

    def from_params(self, params: dict, cfg=None):
        """A model holding ``params`` (the tree a converter writes), every leaf's shape checked."""
        params = str_keys(params)  # a converter's tree may have int keys for list slots
        check_tree(params, self.param_shapes(cfg), what=f"{self.label} weights")
        return fill_model(self.abstract(cfg), params)

    def random_params(self, cfg=None, *, seed: int = 0) -> dict:
        """Random-init weights (numpy, as saved), initialised under jit: op by op, the larger
        models take tens of seconds on a CPU."""
        cfg = self._cfg(cfg)
        tree = jax.jit(lambda: nnx.to_pure_dict(nnx.state(self.build(cfg, rngs=nnx.Rngs(seed)))))()
        return jax.tree.map(np.asarray, str_keys(tree))

    def read_config(self, directory):
        """The config a folder of this model records; refuses a folder holding another model."""
        meta = read_meta(directory)
        if meta.get("model") != self.name:
            raise EventGemError(f"{os.fspath(directory)}: holds weights for model {meta.get('model')!r}, "
                                f"not {self.name!r} (convert with '{self.convert}')")
        try:
            return self.config.from_dict(meta.get("config") or {})
        except (TypeError, EventGemError) as exc:
            raise EventGemError(f"{os.fspath(directory)}: bad {self.label} config ({exc})") from None

    def load(self, directory):
        """(model, meta) from a folder written by the converter, :meth:`save` or :meth:`write_random`.

        Refuses a folder converted for another model and any tree that does not fit its recorded config.
        The model computes at the precision in force (:func:`eventgem_jax.precision.current`)."""
        abstract = self.abstract(self.read_config(directory))
        params, meta = load_weights(directory, model=self.name, expected=model_tree(abstract))
        # The compute precision in force (eventgem_jax.precision: float32 unless --precision says
        # otherwise), applied here, the one loader path, before the host arrays are attached.
        model = precision.current().apply(fill_model(abstract, params), self.name, self.bfloat16)
        if self.host is not None:
            arrays = load_extra(directory, self.host.file, keys=tuple(self.host.shapes(model.cfg)))
            for k, shape in self.host.shapes(model.cfg).items():
                if arrays[k].shape != tuple(shape):
                    raise EventGemError(f"{os.fspath(directory)}: {self.host.file} {k} has shape {arrays[k].shape}, "
                                        f"expected {tuple(shape)}")
            self.host.attach(model, arrays)
        return model, meta

    def save(self, directory, params: dict, cfg, *, source: str | None, source_sha256: str | None = None,
             host: dict | None = None, overwrite: bool = False) -> None:
        """Writes ``params`` (checked against ``cfg``'s tree) as a folder :meth:`load` reads;
        ``host``: the :class:`HostArrays` arrays, which a model with ``host`` must be given."""
        params = str_keys(params)  # a converter's tree may have int keys for list slots
        check_tree(params, self.param_shapes(cfg), what=f"{self.label} weights")
        if (host is None) != (self.host is None):
            raise EventGemError(f"{self.label}: host arrays {'missing' if host is None else 'not expected'}")
        save_weights(directory, params, model=self.name, config=cfg.to_dict(), source=source,
                     source_sha256=source_sha256, overwrite=overwrite,
                     extra=None if host is None else {self.host.file: host})

    def write_random(self, directory, cfg=None, *, seed: int = 0, overwrite: bool = False) -> None:
        """A random-init folder (demos and tests only: it carries no knowledge of places)."""
        cfg = self._cfg(cfg)
        host = None if self.host is None else self.host.random(cfg, np.random.default_rng(seed))
        self.save(directory, self.random_params(cfg, seed=seed), cfg, source="random-init (no trained weights)",
                  host=host, overwrite=overwrite)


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
