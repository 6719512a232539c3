"""EventVLAD's place descriptor: MatConvNet VGG16 to ``fc8``, then NetVLAD on the logits, in Flax NNX.

As Event-LAB's ``build_eventvlad_model_from_tar`` builds it from alexjunholee/EventVLAD @ b02f7c5:
``TripletNet(EmbedNet(Imagenet_vgg(), NetVLAD(K, D, normalize_input=True)))`` with (K, D)
read from the checkpoint's centroids (64, 1000).

* ``encoder`` (``Imagenet_vgg``): 13 x (3x3 conv pad 1 + ReLU), 2x2/2 max-pools after
  conv1_2, conv2_2, conv3_3, conv4_3, conv5_3; ``fc6`` a 7x7 conv on the 7x7 pool5 map (one
  output pixel, so computed as one matmul of the flattened map), ReLU, ``fc7`` + ReLU, ``fc8``:
  (B, 1000) ImageNet logits. The input is 224x224 RGB on the 0..255 scale minus the
  MatConvNet mean (no std).
* ``pool`` (``NetVLAD``) runs on those logits as a single 'pixel' (D = 1000, not on conv5):
  L2-normalise (eps 1e-12), soft-assign with a 1x1 conv + softmax over the K clusters,
  residuals a_k (x - c_k), intra-normalise each (eps 1e-12), then ``lastfc`` (K -> 1, no
  bias) sums the clusters with learned weights: (B, D). No final L2 normalisation: the
  descriptors are not unit vectors and the reference compares them by raw dot product.

Conventions: NHWC float32. Attribute names mirror the checkpoint's keys (``encoder.conv1_1``,
``pool.centroids``, ``pool.conv``, ``pool.lastfc``), so the converter's table is the identity.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
from flax import nnx

from eventgem_jax.checkpoint import ModelConfig, ModelSpec
from eventgem_jax.errors import EventGemError
from eventgem_jax.frames.representations import exact_div
from eventgem_jax.precision import Float32Only, at_use, full

__all__ = ["MODEL_NAME", "SPEC", "VGG_MEAN_RGB", "EventVLADNet", "NetVLAD", "VGG16", "VladConfig", "load"]

MODEL_NAME = "eventvlad-netvlad"
# Imagenet_matconvnet_vgg_verydeep_16_dag.meta['mean'] as Event-LAB's preprocessing writes it (RGB).
VGG_MEAN_RGB = (122.7449417, 114.9440994, 101.6417770)
VGG_DEPTHS = (2, 2, 3, 3, 3)  # 3x3 convs per stage, a max-pool after each stage


@dataclasses.dataclass(frozen=True, kw_only=True)
class VladConfig(ModelConfig):
    """VGG16 + NetVLAD settings; (num_clusters, dim) come from the checkpoint's centroids."""

    num_clusters: int = 64
    dim: int = 1000  # NetVLAD's D: fc8's width
    normalize_input: bool = True
    eps: float = 1e-12  # F.normalize
    input_size: int = 224
    mean_rgb: tuple[float, float, float] = VGG_MEAN_RGB
    vgg_widths: tuple[int, ...] = (64, 128, 256, 512, 512)  # conv channels per stage (smaller only in tests)
    fc_width: int = 4096  # fc6 / fc7



