"""Batched descriptor extraction and chunked top-k retrieval, on one device or sharded.

Conventions:

* Descriptors are rows ``(n, D)`` float32, L2-normalised; similarity is the dot product
  (EventGeM: ``sim = (q @ r.T).T``; distance = 1 - sim).
* Top-k returns, per query, the k references of highest similarity in descending order;
  **ties go to the lowest reference index first** (``lax.top_k`` keeps the lower index
  first, and chunks are merged as [kept so far | next chunk], so equal values stay in
  index order). The result is identical to ranking the full row.
* Memory stays bounded: at most ``query_chunk x ref_chunk`` similarities exist at once
  (split over the devices), never the whole refs x queries matrix.
* Multi-device: a 1-D :class:`jax.sharding.Mesh` with axis ``"batch"``; windows (for
  extraction) and queries (for retrieval) are split over it, weights and references are
  replicated. Batch and chunk sizes are rounded up to a multiple of the device count.
* Fixed shapes: every call of a compiled function sees the same batch / chunk size; the
  last batch is padded (zeros) and the padded rows are dropped, so padding never reaches
  a result (every window and every query is computed independently).
"""

from __future__ import annotations

import functools
import math
from collections.abc import Iterable, Iterator

import jax
import jax.numpy as jnp
import numpy as np
from flax import nnx
from jax.sharding import Mesh, NamedSharding
from jax.sharding import PartitionSpec as P
from tqdm import tqdm

from eventgem_jax.backend import policy
from eventgem_jax.errors import EventGemError

AXIS = "batch"


def make_mesh(devices=None) -> Mesh:
    """A 1-D mesh over ``devices`` (default: all) with the batch axis ``"batch"``."""
    devices = list(jax.devices() if devices is None else devices)
    if not devices:
        raise EventGemError("no devices to build a mesh over")
    return Mesh(np.array(devices), (AXIS,))


