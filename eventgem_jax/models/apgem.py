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

Conventions: NHWC. :func:`describe` is the batched, jit-compiled entry point. A loaded model
carries its folder's PCA as ``model.whitening`` (:data:`SPEC` reads it beside the weights).
"""

from __future__ import annotations

import dataclasses
import functools
import hashlib

import jax
import jax.numpy as jnp
import numpy as np
from flax import nnx

from eventgem_jax.checkpoint import HostArrays, ModelConfig, ModelSpec
from eventgem_jax.errors import EventGemError
from eventgem_jax.frames.representations import exact_div
from eventgem_jax.models.resnet import ResNet
from eventgem_jax.precision import full

__all__ = ["MODEL_NAME", "SPEC", "APGeM", "APGeMConfig", "Whitening", "describe", "forward", "load", "prepare_images"]

MODEL_NAME = "apgem"
IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)
WHITEN_FILE = "whitening.npz"
MIN_SIDE = 32  # one layer4 cell


@dataclasses.dataclass(frozen=True, kw_only=True)
class APGeMConfig(ModelConfig):
    """``resnet101_rmac`` with GeM pooling, as ``Resnet-101-AP-GeM.pt``'s ``model_options`` build it."""

    layers: tuple[int, ...] = (3, 4, 23, 3)
    out_dim: int = 2048
    gem_eps: float = 1e-6
    bn_eps: float = 1e-5
    whitenp: float = 0.25  # VPR-methods-evaluation's whiten_features(whitenp=0.25, whitenv=None, whitenm=1.0)
    whitenm: float = 1.0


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
        self.whitening: Whitening | None = None  # the folder's PCA, set by SPEC.load (not a parameter)

    def __call__(self, x, *, intermediates: bool = False):
        """(B, H, W, 3) normalised RGB -> (B, out_dim) L2-normalised descriptors (before whitening)."""
        feats = self.features(x)
        pooled = gem(full(feats), self.adpool.p[...], self.cfg.gem_eps)  # GeM and the L2 in float32
        fc = full(self.fc(pooled))
        out = l2_normalize(fc)
        if intermediates:
            return out, {"backbone": feats, "gem": pooled, "fc": fc}
        return out


@dataclasses.dataclass(frozen=True, eq=False)
class Whitening:
    """The checkpoint's PCA (float64): ``mean`` (D,), ``components`` (D, D), ``explained_variance`` (D,).

    A static attribute of the loaded model, so it is part of the model's graph definition: it
    compares by a digest of its arrays, so two loads of one folder share their compiled graphs."""

    mean: np.ndarray
    components: np.ndarray
    explained_variance: np.ndarray
    whitenp: float = 0.25
    whitenm: float = 1.0
    digest: str = dataclasses.field(init=False, repr=False)

    def __post_init__(self):
        h = hashlib.sha256(repr((self.whitenp, self.whitenm)).encode())
        for a in (self.mean, self.components, self.explained_variance):
            h.update(np.ascontiguousarray(a, np.float64).tobytes())
        object.__setattr__(self, "digest", h.hexdigest())

    def __eq__(self, other):
        return isinstance(other, Whitening) and other.digest == self.digest

    def __hash__(self):
        return hash(self.digest)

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


def describe(model: APGeM, images) -> np.ndarray:
    """(B, H, W, 3) RGB or (B, H, W) gray uint8 -> (B, 2048) float32 final descriptors, whitened
    with ``model.whitening``."""
    if model.whitening is None:
        raise EventGemError("this AP-GeM has no PCA whitening: load it from a weights folder (apgem.load)")
    return model.whitening(np.asarray(forward(model, images)))


# --------------------------------------------------------------------------- weights


def _whitening_shapes(cfg: APGeMConfig) -> dict:
    d = cfg.out_dim
    return {"mean": (d,), "components": (d, d), "explained_variance": (d,)}


def _attach_whitening(model: APGeM, w: dict) -> None:
    model.whitening = Whitening(*(np.asarray(w[k], np.float64) for k in ("mean", "components", "explained_variance")),
                                model.cfg.whitenp, model.cfg.whitenm)


def _random_whitening(cfg: APGeMConfig, rng: np.random.Generator) -> dict:
    """A valid random PCA: orthonormal components, positive variances (random-init folders only)."""
    d = cfg.out_dim
    return {"mean": rng.normal(0, 0.1, d), "components": np.linalg.qr(rng.normal(size=(d, d)))[0],
            "explained_variance": rng.uniform(0.5, 2.0, d)}


SPEC = ModelSpec(name=MODEL_NAME, config=APGeMConfig, build=APGeM, label="AP-GeM",
                 small=APGeMConfig(layers=(1, 1, 1, 1), out_dim=16),
                 convert="python -m weights_convert apgem SRC DIR", bfloat16="cast",
                 host=HostArrays(WHITEN_FILE, _whitening_shapes, _attach_whitening, _random_whitening))
load = SPEC.load  # (model carrying its whitening, meta) from ``python -m weights_convert apgem`` output
