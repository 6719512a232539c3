"""The ``eventgem`` command line: info, represent, and its bad-input behaviour."""

from __future__ import annotations

import os
import subprocess
import sys

import numpy as np
import pytest
from conftest import shared_path

from eventgem_jax.cli import main


def test_info_on_real_recordings(capsys):
    assert main(["info", str(shared_path("data", "events", "davis346.aedat4"))]) == 0
    out = capsys.readouterr().out
    assert "346x260" in out and "117,667" in out and "72,363 positive" in out
    assert main(["info", str(shared_path("data", "events", "prophesee_evt2.raw"))]) == 0
    assert "640x480" in capsys.readouterr().out


@pytest.mark.golden
@pytest.mark.parametrize("kind,key,extra", [
    ("histogram", "hist", []),
    ("ecdpt-input", "ecdpt_input", []),
    ("mcts", "mcts_eventgem_cropped", []),
    ("tencode", "tencode_eventgem", ["--compat", "eventgem-0.1.0"]),
    ("tencode", "tencode_eventgem_reltime", []),
])
def test_represent_reproduces_golden_windows(tmp_path, golden_representations, kind, key, extra):
    g = golden_representations
    out = tmp_path / "f.npz"
    rc = main(["represent", str(shared_path("data", "events", "davis346.aedat4")), "--kind", kind, "--out", str(out),
               "--quiet", "--batch-size", "3", *extra])
    assert rc == 0
    d = np.load(out)
    assert d["frames"].dtype == np.float32 and d["frames"].shape[0] == 2  # floor(0.129999 s / 50 ms)
    np.testing.assert_array_equal(d["t_start_us"], g["window_bounds_us"][:2, 0])
    np.testing.assert_array_equal(d["t_end_us"], g["window_bounds_us"][:2, 1])
    assert str(d["kind"]).startswith(kind)
    want = g[key][:2]
    if want.shape[1] in (2, 3, 10) and want.ndim == 4 and key != "hist":
        want = want.transpose(0, 2, 3, 1)  # golden CHW -> NHWC
    np.testing.assert_allclose(d["frames"], want, rtol=0, atol=2e-7)


@pytest.mark.golden
def test_represent_superevent_preset_with_offset_and_pngs(tmp_path, golden_representations):
    g = golden_representations
    out, png = tmp_path / "s.npz", tmp_path / "png"
    t2 = int(g["window_bounds_us"][2, 0])
    rc = main(["represent", str(shared_path("data", "events", "davis346_events.npz")), "--kind", "mcts",
               "--preset", "superevent", "--offset-s", f"{t2 / 1e6:.6f}", "--out", str(out), "--png", str(png),
               "--quiet"])
    assert rc == 0
    d = np.load(out)
    assert d["frames"].shape == (0, 260, 346, 10)  # W2 is the last 50 ms: it ends after the last event
    rc = main(["represent", str(shared_path("data", "events", "davis346_events.npz")), "--kind", "mcts",
               "--preset", "superevent", "--out", str(out), "--png", str(png), "--quiet"])
    d = np.load(out)
    np.testing.assert_allclose(d["frames"], g["mcts_superevent_window"][:2], rtol=0, atol=1e-6)
    assert sorted(os.listdir(png)) == ["mcts_000000.png", "mcts_000001.png"]
    import cv2

    img = cv2.imread(str(png / "mcts_000000.png"))
    assert img.shape == (2 * 260, 5 * 346, 3) and img.max() > 0


@pytest.mark.golden
def test_represent_superevent_history_carries_stamps(tmp_path, golden_representations):
    g = golden_representations
    out = tmp_path / "h.npz"
    assert main(["represent", str(shared_path("data", "events", "davis346_events.npz")), "--kind", "mcts",
                 "--preset", "superevent", "--history", "--batch-size", "1", "--out", str(out), "--quiet"]) == 0
    f = np.load(out)["frames"]
    np.testing.assert_allclose(f[0], g["mcts_superevent_window"][0], rtol=0, atol=1e-6)  # W0: nothing before
    np.testing.assert_allclose(f[1], g["mcts_superevent_history_W1W2"][0], rtol=0, atol=1e-6)


