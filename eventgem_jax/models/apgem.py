"""ResNet101-AP-GeM (Revaud et al., naver/deep-image-retrieval @ 610247f) as VPR-methods-evaluation runs it.

``ResNet_RMAC`` (``resnet101_rmac``, pooling "gem"): ResNet-101 backbone -> GeM with the
**learned** exponent ``adpool.p`` read from the checkpoint (``clamp(1e-6) ** p``, spatial
mean, ``** (1/p)``; the wrapper's ``gemp = 3`` is never used) -> no L2 before the FC ->
FC 2048 -> 2048 with bias -> L2 (``F.normalize``, eps 1e-12). Then the wrapper
(gmberton/VPR-methods-evaluation @ adbb6e2 ``vpr_models/apgem.py``) whitens each descriptor
with the checkpoint's sklearn PCA ("Landmarks_clean") in **float64** on the host:
``y = (x - mean_) @ components_.T / explained_variance_ ** 0.25``, ``y / ||y||`` (no eps),
and stores float32.

Input preparation (``test_dataset.py``): RGB uint8 (a grayscale image replicated to three
channels, as ``PIL.convert("RGB")`` does), ``/ 255``, ImageNet mean / std, **no resize**:
images go in at their own size. Batches are of equal-size images.

Conventions: NHWC. :func:`describe` is the batched, jit-compiled entry point.
"""

from __future__ import annotations

import dataclasses
import functools

import jax
import jax.numpy as jnp
import numpy as np
from flax import nnx

from eventgem_jax.checkpoint import check_tree, fill_model, load_extra, load_model, model_tree
from eventgem_jax.errors import EventGemError
from eventgem_jax.frames.representations import exact_div
from eventgem_jax.models.resnet import ResNet

__all__ = ["MODEL_NAME", "APGeM", "APGeMConfig", "Whitening", "abstract_model", "describe", "from_params", "load",
           "param_shapes", "prepare_images"]

MODEL_NAME = "apgem"
IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)
WHITEN_FILE = "whitening.npz"
MIN_SIDE = 32  # one layer4 cell


@dataclasses.dataclass(frozen=True, kw_only=True)
class APGeMConfig:
    """``resnet101_rmac`` with GeM pooling, as ``Resnet-101-AP-GeM.pt``'s ``model_options`` build it."""

    layers: tuple[int, ...] = (3, 4, 23, 3)
    out_dim: int = 2048
    gem_eps: float = 1e-6
    bn_eps: float = 1e-5
    whitenp: float = 0.25  # VPR-methods-evaluation's whiten_features(whitenp=0.25, whitenv=None, whitenm=1.0)
    whitenm: float = 1.0

    def to_dict(self) -> dict:
        return {k: list(v) if isinstance(v, tuple) else v for k, v in dataclasses.asdict(self).items()}

    @classmethod
    def from_dict(cls, d: dict) -> APGeMConfig:
        names = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(d) - names)
        if unknown:
            raise EventGemError(f"unknown AP-GeM config entries {unknown}")
        return cls(**{k: tuple(v) if isinstance(v, list) else v for k, v in d.items()})


def gem(x, p, eps: float = 1e-6):
    """(B, h, w, C), p (1,) -> (B, C): ``mean(clamp(x, eps) ** p) ** (1 / p)`` (GeneralizedMeanPoolingP)."""
    m = jnp.mean(jnp.power(jnp.maximum(x, eps), p), axis=(1, 2))
    return jnp.power(m, 1.0 / p)


def l2_normalize(x, eps: float = 1e-12):
    """torch ``F.normalize(x, dim=-1)``: ``x / max(||x||, eps)``."""
    n = jnp.sqrt(jnp.sum(x * x, axis=-1, keepdims=True))
    return exact_div(x, jnp.maximum(n, eps))


class GeMP(nnx.Module):
    def __init__(self):
        self.p = nnx.Param(jnp.full((1,), 3.0, jnp.float32))


class APGeM(ResNet):
    """ResNet-101 + ``adpool`` (GeM, learned p) + ``fc``; attribute names are the state dict's."""

    def __init__(self, cfg: APGeMConfig = APGeMConfig(), *, rngs: nnx.Rngs):
        super().__init__(cfg.layers, bn_eps=cfg.bn_eps, rngs=rngs)
        self.cfg = cfg
        self.adpool = GeMP()
        self.fc = nnx.Linear(self.out_channels, cfg.out_dim, rngs=rngs)

    def __call__(self, x, *, intermediates: bool = False):
        """(B, H, W, 3) normalised RGB -> (B, out_dim) L2-normalised descriptors (before whitening)."""
        feats = self.features(x)
        pooled = gem(feats, self.adpool.p[...], self.cfg.gem_eps)
        fc = self.fc(pooled)
        out = l2_normalize(fc)
        if intermediates:
            return out, {"backbone": feats, "gem": pooled, "fc": fc}
        return out


