"""A torchvision-layout ResNet backbone (bottleneck blocks, stride on the 3x3) in Flax NNX.

This is the backbone of dirtorch's ``ResNet_RMAC`` (naver/deep-image-retrieval @ 610247f,
``nets/backbones/resnet.py``): conv1 7x7 s2 p3 -> BN -> ReLU -> maxpool 3 s2 p1 ->
``layer1..layer4`` of ``Bottleneck`` blocks (1x1 -> 3x3 with the stride -> 1x1 x4, a 1x1
strided conv + BN on the shortcut of each stage's first block). No conv has a bias; BN
runs on its running statistics (eps 1e-5). NHWC. Attribute names mirror the torch tree
(``layer3[5].conv2``, ``layer1[0].downsample[0]``), so state-dict keys map by name.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from flax import nnx

from eventgem_jax.models.layers import PointwiseConv

__all__ = ["Bottleneck", "ResNet", "StridedPointwiseConv", "maxpool3s2"]


def _conv(cin, cout, k, stride, *, rngs):
    p = k // 2
    return nnx.Conv(cin, cout, (k, k), strides=stride, padding=((p, p), (p, p)), use_bias=False, rngs=rngs)


def _bn(c, eps, rngs):
    return nnx.BatchNorm(c, use_running_average=True, epsilon=eps, rngs=rngs)


def maxpool3s2(x):
    """torch ``MaxPool2d(3, stride=2, padding=1)`` (padding never wins: it is -inf), NHWC."""
    return jax.lax.reduce_window(x, -jnp.inf, jax.lax.max, (1, 3, 3, 1), (1, 2, 2, 1),
                                 ((0, 0), (1, 1), (1, 1), (0, 0)))


class StridedPointwiseConv(PointwiseConv):
    """``nn.Conv2d(i, o, 1, stride=s, bias=False)``: subsample by ``s``, then a channel matmul
    (a 1x1 kernel with no padding reads exactly the pixels at multiples of the stride)."""

    def __init__(self, i: int, o: int, stride: int, *, rngs: nnx.Rngs):
        super().__init__(i, o, use_bias=False, rngs=rngs)
        self.stride = stride

    def __call__(self, x):
        return super().__call__(x[:, ::self.stride, ::self.stride])


class Bottleneck(nnx.Module):
    expansion = 4

    def __init__(self, cin, planes, stride, eps, *, downsample: bool, rngs):
        self.conv1 = PointwiseConv(cin, planes, use_bias=False, rngs=rngs)
        self.bn1 = _bn(planes, eps, rngs)
        self.conv2 = _conv(planes, planes, 3, stride, rngs=rngs)
        self.bn2 = _bn(planes, eps, rngs)
        self.conv3 = PointwiseConv(planes, planes * 4, use_bias=False, rngs=rngs)
        self.bn3 = _bn(planes * 4, eps, rngs)
        self.downsample = (nnx.List([StridedPointwiseConv(cin, planes * 4, stride, rngs=rngs), _bn(planes * 4, eps, rngs)])
                           if downsample else None)

    def __call__(self, x):
        y = jax.nn.relu(self.bn1(self.conv1(x)))
        y = jax.nn.relu(self.bn2(self.conv2(y)))
        y = self.bn3(self.conv3(y))
        if self.downsample is not None:
            x = self.downsample[1](self.downsample[0](x))
        return jax.nn.relu(y + x)


class ResNet(nnx.Module):
    """conv1 / bn1 / maxpool / layer1..layer4; ``layers`` blocks per stage ((3, 4, 23, 3) for ResNet-101)."""

    def __init__(self, layers=(3, 4, 23, 3), *, bn_eps: float = 1e-5, rngs: nnx.Rngs):
        self.conv1 = nnx.Conv(3, 64, (7, 7), strides=2, padding=((3, 3), (3, 3)), use_bias=False, rngs=rngs)
        self.bn1 = _bn(64, bn_eps, rngs)
        cin = 64
        for i, (planes, n) in enumerate(zip((64, 128, 256, 512), layers)):
            stride = 1 if i == 0 else 2
            blocks = []
            for j in range(n):
                blocks.append(Bottleneck(cin, planes, stride if j == 0 else 1, bn_eps,
                                         downsample=(j == 0 and (stride != 1 or cin != planes * 4)), rngs=rngs))
                cin = planes * 4
            setattr(self, f"layer{i + 1}", nnx.List(blocks))
        self.out_channels = cin

    def stem(self, x):
        return maxpool3s2(jax.nn.relu(self.bn1(self.conv1(x))))

    def features(self, x):
        """(B, H, W, 3) normalised RGB -> (B, H/32, W/32, 2048) layer4 output."""
        x = self.stem(x)
        for name in ("layer1", "layer2", "layer3", "layer4"):
            for block in getattr(self, name):
                x = block(x)
        return x
