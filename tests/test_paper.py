"""``eventgem paper``: the protocol, the dry run and an end-to-end run on generated data.

References: the paper's numbers against ``../shared/paper/tables.json`` (the file they were
copied from); the run count against the paper's 11 rows x 8 queries; each cell of paper.json
against the evaluate results it was read from."""

from __future__ import annotations

import json

import pytest
from conftest import shared_path

from eventgem_jax.cli import main
from eventgem_jax.errors import EventGemError
from eventgem_jax.evaluation import datasets as D
from eventgem_jax.evaluation import paper as P
from eventgem_jax.evaluation import paper_demo as PD
from eventgem_jax.evaluation.paper_demo import DemoPaper

PAPER_ROWS = ("lens", "sparse-event-vpr", "eventvlad", "lens+rerank", "sparse-event-vpr+rerank", "eventvlad+rerank",
              "e2vid-apgem", "global", "superevent", "eventgem", "eventgem-d")


@pytest.fixture(scope="module")
def demo_out(tmp_path_factory):
    """A ``demo --paper --paper-size tiny`` folder holding its generated datasets (``data/``),
    shared by the tests of this module (the end-to-end test runs the demo on it)."""
    out = tmp_path_factory.mktemp("demo-paper")
    DemoPaper(out=out, size="tiny", small_weights=True, quiet=True).data(PD.protocol_traverses(P.load_protocol()))
    return out


@pytest.fixture(scope="module")
def paper_root(demo_out):
    return demo_out / "data"


def test_generated_datasets_in_the_real_layouts(paper_root):
    # every traverse of Tables I-III opens through evaluate's adapters, at its sensor's size;
    # Brisbane's windows start at the real offsets, where the generated events and NMEA start
    for dataset, names in PD.protocol_traverses(P.load_protocol()).items():
        for name in names:
            t = D.open_traverse(dataset, paper_root / dataset, name)
            src = t.open_events()
            assert (src.height, src.width) == PD.SENSORS[dataset] and len(t.pose.t) >= 2
            if dataset == "brisbane":
                first = src.time_range()[0] * 1e-6  # us
                assert t.offset_s == D.BRISBANE_OFFSETS_S[name]
                assert -1e-6 <= first - t.offset_s < 0.05 and abs(t.pose.t[0] - t.offset_s) < 0.01
    with pytest.raises(EventGemError, match="size must be one of"):
        PD.generate_paper_datasets(paper_root, {}, size="huge")


def test_shipped_numbers_are_the_papers():
    assert P.paper_numbers() == json.loads(shared_path("paper", "tables.json").read_text())
    assert "arXiv 2603.05807" in P.paper_numbers()["source"]


def test_protocol_states_the_papers_settings():
    proto = P.load_protocol()
    assert list(proto["tables"]) == ["I", "II", "III", "V"]
    assert tuple(proto["methods"]) == PAPER_ROWS
    m = proto["methods"]
    assert (m["lens"]["lens_dims"], m["lens"]["lens_timebin"], m["lens"]["lens_sequence"]) == (28, 1000, 10)
    for row in ("lens+rerank", "sparse-event-vpr+rerank", "eventvlad+rerank"):
        assert (m[row]["baseline_rerank_top_k"], m[row]["baseline_rerank_alpha"], m[row]["baseline_rerank_ransac"],
                m[row]["baseline_rerank_hypotheses"]) == (100, 0.5, "ransac", 2000)
    assert (m["eventgem"]["top_k"], m["eventgem"]["rerank_alpha"], m["eventgem"]["ransac_hypotheses"]) == (50, 0.05, 100)
    # the paper's tables and queries are the shipped numbers' tables and queries
    paper = P.paper_numbers()["tables"]
    for name in P.TABLES:
        t = proto["tables"][name]
        assert t["reference"] == paper[name]["reference"] and t["queries"] == list(paper[name]["queries"])
        assert set(paper[name]["rows"]) == set(PAPER_ROWS)
    v, pv = proto["tables"]["V"], paper["V_window_ms"]
    assert v["methods"] == pv["columns"] and [str(w) for w in v["sweep"]["window_ms"]] == list(pv["rows"])
    assert (v["reference"], v["queries"]) == (pv["reference"], [pv["query"]])


