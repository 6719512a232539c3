"""The backend policy: every speed choice that depends on the device lives here, read once.

On XLA:CPU a whole batch as one graph runs slower per window than batch 1 (its activations
outgrow the caches), so on CPU the networks loop over windows: Depth AnyEvent and SuperEvent
two windows a step as independent batch-1 graphs (:func:`map_pairs`), ECDPT eight windows a
step (``lax.map``), and DINOv2's attention in two query halves. None of these changes a
result beyond float32 rounding of the reduction order (bit-identical where measured; see the
tests), and none helps an accelerator, whose parallelism needs the batched graph: GPUs and
TPUs get :data:`ACCELERATOR`. The measurements behind each choice are in
``experiments/results/``.

:func:`policy` picks by ``jax.default_backend()``; the environment variable
``EVENTGEM_BACKEND_POLICY`` (``cpu`` or ``accelerator``) or :func:`use_policy` overrides it,
e.g. to check on CPU that the accelerator policy gives the same results.

Matmul precision, on every backend: importing the package sets JAX's default matmul precision
to :data:`MATMUL_PRECISION` (``"float32"``, i.e. ``Precision.HIGHEST``), so a float32 matmul or
convolution is a float32 one on a GPU (not TF32) and a TPU (not bfloat16 passes), as on the
CPU, and the golden parity holds there too. The setting is read when a function is traced and
written into each ``dot_general`` / ``conv_general_dilated`` of the graph (tests/test_precision.py
reads it back from the lowered StableHLO), so it covers every compiled graph of the package,
the models, the representations' and re-ranks' matmuls and any op added later, where per-op
``precision=`` arguments would have to be repeated at each op (and Flax's layers) and a
forgotten one would silently run TF32. The cost: it is process-wide, so it also applies to
the embedding program's own JAX code once the package is imported (set it back with
``jax.config.update("jax_default_matmul_precision", ...)`` after the import to opt out).
The bfloat16 mode (:mod:`eventgem_jax.precision`) is a cast of the operands, not this setting.
"""

from __future__ import annotations

import contextlib
import dataclasses
import os

import jax
import jax.numpy as jnp

from eventgem_jax.errors import EventGemError

ENV = "EVENTGEM_BACKEND_POLICY"
MATMUL_PRECISION = "float32"  # jax_default_matmul_precision: full float32 (HIGHEST) on every backend


def pin_matmul_precision() -> None:
    """Sets JAX's default matmul precision to :data:`MATMUL_PRECISION` (see the module docstring)."""
    jax.config.update("jax_default_matmul_precision", MATMUL_PRECISION)


pin_matmul_precision()


@dataclasses.dataclass(frozen=True)
class Policy:
    """How the networks batch their windows on one kind of device."""

    name: str
    pair_windows: bool  # Depth AnyEvent / SuperEvent / EventVLAD: two windows a step instead of the batched graph
    ecdpt_micro_batch: int | None  # ECDPT: windows per lax.map step inside a batch (None: the whole batch)
    attention_query_chunks: int  # DINOv2 attention: consecutive query runs, each its own graph


CPU = Policy(name="cpu", pair_windows=True, ecdpt_micro_batch=8, attention_query_chunks=2)
ACCELERATOR = Policy(name="accelerator", pair_windows=False, ecdpt_micro_batch=None, attention_query_chunks=1)
POLICIES = {p.name: p for p in (CPU, ACCELERATOR)}

_forced: list[Policy] = []


def _named(name: str, what: str) -> Policy:
    if name not in POLICIES:
        raise EventGemError(f"{what}: unknown backend policy {name!r}; expected one of {', '.join(POLICIES)}")
    return POLICIES[name]


def policy() -> Policy:
    """The policy in force: :func:`use_policy`'s, else ``$EVENTGEM_BACKEND_POLICY``'s, else the
    default backend's (``cpu`` -> :data:`CPU`, anything else -> :data:`ACCELERATOR`)."""
    if _forced:
        return _forced[-1]
    env = os.environ.get(ENV)
    if env:
        return _named(env, ENV)
    return CPU if jax.default_backend() == "cpu" else ACCELERATOR


@contextlib.contextmanager
def use_policy(name: str):
    """Runs the block under policy ``name``. Compiled functions traced under another policy are
    dropped on entry and exit (``jax.clear_caches``), so the block really traces under it."""
    p = _named(name, "use_policy")
    jax.clear_caches()
    _forced.append(p)
    try:
        yield p
    finally:
        _forced.pop()
        jax.clear_caches()


def map_pairs(fn, xs):
    """``jax.lax.map(fn, xs)`` with two items a step as independent graphs (an odd last item alone).

    XLA's runtime overlaps the two graphs, so the small ops that leave one core idle in a
    batch-1 graph (LayerNorms, residuals, reductions) fill it with the other window's work;
    every item is still computed by the batch-1 graph, bit for bit.

    Args:
        fn: one item (the pytree ``xs`` without its leading axis) -> a pytree of arrays.
        xs: a pytree whose leaves share the leading (batch) axis.

    Returns:
        fn's outputs stacked along a new leading axis, in order.
    """
    n = jax.tree.leaves(xs)[0].shape[0]
    paired = n // 2 * 2

    def step(pair):
        outs = [fn(jax.tree.map(lambda a: a[j], pair)) for j in range(2)]
        return jax.tree.map(lambda *a: jnp.stack(a), *outs)

    parts = []
    if paired:
        pairs = jax.tree.map(lambda a: a[:paired].reshape(paired // 2, 2, *a.shape[1:]), xs)
        parts.append(jax.tree.map(lambda a: a.reshape(paired, *a.shape[2:]), jax.lax.map(step, pairs)))
    if n % 2:
        parts.append(jax.tree.map(lambda a: a[None], fn(jax.tree.map(lambda a: a[n - 1], xs))))
    return parts[0] if len(parts) == 1 else jax.tree.map(lambda *a: jnp.concatenate(a), *parts)
