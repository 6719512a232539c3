"""``python -m weights_convert lens MODEL.pth DST_DIR``: a LENS model of AdamDHines/LENS @ f44a08c.

The file is a plain ``torch.save(state_dict)`` of ``LENS_Trainer`` with four float32 tensors:
``feature_layer.w.weight`` (FN, IN), ``feature_layer.thr`` (1, FN), ``output_layer.w.weight``
(DB, FN), ``output_layer.thr`` (1, DB). The architecture is read from the file name's tag
(``..._LENS_IN100_FN200_DB100.pth``, as the authors' ``generate_model_name`` writes it) and
must agree with the tensor shapes; without a tag it is read from the shapes alone. The table
is total: the two weights (transposed to NNX ``Linear`` kernels) and the two thresholds (kept,
though inference does not use them).
"""

from __future__ import annotations

import os

import jax
import numpy as np

from eventgem_jax.errors import EventGemError
from weights_convert.core import ConversionError, convert, load_torch_checkpoint, sha256_file, to_numpy_state_dict

NAME = "lens"
HELP = "LENS spiking place-recognition model (AdamDHines/LENS @ f44a08c, *_LENS_INxx_FNxx_DBxx.pth)"

TABLE = {
    ("feature_layer", "w", "kernel"): ("feature_layer.w.weight", "linear"),
    ("feature_layer", "thr"): ("feature_layer.thr", "identity"),
    ("output_layer", "w", "kernel"): ("output_layer.w.weight", "linear"),
    ("output_layer", "thr"): ("output_layer.thr", "identity"),
}


def config_from(sd: dict, name: str, **kw):
    """The :class:`LensConfig` of a state dict: the file name's tag, checked against the shapes."""
    from eventgem_jax.models.lens import LensConfig

    w1 = sd.get("feature_layer.w.weight")
    w2 = sd.get("output_layer.w.weight")
    try:
        cfg = LensConfig.from_name(name, **kw)
    except EventGemError:
        if w1 is None or w2 is None or np.ndim(w1) != 2 or np.ndim(w2) != 2:
            raise ConversionError(f"{name}: no INxx_FNxx_DBxx tag in the name and no LENS weight matrices "
                                  f"(keys {sorted(sd)[:6]})") from None
        cfg = LensConfig(n_input=int(np.shape(w1)[1]), n_feature=int(np.shape(w1)[0]),
                         n_places=int(np.shape(w2)[0]), **kw)
    return cfg


def convert_state_dict(sd: dict, cfg, *, what: str = "checkpoint") -> dict:
    from eventgem_jax.models.lens import SPEC

    expected = {tuple(p.key for p in path): tuple(leaf.shape)
                for path, leaf in jax.tree_util.tree_flatten_with_path(SPEC.param_shapes(cfg))[0]}
    nested = convert(sd, TABLE, expected, what=f"{what} ({cfg.name})")
    return jax.tree.map(lambda a: a.astype(np.float32), nested)


def add_arguments(p) -> None:
    p.add_argument("--timebin", type=int, default=250, help="simulation steps per frame (authors: 250)")


def run(args) -> None:
    from eventgem_jax.models.lens import SPEC

    obj = load_torch_checkpoint(args.src)
    sd = to_numpy_state_dict(obj, args.src, containers=("state_dict",))
    cfg = config_from(sd, os.path.basename(os.fspath(args.src)), timebin=args.timebin)
    params = convert_state_dict(sd, cfg, what=os.fspath(args.src))
    SPEC.save(args.dst, params, cfg, source=str(args.src), source_sha256=sha256_file(args.src),
              overwrite=args.overwrite)
    print(f"wrote {args.dst}: LENS {cfg.name}")
