"""Several cooperating processes (and hosts) with JAX's own multi-controller runtime.

A run of ``evaluate``, ``build-bank``, ``train-gem``, ``describe``, ``keypoints`` or
``depth`` may be started as N processes of one job. Each process finds its place the way JAX
does: from explicit ``--coordinator HOST:PORT --num-processes N --process-id I``, or, with
``--distributed`` (implied when the environment names a multi-process job: SLURM with more
than one task, Open MPI, ``JAX_COORDINATOR_ADDRESS``), from
:func:`jax.distributed.initialize`'s own cluster detection. A single process needs nothing
and never initialises the runtime.

What the processes share is small and explicit (the rest of the package asks
:func:`current` and works on its share):

* :meth:`Cluster.share`: the contiguous window range [start, stop) of a traverse a process
  computes (the last process takes everything from its start on, so the split is exact even
  where the window count is only estimated);
* :func:`gather_arrays`: every process's dict of host arrays, in process order, over JAX's
  collectives (``process_allgather``, gloo on CPU): features, re-rank results, timings;
* :func:`barrier`: a named barrier with a timeout.

Faults: the runtime is started with ``jax_enable_recoverability`` and a heartbeat timeout
(``--peer-timeout``), so a collective whose peer died raises here instead of aborting the
process; it becomes :class:`PeerLost`, which names the processes the coordinator no longer
sees. A process that loses the coordinator (process 0) itself is aborted by JAX's runtime
from C++ (no exception reaches Python); so each process of a multi-process run works in a child
that :func:`supervise` watches, and the parent turns that abort into one line naming the lost
coordinator. Either way the run exits non-zero within about the timeout, and since only
process 0 writes outputs, and only at the end (atomically), nothing half-written is left; the
feature cache keeps what was finished, so a rerun resumes.
"""

from __future__ import annotations

import contextlib
import ctypes
import dataclasses
import io
import os
import signal
import socket
import subprocess
import sys
import time

import jax
import numpy as np
from jax._src import distributed as _jax_distributed
from jax.experimental import multihost_utils

from eventgem_jax.errors import EventGemError

DEFAULT_PEER_TIMEOUT_S = 120
SUPERVISED_ENV = "EVENTGEM_SUPERVISED"  # set in the child a supervisor runs (see supervise)
_PIECE = 1 << 26  # bytes per collective in gather_arrays: bounds the extra memory of a gather


class PeerLost(EventGemError):
    """Another process of the run died or became unreachable."""


@dataclasses.dataclass(frozen=True)
class Cluster:
    """This process's place in the run: ``index`` of ``count`` processes."""

    index: int = 0
    count: int = 1
    timeout_s: int = DEFAULT_PEER_TIMEOUT_S

    @property
    def writer(self) -> bool:
        """Process 0 alone writes outputs."""
        return self.index == 0

    def share(self, n: int | None, index: int | None = None) -> tuple[int, int | None]:
        """[start, stop) of ``n`` windows for process ``index`` (default: this one): contiguous,
        as even as possible; the last process's stop is None (to the end of the stream)."""
        i = self.index if index is None else index
        if self.count == 1 or not n:
            return (0, None) if i == self.count - 1 else (0, 0)
        start = (n * i) // self.count
        return start, None if i == self.count - 1 else (n * (i + 1)) // self.count


_CLUSTER = Cluster()
_STATS = {"gathers": 0, "gather_s": 0.0, "gathered_bytes": 0, "barriers": 0, "barrier_s": 0.0}


def stats() -> dict:
    """This process's time in collectives so far: gathers (their count, seconds and the bytes
    received) and barriers; the seconds include waiting for the slowest process."""
    return dict(_STATS)


def current() -> Cluster:
    """The run's :class:`Cluster` (one process unless :func:`initialize` joined a job)."""
    return _CLUSTER