@pytest.mark.parametrize("argv,match", [
    (["info", "/nonexistent/rec.h5"], "no such file"),
    (["represent", "{bad}", "--kind", "histogram", "--out", "{out}"], "unknown event file format"),
    (["represent", "{npz}", "--kind", "histogram", "--window-ms", "0", "--out", "{out}"], "--window-ms must be positive"),
    (["represent", "{npz}", "--kind", "histogram", "--window-ms", "-5", "--out", "{out}"], "--window-ms must be positive"),
    (["represent", "{npz}", "--kind", "mcts", "--sensor", "34x", "--out", "{out}"], "--sensor must look like"),
    (["represent", "{npz}", "--kind", "histogram", "--compat", "eventgem-0.1.0", "--out", "{out}"], "tencode only"),
    (["represent", "{npz}", "--kind", "histogram", "--out", "{dir}/x.txt"], "must end in .npz"),
    (["represent", "{unsorted}", "--kind", "histogram", "--out", "{out}"], "timestamps decrease"),
])
def test_bad_input_is_one_line_and_writes_nothing(tmp_path, capsys, argv, match):
    (tmp_path / "bad.xyz").write_bytes(b"\x01\x02\x03")
    np.savez(tmp_path / "unsorted.npz", x=np.zeros(3, np.uint16), y=np.zeros(3, np.uint16),
             t=np.array([0, 10, 5]), p=np.ones(3, np.uint8), sensor_hw=np.array([260, 346]))
    out = tmp_path / "o.npz"
    subs = {"{bad}": str(tmp_path / "bad.xyz"), "{out}": str(out), "{dir}": str(tmp_path),
            "{npz}": str(shared_path("data", "events", "davis346_events.npz")),
            "{unsorted}": str(tmp_path / "unsorted.npz")}
    argv = [subs.get(a, a) for a in argv]
    argv = [a.replace("{dir}", str(tmp_path)) for a in argv]
    assert main(argv + (["--quiet"] if argv[0] == "represent" else [])) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("eventgem: error:") and match in err and "\n" not in err
    assert not out.exists()
    assert not [f for f in os.listdir(tmp_path) if f.endswith(".tmp.npz")]


def test_dropped_events_are_reported_and_gaps_give_empty_frames(tmp_path, capsys):
    t = np.array([0, 10, 20, 30, 130_000, 140_000, 200_001])  # 50-100 and 100-150 ms hold nothing in-sensor
    x = np.array([1, 2, 400, 3, 4, 5, 6])
    np.savez(tmp_path / "gap.npz", x=x, y=np.ones(7, int), t=t, p=np.ones(7, np.uint8), sensor_hw=np.array([260, 346]))
    out = tmp_path / "gap_out.npz"
    assert main(["represent", str(tmp_path / "gap.npz"), "--kind", "histogram", "--out", str(out)]) == 0
    err = capsys.readouterr().err
    assert "4 windows from 7 events" in err and "1 outside the sensor" in err and "1 in the trailing" in err
    f = np.load(out)["frames"]
    assert f.shape == (4, 260, 346, 2) and f[0].sum() == 3 and f[1].sum() == 0 and f[2].sum() == 2
    assert main(["represent", str(tmp_path / "gap.npz"), "--kind", "ecdpt-input", "--out", str(out), "--quiet"]) == 0
    np.testing.assert_array_equal(np.load(out)["frames"][1], -1.0)  # an empty window is valid: all -1


def test_capacity_is_never_exceeded_silently(tmp_path, capsys):
    out = tmp_path / "o.npz"
    rc = main(["represent", str(shared_path("data", "events", "davis346_events.npz")), "--kind", "histogram",
               "--max-capacity", "20000", "--out", str(out), "--quiet"])
    assert rc == 2 and "more than the capacity limit of 20,000" in capsys.readouterr().err
    assert not out.exists()


@pytest.mark.slow
def test_console_script_exit_codes(tmp_path):
    exe = [sys.executable, "-m", "eventgem_jax"]
    r = subprocess.run(exe + ["info", str(tmp_path / "missing.aedat4")], capture_output=True, text=True)
    assert r.returncode == 2 and "Traceback" not in r.stderr and "no such file" in r.stderr
    r = subprocess.run(exe + ["--help"], capture_output=True, text=True)
    assert r.returncode == 0 and "represent" in r.stdout
