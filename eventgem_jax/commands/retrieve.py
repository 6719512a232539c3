"""``eventgem retrieve --reference REF.npz --query QRY.npz --out topk.npz``: top-k places."""

from __future__ import annotations

import os
import sys

import numpy as np

from eventgem_jax.errors import EventGemError
from eventgem_jax.frames.build import save_npz_atomic
from eventgem_jax.stages.retrieval import mesh_for, top_k

NAME = "retrieve"
HELP = "top-k most similar reference windows for every query window (dot product of descriptors)"
DESCRIPTION = HELP + """

REF.npz and QRY.npz come from `eventgem describe` (key `descriptors`, (n, D)); both are
L2-normalised again before the dot product. Writes OUT.npz with `indices` (n_query, k)
int32 reference rows, best first, and `similarity` (n_query, k) float32 (distance =
1 - similarity). Ties go to the lowest reference index. The similarity matrix is computed
in blocks of at most --query-chunk x --ref-chunk, never whole.
"""


def add_arguments(p) -> None:
    p.add_argument("--reference", required=True, metavar="REF.npz", help="reference descriptors")
    p.add_argument("--query", required=True, metavar="QRY.npz", help="query descriptors")
    p.add_argument("--top-k", type=int, default=50, help="references per query (default 50)")
    p.add_argument("--ref-chunk", type=int, default=4096, help="references per block (default 4096)")
    p.add_argument("--query-chunk", type=int, default=1024, help="queries per block (default 1024)")
    p.add_argument("--devices", type=int, default=1, help="shard the queries over this many devices (default 1; 0: all)")
    p.add_argument("--out", required=True, help="output .npz")
    p.add_argument("--quiet", action="store_true", help="no progress bar or summary")


def load_descriptors(path) -> np.ndarray:
    path = os.fspath(path)
    if not os.path.isfile(path):
        raise EventGemError(f"{path}: no such descriptor file")
    try:
        with np.load(path, allow_pickle=False) as d:
            if "descriptors" not in d.files:
                raise EventGemError(f"{path}: not a descriptor file (no 'descriptors'; has {sorted(d.files)})")
            desc = np.asarray(d["descriptors"], np.float32)
    except (OSError, ValueError) as exc:
        raise EventGemError(f"{path}: unreadable descriptor file ({exc})") from None
    if desc.ndim != 2:
        raise EventGemError(f"{path}: descriptors must be (n, D), got shape {desc.shape}")
    return desc


def normalise(x: np.ndarray) -> np.ndarray:
    """``F.normalize(x, dim=1)`` (eps 1e-12)."""
    return x / np.maximum(np.linalg.norm(x, axis=1, keepdims=True), 1e-12)


def run(args) -> int:

    if not args.out.endswith(".npz"):
        raise EventGemError(f"--out must end in .npz, got {args.out!r}")
    ref = load_descriptors(args.reference)
    qry = load_descriptors(args.query)
    if ref.shape[0] == 0:
        raise EventGemError(f"{args.reference}: the reference bank is empty")
    if ref.shape[0] < args.top_k:
        raise EventGemError(f"{args.reference}: {ref.shape[0]} reference(s), fewer than --top-k {args.top_k}")
    idx, sim = top_k(normalise(ref), normalise(qry), args.top_k, ref_chunk=args.ref_chunk,
                     query_chunk=args.query_chunk, mesh=mesh_for(args.devices), progress=not args.quiet)
    save_npz_atomic(args.out, indices=idx.astype(np.int32), similarity=sim.astype(np.float32))
    if not args.quiet:
        print(f"wrote {args.out}: top-{args.top_k} of {ref.shape[0]} references for {qry.shape[0]} queries",
              file=sys.stderr)
    return 0
