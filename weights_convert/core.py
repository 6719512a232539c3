"""The converter core every model shares: safe loading, a total mapping table, checks.

A model's converter is a table ``{flax_path: (torch_key, rule)}`` plus the Flax shapes it
must fill. :func:`convert` applies it and fails listing every torch key left unused (unless
an explicit ignore pattern names it), every Flax parameter left unfilled and every shape
mismatch. No renames are guessed.
"""

from __future__ import annotations

import hashlib
import os
import pickle
import re
import zipfile
from collections.abc import Callable, Iterable

import jax
import numpy as np

from eventgem_jax.errors import EventGemError


class ConversionError(EventGemError):
    """A checkpoint does not fit the model; the message lists every problem."""


# Transpose rules from PyTorch layouts to Flax (NHWC) layouts.
RULES: dict[str, Callable[[np.ndarray], np.ndarray]] = {
    "identity": lambda a: a,
    "linear": lambda a: a.T,  # (out, in) -> (in, out)
    "conv": lambda a: a.transpose(2, 3, 1, 0),  # (O, I, kh, kw) -> (kh, kw, I, O)
    "conv_transpose": lambda a: a.transpose(2, 3, 0, 1),  # ConvTranspose2d (I, O, kh, kw) -> (kh, kw, I, O)
}


def sha256_file(path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def load_torch_checkpoint(path):
    """``torch.load(path, weights_only=True)`` with one-line errors.

    weights_only refuses pickles that would run code (an untrusted download must not be
    able to), so only tensors, containers and plain values load.
    """
    path = os.fspath(path)
    if not os.path.isfile(path):
        raise ConversionError(f"{path}: no such checkpoint file")
    try:
        import torch
    except ImportError:
        raise ConversionError("the converter needs torch: pip install -e '.[convert]'") from None
    try:
        return torch.load(path, map_location="cpu", weights_only=True)
    except pickle.UnpicklingError as exc:
        first = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        raise ConversionError(f"{path}: refused: not a plain tensor checkpoint ({first})") from None
    except (RuntimeError, EOFError, zipfile.BadZipFile, ValueError, OSError) as exc:
        first = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        raise ConversionError(f"{path}: unreadable or truncated checkpoint ({first})") from None


def to_numpy_state_dict(obj, path, containers: Iterable[str]) -> dict[str, np.ndarray]:
    """Unwraps ``{container: state_dict}`` (first match of ``containers``) or a bare state
    dict, and turns every tensor into a numpy array. Non-tensor values are an error."""
    import torch

    if not isinstance(obj, dict):
        raise ConversionError(f"{path}: expected a dict of tensors, got {type(obj).__name__}")
    for key in containers:
        if key in obj and isinstance(obj[key], dict):
            obj = obj[key]
            break
    out = {}
    for k, v in obj.items():
        if not isinstance(k, str):
            raise ConversionError(f"{path}: state dict key {k!r} is not a string")
        if not isinstance(v, torch.Tensor):
            raise ConversionError(f"{path}: entry {k!r} is a {type(v).__name__}, not a tensor "
                                  f"(is this a state dict? top-level keys: {sorted(map(str, obj))[:8]})")
        out[k] = v.detach().cpu().numpy()
    if not out:
        raise ConversionError(f"{path}: the checkpoint holds no tensors")
    return out


def strip_prefixes(sd: dict, prefixes: Iterable[str]) -> dict:
    """Removes any of ``prefixes`` from the front of each key, repeatedly (e.g. both
    ``module.`` and ``encoder_q.``). Two keys that collide after stripping are an error."""
    prefixes = tuple(prefixes)
    out = {}
    for k, v in sd.items():
        s = k
        changed = True
        while changed:
            changed = False
            for pre in prefixes:
                if s.startswith(pre):
                    s, changed = s[len(pre):], True
        if s in out:
            raise ConversionError(f"keys collide after stripping {prefixes}: {s!r}")
        out[s] = v
    return out


def convert(sd: dict[str, np.ndarray], table: dict[tuple, tuple[str, str]],
            expected: dict[tuple, tuple], *, ignore: Iterable[str] = (), what: str = "checkpoint") -> dict:
    """Applies ``table`` (flax path -> (torch key, rule)) to ``sd``; returns a nested dict.

    ``expected``: flax path -> shape, every parameter the model needs. ``ignore``: regular
    expressions (full match) naming torch keys that are known extras.
    """
    ignore_re = [re.compile(p) for p in ignore]
    missing_flax = sorted(set(expected) - set(table))
    missing_torch, bad_shape, used = [], [], set()
    flat = {}
    for path, (key, rule) in table.items():
        if key not in sd:
            missing_torch.append(key)
            continue
        used.add(key)
        arr = RULES[rule](np.asarray(sd[key]))
        want = tuple(expected.get(path, arr.shape))
        if tuple(arr.shape) != want:
            bad_shape.append(f"{key} {tuple(sd[key].shape)} -> {'.'.join(map(str, path))} wants {want}")
            continue
        flat[path] = np.ascontiguousarray(arr)
    unused = sorted(k for k in sd if k not in used and not any(r.fullmatch(k) for r in ignore_re))
    problems = []
    if missing_torch:
        problems.append(f"{len(missing_torch)} missing key(s): {missing_torch}")
    if unused:
        problems.append(f"{len(unused)} unexpected key(s): {unused}")
    if bad_shape:
        problems.append(f"{len(bad_shape)} shape mismatch(es): {bad_shape}")
    if missing_flax:
        problems.append(f"{len(missing_flax)} model parameter(s) without a source: "
                        f"{['.'.join(map(str, p)) for p in missing_flax]}")
    if problems:
        raise ConversionError(f"{what} does not fit the model: " + "; ".join(problems))
    nested: dict = {}
    for path, arr in flat.items():
        d = nested
        for part in path[:-1]:
            d = d.setdefault(part, {})
        d[path[-1]] = arr
    return nested


def _default_kernel_rule(keys: tuple, shape: tuple) -> str:
    return "conv" if len(shape) == 4 else "linear"


def nnx_table(shapes: dict, leaves: dict[str, str], *, kernel_rule=_default_kernel_rule) -> tuple[dict, dict]:
    """(table, expected) for :func:`convert` from a model's string-keyed parameter shapes, when its
    NNX attribute tree mirrors the torch module tree: every ``kernel`` is the torch ``weight``
    under ``kernel_rule(keys, shape)`` (default: ``conv`` for 4-d kernels, else ``linear``);
    every other leaf is renamed by ``leaves`` (e.g. BatchNorm ``scale`` -> ``weight``) as is."""
    table, expected = {}, {}
    for path, leaf in jax.tree_util.tree_flatten_with_path(shapes)[0]:
        keys = tuple(p.key for p in path)
        if keys[-1] == "kernel":
            torch_leaf, rule = "weight", kernel_rule(keys, tuple(leaf.shape))
        else:
            torch_leaf, rule = leaves[keys[-1]], "identity"
        table[keys] = (".".join(keys[:-1] + (torch_leaf,)), rule)
        expected[keys] = tuple(leaf.shape)
    return table, expected
