"""Atomic writes (build a file or a directory beside its target, then rename it into place),
and reading the versioned JSON records those directories carry.

A reader (or a later run) sees either the old target or the complete new one, never a
half-written one, and a failure leaves no temporary file or folder behind. Overwrite checks
and their messages stay with the callers.
"""

from __future__ import annotations

import contextlib
import json
import os
import shutil
import tempfile

from eventgem_jax.errors import EventGemError


@contextlib.contextmanager
def atomic_dir(target, *, create: bool = True):
    """Yields the path of a new directory to fill; on a clean exit it replaces ``target``.

    The new directory lives in a temporary sibling folder of ``target`` (same filesystem, so
    the final rename is atomic); with ``create=False`` it is not created, for writers that
    insist on making it themselves (orbax). The parent of ``target`` is created if missing.
    An existing ``target`` is moved aside, not deleted, until the new one is in place; if the
    body raises, or the rename fails, ``target`` is left as it was. The temporary folder (and
    the old target) are removed in every case.
    """
    target = os.path.abspath(os.fspath(target))
    parent, name = os.path.split(target)
    os.makedirs(parent, exist_ok=True)
    staging = tempfile.mkdtemp(prefix=f".{name}.", dir=parent)
    new = os.path.join(staging, "new")
    try:
        if create:
            os.mkdir(new)
        yield new
        if os.path.lexists(target):
            old = os.path.join(staging, "old")
            os.rename(target, old)
            try:
                os.rename(new, target)
            except BaseException:
                os.rename(old, target)
                raise
        else:
            os.rename(new, target)
    finally:
        shutil.rmtree(staging, ignore_errors=True)


def atomic_write_file(path, write, *, suffix: str = "") -> None:
    """Calls ``write(tmp)`` on the hidden sibling ``.NAME.PID.tmpSUFFIX``, then renames it to ``path``.

    ``suffix`` keeps writers that pick a format from the extension (or append one, as
    ``np.savez`` does without ``.npz``) writing the temporary file itself. The temporary file
    is removed if anything fails; ``path`` keeps its old contents then.
    """
    path = os.fspath(path)
    parent, name = os.path.split(path)
    tmp = os.path.join(parent, f".{name}.{os.getpid()}.tmp{suffix}")
    try:
        write(tmp)
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.remove(tmp)


def read_json_record(directory, name: str, *, label: str, fmt: int, kind: str | None = None,
                     record: str = "manifest", missing: str | None = None) -> dict:
    """Reads the versioned JSON record ``directory/name`` (weights metadata, bank and artefact
    manifests, train-gem results): clear errors when it is missing, unreadable, of another
    ``kind`` (checked first, so a wrong folder is named as such) or of another format.
    ``label`` names the folder's kind in messages ("weights", "bank", ...); ``missing`` what
    the folder is not when the record is absent (default "an eventgem LABEL")."""
    path = os.path.join(os.fspath(directory), name)
    if not os.path.isfile(path):
        raise EventGemError(f"{os.fspath(directory)}: not {missing or f'an eventgem {label}'} (no {name})")
    try:
        with open(path, encoding="utf-8") as f:
            doc = json.load(f)
    except (OSError, json.JSONDecodeError) as exc:
        raise EventGemError(f"{path}: unreadable {record} ({exc})") from None
    if kind is not None and doc.get("kind") != kind:
        raise EventGemError(f"{directory}: holds an eventgem {doc.get('kind')!r}, not a {kind}")
    if doc.get("format") != fmt:
        raise EventGemError(f"{directory}: {label} format {doc.get('format')!r}, this version reads {fmt}")
    return doc
