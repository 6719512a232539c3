"""Live tcp:// sources and stream faults in the localiser.

The live side runs over loopback: a dv-processing NetworkWriter in a subprocess
(tests/dv_replay.py) replays the real DAVIS346 recording, and the localiser's per-window
results are checked against the same localiser reading the file through our own AEDAT4 reader
(the aedat package, an independent decoder). Random-init weights (small ECDPT), 10 ms windows:
12 whole windows and a partial one.
"""

from __future__ import annotations

import json
import pathlib
import socket
import subprocess
import sys

import numpy as np
import pytest
from conftest import shared_path

from eventgem_jax.cli import main
from eventgem_jax.deploy.bank import load_bank
from eventgem_jax.deploy.localize import localize
from eventgem_jax.deploy.query import live_query
from eventgem_jax.errors import EventGemError
from eventgem_jax.events.live import open_network, parse_tcp_url
from eventgem_jax.events.readers import open_events
from eventgem_jax.models.registry import write_random_weights

REPLAY = pathlib.Path(__file__).with_name("dv_replay.py")
WINDOW_US, K = 10_000, 3


@pytest.fixture
def dv_processing():
    """dv-processing (the ``live`` extra), or a skip: tcp:// sources and the sender need it."""
    return pytest.importorskip("dv_processing")


@pytest.fixture(scope="module")
def recording():
    return shared_path("data", "events", "davis346.aedat4")


@pytest.fixture(scope="module")
def weights(tmp_path_factory):
    root = tmp_path_factory.mktemp("weights")
    write_random_weights(root, small=True, models=("ecdpt",))
    return root


@pytest.fixture(scope="module")
def bank(tmp_path_factory, weights, recording):
    out = tmp_path_factory.mktemp("b") / "bank"
    assert main(["build-bank", str(recording), "--weights", str(weights), "--window-ms", "10", "--out", str(out)]) == 0
    return out


@pytest.fixture(scope="module")
def query(weights):
    return live_query(weights, sensor_hw=(260, 346), top_k=K)[0]


@pytest.fixture(scope="module")
def reference(bank, query, recording):
    """The file-source run: per-window lines and the summary."""
    out = []
    summary = localize(open_events(recording), load_bank(bank), query,
                       window_kw={"window_us": WINDOW_US}, emit=out.append)
    return out, summary


