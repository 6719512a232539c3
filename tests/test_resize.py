"""torch-exact resizes (eventgem_jax/resize.py) against torch.nn.functional.interpolate."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from eventgem_jax.errors import EventGemError
from eventgem_jax.frames.resize import bicubic_taps, resize_bicubic, resize_bilinear


def _torch(x_nhwc, **kw):
    """torch.nn.functional.interpolate on an NHWC array (its tests are marked ``torch``)."""
    import torch

    t = torch.from_numpy(np.ascontiguousarray(x_nhwc.transpose(0, 3, 1, 2)))
    return torch.nn.functional.interpolate(t, **kw).numpy().transpose(0, 2, 3, 1)


BICUBIC_CASES = [  # (h, w, out_hw, align_corners): odd sizes, up and down
    (240, 346, (266, 378), False),  # EventGeM-D's network input resize
    (13, 17, (29, 9), False),
    (13, 17, (29, 9), True),
    (7, 11, (5, 23), False),
    (37, 37, (19, 27), True),
]


@pytest.mark.torch
@pytest.mark.parametrize("h,w,out_hw,ac", BICUBIC_CASES)
def test_bicubic_size_bit_exact_under_jit(h, w, out_hw, ac):
    x = np.random.default_rng(h * w).standard_normal((2, h, w, 3)).astype(np.float32)
    got = np.asarray(jax.jit(lambda v: resize_bicubic(v, out_hw, align_corners=ac))(x))
    np.testing.assert_array_equal(got, _torch(x, size=out_hw, mode="bicubic", align_corners=ac))


@pytest.mark.torch
def test_bicubic_scale_factor_rule_pos_embed():
    # DINOv2's interpolate_pos_encoding: 37x37 grid, scale_factor (19.1/37, 27.1/37): output
    # floor(37 s) = (19, 27) and coordinates mapped with 1/s, not 37/19.
    x = np.random.default_rng(0).standard_normal((1, 37, 37, 16)).astype(np.float32)
    sf = ((19 + 0.1) / 37, (27 + 0.1) / 37)
    got = np.asarray(jax.jit(lambda v: resize_bicubic(v, scale_factor=sf))(x))
    want = _torch(x, scale_factor=sf, mode="bicubic", antialias=False, align_corners=False)
    assert got.shape == (1, 19, 27, 16)
    np.testing.assert_array_equal(got, want)
    by_size = np.asarray(resize_bicubic(x, (19, 27)))
    assert np.abs(by_size - want).max() > 1e-3  # the two rules really differ


@pytest.mark.torch
def test_bicubic_weights_match_torch_impulses():
    import torch

    w, ow = 17, 29
    got = np.zeros((ow, w), np.float32)
    idx, wt = bicubic_taps(w, ow, False)
    for j in range(ow):
        for k in range(4):
            got[j, idx[j, k]] += wt[j, k]
    eye = np.eye(w, dtype=np.float32)[:, None, None, :]  # (w, 1, 1, w) NCHW impulses
    want = torch.nn.functional.interpolate(torch.from_numpy(eye), size=(1, ow), mode="bicubic", align_corners=False)
    want = want.numpy()[:, 0, 0, :].T
    np.testing.assert_array_equal(got, want)


def test_bicubic_eager_close_to_jit():
    # Eager dispatch does not fuse multiply-adds, so it may differ from torch by 1 ulp.
    x = np.random.default_rng(1).standard_normal((1, 13, 17, 2)).astype(np.float32)
    np.testing.assert_allclose(np.asarray(resize_bicubic(x, (29, 9))),
                               np.asarray(jax.jit(lambda v: resize_bicubic(v, (29, 9)))(x)), atol=1e-6)


BILINEAR_CASES = [  # (c, h, w, out_hw, align_corners, layout, exact)
    (5, 19, 27, (38, 54), True, "contiguous", True),
    (3, 13, 7, (26, 15), True, "contiguous", True),
    (1, 13, 7, (26, 15), True, "contiguous", True),
    (32, 148, 212, (266, 378), False, "channels_last", True),
    (1, 266, 378, (240, 346), False, "channels_last", True),
    (64, 17, 25, (36, 52), True, "contiguous", False),  # torch picks yet another kernel: 1 ulp
]


@pytest.mark.torch
@pytest.mark.parametrize("c,h,w,out_hw,ac,layout,exact", BILINEAR_CASES)
def test_bilinear_against_torch_odd_sizes(c, h, w, out_hw, ac, layout, exact):
    x = np.random.default_rng(c + h).standard_normal((1, h, w, c)).astype(np.float32)
    got = np.asarray(jax.jit(lambda v: resize_bilinear(v, out_hw, align_corners=ac, torch_layout=layout))(x))
    want = _torch(x, size=out_hw, mode="bilinear", align_corners=ac)
    if exact:
        np.testing.assert_array_equal(got, want)
    else:
        np.testing.assert_allclose(got, want, rtol=0, atol=4 * np.finfo(np.float32).eps * np.abs(want).max())


def test_resize_bad_input():
    with pytest.raises(EventGemError, match="exactly one"):
        resize_bicubic(jnp.zeros((4, 4, 1)), (2, 2), scale_factor=0.5)
    with pytest.raises(EventGemError, match="expects"):
        resize_bicubic(jnp.zeros((4, 4)), (2, 2))
    with pytest.raises(EventGemError, match="empty"):
        resize_bicubic(jnp.zeros((4, 4, 1)), scale_factor=0.1)
    with pytest.raises(EventGemError, match="torch_layout"):
        resize_bilinear(jnp.zeros((4, 4, 1)), (2, 2), torch_layout="nchw")
