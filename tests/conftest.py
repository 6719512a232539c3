"""Shared test set-up.

* ``shared_path`` / the ``shared`` fixture: the read-only ``../shared`` folder (real data and
  golden fixtures; ``EVENTGEM_SHARED`` points elsewhere). Tests that need it skip with a clear
  reason when it is absent (a user's fresh clone). A test that reads ``../shared/golden`` must be
  marked ``golden`` (checked when it calls ``shared_path``).
* EVENTGEM_REQUIRE_SHARED=1 (``.ci/run`` sets it): every skip becomes a failure that carries
  the skip's reason, ``pytest.importorskip`` and module-level skips included, so CI cannot pass
  by skipping the tests it exists to run.
* Markers (registered in pyproject.toml): ``golden``, ``torch`` (needs torch: such a test
  skips before its fixtures run where torch is not installed, so it may simply ``import torch``),
  ``slow`` (over ~2 s with its fixtures, measured with ``--durations``, or sharing a
  costly module fixture with such a test; ``-m "not slow"`` is the fast subset, about 2 minutes).
* torch / timm: the project pins the CPU build torch==2.13.0. PyPI's torchvision (which
  timm imports) fails to import beside it ("operator torchvision::nms does not exist")
  because its compiled ops are missing; timm never calls them, so we define the two ops
  torchvision registers fake kernels for (``nms``, ``qnms``) before anything imports it.
* The tests compile far more than they compute (tiny inputs, hundreds of distinct graphs), so two
  settings cut compile time without changing a bit of any result, in this process and in every
  subprocess a test starts (:func:`xla_flags` adds a test's own ``XLA_FLAGS``):
  ``--xla_llvm_disable_expensive_passes=true`` (LLVM skips its costly optimisation passes) and
  one persistent compilation cache for the session (a graph another test or process already
  compiled is loaded, not recompiled). Checked on a multi-method demo run (ECDPT+GeM, SuperEvent,
  EventGeM-D, E2VID+AP-GeM, EventVLAD): every similarity matrix is bit-identical with and without
  the flag (experiments/results/test_compile_flags.md); LLVM's ``-O0``
  (``--xla_backend_optimization_level=0``) would compile faster still but changes the last bits
  (up to 6.6e-7 in those similarities), so it is not used.
"""

from __future__ import annotations

import atexit
import os
import pathlib
import shutil
import subprocess
import sys
import tempfile

import numpy as np
import pytest

from weights_convert.torch_setup import stub_torchvision_ops

REPO = pathlib.Path(__file__).resolve().parents[1]
SHARED = pathlib.Path(os.environ.get("EVENTGEM_SHARED", REPO.parent / "shared"))

TEST_XLA_FLAGS = ("--xla_llvm_disable_expensive_passes=true",)


def xla_flags(*extra: str) -> str:
    """``XLA_FLAGS`` for a test's subprocess: the suite's compile flags plus ``extra``."""
    return " ".join([os.environ.get("XLA_FLAGS", ""), *extra]).strip()


if TEST_XLA_FLAGS[0] not in os.environ.get("XLA_FLAGS", ""):  # not again in an xdist worker
    os.environ["XLA_FLAGS"] = xla_flags(*TEST_XLA_FLAGS)  # read when the first jax backend starts, after this

# One persistent compilation cache for the session, its pytest-xdist workers and every subprocess
# they start (a fresh folder made by the controlling process, inherited through the environment,
# removed at exit): a graph compiled by one test, worker or process is loaded, not recompiled, by the
# next that builds the same program (the same executable, so the same arithmetic). No size limit: a
# limit turns on jax's file lock, but also a scan of every entry at each write (lru_cache.py
# _evict_if_needed), which made compile-heavy tests up to 10x slower. Unlocked, an entry read while
# another process writes it is a truncated compressed file: jax warns and compiles (compiler.py
# _cache_read), it never runs a partial executable.
_XLA_CACHE = os.environ.get("EVENTGEM_TEST_XLA_CACHE")
if _XLA_CACHE is None:
    _XLA_CACHE = tempfile.mkdtemp(prefix="eventgem-test-xla-cache-")
    os.environ["EVENTGEM_TEST_XLA_CACHE"] = _XLA_CACHE
    atexit.register(shutil.rmtree, _XLA_CACHE, ignore_errors=True)
_JAX_CACHE = {"JAX_COMPILATION_CACHE_DIR": _XLA_CACHE, "JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS": "0",
              "JAX_PERSISTENT_CACHE_MIN_ENTRY_SIZE_BYTES": "0"}
os.environ.update(_JAX_CACHE)
if "jax" in sys.modules:  # imported before this file: its config read the environment already
    import jax

    jax.config.update("jax_compilation_cache_dir", _XLA_CACHE)
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
    jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)

REQUIRE_SHARED = os.environ.get("EVENTGEM_REQUIRE_SHARED") == "1"
_RUNNING: list[pytest.Item] = []  # the test being set up / run, for shared_path's marker check

stub_torchvision_ops()  # before any test imports timm


def _no_skips(report):
    """Under EVENTGEM_REQUIRE_SHARED=1, turn a skipped report (not an xfail) into a failure."""
    if REQUIRE_SHARED and report.skipped and not hasattr(report, "wasxfail"):
        reason = report.longrepr[2] if isinstance(report.longrepr, tuple) else str(report.longrepr)
        report.outcome = "failed"
        report.longrepr = f"skipped under EVENTGEM_REQUIRE_SHARED=1, which allows none: {reason.removeprefix('Skipped: ')}"
    return report


