"""What the bank, the artefact and the localiser share: the chains they serve, output folders, manifests.

Light on purpose (the standard library, the package's errors and file helpers): the
artefact's runtime imports it, and running an artefact needs jax only.
"""

from __future__ import annotations

import dataclasses
import json
import os
import sys

from eventgem_jax.errors import EventGemError
from eventgem_jax.fsutil import atomic_dir, read_json_record

MANIFEST = "manifest.json"


@dataclasses.dataclass(frozen=True)
class Chain:
    """What a bank and a query chain of one method hold beside its global descriptors: SuperEvent
    keypoints (the keypoint re-rank) and / or Depth AnyEvent maps (the depth re-rank).

    descriptor: ``"ecdpt"``, ECDPT + GeM (384-d, EventGeM 0.1.0), or ``"superevent"``, GeM over
      SuperEvent's FPN map from the keypoints' own forward (128-d), PCA-whitened by a transform
      fitted on the reference bank and stored with it (EventGeM HEAD 0611d85).
    match_filter: the keypoint re-rank's default match filter (``"ratio"``: Lowe's test, EventGeM
      0.1.0; ``"mutual"``: mutual nearest neighbours, HEAD 0611d85).
    """

    keypoints: bool
    depth: bool
    descriptor: str = "ecdpt"
    match_filter: str = "ratio"

    @property
    def models(self) -> tuple[str, ...]:
        """The converted models the chain runs."""
        se = self.keypoints or self.descriptor == "superevent"
        return ("ecdpt",) * (self.descriptor == "ecdpt") + ("superevent",) * se + ("depthanyevent",) * self.depth

    @property
    def whitened(self) -> bool:
        """Whether the bank stores a whitening (``whiten_mean``, ``whiten_components``, ``whiten_scale``)."""
        return self.descriptor == "superevent"


# The methods a bank and an artefact can serve; the evaluation's network methods are these chains.
CHAINS = {
    "global": Chain(keypoints=False, depth=False),
    "eventgem": Chain(keypoints=True, depth=False),
    "eventgem-d": Chain(keypoints=True, depth=True),
    "global+depth": Chain(keypoints=False, depth=True),
    "superevent-gem": Chain(keypoints=False, depth=False, descriptor="superevent"),
    "eventgem-se": Chain(keypoints=True, depth=False, descriptor="superevent", match_filter="mutual"),
}


def check_method(method: str) -> Chain:
    """The chain of ``method``, or a one-line error naming the ones a bank can serve."""
    if method not in CHAINS:
        raise EventGemError(f"unknown or unsupported method {method!r}; expected one of {', '.join(CHAINS)}")
    return CHAINS[method]


def check_new_output(out, *, overwrite: bool) -> None:
    """Refuses an existing output before any work is done (unless ``overwrite``)."""
    if os.path.exists(os.fspath(out)) and not overwrite:
        raise EventGemError(f"{os.path.abspath(os.fspath(out))}: already exists; choose a new path or pass --overwrite")


def write_dir_atomic(out, files: dict, manifest: dict, *, overwrite: bool) -> None:
    """Writes ``{name: bytes | callable(path)}`` and ``manifest.json`` into directory ``out``
    via a temporary sibling, renamed into place."""
    check_new_output(out, overwrite=overwrite)
    out = os.path.abspath(os.fspath(out))
    try:
        os.makedirs(os.path.dirname(out), exist_ok=True)
    except OSError as exc:
        raise EventGemError(f"{out}: cannot create the output folder ({exc.strerror})") from None
    files = {**files, MANIFEST: json.dumps(manifest, indent=2, sort_keys=True).encode()}
    with atomic_dir(out) as tmp:
        for name, content in files.items():
            path = os.path.join(tmp, name)
            if callable(content):
                content(path)
            else:
                with open(path, "wb") as f:
                    f.write(content)


def read_manifest(directory, kind: str, fmt: int) -> dict:
    return read_json_record(directory, MANIFEST, label=kind, fmt=fmt, kind=kind)


def flatbuffers(fn, *args):
    """Calls a ``jax.export`` (de)serializer, naming the missing dependency if there is one."""
    try:
        return fn(*args)
    except ImportError as exc:
        raise EventGemError(f"jax.export (de)serialization needs flatbuffers: pip install flatbuffers (a dependency of"
                            f" eventgem-jax; {exc})") from None


def print_json(rec: dict) -> None:
    """One JSON line on stdout, flushed (the localiser's default output)."""
    sys.stdout.write(json.dumps(rec) + "\n")
    sys.stdout.flush()
