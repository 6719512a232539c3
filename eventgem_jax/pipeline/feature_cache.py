"""On-disk cache of per-traverse features (global descriptors, keypoints, depth), with resume.

Layout: ``ROOT/STAGE/KEY/`` per stage and key, holding

* ``meta.json``: the key's inputs, human readable (what was computed, from what);
* ``chunk-START-STOP.npz``: windows [START, STOP) of the stage, one file per compiled batch,
  written atomically (temporary name, then rename) as soon as the batch is done: feature
  arrays (``a/NAME``), per-window seconds of each timed stage (``t/STAGE``) and, for a
  recurrent model, the state after window STOP-1 (``s/I``, the state's leaves in order);
* ``complete.json``: the completion marker (window count, chunk names, the last
  representation call's time).

The key is the SHA-256 of a canonical JSON (sorted keys) of :meth:`StageCache` inputs: the
stage, the code (:func:`eventgem_jax.provenance.code_version`: eventgem_jax's version, a SHA-256
over every ``.py`` file of the whole package, jax's version, the cache format), the networks'
compute precision (:mod:`eventgem_jax.precision`: a bfloat16 run never reads float32 features), the weights' SHA-256 (:func:`eventgem_jax.checkpoint.weights_fingerprint`),
a ``train-gem`` run's SHA-256, the representation (``RepresentationSpec.describe()``), the
window length / offset / max windows, the hot-pixel list's SHA-256 and the events file's
identity: resolved path, size and modification time (ns). The events' *content* is not
hashed: that would mean reading a multi-GB recording at every run, which costs about as
much as windowing it; a file rewritten in place keeps its key only if its size and mtime
are unchanged (``touch`` it, or pass ``--no-cache``, after editing a file with a tool that
preserves mtimes). The batch size and the device count are not in the key: features do
not depend on them (tests/test_feature_cache.py, on CPU: global descriptors and keypoints
bit for bit across batch sizes and 1 vs 2 devices; feed-forward depth sharded over 2
devices within 5e-7 m, tested at 1e-5 m).

Loading (:meth:`StageCache.load`) walks the chunks from window 0; the first one that is
missing, unreadable, truncated (zip CRC / central directory), or whose arrays disagree with
its window range ends the usable prefix, and it and every later chunk are deleted, never
loaded. A stage resumes from the end of that prefix.
"""

from __future__ import annotations

import dataclasses
import json
import os
import pathlib
import re
import zipfile

import numpy as np

from eventgem_jax.errors import EventGemError
from eventgem_jax.fsutil import atomic_write_file
from eventgem_jax.provenance import cache_record, digest

ENV = "EVENTGEM_CACHE"
META_FILE = "meta.json"
COMPLETE_FILE = "complete.json"
_CHUNK = re.compile(r"^chunk-(\d{9})-(\d{9})\.npz$")


def default_root() -> pathlib.Path:
    """``$EVENTGEM_CACHE``, else ``~/.cache/eventgem-jax/features``."""
    env = os.environ.get(ENV)
    return pathlib.Path(env) if env else pathlib.Path.home() / ".cache" / "eventgem-jax" / "features"


def cache_key(inputs: dict) -> str:
    """The key of a full inputs record (:func:`eventgem_jax.provenance.digest`)."""
    return digest(inputs)


def _write_json_atomic(path: pathlib.Path, doc) -> None:
    text = json.dumps(doc, indent=2, sort_keys=True)
    atomic_write_file(path, lambda tmp: pathlib.Path(tmp).write_text(text))


@dataclasses.dataclass
class Loaded:
    """What :meth:`StageCache.load` found.

    windows: the end of the usable prefix [start, windows) (start: 0 unless a share was asked
    for). arrays: their feature arrays.
    seconds: ``{stage: (windows,) per-window seconds}`` as measured when they were computed.
    state: the recurrent state's leaves after the last loaded window (None if none stored).
    complete: the stage finished (a cache hit). tail: ``complete.json``'s extra timing.
    dropped: names of the chunks found corrupt or out of order and deleted.
    """

    windows: int = 0
    arrays: dict = dataclasses.field(default_factory=dict)
    seconds: dict = dataclasses.field(default_factory=dict)
    state: list | None = None
    complete: bool = False
    tail: dict = dataclasses.field(default_factory=dict)
    dropped: list = dataclasses.field(default_factory=list)


