"""Runs over several processes (:mod:`eventgem_jax.distributed`): two local CPU processes on the
loopback address (JAX's gloo collectives) against one process, on the demo's generated traverses.

Reference: the same command as one process. Tolerance: none; every window's features depend on its
own events only and each process runs the very batches one process would (the same chunk of windows
per compiled call is not guaranteed, but ECDPT, SuperEvent and a feed-forward model are row-wise in
XLA on CPU and the recurrent depth stream runs whole on one process), and the re-rank gives each
process whole query batches with the keys one process uses, so results are compared bit for bit.
"""

from __future__ import annotations

import argparse
import json
import os
import pathlib
import signal
import socket
import subprocess
import sys
import time

import numpy as np
import pytest
from conftest import write_generic_recording

from eventgem_jax.cli import main
from eventgem_jax.distributed import Cluster, wants_supervisor
from eventgem_jax.events import synthetic as S
from eventgem_jax.models.depthanyevent import DepthAnyEventConfig
from eventgem_jax.models.registry import write_random_weights
from eventgem_jax.pipeline.feature_cache import StageCache

REPO = pathlib.Path(__file__).resolve().parents[1]
METHODS = ("global", "eventgem", "eventgem-d")


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _launch(argv, n=2, extra_env=None):
    """``eventgem ARGV`` as ``n`` processes of one run; returns their Popen objects."""
    port = _free_port()
    env = {**os.environ, "PYTHONUNBUFFERED": "1", **(extra_env or {})}
    return [subprocess.Popen([sys.executable, "-m", "eventgem_jax.cli", *argv, "--coordinator", f"127.0.0.1:{port}",
                              "--num-processes", str(n), "--process-id", str(i), "--peer-timeout", "30"],
                             cwd=REPO, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
            for i in range(n)]


def _wait(procs, timeout=600):
    out = []
    for p in procs:
        so, se = p.communicate(timeout=timeout)
        out.append((p.returncode, so, se))
    return out


@pytest.fixture(scope="module")
def demo(tmp_path_factory):
    root = tmp_path_factory.mktemp("dist")
    S.generate_dataset(root / "data", route_seconds=4.0, fps=60.0)
    write_random_weights(root / "weights", small=True, models=("ecdpt", "superevent"))
    write_random_weights(root / "weights", models=("depthanyevent",),  # recurrent: one stream per traverse
                         configs={"depthanyevent": DepthAnyEventConfig(recurrent=True, input_size_height=70,
                                                                       input_size_width=70)})
    return root


def _evaluate_argv(root, out, cache):
    ref, qry = (t.name for t in S.default_traverses(0))
    argv = ["evaluate", "--dataset", "brisbane", "--data-root", str(root / "data"), "--reference", ref,
            "--query", qry, "--window-ms", "500", "--tolerance-m", "6", "--top-k", "3", "--ransac-hypotheses", "64",
            "--batch-size", "2", "--latency-windows", "0", "--weights", str(root / "weights"), "--cache", str(cache),
            "--out", str(out), "--quiet"]
    for m in METHODS:
        argv += ["--method", m]
    return argv


@pytest.fixture(scope="module")
def one_process(demo, tmp_path_factory):
    out = tmp_path_factory.mktemp("one") / "res"
    assert main(_evaluate_argv(demo, out, out.parent / "cache")) == 0
    return out


def _same_results(a: pathlib.Path, b: pathlib.Path) -> None:
    qa, qb = json.loads((a / "results.json").read_text()), json.loads((b / "results.json").read_text())
    names = sorted(p.relative_to(a) for p in a.rglob("*.npy"))
    assert names and names == sorted(p.relative_to(b) for p in b.rglob("*.npy"))
    for n in names:
        np.testing.assert_array_equal(np.load(b / n), np.load(a / n), err_msg=str(n))
    for q, rec in qa["queries"].items():
        for m in METHODS:
            assert qb["queries"][q]["methods"][m]["recall_curve"] == rec["methods"][m]["recall_curve"]


def test_shares_tile_the_windows():
    for count in (1, 2, 3, 7):
        for n in (0, 1, 5, 13, 100):
            shares = [Cluster(index=i, count=count).share(n) for i in range(count)]
            ends = [n if s[1] is None else s[1] for s in shares]
            assert shares[-1][1] is None and [s[0] for s in shares[1:]] == ends[:-1]
            assert shares[0][0] == 0 and all(e >= s for (s, _), e in zip(shares, ends))
            assert max(e - s for (s, _), e in zip(shares, ends)) - min(e - s for (s, _), e in zip(shares, ends)) <= 1


def test_which_runs_work_under_a_supervisor():
    def ns(**kw):
        return argparse.Namespace(**{"coordinator": None, "num_processes": None, "process_id": None,
                                     "distributed": False, "peer_timeout": 120, **kw})

    assert not wants_supervisor(ns(), environ={})  # one process
    assert wants_supervisor(ns(coordinator="h:1", num_processes=2, process_id=1), environ={})
    assert wants_supervisor(ns(coordinator="h:1", num_processes=2, process_id=0), environ={})
    assert not wants_supervisor(ns(coordinator="h:1", num_processes=1, process_id=0), environ={})
    assert not wants_supervisor(ns(coordinator="h:1"), environ={})  # incomplete: initialize refuses it
    assert wants_supervisor(ns(distributed=True), environ={})
    assert wants_supervisor(ns(), environ={"SLURM_NTASKS": "4"})
    assert not wants_supervisor(ns(distributed=True), environ={"EVENTGEM_SUPERVISED": "4242"})  # the child
    assert not wants_supervisor(argparse.Namespace(command="info"), environ={})  # no distributed options


def test_the_supervising_parent_starts_no_jax_backend():
    """The parent of a supervised process parses its command and waits: it must not claim the
    devices (on a TPU or GPU host the child needs them), so building the parser and deciding
    to supervise start no backend."""
    code = ("from eventgem_jax import cli, distributed; from jax._src import xla_bridge as xb; "
            "a = cli.build_parser().parse_args(['evaluate', '--dataset', 'generic', '--reference', 'a', '--query', 'b', "
            "'--method', 'sad', '--out', 'o', '--coordinator', 'h:1', '--num-processes', '2', '--process-id', '1']); "
            "print(distributed.wants_supervisor(a, environ={}), sorted(xb._backends))")
    p = subprocess.run([sys.executable, "-c", code], cwd=REPO, capture_output=True, text=True, timeout=120)
    assert p.returncode == 0 and p.stdout.split() == ["True", "[]"], (p.stdout, p.stderr[-2000:])


def test_a_share_never_touches_another_share_of_the_cache(tmp_path):
    sc = StageCache(tmp_path, "global", {"x": 1})
    sc.begin()
    for s, e in ((0, 2), (2, 4), (4, 6), (6, 9)):
        sc.write_chunk(s, {"d": np.full((e - s, 2), s, np.float32)}, {"global": np.ones(e - s)})
    (sc.dir / "chunk-000000002-000000004.npz").write_bytes(b"truncated")  # process 0's share is damaged
    got = StageCache(tmp_path, "global", {"x": 1}).load(4, None)  # process 1's share: untouched by 0's damage
    assert got.windows == 9 and got.arrays["d"][:, 0].tolist() == [4, 4, 6, 6, 6]
    got = StageCache(tmp_path, "global", {"x": 1}).load(0, 4)
    assert got.windows == 2 and got.dropped == ["chunk-000000002-000000004.npz"]
    left = sorted(p.name for p in sc.dir.glob("chunk-*"))
    assert left == ["chunk-000000000-000000002.npz", "chunk-000000004-000000006.npz", "chunk-000000006-000000009.npz"]


@pytest.mark.slow
def test_two_processes_give_one_process_results(demo, one_process, tmp_path):
    out, cache = tmp_path / "res", tmp_path / "cache"
    res = _wait(_launch(_evaluate_argv(demo, out, cache)))
    assert [r[0] for r in res] == [0, 0], [r[2][-2000:] for r in res]
    _same_results(one_process, out)
    doc = json.loads((out / "results.json").read_text())
    assert doc["processes"]["count"] == 2
    feats = doc["queries"][S.default_traverses(0)[1].name]["methods"]["eventgem-d"]["features"]
    assert feats["reference/global"]["computed_by"] == "shares of every process"
    assert feats["query/depth"]["computed_by"] in ("process 0", "process 1")  # recurrent: one stream
    # The shares' chunks make a complete cache entry a one-process run reads whole.
    again = tmp_path / "again"
    assert main(_evaluate_argv(demo, again, cache)) == 0
    rep = json.loads((again / "results.json").read_text())["queries"]
    assert {v["cache"] for q in rep.values() for m in q["methods"].values() for v in m["features"].values()} == {"hit"}
    _same_results(one_process, again)


@pytest.mark.slow
def test_build_bank_over_two_processes(demo, tmp_path):
    ref = S.default_traverses(0)[0].name
    argv = ["build-bank", str(demo / "data" / ref / f"{ref}.hdf5"), "--weights", str(demo / "weights"),
            "--method", "eventgem", "--window-ms", "500", "--batch-size", "2"]
    assert main([*argv, "--out", str(tmp_path / "one")]) == 0
    res = _wait(_launch([*argv, "--out", str(tmp_path / "two")]))
    assert [r[0] for r in res] == [0, 0], [r[2][-2000:] for r in res]
    with np.load(tmp_path / "one" / "bank.npz") as a, np.load(tmp_path / "two" / "bank.npz") as b:
        assert a.files and sorted(a.files) == sorted(b.files)
        for k in a.files:
            np.testing.assert_array_equal(b[k], a[k], err_msg=k)
    ma, mb = (json.loads((tmp_path / d / "manifest.json").read_text()) for d in ("one", "two"))
    assert ma["size"] == mb["size"] > 0


@pytest.mark.slow
def test_a_killed_process_ends_the_run_and_a_rerun_resumes(demo, one_process, tmp_path):
    out, cache = tmp_path / "res", tmp_path / "cache"
    procs = _launch(_evaluate_argv(demo, out, cache))
    deadline = time.monotonic() + 300
    # Kill process 1 once its share of the reference keypoints has a chunk in the cache.
    while time.monotonic() < deadline and procs[1].poll() is None:
        if any(int(p.name.split("-")[1]) > 0 for p in cache.glob("keypoints/*/chunk-*.npz")):
            break
        time.sleep(0.2)
    assert procs[1].poll() is None, procs[1].communicate()[1][-2000:]
    procs[1].send_signal(signal.SIGKILL)
    t0 = time.monotonic()
    rc, _, err = _wait(procs[:1], timeout=120)[0]
    procs[1].wait()
    assert rc != 0 and time.monotonic() - t0 < 90
    assert "process 1 of 2 is gone" in err, err[-2000:]
    assert not out.exists() and not list(tmp_path.glob(".res*"))  # no results folder, not even a partial one
    res = _wait(_launch(_evaluate_argv(demo, out, cache)))
    assert [r[0] for r in res] == [0, 0], [r[2][-2000:] for r in res]
    _same_results(one_process, out)
    doc = json.loads((out / "results.json").read_text())
    got = {v["cache"] for q in doc["queries"].values() for m in q["methods"].values() for v in m["features"].values()}
    assert "hit" in got or any(s.startswith("resumed") for s in got)


@pytest.mark.slow
def test_a_killed_coordinator_ends_the_others_with_one_clear_line(demo, tmp_path):
    """Process 0 (the coordinator) killed mid-run: JAX's runtime aborts the other processes from
    C++; their supervisor (distributed.supervise) reports it as one line naming process 0, and
    the killed process's worker died with its parent (else the coordinator would still answer)."""
    out, cache = tmp_path / "res", tmp_path / "cache"
    procs = _launch(_evaluate_argv(demo, out, cache))
    deadline = time.monotonic() + 300
    while time.monotonic() < deadline and procs[0].poll() is None:
        if list(cache.glob("keypoints/*/chunk-*.npz")):
            break
        time.sleep(0.2)
    assert procs[0].poll() is None, procs[0].communicate()[1][-2000:]
    procs[0].send_signal(signal.SIGKILL)
    t0 = time.monotonic()
    rc, _, err = _wait(procs[1:], timeout=120)[0]
    procs[0].wait()
    assert rc != 0 and time.monotonic() - t0 < 90, err[-2000:]
    last = err.strip().splitlines()[-1]
    assert last.startswith("eventgem: error: process 1") and "coordinator (process 0)" in last, err[-2000:]
    assert "is gone" in last or "does not answer" in last, last
    assert not out.exists() and not list(tmp_path.glob(".res*"))


@pytest.mark.slow
def test_an_unreachable_coordinator_is_a_clear_error(tmp_path):
    t0 = time.monotonic()
    p = subprocess.run([sys.executable, "-m", "eventgem_jax.cli", "evaluate", "--dataset", "generic", "--reference",
                        "a.npz", "--query", "a.npz", "--method", "sad", "--out", str(tmp_path / "o"), "--coordinator",
                        f"127.0.0.1:{_free_port()}", "--num-processes", "2", "--process-id", "1", "--peer-timeout", "3"],
                       cwd=REPO, capture_output=True, text=True, timeout=120)
    assert p.returncode == 2 and time.monotonic() - t0 < 60
    assert "cannot join the distributed run at 127.0.0.1:" in p.stderr and "Traceback" not in p.stderr


def test_partial_distributed_options_are_refused(capsys):
    assert main(["evaluate", "--dataset", "generic", "--reference", "a.npz", "--query", "a.npz", "--method", "sad", "--out", "o",
                 "--coordinator", "127.0.0.1:1234"]) == 2
    assert "go together" in capsys.readouterr().err


@pytest.mark.slow
def test_train_gem_data_parallel_over_two_processes(tmp_path):
    """Tolerances: the mesh sums two half-batch gradients where one process sums the whole batch,
    so the float32 sums differ in order: epoch losses agree to 1e-6 relative (measured 3e-7) and p
    to 1e-5 after 9 Adam steps (measured 1.4e-6; p moves by ~3e-2). Without --whiten: Adam divides
    each gradient entry by its own running magnitude, so the whitening matrix's near-zero entries
    turn reduction-order noise into whole steps (measured 1.5e-5 on p with it)."""
    write_random_weights(tmp_path / "w", small=True, models=("ecdpt",))
    for i, name in enumerate("abc"):
        write_generic_recording(tmp_path, name, i)
    argv = ["train-gem", "--dataset", "generic", "--reference", str(tmp_path / "a.npz"),
            "--query", str(tmp_path / "b.npz"), "--val-query", str(tmp_path / "c.npz"),
            "--reference-pose", str(tmp_path / "a.csv"), "--query-pose", str(tmp_path / "b.csv"),
            "--val-query-pose", str(tmp_path / "c.csv"), "--tolerance-m", "5", "--weights", str(tmp_path / "w"),
            "--epochs", "3", "--batch-size", "4", "--negatives", "4", "--quiet", "--patience", "9"]
    assert main([*argv, "--out", str(tmp_path / "one")]) == 0
    res = _wait(_launch([*argv, "--out", str(tmp_path / "two")]))
    assert [r[0] for r in res] == [0, 0], [r[2][-2000:] for r in res]
    one, two = ([json.loads(s) for s in (tmp_path / d / "log.jsonl").read_text().splitlines()] for d in ("one", "two"))
    assert [r["epoch"] for r in two] == [0, 1, 2] and [r["steps"] for r in two] == [r["steps"] for r in one]
    assert abs(one[-1]["p"] - one[0]["p"]) > 1e-3  # p trains
    for a, b in zip(one, two):
        assert b["loss"] == pytest.approx(a["loss"], rel=1e-6)
        assert b["p"] == pytest.approx(a["p"], abs=1e-5) and b["val_recall"] == a["val_recall"]
    ga, gb = (json.loads((tmp_path / d / "gem.json").read_text()) for d in ("one", "two"))
    assert gb["p"] == pytest.approx(ga["p"], abs=1e-5)
    assert not (tmp_path / "two" / "log.jsonl").read_text().count("\n") > 3  # one writer


def _as_hdf5(npz, out):
    """The npz recording's events in the Brisbane HDF5 layout (ns timestamps, sensor attributes)."""
    import h5py

    with np.load(npz) as d, h5py.File(out, "w") as f:
        for k in "xyp":
            f.create_dataset(f"events/{k}", data=d[k])
        f.create_dataset("events/t", data=d["t"].astype(np.int64) * 1000)
        f["events"].attrs["height"], f["events"].attrs["width"] = int(d["sensor_hw"][0]), int(d["sensor_hw"][1])


@pytest.mark.slow
def test_describe_keypoints_and_depth_over_two_processes(tmp_path):
    from eventgem_jax.events.synthetic import write_uniform_events

    write_uniform_events(tmp_path / "a.npz", 60_000, duration_us=250_000, seed=0)  # 4 whole 50 ms windows
    w = tmp_path / "w"
    write_random_weights(w, small=True, models=("ecdpt", "superevent"))
    write_random_weights(w / "ff", models=("depthanyevent",),
                         configs={"depthanyevent": DepthAnyEventConfig(input_size_height=28,
                                                                       input_size_width=28)})
    for cmd, weights in (("describe", w / "ecdpt"), ("keypoints", w / "superevent"), ("depth", w / "ff" / "depthanyevent")):
        argv = [cmd, str(tmp_path / "a.npz"), "--weights", str(weights), "--batch-size", "2", "--quiet"]
        png = (lambda run: ["--png", str(tmp_path / f"{cmd}-png-{run}")]) if cmd != "describe" else (lambda run: [])
        assert main([*argv, *png("one"), "--out", str(tmp_path / f"{cmd}-one.npz")]) == 0
        res = _wait(_launch([*argv, *png("two"), "--out", str(tmp_path / f"{cmd}-two.npz")]))
        assert [r[0] for r in res] == [0, 0], [r[2][-2000:] for r in res]
        with np.load(tmp_path / f"{cmd}-one.npz") as a, np.load(tmp_path / f"{cmd}-two.npz") as b:
            assert sorted(a.files) == sorted(b.files) and len(a["t_start_us"]) == 4
            for k in a.files:
                np.testing.assert_array_equal(b[k], a[k], err_msg=f"{cmd}: {k}")
        if cmd == "describe":  # an HDF5 copy: process 1 seeks to its share's start instead of reading from 0
            _as_hdf5(tmp_path / "a.npz", tmp_path / "a.h5")
            res = _wait(_launch([cmd, str(tmp_path / "a.h5"), *argv[2:], "--out", str(tmp_path / "describe-h5.npz")]))
            assert [r[0] for r in res] == [0, 0], [r[2][-2000:] for r in res]
            with np.load(tmp_path / "describe-one.npz") as a, np.load(tmp_path / "describe-h5.npz") as b:
                for k in a.files:
                    np.testing.assert_array_equal(b[k], a[k], err_msg=f"hdf5: {k}")
        if cmd != "describe":  # the pictures: the same 4 files, byte for byte (keypoints: 2 from each process)
            one, two = (sorted((tmp_path / f"{cmd}-png-{run}").glob("*.png")) for run in ("one", "two"))
            assert [p.name for p in one] == [p.name for p in two] and len(one) == 4, (one, two)
            for p, q in zip(one, two):
                assert p.read_bytes() == q.read_bytes(), p.name