def _round_up(n: int, m: int) -> int:
    return -(-n // m) * m


def _mesh_size(mesh: Mesh | None) -> int:
    return 1 if mesh is None else int(mesh.devices.size)


# --------------------------------------------------------------------------- extraction


@functools.lru_cache(maxsize=16)
def _compiled_forward(graphdef, bs: int, mb: int | None, mesh: Mesh | None):
    """The jitted ``forward(state, frames)`` of one model structure, batch size, micro-batch
    and mesh, shared by every :class:`DescriptorExtractor` built for them, so a new extractor
    of an already-seen model (e.g. the same weights loaded again) neither retraces nor
    recompiles. Keyed on the NNX graphdef (static structure and configuration, no arrays,
    compared by value): the parameters are an argument, so this cache keeps none alive."""

    def forward(state, x):
        net = nnx.merge(graphdef, state)
        if mb is None:
            return net(x)
        y = jax.lax.map(net, x.reshape(bs // mb, mb, *x.shape[1:]))
        return y.reshape(bs, *y.shape[2:])

    if mesh is None:
        return jax.jit(forward)
    rep, x_sharding = NamedSharding(mesh, P()), NamedSharding(mesh, P(AXIS))
    return jax.jit(forward, in_shardings=(rep, x_sharding), out_shardings=x_sharding)


class DescriptorExtractor:
    """Runs a model over window batches of a fixed size under one jit.

    Args:
      model: an NNX module mapping (B, H, W, C) frames to (B, D) descriptors (e.g.
        :class:`~eventgem_jax.models.ecdpt.EcdptGeM`).
      batch_size: windows per compiled call (rounded up to a multiple of the devices).
      mesh: shard windows over this mesh's ``"batch"`` axis; None: the default device.
      micro_batch: on one device, run the batch through the network this many windows
        at a time inside the same compiled call (``lax.map``), when it divides the batch;
        None: the whole batch at once; ``"auto"`` (default): the backend policy's
        (:mod:`eventgem_jax.backend`: 8 on CPU, where their activations stay in cache).
    """

    def __init__(self, model, *, batch_size: int = 32, mesh: Mesh | None = None, micro_batch: int | None | str = "auto"):
        if batch_size <= 0:
            raise EventGemError(f"batch size must be positive, got {batch_size}")
        self.mesh = mesh
        self.batch_size = _round_up(batch_size, _mesh_size(mesh))
        self._check = getattr(getattr(model, "backbone", model), "check_input", None)
        graphdef, state = nnx.split(model)
        bs = self.batch_size
        if micro_batch == "auto":
            micro_batch = policy().ecdpt_micro_batch
        mb = micro_batch if (mesh is None and micro_batch and bs > micro_batch and bs % micro_batch == 0) else None
        self.micro_batch = mb
        self._fn = _compiled_forward(graphdef, bs, mb, mesh)
        if mesh is None:
            self._state = state
            self._x_sharding = None
        else:
            rep, self._x_sharding = NamedSharding(mesh, P()), NamedSharding(mesh, P(AXIS))
            self._state = jax.device_put(state, rep)

    def _one(self, frames) -> np.ndarray:
        # frames: numpy, or a jax.Array already on the device (iter_frames(device=True)),
        # which is padded and fed there, never copied through the host.
        n = frames.shape[0]
        x = jnp.asarray(frames, jnp.float32)
        if n < self.batch_size:
            x = jnp.concatenate([x, jnp.zeros((self.batch_size - n,) + x.shape[1:], x.dtype)])
        if self._x_sharding is not None:
            x = jax.device_put(x, self._x_sharding)
        return np.asarray(self._fn(self._state, x))[:n]

    def __call__(self, frames, *, progress: bool = False) -> np.ndarray:
        """Descriptors (n, D) float32 of frames (n, H, W, C)."""
        frames = np.asarray(frames, np.float32)
        if frames.ndim != 4:
            raise EventGemError(f"window batches must be (n, H, W, C), got shape {frames.shape}")
        if self._check is not None:
            self._check(frames)
        out = list(self.iter_batches(frames, progress=progress))
        if not out:
            return np.zeros((0, 0), np.float32)
        return np.concatenate(out)

    def iter_batches(self, frames: np.ndarray, *, progress: bool = False) -> Iterator[np.ndarray]:
        n = frames.shape[0]
        starts = range(0, n, self.batch_size)
        if progress:

            starts = tqdm(starts, total=math.ceil(n / self.batch_size), unit="batch", desc="describe", leave=False)
        for s in starts:
            yield self._one(frames[s:s + self.batch_size])

    def stream(self, batches: Iterable[np.ndarray]) -> Iterator[np.ndarray]:
        """Descriptors for each array of frames from ``batches`` (any sizes), in order."""
        for frames in batches:
            if not isinstance(frames, jax.Array):
                frames = np.asarray(frames, np.float32)
            if frames.ndim != 4:
                raise EventGemError(f"window batches must be (n, H, W, C), got shape {frames.shape}")
            if self._check is not None:
                self._check(frames)
            yield from self.iter_batches(frames)


# --------------------------------------------------------------------------- retrieval


def _check_bank(references: np.ndarray, queries: np.ndarray, k: int) -> None:
    if references.ndim != 2 or queries.ndim != 2:
        raise EventGemError(f"descriptors must be (n, D); got references {references.shape}, queries {queries.shape}")
    if references.shape[0] == 0:
        raise EventGemError("the reference bank is empty")
    if k <= 0:
        raise EventGemError(f"top-k must be positive, got {k}")
    if references.shape[0] < k:
        raise EventGemError(f"the reference bank holds {references.shape[0]} descriptors, fewer than k = {k}")
    if references.shape[1] != queries.shape[1]:
        raise EventGemError(f"descriptor widths differ: references {references.shape[1]}, queries {queries.shape[1]}")
    for name, a in (("references", references), ("queries", queries)):
        if not np.all(np.isfinite(a)):
            raise EventGemError(f"{name} hold non-finite descriptor values")


@functools.lru_cache(maxsize=16)
def _topk_fn(k: int, n_refs: int, ref_chunk: int, mesh: Mesh | None):
    kc = min(k, ref_chunk)

    def run(q, refs):  # q (qc, D); refs (n_chunks, ref_chunk, D)
        def step(carry, xs):
            vals, idx = carry
            r, c = xs
            sim = jnp.einsum("qd,rd->qr", q, r, precision=jax.lax.Precision.HIGHEST)
            col = c * ref_chunk + jnp.arange(ref_chunk, dtype=jnp.int32)
            sim = jnp.where(col[None, :] < n_refs, sim, -jnp.inf)  # padded references never win
            v, i = jax.lax.top_k(sim, kc)
            # [kept | new]: kept indices are all lower, so ties stay lowest-index first.
            allv = jnp.concatenate([vals, v], axis=1)
            alli = jnp.concatenate([idx, col[i]], axis=1)
            v2, j = jax.lax.top_k(allv, k)
            return (v2, jnp.take_along_axis(alli, j, axis=1)), None

        init = (jnp.full((q.shape[0], k), -jnp.inf, q.dtype), jnp.full((q.shape[0], k), n_refs, jnp.int32))
        chunks = jnp.arange(refs.shape[0], dtype=jnp.int32)
        (vals, idx), _ = jax.lax.scan(step, init, (refs, chunks))
        return idx, vals

    if mesh is None:
        return jax.jit(run)
    qs, rep = NamedSharding(mesh, P(AXIS)), NamedSharding(mesh, P())
    return jax.jit(run, in_shardings=(qs, rep), out_shardings=(qs, qs))


def top_k(references, queries, k: int = 50, *, ref_chunk: int = 4096, query_chunk: int = 1024,
          mesh: Mesh | None = None, progress: bool = False) -> tuple[np.ndarray, np.ndarray]:
    """The k most similar references of every query.

    Args:
      references: (n_ref, D) L2-normalised descriptors (the bank).
      queries: (n_query, D) L2-normalised descriptors.
      k: how many references per query (n_ref >= k).
      ref_chunk, query_chunk: the similarity block computed at once is at most
        query_chunk x ref_chunk float32 (16 MiB by default), whatever the bank size.
      mesh: split the queries over this mesh's ``"batch"`` axis.

    Returns:
      (indices (n_query, k) int32, similarity (n_query, k) float32), best first; ties go
      to the lowest reference index.
    """
    references = np.asarray(references, np.float32)
    queries = np.asarray(queries, np.float32)
    _check_bank(references, queries, k)
    if ref_chunk <= 0 or query_chunk <= 0:
        raise EventGemError(f"chunk sizes must be positive, got ref_chunk={ref_chunk}, query_chunk={query_chunk}")
    n_ref, d = references.shape
    n_q = queries.shape[0]
    if n_q == 0:
        return np.zeros((0, k), np.int32), np.zeros((0, k), np.float32)
    ndev = _mesh_size(mesh)
    rc = min(ref_chunk, n_ref)
    qc = _round_up(min(query_chunk, n_q), ndev)
    n_chunks = -(-n_ref // rc)
    refs = np.zeros((n_chunks * rc, d), np.float32)
    refs[:n_ref] = references
    refs = refs.reshape(n_chunks, rc, d)
    fn = _topk_fn(k, n_ref, rc, mesh)
    refs_dev = jnp.asarray(refs) if mesh is None else jax.device_put(refs, NamedSharding(mesh, P()))
    idx_out = np.empty((n_q, k), np.int32)
    sim_out = np.empty((n_q, k), np.float32)
    starts = range(0, n_q, qc)
    if progress:

        starts = tqdm(starts, total=math.ceil(n_q / qc), unit="chunk", desc="retrieve", leave=False)
    for s in starts:
        q = queries[s:s + qc]
        n = q.shape[0]
        if n < qc:
            q = np.concatenate([q, np.zeros((qc - n, d), np.float32)])
        idx, sim = fn(q if mesh is None else jax.device_put(q, NamedSharding(mesh, P(AXIS))), refs_dev)
        idx_out[s:s + n] = np.asarray(idx)[:n]
        sim_out[s:s + n] = np.asarray(sim)[:n]
    return idx_out, sim_out


def similarity_matrix(references, queries, *, max_elements: int = 1 << 26) -> np.ndarray:
    """The full (n_ref, n_query) similarity matrix (EventGeM's layout), for small banks only.

    Refuses more than ``max_elements`` entries; use :func:`top_k` for real traverses.
    """
    references = np.asarray(references, np.float32)
    queries = np.asarray(queries, np.float32)
    _check_bank(references, queries, 1)
    if references.shape[0] * queries.shape[0] > max_elements:
        raise EventGemError(f"a {references.shape[0]} x {queries.shape[0]} similarity matrix exceeds "
                            f"max_elements={max_elements}; use top_k")
    return np.asarray(jnp.einsum("rd,qd->rq", references, queries, precision=jax.lax.Precision.HIGHEST))


def pad_to_devices(frames, mesh: Mesh) -> tuple[jax.Array, int]:
    """(frames padded with zeros to a multiple of the mesh's devices and placed split over
    its batch axis, the original count): for the ``shard_map`` extractors, which drop the
    padded rows again. ``frames``: numpy or a jax.Array (padded where it lives)."""
    n = frames.shape[0]
    m = _round_up(max(n, 1), _mesh_size(mesh))
    if m > n:
        xp = jnp if isinstance(frames, jax.Array) else np
        frames = xp.concatenate([frames, xp.zeros((m - n,) + frames.shape[1:], frames.dtype)])
    return jax.device_put(frames, NamedSharding(mesh, P(AXIS))), n


def mesh_for(devices: int) -> Mesh | None:
    """The CLI's ``--devices N``: None for 1 (the default device), a mesh over the first N
    devices otherwise (0: all of them). This process's devices only: in a distributed run
    (:mod:`eventgem_jax.distributed`) each process shards its own share over its own devices."""
    avail = jax.local_devices()
    if devices < 0:
        raise EventGemError(f"--devices must be >= 0, got {devices}")
    if devices == 1 or (devices == 0 and len(avail) == 1):
        return None
    n = len(avail) if devices == 0 else devices
    if n > len(avail):
        raise EventGemError(f"--devices {devices}: only {len(avail)} device(s) available")
    return make_mesh(avail[:n])


__all__ = ["AXIS", "DescriptorExtractor", "make_mesh", "mesh_for", "pad_to_devices",
           "similarity_matrix", "top_k"]