@contextlib.contextmanager
def local_only():
    """Within the block, this process works as if alone (no collectives): for work only one
    process does, such as process 0's latency measurement."""
    global _CLUSTER
    saved, _CLUSTER = _CLUSTER, Cluster(timeout_s=_CLUSTER.timeout_s)
    try:
        yield
    finally:
        _CLUSTER = saved


def environment_names_a_job(environ=os.environ) -> bool:
    """Whether the environment describes a multi-process job JAX can join on its own."""
    def many(name):
        try:
            return int(environ.get(name, "1")) > 1
        except ValueError:
            return False

    return bool(environ.get("JAX_COORDINATOR_ADDRESS")) or many("SLURM_NTASKS") or many("SLURM_STEP_NUM_TASKS") \
        or many("OMPI_COMM_WORLD_SIZE")


def wants_supervisor(args, environ=os.environ) -> bool:
    """Whether the parsed command is one process of a multi-process run (complete explicit
    options, ``--distributed`` or a job in the environment) not yet running under
    :func:`supervise`. Incomplete options are left to :func:`initialize` to refuse."""
    if environ.get(SUPERVISED_ENV) or not hasattr(args, "peer_timeout"):
        return False
    n = args.num_processes
    explicit = args.coordinator is not None and n is not None and args.process_id is not None
    return (explicit and n > 1) or bool(args.distributed) or environment_names_a_job(environ)


def supervise(argv: list[str], args) -> int:
    """Runs this process's part of a multi-process run (``eventgem ARGV``) in a child and waits.

    Why: when the coordinator (process 0) dies, JAX's runtime aborts every other process from
    C++ (a fatal log, then SIGABRT; ``jax.distributed.initialize`` takes no callback for it).
    The parent starts no JAX backend; it passes the child's exit status through, and turns a
    death by signal into one line that names the lost coordinator. The child inherits the
    terminal (progress bars, logs), dies with its parent (:func:`die_with_parent`), and gets the
    SIGTERM / SIGHUP a scheduler sends the parent; a terminal's Ctrl-C reaches both, so the
    parent ignores SIGINT and the child stops as a lone process would.
    """
    env = {**os.environ, SUPERVISED_ENV: str(os.getpid())}
    child = subprocess.Popen([sys.executable, "-m", "eventgem_jax.cli", *argv], env=env)
    forwarded = []

    def forward(sig, _frame):
        forwarded.append(sig)
        child.send_signal(sig)

    saved = {sig: signal.signal(sig, forward) for sig in (signal.SIGTERM, signal.SIGHUP)}
    saved[signal.SIGINT] = signal.signal(signal.SIGINT, signal.SIG_IGN)
    try:
        rc = child.wait()
    finally:
        for sig, handler in saved.items():
            signal.signal(sig, handler)
    if rc >= 0:
        return rc
    sig = signal.Signals(-rc)
    if sig in forwarded or sig == signal.SIGINT:
        return 128 + sig.value  # stopped from outside, as asked
    who = (f"process {args.process_id} of {args.num_processes}" if args.process_id is not None
           else "this process of the run")
    address = args.coordinator or os.environ.get("JAX_COORDINATOR_ADDRESS")
    if address and args.process_id != 0 and _connect_error(address) is not None:
        why = f"the coordinator (process 0) at {address} is gone"
    else:
        why = "see the log above (JAX's runtime aborts a process it finds in a broken run)"
    print(f"eventgem: error: {who} stopped ({sig.name}): {why}; no results were written "
          f"(the feature cache keeps the finished chunks: a rerun resumes)", file=sys.stderr)
    return 1


def die_with_parent(environ=os.environ) -> None:
    """In a supervised child: be killed when the supervisor dies (Linux ``PR_SET_PDEATHSIG``;
    elsewhere a no-op), so that killing a run's process ends its work too."""
    parent = environ.get(SUPERVISED_ENV, "")
    if not parent.isdigit() or not sys.platform.startswith("linux"):
        return
    try:
        ctypes.CDLL(None, use_errno=True).prctl(1, signal.SIGKILL)  # 1: PR_SET_PDEATHSIG
    except (OSError, AttributeError):
        return
    if os.getppid() != int(parent):  # the supervisor died before the line above
        os._exit(128 + signal.SIGKILL.value)