class StageCache:
    """The cache folder of one stage of one traverse under one key.

    Args:
      root: the cache root (``--cache``).
      stage: "global", "keypoints" or "depth".
      inputs: everything the features depend on (JSON-serialisable); the code version is
        added here.
    """

    def __init__(self, root, stage: str, inputs: dict):
        self.key, self.inputs = cache_record(stage, inputs)
        self.stage = stage
        self.dir = pathlib.Path(root) / stage / self.key
        self.status = None  # set by the pipeline: "hit", "resumed at window N" or "computed"
        self.processes, self.owner = 1, None  # a distributed run: its process count, a stream's owner

    # ------------------------------------------------------------------ reading

    def _chunks(self) -> list[tuple[int, int, pathlib.Path]]:
        if not self.dir.is_dir():
            return []
        out = []
        for p in self.dir.iterdir():
            m = _CHUNK.match(p.name)
            if m:
                out.append((int(m.group(1)), int(m.group(2)), p))
        return sorted(out)

    @staticmethod
    def _read_chunk(path: pathlib.Path, start: int, stop: int):
        try:
            with np.load(path, allow_pickle=False) as d:
                got = {k: d[k] for k in d.files}  # reads every member: the zip CRCs are checked
        except (OSError, ValueError, EOFError, KeyError, zipfile.BadZipFile):
            return None
        n = stop - start
        arrays = {k[2:]: v for k, v in got.items() if k.startswith("a/")}
        seconds = {k[2:]: v for k, v in got.items() if k.startswith("t/")}
        if not arrays or any(v.ndim == 0 or len(v) != n for v in (*arrays.values(), *seconds.values())):
            return None
        idx = sorted(int(k[2:]) for k in got if k.startswith("s/"))
        if idx != list(range(len(idx))):
            return None
        state = [got[f"s/{i}"] for i in idx] if idx else None
        return arrays, seconds, state

    def load(self, start: int = 0, stop: int | None = None) -> Loaded:
        """The usable prefix of the cache (see the module docstring); deletes bad chunks.

        ``start`` / ``stop``: one process's share of a distributed run
        (:meth:`eventgem_jax.distributed.Cluster.share`): the prefix of windows [start, stop)
        from ``start`` (``Loaded.windows`` counts from 0, so it is where the share resumes),
        and only chunks that begin in the share are ever deleted: another process owns the
        rest. A finished stage is loaded whole whatever the share (``complete``)."""
        if start == 0 and stop is None:
            return self._load_from(0, None)
        if self.is_complete():
            whole = self._load_from(0, None, delete=False)
            if whole.complete:
                return whole
        return self._load_from(start, stop)

    def is_complete(self) -> bool:
        """Whether the stage looks finished (its marker, and chunk names that tile [0, windows)),
        from the names alone: :meth:`load` still checks every chunk's contents."""
        try:
            windows = json.loads((self.dir / COMPLETE_FILE).read_text()).get("windows")
        except (OSError, ValueError, AttributeError):
            return False
        pos = 0
        for c0, c1, _ in self._chunks():
            if c0 == pos and c1 > c0:
                pos = c1
        return isinstance(windows, int) and windows > 0 and pos == windows

    def _load_from(self, start: int, stop: int | None, *, delete: bool = True) -> Loaded:
        res = Loaded(windows=start)
        parts, secs = [], []
        mine = [c for c in self._chunks() if c[0] >= start and (stop is None or c[0] < stop)]
        bad_from = None
        for i, (c0, c1, path) in enumerate(mine):
            ok = c0 == res.windows and c1 > c0 and (stop is None or c1 <= stop)
            got = self._read_chunk(path, c0, c1) if ok else None
            if got is not None and parts and (set(got[0]) != set(parts[0]) or set(got[1]) != set(secs[0])):
                got = None
            if got is None:
                bad_from = i
                break
            parts.append(got[0])
            secs.append(got[1])
            res.state = got[2]
            res.windows = c1
        if bad_from is not None:
            for _, _, path in mine[bad_from:]:
                res.dropped.append(path.name)
                if delete:
                    path.unlink(missing_ok=True)
        marker = self.dir / COMPLETE_FILE
        if marker.is_file() and start == 0 and stop is None:
            try:
                done = json.loads(marker.read_text())
            except (OSError, json.JSONDecodeError):
                done = None
            if done is not None and done.get("windows") == res.windows and res.windows > 0 and not res.dropped:
                res.complete = True
                res.tail = done.get("tail", {})
            elif delete:
                marker.unlink(missing_ok=True)
        if parts:
            res.arrays = {k: np.concatenate([p[k] for p in parts]) for k in parts[0]}
            res.seconds = {k: np.concatenate([s[k] for s in secs]) for k in secs[0]}
        return res

    # ------------------------------------------------------------------ writing

    def begin(self) -> None:
        """Creates the folder and its ``meta.json`` (before the first chunk)."""
        try:
            self.dir.mkdir(parents=True, exist_ok=True)
            if not (self.dir / META_FILE).is_file():
                _write_json_atomic(self.dir / META_FILE, self.inputs)
        except OSError as exc:
            raise EventGemError(f"{self.dir}: cannot write the feature cache ({exc.strerror}); "
                                f"choose another --cache or pass --no-cache") from None

    def write_chunk(self, start: int, arrays: dict, seconds: dict, state=None) -> None:
        """Windows [start, start + n) atomically: arrays (n, ...), per-window seconds, state leaves."""
        n = len(next(iter(arrays.values())))
        path = self.dir / f"chunk-{start:09d}-{start + n:09d}.npz"
        payload = {f"a/{k}": np.asarray(v) for k, v in arrays.items()}
        payload.update({f"t/{k}": np.asarray(v, np.float64) for k, v in seconds.items()})
        if state is not None:
            payload.update({f"s/{i}": np.asarray(v) for i, v in enumerate(state)})
        try:
            atomic_write_file(path, lambda tmp: np.savez(tmp, **payload), suffix=".npz")
        except OSError as exc:
            raise EventGemError(f"{path}: cannot write the feature cache ({exc.strerror}); "
                                f"choose another --cache or pass --no-cache") from None

    def finish(self, windows: int, tail: dict) -> None:
        """Writes the completion marker."""
        _write_json_atomic(self.dir / COMPLETE_FILE,
                           {"windows": int(windows), "tail": tail,
                            "chunks": [p.name for _, _, p in self._chunks()]})

    def report(self) -> dict:
        """What results.json records for this stage."""
        out = {"cache": self.status, "key": self.key, "dir": str(self.dir)}
        if self.processes > 1:  # a distributed run: who computed what
            out["processes"] = self.processes
            out["computed_by"] = "shares of every process" if self.owner is None else f"process {self.owner}"
        return out
