"""A traverse's windows streamed through one feature stage, with the feature cache, on one
process or shared among the processes of a distributed run.

:func:`run_stage` is the one loop every per-window stage of the evaluation uses (global
descriptors, keypoints, depth, EventVLAD, E2VID + AP-GeM): windows from
:func:`eventgem_jax.frames.build.iter_frames` in compiled batches, each batch's features
written to the :class:`~eventgem_jax.pipeline.feature_cache.StageCache` as soon as it is
done, timings to a :class:`~eventgem_jax.pipeline.runners.Timed`.

In a distributed run (:mod:`eventgem_jax.distributed`) a stage whose windows are independent
is split: each process builds the representations and features of its contiguous share of
the windows only (:meth:`~eventgem_jax.distributed.Cluster.share` of the window count the
recording's time range gives), writes its share's chunks to the shared cache (distinct chunk
names, so no two processes write one file), and the shares are gathered in window order on
every process. A stage that carries state from window to window (a recurrent depth model,
EventVLAD's triplets, E2VID) is one stream: one process computes the whole traverse
(the k-th such stream of the run goes to process k mod N) and the others receive it. Process 0 writes
the cache's completion marker once every share is in. A stage the cache holds complete is
read, not computed, by every process. The features are identical to a one-process run's:
each window's features depend on its events only (tests/test_distributed.py).
"""

from __future__ import annotations

import json
import time
import zlib

import jax
import numpy as np
from tqdm import tqdm

from eventgem_jax import distributed
from eventgem_jax.errors import EventGemError
from eventgem_jax.frames.build import expected_windows, iter_frames


def _progress_bar(source, window_kw, desc, initial, enabled, stop=None):
    total = expected_windows(source, window_us=window_kw.get("window_us"), offset_us=window_kw.get("offset_us"),
                             max_windows=window_kw.get("max_windows")) if enabled else None
    if total is not None and stop is not None:
        total = min(total, stop)
    return tqdm(total=total, initial=initial, unit="win", desc=desc, leave=False, dynamic_ncols=True,
                disable=not enabled)


def _concat(parts: list) -> dict:
    return {k: np.concatenate([p[k] for p in parts]) for k in parts[0]}


def _cap(window_kw: dict, stop: int | None) -> dict:
    if stop is None:
        return window_kw
    cap = window_kw.get("max_windows")
    return {**window_kw, "max_windows": stop if cap is None else min(cap, stop)}


def _run_range(stage, source_factory, spec, window_kw, timer, batch_size, make_compute, cache, progress,
               start: int = 0, stop: int | None = None, initial_state=None,
               state_out: list | None = None) -> tuple[dict | None, bool]:
    """Windows [start, stop) of the stage (stop None: to the end); (arrays or None if the share
    is empty, whether the cache held the whole stage). A whole run (start 0, stop None) writes
    the cache's completion marker. ``initial_state``: the state's leaves before window 0 (None:
    the model's own); ``state_out`` gets the leaves after the last window appended."""
    parts, done, state, got = [], start, None, None
    whole = start == 0 and stop is None
    if cache is not None:
        got = cache.load(start, stop)
        if got.complete:
            for k, v in got.seconds.items():
                timer.add_per_window(k, 0, v)
            for k, v in got.tail.items():
                timer.add(k, float(v["seconds"]), tuple(v["windows"]))
            cache.status = "hit"
            if state_out is not None:
                state_out.append(got.state)
            return got.arrays, True
        done = got.windows
        if done > start:
            parts.append(got.arrays)
            for k, v in got.seconds.items():
                timer.add_per_window(k, start, v)
        cache.begin()
    if stop is not None and done >= stop:
        if cache is not None:
            cache.status = "hit"
        if state_out is not None:
            state_out.append(None if got is None else got.state)
        return (_concat(parts) if parts else None), False
    compute, restore = make_compute()
    leaves = got.state if got is not None and got.state is not None else initial_state if done == 0 else None
    if leaves is not None:
        state = restore(leaves)
    source = source_factory()
    it = iter_frames(source, spec, batch_size=batch_size, skip_windows=done, device=True, **_cap(window_kw, stop))
    pos, last = done, (max(done - 1, 0), done)
    with _progress_bar(source, window_kw, progress, done, progress is not None, stop) as bar:
        while True:
            t0 = time.perf_counter()
            try:
                b = next(it)
            except StopIteration:
                tail = time.perf_counter() - t0  # the windowing after the last batch
                break
            t_rep = time.perf_counter() - t0
            t1 = time.perf_counter()
            arrays, state = compute(b.frames, state)
            t_feat = time.perf_counter() - t1
            n = len(b.frames)
            arrays = {**arrays, "t_start_us": b.t_start_us}
            last = (pos, pos + n)
            timer.add("representations", t_rep, last)
            timer.add(stage, t_feat, last)
            if cache is not None:
                leaves = None if state is None else [np.asarray(x) for x in jax.tree.leaves(state)]
                cache.write_chunk(pos, arrays, {"representations": np.full(n, t_rep / n),
                                                stage: np.full(n, t_feat / n)}, leaves)
            parts.append(arrays)
            pos += n
            bar.update(n)
    if whole and pos == 0:
        raise EventGemError("the traverse has no windows")
    timer.add("representations", tail, last)
    if cache is not None:
        if whole:
            cache.finish(pos, {"representations": {"seconds": tail, "windows": list(last)}})
        cache.status = "computed" if done == start else f"resumed at window {done}"
    if state_out is not None:
        state_out.append(None if state is None else [np.asarray(x) for x in jax.tree.leaves(state)])
    return (_concat(parts) if parts else None), False


