"""Shared test set-up.

* ``shared`` fixture: the read-only ``../shared`` folder (real data and golden fixtures).
  Tests that need it skip with a clear reason when it is absent (a user's fresh clone);
  ``.ci/run`` sets EVENTGEM_REQUIRE_SHARED=1, which turns that skip into a failure.
* torch / timm: the project pins the CPU build torch==2.13.0. PyPI's torchvision (which
  timm imports) fails to import beside it ("operator torchvision::nms does not exist")
  because its compiled ops are missing; timm never calls them, so we define the two ops
  torchvision registers fake kernels for (``nms``, ``qnms``) before anything imports it.
"""

from __future__ import annotations

import os
import pathlib

import pytest

from weights_convert.torch_setup import stub_torchvision_ops

REPO = pathlib.Path(__file__).resolve().parents[1]
SHARED = pathlib.Path(os.environ.get("EVENTGEM_SHARED", REPO.parent / "shared"))

stub_torchvision_ops()  # before any test imports timm


@pytest.fixture(autouse=True, scope="session")
def _feature_cache_in_tmp(tmp_path_factory):
    """Evaluations in tests write their feature cache under pytest's temporary folder, never
    into the user's ~/.cache (tests that exercise the cache pass --cache explicitly)."""
    old = os.environ.get("EVENTGEM_CACHE")
    os.environ["EVENTGEM_CACHE"] = str(tmp_path_factory.mktemp("feature-cache"))
    yield
    if old is None:
        os.environ.pop("EVENTGEM_CACHE", None)
    else:
        os.environ["EVENTGEM_CACHE"] = old


@pytest.fixture
def ecdpt_traces(monkeypatch):
    """Shapes ``EcdptGeM.__call__`` was traced with, from a cleared compiled-forward cache on:
    Python runs the patched call only while jax traces, so the list's length counts traces."""
    from eventgem_jax.models.ecdpt import EcdptGeM
    from eventgem_jax.stages import retrieval

    traces = []
    real = EcdptGeM.__call__

    def counting(self, x):
        traces.append(x.shape)
        return real(self, x)

    monkeypatch.setattr(EcdptGeM, "__call__", counting)
    retrieval._compiled_forward.cache_clear()
    return traces


def shared_path(*parts) -> pathlib.Path:
    """A path under ../shared, or a skip (a failure under EVENTGEM_REQUIRE_SHARED=1)."""
    p = SHARED.joinpath(*parts)
    if not p.exists():
        msg = f"needs {p} (the project's ../shared data folder is not here)"
        if os.environ.get("EVENTGEM_REQUIRE_SHARED") == "1":
            pytest.fail(msg)
        pytest.skip(msg)
    return p


@pytest.fixture
def shared():
    return shared_path()


@pytest.fixture(scope="session")
def golden_representations():
    import numpy as np

    p = shared_path("golden", "representations", "cases.npz")
    with np.load(p, allow_pickle=False) as d:
        return {k: d[k] for k in d.files}


@pytest.fixture(scope="session")
def davis_events():
    from eventgem_jax.events.readers import open_events

    return open_events(shared_path("data", "events", "davis346_events.npz")).read_all()