def test_dry_run_lists_88_runs_and_refuses_a_missing_traverse(paper_root, tmp_path, capsys):
    w = tmp_path / "w"
    for m in ("ecdpt", "superevent", "depthanyevent", "e2vid", "apgem", "eventvlad-denoiser", "eventvlad-netvlad"):
        (w / m).mkdir(parents=True)
    args = ["paper", "--data-root", str(paper_root), "--weights", str(w), "--out", str(tmp_path / "o"), "--dry-run"]
    assert main(args) == 0
    out = capsys.readouterr().out.splitlines()
    runs = [line for line in out if line.startswith("table ")]
    assert len(runs) == 88 and out[-1] == "88 runs" and not (tmp_path / "o").exists()
    assert sum(1 for line in out if line.startswith("ok  ") and "weights" not in line) == 11  # 4 + 3 + 4 traverses
    lens = next(line for line in runs if line.startswith("table I ") and line.endswith("window_ms=50.0")
                and " lens " in line)
    assert "lens_dims=28" in lens and "lens_frames=event-lab" in lens and "baseline_hot_pixels=keep" in lens
    assert main(["paper", "--data-root", str(paper_root), "--weights", str(w), "--out", str(tmp_path / "o"),
                 "--dry-run", "--tables", "III", "--methods", "eventgem"]) == 0
    assert capsys.readouterr().out.splitlines()[-1] == "3 runs"
    # eventgem-se, the authors' later pipeline: an extra row, run only when named
    assert main(["paper", "--data-root", str(paper_root), "--weights", str(w), "--out", str(tmp_path / "o"),
                 "--dry-run", "--tables", "III", "--methods", "eventgem,eventgem-se"]) == 0
    out = capsys.readouterr().out.splitlines()
    se = [line for line in out if line.startswith("table III ") and " eventgem-se " in line]
    assert out[-1] == "6 runs" and len(se) == 3 and all("ransac_hypotheses=100" in line for line in se)
    assert main(["paper", "--data-root", str(paper_root), "--weights", str(w), "--out", str(tmp_path / "o"),
                 "--dry-run", "--tables", "V"]) == 0
    out = capsys.readouterr().out.splitlines()
    assert out[-1] == "8 runs" and sum("row 10 " in line and "window_ms=10" in line for line in out) == 2
    aside = paper_root / "nsavp" / ".R0_FN0-aside"
    (paper_root / "nsavp" / "R0_FN0").rename(aside)
    try:
        assert main(args) == 2
        err = capsys.readouterr().err.strip()
        assert err.count("\n") == 0 and "R0_FN0" in err and "table II" in err
    finally:
        aside.rename(paper_root / "nsavp" / "R0_FN0")


def test_demo_protocol_is_the_papers_but_the_tolerances(tmp_path):
    # demo --paper's protocol: the packaged one, only the tables' tolerances scaled to the routes
    demo, packaged = P.load_protocol(PD.demo_protocol("tiny", tmp_path / "p.toml")), P.load_protocol()
    size = PD.SIZES["tiny"]
    assert demo["methods"] == packaged["methods"] and demo["defaults"] == packaged["defaults"]
    for name, t in packaged["tables"].items():
        want = size.indoor_tolerance_m if t["dataset"] == "fast-slow" else size.outdoor_tolerance_m
        assert demo["tables"][name] == {**t, "tolerance_m": want} and t["tolerance_m"] in (70.0, 3.0)
    assert len(P.plan(demo)) == 88


@pytest.mark.slow
def test_demo_paper_runs_all_11_rows_end_to_end(demo_out, capsys):
    # `eventgem demo --paper` (its defaults) on the tiny generated datasets (reused from the fixture), small
    # random weights: Tables I-III, all 11 rows, the paper's settings but the tolerances. Every
    # table, query and row is present in paper.json and paper.md, each cell is the evaluate result
    # it came from, the paper's numbers are the shipped file's, the settings are recorded, and
    # the places (about 20 against the paper's 12,828 ...) are flagged as mismatches.
    args = ["demo", "--paper", "--out", str(demo_out)]  # the default: tiny, small random weights
    assert main(args) == 0
    printed = capsys.readouterr().out
    out = demo_out / "paper"
    doc = json.loads((out / "paper.json").read_text())
    proto = P.load_protocol(demo_out / "protocol.toml")
    paper = P.paper_numbers()["tables"]
    md = (out / "paper.md").read_text()
    assert list(doc["tables"]) == list(P.TABLES) and md in printed
    for name, t in doc["tables"].items():
        want = paper[name]
        assert list(t["queries"]) == list(want["queries"]) and f"## Table {name}:" in md
        for qi, (q, rec) in enumerate(t["queries"].items()):
            assert tuple(rec["methods"]) == PAPER_ROWS
            full = json.loads((out / f"table-{name}" / q / "results.json").read_text())
            res = full["queries"][q]["methods"]
            for m in PAPER_ROWS:
                cell = rec["methods"][m]
                assert cell["paper"] == want["rows"][m][qi]
                assert cell["ours"] == [res[m]["recall_at"][k] for k in P.KS]
                assert all(0.0 <= v <= 1.0 for v in cell["ours"]) and cell["ours"] == sorted(cell["ours"])
                assert cell["settings"]["recorded"] == res[m]["settings"]
                assert {k: cell["settings"][k] for k in proto["methods"][m]} == proto["methods"][m]
                assert cell["settings"]["tolerance_m"] == proto["tables"][name]["tolerance_m"]
                assert f"| {cell['label']} |" in md
            assert rec["places"]["reference"] == {"ours": full["reference"]["windows"],
                                                  "paper": want["reference_places"], "match": False}
            assert rec["places"]["query"] == {"ours": full["queries"][q]["traverse"]["windows"],
                                              "paper": want["queries"][q], "match": False}
            recorded = rec["methods"]
            assert recorded["sparse-event-vpr+rerank"]["settings"]["recorded"]["baseline_rerank"]["top_k"] == 100
            assert recorded["eventgem"]["settings"]["recorded"]["rerank"]["ransac_hypotheses"] == 100
    assert "places mismatch" in md and (out / "runtime.png").stat().st_size > 0
    # resumed: the data is reused and the results are read back, nothing is recomputed
    stamp = (out / "table-III" / "Q-low1" / "results.json").stat().st_mtime_ns
    assert main(args) == 0
    assert (out / "table-III" / "Q-low1" / "results.json").stat().st_mtime_ns == stamp