def initialize(*, coordinator: str | None = None, num_processes: int | None = None, process_id: int | None = None,
               auto: bool = False, timeout_s: int = DEFAULT_PEER_TIMEOUT_S) -> Cluster:
    """Joins the run the options or the environment describe (see the module docstring);
    returns this process's :class:`Cluster`. Does nothing for a single process."""
    global _CLUSTER
    explicit = [v is not None for v in (coordinator, num_processes, process_id)]
    if any(explicit) and not all(explicit):
        raise EventGemError("--coordinator, --num-processes and --process-id go together: give all three "
                            "(or none, and let --distributed find them in the environment)")
    if timeout_s <= 0:
        raise EventGemError(f"--peer-timeout must be positive, got {timeout_s}")
    if all(explicit):
        if num_processes < 1 or not 0 <= process_id < num_processes:
            raise EventGemError(f"--process-id {process_id} is not in [0, --num-processes {num_processes})")
        if ":" not in coordinator:
            raise EventGemError(f"--coordinator {coordinator!r}: expected HOST:PORT")
        if num_processes == 1:
            return _CLUSTER
        kw = dict(coordinator_address=coordinator, num_processes=num_processes, process_id=process_id)
    elif auto or environment_names_a_job():
        kw = {}
    else:
        return _CLUSTER
    if _CLUSTER.count > 1:
        raise EventGemError("this process already joined a distributed run")
    address = kw.get("coordinator_address") or os.environ.get("JAX_COORDINATOR_ADDRESS")
    if address and kw.get("process_id", -1) != 0:
        _wait_for_coordinator(address, timeout_s)
    jax.config.update("jax_enable_recoverability", True)
    try:
        jax.distributed.initialize(**kw, initialization_timeout=timeout_s, heartbeat_timeout_seconds=timeout_s)
    except (ValueError, RuntimeError, jax.errors.JaxRuntimeError) as exc:
        where = kw.get("coordinator_address", "the coordinator the environment names")
        raise EventGemError(f"cannot join the distributed run at {where} within {timeout_s} s: "
                            f"{str(exc).splitlines()[0]}") from None
    _CLUSTER = Cluster(index=jax.process_index(), count=jax.process_count(), timeout_s=timeout_s)
    return _CLUSTER


def _wait_for_coordinator(address: str, timeout_s: int) -> None:
    """Waits until ``HOST:PORT`` accepts connections. JAX's client aborts the whole process
    (a fatal log, no exception) when it cannot register with the coordinator, so a process
    other than 0 checks first and fails with a clear error instead."""
    deadline = time.monotonic() + timeout_s
    while (refused := _connect_error(address)) is not None:
        if time.monotonic() >= deadline:
            raise EventGemError(f"cannot join the distributed run at {address} within {timeout_s} s: "
                                f"the coordinator (process 0) does not answer ({refused})")
        time.sleep(0.5)


def _connect_error(address: str) -> str | None:
    """None if ``HOST:PORT`` accepts a connection, else why not."""
    host, _, port = address.rpartition(":")
    try:
        with socket.create_connection((host.strip("[]"), int(port)), timeout=2):
            return None
    except (OSError, ValueError) as exc:
        return str(exc) or type(exc).__name__


def _client():
    """The runtime's coordination client: barriers with a timeout and the live-process list,
    which ``jax.distributed``'s public API does not offer."""
    return _jax_distributed.global_state.client


