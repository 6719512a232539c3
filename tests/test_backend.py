"""The backend policy (eventgem_jax.backend): the accelerator policy, forced on CPU, gives the
same features as the CPU policy, so the CPU-only batching tricks change no result.

Reference: each network run under the other policy (the batched graph instead of two
windows a step / micro-batches / query halves). Tolerances: float32 reassociation in the
batched graphs, stated per stage.
"""

from __future__ import annotations

import numpy as np
import pytest

from eventgem_jax import backend
from eventgem_jax.errors import EventGemError
from eventgem_jax.models import depthanyevent, ecdpt, superevent
from eventgem_jax.models.depthanyevent import DepthAnyEventConfig
from eventgem_jax.models.registry import write_random_weights
from eventgem_jax.stages.depth import DepthPredictor
from eventgem_jax.stages.keypoints import KeypointExtractor
from eventgem_jax.stages.retrieval import DescriptorExtractor


@pytest.fixture(scope="module")
def weights(tmp_path_factory):
    root = tmp_path_factory.mktemp("weights")
    out = write_random_weights(root, small=True, models=("ecdpt", "superevent"))
    small_input = DepthAnyEventConfig(input_size_height=42, input_size_width=56)
    out.update(write_random_weights(root / "d", models=("depthanyevent",), configs={"depthanyevent": small_input}))
    return out


def _both(fn):
    with backend.use_policy("cpu") as p:
        assert backend.policy() is p is backend.CPU
        cpu = fn()
    with backend.use_policy("accelerator") as p:
        assert backend.policy() is p is backend.ACCELERATOR
        acc = fn()
    return cpu, acc


def test_policy_follows_the_backend_and_the_override(monkeypatch):
    assert backend.policy() is backend.CPU  # the tests run on XLA:CPU
    monkeypatch.setenv(backend.ENV, "accelerator")
    assert backend.policy() is backend.ACCELERATOR
    monkeypatch.setenv(backend.ENV, "tpu")
    with pytest.raises(EventGemError, match="unknown backend policy 'tpu'"):
        backend.policy()
    with pytest.raises(EventGemError, match="unknown backend policy"):
        with backend.use_policy("gpu"):
            pass


@pytest.mark.slow
def test_ecdpt_micro_batches_equal_the_batched_graph(weights):
    model, _ = ecdpt.load(weights["ecdpt"])
    frames = np.random.default_rng(0).uniform(-1, 1, (16, 224, 224, 2)).astype(np.float32)

    def run():
        ex = DescriptorExtractor(model, batch_size=16)
        return ex.micro_batch, ex(frames)

    (mb_cpu, cpu), (mb_acc, acc) = _both(run)
    assert (mb_cpu, mb_acc) == (8, None)
    np.testing.assert_allclose(cpu, acc, rtol=0, atol=1e-6)  # unit descriptors


@pytest.mark.slow
def test_superevent_pairs_equal_the_batched_graph(weights):
    model, _ = superevent.load(weights["superevent"])
    rng = np.random.default_rng(1)
    frames = (rng.random((3, 40, 80, 10)) < 0.1).astype(np.float32) * rng.random((3, 40, 80, 10)).astype(np.float32)
    cpu, acc = _both(lambda: KeypointExtractor(model, offset=(10, 13))(frames))
    for key in ("keypoints", "valid"):
        np.testing.assert_array_equal(cpu[key], acc[key], err_msg=key)
    np.testing.assert_allclose(cpu["scores"], acc["scores"], rtol=0, atol=1e-6)
    np.testing.assert_allclose(cpu["descriptors"], acc["descriptors"], rtol=0, atol=1e-6)


@pytest.mark.slow
def test_depth_pairs_and_query_halves_equal_the_batched_graph(weights):
    model, _ = depthanyevent.load(weights["depthanyevent"])
    frames = np.random.default_rng(2).random((3, 40, 52, 3)).astype(np.float32)
    cpu, acc = _both(lambda: np.asarray(DepthPredictor(model)(frames)))
    assert cpu.shape == (3, 40, 52) and np.isfinite(cpu).all()
    np.testing.assert_allclose(cpu, acc, rtol=0, atol=1e-5)  # metres in [0, 80]