# The modules that take longest (several minutes each on 2 cores), run first: pytest-xdist's
# ``--dist loadscope`` hands out whole modules in collection order, so a long module picked up
# last would leave one worker running alone at the end.
_LONG_MODULES = ("test_distributed.py", "test_paper.py", "test_feature_cache.py", "test_accelerator_check.py",
                 "test_pipeline.py", "test_deploy.py", "test_methods.py", "test_eventvlad.py")


def pytest_collection_modifyitems(config, items):
    """Long modules first (a stable sort: each module's tests keep their order and stay together)."""
    rank = {name: i for i, name in enumerate(_LONG_MODULES)}
    items.sort(key=lambda item: rank.get(item.path.name, len(rank)))


def pytest_xdist_auto_num_workers(config):
    """``-n auto``: one worker per core, at most 4 (each worker's XLA already runs its computations
    on every core; more workers only add memory and per-worker set-up)."""
    return max(1, min(os.cpu_count() or 1, 4))


@pytest.hookimpl(wrapper=True)
def pytest_runtest_makereport(item, call):
    return _no_skips((yield))


@pytest.hookimpl(wrapper=True)
def pytest_make_collect_report(collector):
    return _no_skips((yield))  # a module-level skip / importorskip


@pytest.hookimpl(wrapper=True)
def pytest_runtest_setup(item):
    """A test marked ``torch`` skips (before its fixtures run) where torch is not installed."""
    _RUNNING.append(item)
    try:
        if item.get_closest_marker("torch") is not None:
            pytest.importorskip("torch")
        return (yield)
    finally:
        _RUNNING.pop()


@pytest.hookimpl(wrapper=True)
def pytest_runtest_call(item):
    _RUNNING.append(item)
    try:
        return (yield)
    finally:
        _RUNNING.pop()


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
    if parts and parts[0] == "golden" and _RUNNING and _RUNNING[-1].get_closest_marker("golden") is None:
        pytest.fail(f"{_RUNNING[-1].nodeid} reads ../shared/golden: mark it @pytest.mark.golden", pytrace=False)
    p = SHARED.joinpath(*parts)
    if not p.exists():
        pytest.skip(f"needs {p} (the project's ../shared data folder is not here)")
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


# --------------------------------------------------------------------------- SuperEvent golden weights
# Shared by test_superevent.py and test_keypoints.py (session scope: converted once a run).


def materialize_golden(name: str, out: pathlib.Path) -> pathlib.Path:
    """../shared/golden/NAME/spec.json materialised into the .pth OUT (its tests: ``golden``, ``torch``)."""
    spec = shared_path("golden", name, "spec.json")
    subprocess.run([sys.executable, str(shared_path("golden", "materialize.py")), str(spec), str(out)], check=True)
    return out


@pytest.fixture(scope="session")
def superevent_pth(tmp_path_factory):
    """The golden SuperEvent spec materialised into a .pth under a temp dir (../shared is read-only)."""
    return materialize_golden("superevent", tmp_path_factory.mktemp("superevent") / "super_event_weights.pth")


@pytest.fixture(scope="session")
def superevent_weights(superevent_pth, tmp_path_factory):
    """``superevent_pth`` through the converter CLI: an eventgem weights directory."""
    from weights_convert.__main__ import main

    dst = tmp_path_factory.mktemp("converted") / "superevent"
    assert main(["superevent", str(superevent_pth), str(dst)]) == 0
    return dst


@pytest.fixture(scope="session")
def superevent_model(superevent_weights):
    from eventgem_jax.models import superevent as S

    return S.load(superevent_weights)[0]  # (model, meta)


@pytest.fixture(scope="session")
def uniform_traverse(tmp_path_factory):
    """A 250 ms recording of 60k uniform events (``a.npz``) and a straight 100 m pose track
    (``a.csv``), for the evaluate tests that match a traverse with itself."""
    from eventgem_jax.events.synthetic import write_uniform_events

    d = tmp_path_factory.mktemp("uniform-traverse")
    write_uniform_events(d / "a.npz", 60_000, duration_us=250_000, seed=0)
    (d / "a.csv").write_text("t,x,y\n0,0,0\n0.125,50,0\n0.25,100,0\n")
    return d


def write_generic_recording(d: pathlib.Path, name: str, seed: int, n_windows: int = 12) -> None:
    """``d/NAME.npz``: ``n_windows`` 50 ms windows of 3,000 uniform random events each (a DAVIS346
    sensor), and ``d/NAME.csv``: a straight pose track of 10 m a window (the train-gem tests)."""
    rng = np.random.default_rng(seed)
    n = 3000 * n_windows
    t_end = n_windows * 50_000
    np.savez(d / f"{name}.npz", x=rng.integers(0, 346, n).astype(np.uint16),
             y=rng.integers(0, 260, n).astype(np.uint16), t=np.sort(rng.integers(0, t_end, n)).astype(np.int64),
             p=rng.integers(0, 2, n).astype(np.uint8), sensor_hw=np.array([260, 346]))
    (d / f"{name}.csv").write_text(f"t,x,y\n0,0,0\n{t_end * 1e-6},{10 * n_windows},0\n")  # 10 m per window
