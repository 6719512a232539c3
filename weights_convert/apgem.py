"""``python -m weights_convert apgem SRC DST_DIR``: NAVER's ``Resnet-101-AP-GeM.pt``.

The file is ``{"state_dict": {...}, "model_options": {"arch": "resnet101_rmac", ...},
"pca": {"Landmarks_clean": <sklearn PCA>}}`` (dirtorch ``extract_features.py::load_model``;
VPR-methods-evaluation whitens with "Landmarks_clean"). The PCA is a pickled scikit-learn
object, so the file is read with :mod:`weights_convert.safe_pickle`'s restricted unpickler
(never ``pickle.load``, never ``torch.load(weights_only=False)``); neither torch nor
scikit-learn is needed. A ``module.`` prefix on the keys is stripped, as dirtorch's
``load_checkpoint`` does.

The table maps every Flax path to its torch key by name (``kernel`` -> ``weight``: conv
OIHW -> HWIO, linear transposed; BN ``scale``/``mean``/``var`` -> ``weight``/
``running_mean``/``running_var``); ``adpool.p``, the learned GeM exponent, is read as it
is. The BN ``num_batches_tracked`` counters are the one ignored pattern. The PCA's
``mean_``, ``components_`` and ``explained_variance_`` are written, in float64, to
``DST/whitening.npz``.
"""

from __future__ import annotations

import jax
import numpy as np

from weights_convert import safe_pickle
from weights_convert.core import ConversionError, convert, nnx_table, sha256_file, strip_prefixes

NAME = "apgem"
HELP = "ResNet101-AP-GeM global descriptor (Resnet-101-AP-GeM.pt, naver/deep-image-retrieval @ 610247f)"

IGNORE = (r".*\.num_batches_tracked",)
_LEAF = {"scale": "weight", "mean": "running_mean", "var": "running_var", "bias": "bias", "p": "p"}
DEFAULT_WHITEN = "Landmarks_clean"


def build_table(shapes: dict) -> tuple[dict, dict]:
    """(table, expected) for :func:`weights_convert.core.convert` from the model's param shapes."""
    return nnx_table(shapes, _LEAF)


def _state_dict(obj, what) -> dict[str, np.ndarray]:
    if not isinstance(obj, dict):
        raise ConversionError(f"{what}: expected a dict checkpoint, got {type(obj).__name__}")
    sd = obj.get("state_dict", obj)
    if not isinstance(sd, dict):
        raise ConversionError(f"{what}: 'state_dict' is a {type(sd).__name__}, not a dict")
    out = {}
    for k, v in sd.items():
        if not isinstance(v, np.ndarray):
            raise ConversionError(f"{what}: entry {k!r} is a {type(v).__name__}, not a tensor")
        out[str(k)] = v
    return strip_prefixes(out, ("module.",))


def check_options(obj, what) -> None:
    """The file's ``model_options`` must build what is ported: resnet101_rmac, GeM, 2048-d."""
    opts = obj.get("model_options") if isinstance(obj, dict) else None
    if opts is None:
        return  # not verified for the real file; the key table still checks every tensor
    if not isinstance(opts, dict):
        raise ConversionError(f"{what}: model_options is a {type(opts).__name__}, not a dict")
    problems = []
    if opts.get("arch") != "resnet101_rmac":
        problems.append(f"arch {opts.get('arch')!r} (resnet101_rmac)")
    if opts.get("pooling", "gem") != "gem":
        problems.append(f"pooling {opts.get('pooling')!r} (gem)")
    if int(opts.get("out_dim", 2048)) != 2048:
        problems.append(f"out_dim {opts.get('out_dim')!r} (2048)")
    if problems:
        raise ConversionError(f"{what}: model_options not ported: " + "; ".join(problems))


def read_whitening(obj, name: str, what) -> dict[str, np.ndarray]:
    pcas = obj.get("pca") if isinstance(obj, dict) else None
    if not isinstance(pcas, dict) or name not in pcas:
        found = sorted(map(str, pcas)) if isinstance(pcas, dict) else None
        raise ConversionError(f"{what}: no PCA whitening {name!r} (the file's 'pca' entries: {found})")
    pca = pcas[name]
    fields = getattr(pca, "__dict__", {})
    missing = [k for k in ("mean_", "components_", "explained_variance_") if not isinstance(fields.get(k), np.ndarray)]
    if missing:
        raise ConversionError(f"{what}: PCA {name!r} lacks {missing}")
    if not fields.get("whiten", False):
        raise ConversionError(f"{what}: PCA {name!r} has whiten=False; VPR-methods-evaluation whitens")
    return {"mean": fields["mean_"].astype(np.float64), "components": fields["components_"].astype(np.float64),
            "explained_variance": fields["explained_variance_"].astype(np.float64)}


def convert_checkpoint(obj, cfg=None, *, whiten: str = DEFAULT_WHITEN, what: str = "checkpoint"):
    """Loaded checkpoint -> (params nested dict of float32, whitening dict of float64)."""
    from eventgem_jax.models.apgem import SPEC, APGeMConfig

    cfg = cfg or APGeMConfig()
    sd = _state_dict(obj, what)
    if "adpool.p" not in sd and not any(k.startswith("layer4.") for k in sd):
        raise ConversionError(f"{what}: not an AP-GeM checkpoint (no 'layer4.*' / 'adpool.p' keys; "
                              f"first keys {sorted(sd)[:4]})")
    check_options(obj, what)
    table, expected = build_table(SPEC.param_shapes(cfg))
    nested = convert(sd, table, expected, ignore=IGNORE, what=what)
    white = read_whitening(obj, whiten, what)
    d = cfg.out_dim
    for k, shape in (("mean", (d,)), ("components", (d, d)), ("explained_variance", (d,))):
        if white[k].shape != shape:
            raise ConversionError(f"{what}: PCA {k} has shape {white[k].shape}, expected {shape}")
    return jax.tree.map(lambda a: a.astype(np.float32), nested), white


def add_arguments(p) -> None:
    p.add_argument("--whiten", default=DEFAULT_WHITEN,
                   help=f"which of the file's PCA whitenings to keep (default {DEFAULT_WHITEN}, as VPR-methods-evaluation)")


def run(args) -> None:
    from eventgem_jax.models.apgem import SPEC, APGeMConfig

    cfg = APGeMConfig()
    obj = safe_pickle.load(args.src)
    params, white = convert_checkpoint(obj, cfg, whiten=args.whiten, what=args.src)
    p = float(np.asarray(params["adpool"]["p"]).ravel()[0])
    SPEC.save(args.dst, params, cfg, source=str(args.src), source_sha256=sha256_file(args.src), host=white,
              overwrite=args.overwrite)
    n = sum(int(np.prod(a.shape)) for a in jax.tree.leaves(params))
    print(f"wrote {args.dst}: AP-GeM, {len(jax.tree.leaves(params))} arrays, {n:,} values, GeM p = {p:.6g}, "
          f"whitening {args.whiten!r}")