def max_pool2(x):
    """2x2 stride-2 max-pool (torch ``MaxPool2d(2, 2)``, floor mode), NHWC."""
    b, h, w, c = x.shape
    x = x[:, : h // 2 * 2, : w // 2 * 2]
    return x.reshape(b, h // 2, 2, w // 2, 2, c).max(axis=(2, 4))


def l2_normalize(x, axis: int, eps: float):
    """torch ``F.normalize(x, dim=axis, eps=eps)``: x / max(||x||, eps), a true division."""
    n = jnp.sqrt(jnp.sum(x * x, axis=axis, keepdims=True))
    return exact_div(x, jnp.maximum(n, eps))


class VGG16(nnx.Module):
    """``Imagenet_matconvnet_vgg_verydeep_16_dag`` up to ``fc8``."""

    def __init__(self, cfg: VladConfig, *, rngs: nnx.Rngs):
        cin = 3
        for s, (depth, cout) in enumerate(zip(VGG_DEPTHS, cfg.vgg_widths), 1):
            for j in range(1, depth + 1):
                setattr(self, f"conv{s}_{j}", nnx.Conv(cin, cout, (3, 3), padding=((1, 1), (1, 1)), rngs=rngs))
                cin = cout
        self.fc6 = nnx.Conv(cin, cfg.fc_width, (7, 7), padding="VALID", rngs=rngs)
        self.fc7 = nnx.Linear(cfg.fc_width, cfg.fc_width, rngs=rngs)
        self.fc8 = nnx.Linear(cfg.fc_width, cfg.dim, rngs=rngs)

    def __call__(self, x, trace: dict | None = None):
        """(B, 224, 224, 3) mean-subtracted RGB -> (B, 1000) logits; ``trace`` gets the taps."""
        for s, depth in enumerate(VGG_DEPTHS, 1):
            for j in range(1, depth + 1):
                x = jax.nn.relu(getattr(self, f"conv{s}_{j}")(x))
            if trace is not None and s == 5:
                trace["conv5_3_relu"] = x
            x = max_pool2(x)
        if trace is not None:
            trace["pool5"] = x
        k = self.fc6.kernel[...]
        if x.shape[1:3] != k.shape[:2]:
            raise EventGemError(f"VGG16's fc6 needs a {k.shape[0]}x{k.shape[1]} pool5 map (a 224x224 input), "
                                f"got {x.shape[1]}x{x.shape[2]}")
        # A valid 7x7 conv on a 7x7 map is one dot product per output: HWC flatten order.
        x, k, b = at_use(self.fc6.dtype, x.reshape(x.shape[0], -1), k.reshape(-1, k.shape[-1]), self.fc6.bias[...])
        x = jax.nn.relu(x @ k + b)
        if trace is not None:
            trace["fc6_relu"] = x
        x = jax.nn.relu(self.fc7(x))
        if trace is not None:
            trace["fc7_relu"] = x
        return self.fc8(x)


class NetVLAD(Float32Only, nnx.Module):
    """EventVLAD's ``NetVLAD`` on one descriptor per image (a 1x1 map); float32 under every precision
    (its soft assignment, normalisations and aggregation are the descriptor's)."""

    def __init__(self, cfg: VladConfig, *, rngs: nnx.Rngs):
        self.cfg = cfg
        self.centroids = nnx.Param(jax.random.uniform(rngs.params(), (cfg.num_clusters, cfg.dim)))
        self.conv = nnx.Conv(cfg.dim, cfg.num_clusters, (1, 1), rngs=rngs)
        self.lastfc = nnx.Linear(cfg.num_clusters, 1, use_bias=False, rngs=rngs)

    def __call__(self, x, trace: dict | None = None):
        """(B, D) -> (B, D) descriptors (not unit length)."""
        eps = self.cfg.eps
        x = full(x)
        if self.cfg.normalize_input:
            x = l2_normalize(x, -1, eps)
        logits = x @ self.conv.kernel[...][0, 0] + self.conv.bias[...]
        assign = jax.nn.softmax(logits, axis=-1)
        # With a single pixel, intra-normalisation cancels a_k unless a_k ||x - c_k|| < eps;
        # it is kept, with the eps, to stay exact in that case.
        resid = (x[:, None, :] - self.centroids[...][None]) * assign[:, :, None]
        vlad = l2_normalize(resid, -1, eps)
        if trace is not None:
            trace.update(assign_logits=logits, soft_assign=assign, vlad_intra=vlad)
        return jnp.einsum("bkd,k->bd", vlad, self.lastfc.kernel[...][:, 0], precision=jax.lax.Precision.HIGHEST)


class EventVLADNet(nnx.Module):
    """``EmbedNet(Imagenet_vgg, NetVLAD)``: (B, 224, 224, 3) VGG input -> (B, D) descriptors."""

    def __init__(self, cfg: VladConfig = VladConfig(), *, rngs: nnx.Rngs):
        self.cfg = cfg
        self.encoder = VGG16(cfg, rngs=rngs)
        self.pool = NetVLAD(cfg, rngs=rngs)

    def __call__(self, x, trace: dict | None = None):
        s = self.cfg.input_size
        if x.ndim != 4 or x.shape[1:] != (s, s, 3):
            raise EventGemError(f"EventVLAD's VGG16 expects (B, {s}, {s}, 3) inputs, got shape {tuple(x.shape)}")
        f = self.encoder(x, trace)
        if trace is not None:
            trace["fc8"] = f
        return self.pool(f, trace)


# --------------------------------------------------------------------------- weights


SPEC = ModelSpec(name=MODEL_NAME, config=VladConfig, build=EventVLADNet, label="EventVLAD VGG16 + NetVLAD",
                 small=VladConfig(num_clusters=8, dim=32, vgg_widths=(4, 8, 8, 16, 16), fc_width=32),
                 convert="python -m weights_convert eventvlad-netvlad SRC DIR", bfloat16="cast")
load = SPEC.load  # (model, meta) from a folder written by ``python -m weights_convert eventvlad-netvlad``