def _free_port():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class Writer:
    """tests/dv_replay.py in a subprocess, listening on a free loopback port."""

    def __init__(self, recording, *args):
        self.port = _free_port()
        self.proc = subprocess.Popen([sys.executable, str(REPLAY), str(recording), str(self.port), *args],
                                     stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
        assert self.proc.stdout.readline().strip() == "ready"
        self.url = f"tcp://127.0.0.1:{self.port}"

    def release(self):
        self.proc.stdin.write("go\n")
        self.proc.stdin.flush()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        if self.proc.poll() is None:
            self.proc.kill()
        self.proc.wait(timeout=10)


def _windows(lines):
    return [r for r in lines if "window" in r and "place" in r]


def _assert_same_windows(got, ref):
    assert [(r["window"], r["t_start_us"], r["place"]) for r in got] == \
        [(r["window"], r["t_start_us"], r["place"]) for r in ref]
    # the same events in the same windows through the same compiled function: equal scores
    np.testing.assert_array_equal([r["score"] for r in got], [r["score"] for r in ref])


@pytest.mark.slow
def test_reference_run_reports_the_partial_window(reference, recording):
    out, summary = reference
    t = open_events(recording).read_all().t
    n_whole = int((t[-1] - t[0]) // WINDOW_US)  # Event-LAB: floor((t_last - t_first) / dt) windows
    wins = _windows(out)
    assert [r["place"] for r in wins] == list(range(n_whole)) == [r["window"] for r in wins]  # itself
    last = out[-1]
    part_start = int(t[0]) + n_whole * WINDOW_US
    assert last["event"] == "ended_mid_window" and last["window"] == n_whole
    assert last["t_start_us"] == part_start and last["events"] == int(np.count_nonzero(t >= part_start))
    assert summary["end"] == "end of file" and summary["ended_mid_window"] is True
    assert summary["partial_window_events"] == last["events"] and summary["stalls"] == 0
    assert summary["malformed_dropped"] == {"backwards": 0, "out_of_sensor": 0}


@pytest.mark.slow
@pytest.mark.usefixtures("dv_processing")
def test_loopback_cli_matches_the_file(recording, bank, weights, reference, capsys):
    with Writer(recording) as w:
        rc = main(["localize", "--bank", str(bank), "--weights", str(weights), "--source", w.url,
                   "--top-k", str(K)])
    lines = [json.loads(s) for s in capsys.readouterr().out.strip().splitlines()]
    assert rc == 0
    _assert_same_windows(_windows(lines), _windows(reference[0]))
    assert lines[-2]["event"] == "ended_mid_window" and lines[-2]["end"] == "disconnected"
    assert {k: lines[-2][k] for k in ("window", "t_start_us", "events")} == \
        {k: reference[0][-1][k] for k in ("window", "t_start_us", "events")}
    s = lines[-1]["summary"]
    assert s["end"] == "disconnected" and s["ended_mid_window"] and s["windows"] == len(_windows(reference[0]))


@pytest.mark.slow
@pytest.mark.usefixtures("dv_processing")
def test_stall_is_reported_and_the_run_completes(recording, bank, query, reference):
    out = []
    with Writer(recording, "--start-on-stdin", "--hold-after", "5") as w:
        src = open_network(w.url)
        assert (src.height, src.width) == (260, 346)
        released = []

        def emit(rec):
            out.append(rec)
            if rec.get("event") == "stall" and not released:
                released.append(w.release())  # the sender resumes only once the localiser has said it stalled

        w.release()  # start sending
        summary = localize(src, load_bank(bank), query, window_kw={"window_us": WINDOW_US},
                           emit=emit, stall_timeout_s=0.3)
    ev = [(i, r) for i, r in enumerate(out) if r.get("event") in ("stall", "resumed")]
    kinds = [r["event"] for _, r in ev]
    # one stall (a line per 0.3 s while it lasts), then the packets resume
    assert kinds[-1] == "resumed" and set(kinds[:-1]) == {"stall"}
    first = ev[0][1]
    assert first["action"] == "waiting" and first["idle_s"] >= 0.3
    # packets 0-5 (10 ms each) were in: the stall is inside window 5, after windows 0-4
    assert all(r["window"] == 5 for _, r in ev[:-1])
    assert [r["window"] for r in _windows(out[:ev[0][0]])] == [0, 1, 2, 3, 4]
    _assert_same_windows(_windows(out), _windows(reference[0]))
    assert summary["stalls"] == 1 and summary["end"] == "disconnected"


@pytest.mark.slow
@pytest.mark.usefixtures("dv_processing")
def test_stall_abort_ends_mid_window(recording, bank, query, reference):
    out = []
    with Writer(recording, "--start-on-stdin", "--hold-after", "7") as w:
        src = open_network(w.url)
        w.release()  # start sending; no release at packet 7
        summary = localize(src, load_bank(bank), query,
                           window_kw={"window_us": WINDOW_US}, emit=out.append, stall_timeout_s=0.3,
                           stall_abort_s=0.5)
    stalls = [r for r in out if r.get("event") == "stall"]
    assert [r["action"] for r in stalls] == ["waiting", "end"]  # at 0.3 s, then 0.6 s >= the 0.5 s abort
    assert summary["end"] == "stall abort" and summary["stalls"] == 1 and summary["ended_mid_window"]
    _assert_same_windows(_windows(out), _windows(reference[0])[:7])  # packets 0-7: windows 0-6 complete
    assert out[-1]["event"] == "ended_mid_window" and out[-1]["window"] == 7 and out[-1]["end"] == "stall abort"


@pytest.mark.slow
@pytest.mark.usefixtures("dv_processing")
def test_malformed_events_are_reported_dropped_and_counted(recording, bank, query, reference):
    out = []
    with Writer(recording, "--start-on-stdin", "--backwards-after", "3", "--outside-after", "7") as w:
        src = open_network(w.url)
        w.release()
        summary = localize(src, load_bank(bank), query,
                           window_kw={"window_us": WINDOW_US}, emit=out.append)
    bad = [r for r in out if r.get("event") == "malformed"]
    assert [(r["count"], r["reason"]) for r in bad] == [(100, "timestamps go backwards"),
                                                        (7, "coordinates outside the 346x260 sensor")]
    assert bad[0]["window"] == 3 and bad[1]["window"] == 7
    assert summary["malformed_dropped"] == {"backwards": 100, "out_of_sensor": 7}
    assert "7 outside the sensor" in summary["filter"]
    _assert_same_windows(_windows(out), _windows(reference[0]))  # the state survived: every window matches


@pytest.mark.slow
def test_truncated_file_keeps_its_lines_and_fails(tmp_path, recording, bank, weights, reference, capsys):
    cut = tmp_path / "cut.aedat4"
    cut.write_bytes(recording.read_bytes()[:700_000])
    rc = main(["localize", "--bank", str(bank), "--weights", str(weights), "--source", str(cut), "--top-k", str(K)])
    cap = capsys.readouterr()
    lines = [json.loads(s) for s in cap.out.strip().splitlines()]  # every line whole
    assert rc == 2 and "eventgem: error: the stream failed after" in cap.err and "truncated" in cap.err
    wins = _windows(lines)
    assert 0 < len(wins) < len(_windows(reference[0]))
    _assert_same_windows(wins, _windows(reference[0])[:len(wins)])
    err = next(r for r in lines if r.get("event") == "error")
    assert "truncated" in err["message"] and err["windows_done"] == len(wins)
    s = lines[-1]["summary"]
    assert s["end"] == "error" and "truncated" in s["error"] and s["windows"] == len(wins)
    assert lines[-2]["event"] == "ended_mid_window" and lines[-2]["window"] == len(wins)
    # the partial window holds what the reader gave before failing (read here in the same chunks)
    got = []
    with pytest.raises(EventGemError, match="truncated"):
        for c in open_events(cut).chunks(1 << 16):
            got.append(c.t)
    t = np.concatenate(got)
    assert lines[-2]["events"] == int(np.count_nonzero(t >= lines[-2]["t_start_us"])) > 0


class FlushRecorder:
    """Stands in for stdout: records each write and flush, in order."""

    def __init__(self):
        self.calls = []

    def write(self, text):
        self.calls.append(("write", text))
        return len(text)

    def flush(self):
        self.calls.append(("flush", None))

    def lines(self):
        """The written lines, asserting each was one whole line flushed before anything else."""
        writes = [i for i, (k, _) in enumerate(self.calls) if k == "write"]
        for i in writes:
            assert self.calls[i][1].endswith("\n") and self.calls[i][1].count("\n") == 1, self.calls[i]
            assert i + 1 < len(self.calls) and self.calls[i + 1][0] == "flush", f"line {i} not flushed"
        return [json.loads(self.calls[i][1]) for i in writes]


@pytest.mark.slow
@pytest.mark.usefixtures("dv_processing")
def test_cli_flushes_every_line_and_stall_abort_exits_3(recording, bank, weights, reference, monkeypatch):
    out = FlushRecorder()
    with Writer(recording, "--hold-after", "5") as w:
        monkeypatch.setattr(sys, "stdout", out)
        rc = main(["localize", "--bank", str(bank), "--weights", str(weights), "--source", w.url,
                   "--top-k", str(K), "--stall-timeout", "0.3", "--stall-abort", "0.5"])
        monkeypatch.undo()
    lines = out.lines()
    assert rc == 3
    _assert_same_windows(_windows(lines), _windows(reference[0])[:5])
    assert [r["action"] for r in lines if r.get("event") == "stall"] == ["waiting", "end"]
    assert lines[-2]["event"] == "ended_mid_window" and lines[-2]["window"] == 5
    assert lines[-1]["summary"]["end"] == "stall abort" and lines[-1]["summary"]["stalls"] == 1


@pytest.mark.slow
def test_interrupt_reports_the_window_and_the_summary(recording, bank, query):
    calls = []

    class Stopping:  # the query chain, with Ctrl-C arriving during its fourth call
        def __getattr__(self, name):
            return getattr(query, name)

        def __call__(self, **inputs):
            calls.append(1)
            if len(calls) == 4:  # the warm-up call, then windows 0, 1; Ctrl-C during window 2
                raise KeyboardInterrupt
            return query(**inputs)

    out = []
    summary = localize(open_events(recording), load_bank(bank), Stopping(),
                       window_kw={"window_us": WINDOW_US}, emit=out.append)
    assert [r.get("place") for r in out[:2]] == [0, 1]
    assert out[2:] == [{"event": "interrupted", "window": 2}]
    assert summary["end"] == "interrupted" and summary["windows"] == 2 and not summary["ended_mid_window"]


@pytest.mark.slow
@pytest.mark.usefixtures("dv_processing")
def test_bad_addresses_fail_clearly(bank, weights, capsys):
    assert parse_tcp_url("tcp://127.0.0.1:7777") == ("127.0.0.1", 7777)
    assert parse_tcp_url("tcp://[::1]:80") == ("::1", 80)
    for url, msg in (("tcp://host", "tcp://HOST:PORT"), ("tcp://:80", "tcp://HOST:PORT"),
                     ("tcp://h:99999", "outside 1-65535"), ("tcp://h:80/x", "tcp://HOST:PORT")):
        with pytest.raises(EventGemError, match=msg):
            parse_tcp_url(url)
    with pytest.raises(EventGemError, match="cannot connect"):
        open_network(f"tcp://127.0.0.1:{_free_port()}")
    with pytest.raises(EventGemError, match="eventgem localize reads tcp://"):
        open_events("tcp://127.0.0.1:7777")
    assert main(["localize", "--bank", str(bank), "--weights", str(weights), "--source", "tcp://x:1",
                 "--realtime"]) == 2
    assert "paced by its sender" in capsys.readouterr().err
    assert main(["localize", "--bank", str(bank), "--weights", str(weights), "--source", "tcp://x:1",
                 "--stall-timeout", "0"]) == 2
    assert "--stall-timeout must be positive" in capsys.readouterr().err


@pytest.mark.usefixtures("dv_processing")
def test_silent_server_times_out(tmp_path):
    with socket.socket() as srv:  # accepts, never speaks
        srv.bind(("127.0.0.1", 0))
        srv.listen(1)
        with pytest.raises(EventGemError, match="no stream definition within 0.3 s"):
            open_network(f"tcp://127.0.0.1:{srv.getsockname()[1]}", connect_timeout_s=0.3)


def test_missing_dv_processing_names_the_extra(monkeypatch):
    monkeypatch.setitem(sys.modules, "dv_processing", None)  # import raises ImportError
    with pytest.raises(EventGemError, match=r"pip install 'eventgem-jax\[live\]'"):
        open_network("tcp://127.0.0.1:1")
