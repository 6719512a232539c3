"""``evaluate --method e2vid-apgem --e2vid-frames event-lab`` against ``reconstruct --compat event-lab``.

References: the frames AP-GeM is fed equal, byte for byte, the frames of the ``reconstruct``
command on the same recording (the command's own Event-LAB path, itself checked against the
authors' code in ``test_e2vid.py``); Recall@K equals a by-hand Event-LAB metric step (skimage's
``resize(order=0)`` of the run's ground truth to the (frames x frames) matrix, a row dilation by a
numpy loop as ``create_GTtol``, top-K by ``argsort``). Small random weights and a 48x64 sensor keep
it cheap; the two recordings are chosen so the reader's frame counts differ from the grid's.
"""

from __future__ import annotations

import json

import numpy as np
import pytest
from skimage.transform import resize

from eventgem_jax.cli import main
from eventgem_jax.events.synthetic import write_uniform_events
from eventgem_jax.models import apgem
from eventgem_jax.models.registry import write_random_weights

HW = (48, 64)


def _dilate(gt, rows):
    out = np.zeros_like(gt)
    for j in range(gt.shape[1]):
        for i in np.flatnonzero(gt[:, j]):
            out[max(i - rows, 0):i + rows + 1, j] = True
    return out


def _recall(sim, gt, k):
    hits = [gt[np.argsort(-sim[:, j], kind="stable")[:k], j].any() for j in range(sim.shape[1]) if gt[:, j].any()]
    return float(np.mean(hits))


@pytest.fixture(scope="module")
def setup(tmp_path_factory):
    d = tmp_path_factory.mktemp("e2vid-eventlab")
    for name, dur, seed in (("a", 301_000, 0), ("b", 252_000, 1)):
        write_uniform_events(d / f"{name}.npz", 1_500, duration_us=dur, sensor_hw=HW, seed=seed)
        (d / f"{name}.csv").write_text(f"t,x,y\n0,0,0\n{dur * 1e-6},{dur * 1e-4},0\n")  # 10 m per 100 ms
    write_random_weights(d / "w", small=True, models=("e2vid", "apgem"))
    return d


@pytest.mark.slow
def test_evaluate_eventlab_frames_are_reconstructs(setup, monkeypatch):
    d = setup
    fed, real = [], apgem.describe

    def spy(net, images):
        fed.append(np.array(images))
        return real(net, images)

    monkeypatch.setattr(apgem, "describe", spy)
    rc = main(["evaluate", "--dataset", "generic", "--reference", str(d / "a.npz"), "--query", str(d / "b.npz"),
               "--reference-pose", str(d / "a.csv"), "--query-pose", str(d / "b.csv"), "--tolerance-m", "2",
               "--method", "e2vid-apgem", "--e2vid-frames", "event-lab", "--weights", str(d / "w"),
               "--out", str(d / "o"), "--no-cache", "--quiet", "--latency-windows", "2"])
    assert rc == 0
    monkeypatch.setattr(apgem, "describe", real)
    want = {}
    for name in ("a", "b"):
        assert main(["reconstruct", str(d / f"{name}.npz"), "--weights", str(d / "w"), "--out", str(d / f"{name}.npz.out.npz"),
                     "--compat", "event-lab", "--quiet"]) == 0
        with np.load(d / f"{name}.npz.out.npz") as z:
            want[name] = z["frames"]
    both = np.concatenate([want["a"], want["b"]])
    got = np.concatenate(fed)
    # then the batch-1 path's frames (its two windows and a warm-up), colour too
    assert got.dtype == np.uint8 and got.shape[1:] == (*HW, 3) and len(got) > len(both)
    np.testing.assert_array_equal(got[:len(both)], both)  # reference, then query

    doc = json.loads((d / "o" / "results.json").read_text())
    rec = doc["queries"]["b"]["methods"]["e2vid-apgem"]
    m_ref, m_qry = len(want["a"]), len(want["b"])
    n_ref, n_qry = doc["reference"]["windows"], doc["queries"]["b"]["traverse"]["windows"]
    assert (m_ref, m_qry) != (n_ref, n_qry)  # the reader's frames are not the grid's windows
    # One descriptor a frame, scored against the ground truth resized to the frames and dilated by 2 rows.
    assert rec["ground_truth"]["scored_shape"] == [m_ref, m_qry] and rec["ground_truth"]["dilation_rows"] == 2
    assert rec["settings"]["e2vid"] == {"frames": "event-lab"}
    lat = doc["latency"]["e2vid-apgem"]  # the batch-1 path runs the colour passes too (frames of 3 channels)
    assert lat["windows"] == 2 and lat["hz"] > 0
    gt = np.load(d / "o" / "b" / "gt.npy")
    assert gt.shape == (n_ref, n_qry)
    net, _ = apgem.load(d / "w" / "apgem")
    own = np.asarray(real(net, want["a"])) @ np.asarray(real(net, want["b"])).T
    scored = _dilate(resize(gt.astype(float), (m_ref, m_qry), order=0, preserve_range=True,
                            anti_aliasing=False) > 0.5, 2)
    for k in (1, 5):
        assert rec["recall_at"][str(k)] == pytest.approx(_recall(own, scored, k), abs=1e-9)
    # The recorded (windows) similarity: the frames matrix resized nearest-neighbour to the grid.
    sim = np.load(d / "o" / "b" / "similarity_e2vid-apgem.npy")
    np.testing.assert_allclose(sim, resize(own, (n_ref, n_qry), order=0, preserve_range=True, anti_aliasing=False),
                               rtol=0, atol=1e-6)