def run_stage(stage, source_factory, spec, window_kw, timer, batch_size, make_compute, *, cache=None,
              progress: str | None = None, split: bool = True, initial_state=None,
              state_out: list | None = None) -> dict:
    """Streams a traverse's windows through ``compute`` batch by batch; returns the
    concatenated arrays (with ``t_start_us``).

    ``make_compute()`` -> (compute(frames, state) -> (dict of (n, ...) arrays, state),
    restore(state leaves) -> state); it is only called when something must be computed, so
    a cache hit never loads a model. ``cache``: a
    :class:`~eventgem_jax.pipeline.feature_cache.StageCache`; a hit returns the stored features and
    charges ``timer`` the seconds measured when they were computed; a partial cache resumes
    at its first missing window without building the finished windows' representations
    (``iter_frames(skip_windows=...)``). ``progress``: a progress-bar label (None: silent).
    ``split``: the windows are independent (no state), so a distributed run may share them
    out (see the module docstring). A stateful stream (``split`` False) may start from
    ``initial_state`` (the state's leaves; None: the model's own initial state), and appends
    the leaves of its state after the last window (None for a stateless stage) to
    ``state_out`` when one is given (on every process of a distributed run). The cache key
    must then name the initial state: a cache entry stores the states that followed from it.
    """
    cl = distributed.current()
    if cl.count == 1:
        return _run_range(stage, source_factory, spec, window_kw, timer, batch_size, make_compute, cache, progress,
                          initial_state=initial_state, state_out=state_out)[0]
    return _run_shared(cl, stage, source_factory, spec, window_kw, timer, batch_size, make_compute, cache, progress,
                       split and not spec.history, initial_state, state_out)


def state_from_leaves(like, leaves, *, what: str):
    """A recurrent state of ``like``'s structure from the leaves a cache chunk stored
    (``s/I``); a one-line error when the counts disagree (the cache of another model)."""
    treedef = jax.tree.structure(like)
    if treedef.num_leaves != len(leaves):
        raise EventGemError(f"the cached {what} state has {len(leaves)} arrays, the model's {treedef.num_leaves}")
    return jax.tree.unflatten(treedef, [jax.numpy.asarray(x) for x in leaves])


def stream_owner(stage: str, source, window_kw: dict, count: int) -> int:
    """The process that runs an unsplittable stream (a recurrent model's traverse): a function of
    the stream alone (stage, recording, windowing), the same on every process, so streams of
    different traverses spread over the processes without any state kept between calls."""
    what = json.dumps([stage, str(getattr(source, "path", source)),
                       {k: (None if v is None else np.asarray(v).tolist()) for k, v in sorted(window_kw.items())}],
                      sort_keys=True)
    return zlib.crc32(what.encode()) % count


def _run_shared(cl, stage, source_factory, spec, window_kw, timer, batch_size, make_compute, cache, progress, split,
                initial_state=None, state_out=None):
    every = distributed.gather_arrays({"hit": np.bool_(cache is not None and cache.is_complete())},
                                      what=f"{stage} cache check")
    if all(bool(g["hit"]) for g in every):  # read by every process, nothing to share
        return _run_range(stage, source_factory, spec, window_kw, timer, batch_size, make_compute, cache, None,
                          initial_state=initial_state, state_out=state_out)[0]
    n_est = expected_windows(source_factory(), window_us=window_kw.get("window_us"),
                             offset_us=window_kw.get("offset_us"), max_windows=window_kw.get("max_windows")) \
        if split else None
    owner = None
    if n_est is None:
        owner = stream_owner(stage, source_factory(), window_kw, cl.count)
        start, stop = (0, None) if cl.index == owner else (0, 0)
    else:
        start, stop = cl.share(n_est)
    local = type(timer)()
    arrays, mine = None, []
    if stop != 0:
        arrays, hit = _run_range(stage, source_factory, spec, window_kw, local, batch_size, make_compute, cache,
                                 progress if cl.writer or owner is not None else None, start, stop,
                                 initial_state=initial_state if owner is not None else None, state_out=mine)
        if hit:  # this host's cache holds the whole stage, a peer's does not: contribute the share
            arrays, local = {k: v[start:stop] for k, v in arrays.items()}, type(timer)()
    payload = {} if arrays is None else {f"a/{k}": v for k, v in arrays.items()}
    payload.update(local.to_arrays(start))
    if owner is not None and stop != 0 and mine and mine[0] is not None:  # the stream's final state, to all
        # ("state/": not a timer key, which Timed.add_arrays reads)
        payload.update({f"state/{i:04d}": np.asarray(x) for i, x in enumerate(mine[0])})
    got = distributed.gather_arrays(payload, what=f"{stage} features")
    parts, final = [], None
    for g in got:
        timer.add_arrays(g)
        if any(k.startswith("a/") for k in g):
            parts.append({k[2:]: v for k, v in g.items() if k.startswith("a/")})
        if any(k.startswith("state/") for k in g):
            final = [g[k] for k in sorted(k for k in g if k.startswith("state/"))]
    if state_out is not None:
        state_out.append(final)
    if not parts:
        raise EventGemError("the traverse has no windows")
    out = _concat(parts)
    if cache is not None:
        if owner is None and cl.writer:  # every share is in the cache: mark the stage complete
            cache.finish(len(out["t_start_us"]), {})
        cache.status = cache.status or "computed"
        cache.processes, cache.owner = cl.count, owner
    return out


__all__ = ["run_stage"]