@dataclasses.dataclass(frozen=True, eq=False)
class Whitening:
    """The checkpoint's PCA (float64): ``mean`` (D,), ``components`` (D, D), ``explained_variance`` (D,)."""

    mean: np.ndarray
    components: np.ndarray
    explained_variance: np.ndarray
    whitenp: float = 0.25
    whitenm: float = 1.0

    def __call__(self, x) -> np.ndarray:
        """(N, D) net outputs -> (N, D) float32 whitened, L2-normalised descriptors (float64 inside)."""
        x = np.asarray(x, np.float32).astype(np.float64)
        y = (x - self.mean) @ self.components.T
        y /= self.whitenm * np.power(self.explained_variance, self.whitenp)
        y /= np.linalg.norm(y, axis=1, keepdims=True)
        return y.astype(np.float32)


def prepare_images(images) -> jax.Array:
    """(B, H, W, 3) or (B, H, W) uint8 -> (B, H, W, 3) float32: ``/255``, ImageNet mean / std."""
    x = jnp.asarray(images)
    if x.dtype != jnp.uint8:
        raise EventGemError(f"AP-GeM takes 8-bit images, got dtype {x.dtype}")
    if x.ndim == 3:
        x = jnp.repeat(x[..., None], 3, axis=-1)  # PIL convert("RGB") of a grayscale image
    if x.ndim != 4 or x.shape[-1] != 3:
        raise EventGemError(f"AP-GeM takes (B, H, W, 3) RGB or (B, H, W) gray images, got shape {tuple(x.shape)}")
    if x.shape[1] < MIN_SIDE or x.shape[2] < MIN_SIDE:
        raise EventGemError(f"images {x.shape[1]}x{x.shape[2]} are smaller than {MIN_SIDE}x{MIN_SIDE} "
                            f"(ResNet-101's stride)")
    x = exact_div(x.astype(jnp.float32), 255.0)
    return exact_div(x - jnp.asarray(IMAGENET_MEAN, jnp.float32), jnp.asarray(IMAGENET_STD, jnp.float32))


@functools.lru_cache(maxsize=8)
def _jitted(graphdef, intermediates: bool):
    def f(state, images):
        return nnx.merge(graphdef, state)(prepare_images(images), intermediates=intermediates)

    return jax.jit(f)


def forward(model: APGeM, images, *, intermediates: bool = False):
    """Jit-compiled network on a batch of equal-size uint8 images (no whitening)."""
    images = np.asarray(images)
    if images.dtype != np.uint8:
        raise EventGemError(f"AP-GeM takes 8-bit images, got dtype {images.dtype}")
    graphdef, state = nnx.split(model)
    return _jitted(graphdef, intermediates)(state, images)


def describe(model: APGeM, whitening: Whitening, images) -> np.ndarray:
    """(B, H, W, 3) RGB or (B, H, W) gray uint8 -> (B, 2048) float32 final descriptors."""
    return whitening(np.asarray(forward(model, images)))


# --------------------------------------------------------------------------- weights


@functools.lru_cache(maxsize=4)
def _abstract_split(cfg: APGeMConfig):
    return nnx.split(nnx.eval_shape(lambda: APGeM(cfg, rngs=nnx.Rngs(0))))


def abstract_model(cfg: APGeMConfig = APGeMConfig()) -> APGeM:
    """The network with ShapeDtypeStructs in place of arrays (a fresh copy each call)."""
    graphdef, state = _abstract_split(cfg)
    return nnx.merge(graphdef, jax.tree.map(lambda a: a, state))


def param_shapes(cfg: APGeMConfig = APGeMConfig()) -> dict:
    """Every array the network holds, as a nested dict (string keys, as saved) of ShapeDtypeStructs."""
    return model_tree(abstract_model(cfg))


def from_params(params: dict, cfg: APGeMConfig = APGeMConfig()) -> APGeM:
    check_tree(params, param_shapes(cfg), what="AP-GeM weights")
    return fill_model(abstract_model(cfg), params)


def load(directory) -> tuple[tuple[APGeM, Whitening], dict]:
    """Loads ``python -m weights_convert apgem`` output: ((network, whitening), meta)."""
    net, meta = load_model(directory, model=MODEL_NAME, build=lambda c: abstract_model(APGeMConfig.from_dict(c)),
                           convert="python -m weights_convert apgem SRC DIR")
    cfg = net.cfg
    w = load_extra(directory, WHITEN_FILE, keys=("mean", "components", "explained_variance"))
    d = cfg.out_dim
    for k, shape in (("mean", (d,)), ("components", (d, d)), ("explained_variance", (d,))):
        if w[k].shape != shape:
            raise EventGemError(f"{directory}: whitening {k} has shape {w[k].shape}, expected {shape}")
    whitening = Whitening(w["mean"].astype(np.float64), w["components"].astype(np.float64),
                          w["explained_variance"].astype(np.float64), cfg.whitenp, cfg.whitenm)
    return (net, whitening), meta