def _lost(what: str, exc: Exception) -> PeerLost:
    cl = current()
    try:
        live = set(_client().get_live_nodes(list(range(cl.count))))
        dead = [i for i in range(cl.count) if i not in live]
    except Exception:  # noqa: BLE001 - the coordinator itself may be gone
        dead = None
    if dead is None and cl.index != 0:
        who = "the coordinator (process 0) does not answer"
    elif dead:
        who = (f"process{'es' if len(dead) > 1 else ''} {', '.join(map(str, dead))} of {cl.count} "
               f"{'are' if len(dead) > 1 else 'is'} gone")
    else:
        who = "a peer process died or is unreachable"
    return PeerLost(f"process {cl.index}: {what} failed: {who} ({str(exc).splitlines()[0][:200]})")


def barrier(name: str) -> None:
    """Waits until every process reaches barrier ``name`` (at most the peer timeout)."""
    cl = current()
    if cl.count == 1:
        return
    t0 = time.perf_counter()
    try:
        _client().wait_at_barrier(f"eventgem:{name}", cl.timeout_s * 1000)
    except Exception as exc:  # noqa: BLE001 - the client raises its own runtime error types
        raise _lost(f"barrier {name!r}", exc) from None
    _STATS["barriers"] += 1
    _STATS["barrier_s"] += time.perf_counter() - t0


def finish() -> None:
    """Leaves the run cleanly once this process's work is done (the CLI calls it after a command
    succeeds). In recoverable mode JAX's shutdown does not wait for the other processes, and a
    process whose coordinator (process 0) has gone is aborted by the runtime: so every process
    meets at a barrier, the others disconnect, and process 0 waits until they have before it
    stops the coordinator."""
    global _CLUSTER
    cl = current()
    if cl.count == 1:
        return
    barrier("finish")
    if cl.index != 0:
        jax.distributed.shutdown()
    else:
        deadline = time.monotonic() + cl.timeout_s
        while time.monotonic() < deadline:
            try:
                if set(_client().get_live_nodes(list(range(cl.count)))) <= {0}:
                    break
            except Exception:  # noqa: BLE001 - nothing left to wait for
                break
            time.sleep(0.05)
        jax.distributed.shutdown()
    _CLUSTER = Cluster(timeout_s=cl.timeout_s)


def _allgather_bytes(payload: bytes, what: str) -> list[bytes]:
    try:
        sizes = np.asarray(multihost_utils.process_allgather(np.array([len(payload)], np.int64))).reshape(-1)
        out = [bytearray() for _ in sizes]
        buf = np.frombuffer(payload, np.uint8)
        for off in range(0, int(sizes.max()), _PIECE):
            piece = np.zeros(min(_PIECE, int(sizes.max()) - off), np.uint8)
            mine = buf[off:off + len(piece)]
            piece[:len(mine)] = mine
            got = np.asarray(multihost_utils.process_allgather(piece))
            for i, n in enumerate(sizes):
                out[i] += got[i, :max(0, min(len(piece), int(n) - off))].tobytes()
    except (jax.errors.JaxRuntimeError, ValueError) as exc:  # a dead peer's collective: either, per path
        raise _lost(what, exc) from None
    return [bytes(b) for b in out]


def gather_arrays(arrays: dict, what: str = "gather") -> list[dict]:
    """Every process's ``{name: array}`` (any shapes; numpy dtypes, no objects), in process
    order. One process: ``[arrays]``."""
    if current().count == 1:
        return [arrays]
    t0 = time.perf_counter()
    buf = io.BytesIO()
    np.savez(buf, **{k: np.asarray(v) for k, v in arrays.items()})
    out = []
    blobs = _allgather_bytes(buf.getvalue(), what)
    for blob in blobs:
        with np.load(io.BytesIO(blob), allow_pickle=False) as d:
            out.append({k: d[k] for k in d.files})
    _STATS["gathers"] += 1
    _STATS["gather_s"] += time.perf_counter() - t0
    _STATS["gathered_bytes"] += sum(len(b) for b in blobs)
    return out


__all__ = ["Cluster", "DEFAULT_PEER_TIMEOUT_S", "PeerLost", "barrier", "current", "environment_names_a_job",
           "finish", "gather_arrays", "initialize", "local_only", "stats"]
