"""What ``--precision bfloat16`` costs: every network's bfloat16 outputs against float32, and Recall@K.

    python experiments/precision_report.py                       # all three parts (see the report for times)
    python experiments/precision_report.py --parts demo --reuse experiments/results/precision.json

Writes ``experiments/results/precision.md`` (and ``precision.json``):

1. Per network, bfloat16 against float32 on the golden inputs of ``../shared/golden`` (the weights
   materialised from each golden spec and converted, as the parity tests do): ECDPT+GeM descriptor
   cosine per window; SuperEvent keypoint-set Jaccard (pixel positions) and the cosine of the
   descriptors at the common keypoints; Depth AnyEvent (feed-forward and RecDAv2, two windows,
   the state carried) depth error and the change of the depth re-rank's SSIM score of the golden
   window pair; E2VID frame difference (three windows, the state carried); EventVLAD and AP-GeM
   descriptor cosine. Every network is forced to bfloat16 here (``Precision("bfloat16")``), so a
   network kept float32 by :data:`eventgem_jax.precision.KEPT_FLOAT32` is measured too.
2. Recall@1/5/10 of ``global``, ``eventgem``, ``eventgem-d`` on the demo's generated data
   (:mod:`eventgem_jax.events.synthetic` as ``eventgem demo`` builds it, random-init weights with a
   2-block ECDPT) and of the LENS-free baselines on the real Speck pair
   (``../shared/data/lens_speck_example``: ``sad``, ``sparse-event-vpr``, and ``apgem`` with the
   golden-spec AP-GeM weights), each run twice through ``evaluate``, under ``precision.use``
   float32 and bfloat16 (what ``--precision`` does), with separate feature caches.

Targets (issue 30): ECDPT+GeM cosine >= 0.995 on every window, SuperEvent Jaccard >= 0.8, demo
R@1 within 0.02 of float32 per method. On CPU bfloat16 is emulated (slower): no speed column
here; ``experiments/benchmarks/accelerator_check.py`` measures it on a GPU.
"""

from __future__ import annotations

import argparse
import json
import pathlib
import subprocess
import sys
import tempfile
import time

import jax
import jax.numpy as jnp
import numpy as np

ROOT = pathlib.Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "tests"))  # test_apgem's fake-PCA checkpoint helpers

import test_apgem as TA  # noqa: E402

from eventgem_jax import precision  # noqa: E402
from eventgem_jax.evaluation.methods import make_config  # noqa: E402
from eventgem_jax.evaluation.run import evaluate  # noqa: E402
from eventgem_jax.events import synthetic as S  # noqa: E402
from eventgem_jax.models import apgem, depthanyevent, e2vid, ecdpt, eventvlad, eventvlad_denoiser, superevent  # noqa: E402
from eventgem_jax.models.registry import write_random_weights  # noqa: E402
from eventgem_jax.rerank.fusion import depth_ssim  # noqa: E402
from eventgem_jax.stages import e2vid as RC  # noqa: E402
from eventgem_jax.stages.depth import predict_depth, predict_depth_sequence  # noqa: E402
from eventgem_jax.stages.eventvlad import EventVLAD  # noqa: E402
from eventgem_jax.stages.keypoints import KeypointExtractor  # noqa: E402
from weights_convert.__main__ import main as convert  # noqa: E402

SHARED = ROOT.parent / "shared"
GOLDEN = SHARED / "golden"
BF16 = precision.Precision("bfloat16")  # every network in bfloat16, the kept-float32 list ignored
TARGETS = {"ecdpt_cosine_min": 0.995, "superevent_jaccard_min": 0.8, "demo_r1_max_drop": 0.02}


def _golden(name):
    with np.load(GOLDEN / name / "cases.npz", allow_pickle=False) as d:
        return {k: d[k] for k in d.files}


def _materialize(spec, out):
    subprocess.run([sys.executable, str(GOLDEN / "materialize.py"), str(spec), str(out)], check=True)
    return out


def _cos(a, b):
    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    return np.sum(a * b, -1) / np.maximum(np.linalg.norm(a, axis=-1) * np.linalg.norm(b, axis=-1), 1e-30)


def golden_weights(tmp: pathlib.Path) -> dict:
    """Each golden spec materialised and converted with the CLI's converters: {network: dir}."""
    out = {}
    for name, tag in (("ecdpt", "ecdpt"), ("superevent", "superevent"), ("depthanyevent", "depthanyevent"),
                      ("depthanyevent_recurrent", "depthanyevent")):
        pth = _materialize(GOLDEN / name / "spec.json", tmp / f"{name}.pth")
        assert convert([tag, str(pth), str(tmp / name)]) == 0
        pth.unlink()
        out[name] = tmp / name
    e2 = _materialize(GOLDEN / "e2vid" / "spec.json", tmp / "E2VID_lightweight.pth.tar")
    assert convert(["e2vid", str(e2), str(tmp / "e2vid")]) == 0
    out["e2vid"] = tmp / "e2vid"
    for name, spec, tag in (("denoiser", "denoiser_spec.json", "eventvlad-denoiser"),
                            ("netvlad", "vgg16_eventvlad_spec.json", "eventvlad-netvlad")):
        src = _materialize(GOLDEN / "eventvlad" / spec, tmp / f"eventvlad_{name}")
        assert convert([tag, str(src), str(tmp / f"eventvlad-{name}")]) == 0
        out[f"eventvlad-{name}"] = tmp / f"eventvlad-{name}"
    out["apgem"] = _apgem_weights(tmp)
    return out


def _apgem_weights(tmp):
    """The AP-GeM golden checkpoint as tests/test_apgem.py builds it (materialize.py + the PCA)."""
    src = TA.build_golden_checkpoint(GOLDEN, tmp / "Resnet-101-AP-GeM.pt")
    root = tmp / "apgem-root"
    assert convert(["apgem", str(src), str(root / "apgem"), "--whiten", "Landmarks_clean"]) == 0
    return root / "apgem"


# --------------------------------------------------------------------------- 1. the golden inputs


def _both(module, directory):
    """(float32 model, bfloat16 model) of one weights folder, both through the loader
    (``ModelSpec.load`` applies the precision in force, as ``--precision`` does)."""
    m32, _ = module.load(directory)
    with precision.use(BF16):
        m16, _ = module.load(directory)
    return m32, m16


def _timed(name, fn, *args):
    t0 = time.perf_counter()
    out = fn(*args)
    print(f"{name}: {out} ({time.perf_counter() - t0:.0f} s)", flush=True)
    return out


def ecdpt_part(w):
    g = _golden("ecdpt")
    x = jnp.asarray(g["inputs"].transpose(0, 2, 3, 1))
    m32, m16 = _both(ecdpt, w["ecdpt"])
    d32, d16 = np.asarray(m32(x)), np.asarray(m16(x))
    return {"windows": len(x), "descriptor_cosine": _cos(d32, d16).tolist(),
            "max_abs_diff": float(np.max(np.abs(d32 - d16)))}


def superevent_part(w):
    g = _golden("superevent")
    x = np.concatenate([g[f"case{i}_input"] for i in range(3)]).transpose(0, 2, 3, 1)
    s32, s16 = _both(superevent, w["superevent"])
    k32 = KeypointExtractor(s32, offset=(10, 13))(x)
    k16 = KeypointExtractor(s16, offset=(10, 13))(x)
    jac, cos = [], []
    for i in range(len(x)):
        a = {tuple(p): j for j, p in enumerate(np.asarray(k32["keypoints"][i])[np.asarray(k32["valid"][i])])}
        b = {tuple(p): j for j, p in enumerate(np.asarray(k16["keypoints"][i])[np.asarray(k16["valid"][i])])}
        common = sorted(set(a) & set(b))
        jac.append(len(common) / max(len(set(a) | set(b)), 1))
        da = np.asarray(k32["descriptors"][i])[[a[p] for p in common]]
        db = np.asarray(k16["descriptors"][i])[[b[p] for p in common]]
        cos.append(float(np.min(_cos(da, db))) if common else None)
    return {"windows": len(x), "keypoint_jaccard": jac, "min_descriptor_cosine_common": cos,
            "keypoints_per_window": int(np.asarray(k32["valid"]).sum(-1).max())}


def depth_part(w, name):
    g = _golden(name)
    frames = np.concatenate([g["tencode_w1"], g["tencode_w2"]]).transpose(0, 2, 3, 1)
    m32, m16 = _both(depthanyevent, w[name])
    if m32.cfg.recurrent:
        z32, z16 = predict_depth_sequence(m32, frames)[0], predict_depth_sequence(m16, frames)[0]
    else:
        z32, z16 = predict_depth(m32, frames), predict_depth(m16, frames)
    z32, z16 = np.asarray(z32), np.asarray(z16)
    s32 = float(depth_ssim(jnp.asarray(z32[0]), jnp.asarray(z32[1]))[0])
    s16 = float(depth_ssim(jnp.asarray(z16[0]), jnp.asarray(z16[1]))[0])
    self_ssim = [float(depth_ssim(jnp.asarray(z32[i]), jnp.asarray(z16[i]))[0]) for i in range(2)]
    rel = np.abs(z16 - z32) / np.maximum(np.abs(z32), 1e-6)
    return {"windows": 2, "max_abs_depth_error_m": float(np.max(np.abs(z16 - z32))),
            "mean_abs_depth_error_m": float(np.mean(np.abs(z16 - z32))),
            "median_rel_error": float(np.median(rel)), "depth_range_m": [float(z32.min()), float(z32.max())],
            "pair_ssim_float32": s32, "pair_ssim_bfloat16": s16, "pair_ssim_change": s16 - s32,
            "ssim_bf16_vs_f32_same_window": self_ssim}


def e2vid_part(w):
    g = _golden("e2vid")
    vox = jnp.asarray(g["voxel_norm"].transpose(0, 2, 3, 1))
    h, wd = vox.shape[1:3]
    imgs = {}
    for tag, model in zip(("float32", "bfloat16"), _both(e2vid, w["e2vid"]), strict=True):
        crop = RC.Crop(h, wd, model.cfg.num_encoders)
        st, seq = RC.initial_state(model, h, wd)["gray"], []
        for i in range(len(vox)):
            img, st = model(crop.pad(vox[i][None]), st)
            seq.append(np.asarray(img[0, ..., 0]))
        imgs[tag] = np.stack(seq)
    diff = np.abs(imgs["bfloat16"] - imgs["float32"])
    return {"windows": len(vox), "max_abs_frame_diff": float(diff.max()), "mean_abs_frame_diff": float(diff.mean()),
            "max_abs_frame_diff_u8_levels": float(diff.max() * 255), "per_window_max": [float(d.max()) for d in diff]}


def eventvlad_part(w):
    g = _golden("eventvlad")
    dens = _both(eventvlad_denoiser, w["eventvlad-denoiser"])
    nets = _both(eventvlad, w["eventvlad-netvlad"])
    ev32, ev16 = (EventVLAD(d, n, batch_size=2) for d, n in zip(dens, nets, strict=True))
    cos, u8 = [], []
    for side in ("ref", "qry"):
        a, b = ev32.describe(g[f"{side}_frames"], keep_u8=True), ev16.describe(g[f"{side}_frames"], keep_u8=True)
        cos += _cos(a.descriptors, b.descriptors).tolist()
        u8.append(float(np.max(np.abs(a.denoised_u8.astype(int) - b.denoised_u8.astype(int)))))
    return {"windows": len(cos), "descriptor_cosine": cos, "denoised_png_max_level_diff": max(u8)}


def apgem_part(w):
    g = _golden("apgem")
    net, net16 = _both(apgem, w["apgem"])
    cos = []
    for key in ("db_images_rgb", "query_images_rgb"):
        for img in g[key]:
            cos.append(float(_cos(apgem.describe(net, img[None]), apgem.describe(net16, img[None]))[0]))
    return {"images": len(cos), "descriptor_cosine": cos}


def networks(w: dict) -> dict:
    """Every network's bfloat16 outputs against float32 on its golden inputs."""
    out = {"ecdpt": _timed("ecdpt", ecdpt_part, w), "superevent": _timed("superevent", superevent_part, w)}
    for name in ("depthanyevent", "depthanyevent_recurrent"):
        out[name] = _timed(name, depth_part, w, name)
    for name, fn in (("e2vid", e2vid_part), ("eventvlad", eventvlad_part), ("apgem", apgem_part)):
        out[name] = _timed(name, fn, w)
    return out


# --------------------------------------------------------------------------- 2. Recall@K


def _recall(cfg_kw: dict, tmp: pathlib.Path, tag: str) -> dict:
    out = {}
    for name in ("float32", "bfloat16"):
        t0 = time.perf_counter()
        with precision.use(name):
            doc = evaluate(make_config(**cfg_kw, out=str(tmp / f"{tag}-{name}"), cache=str(tmp / f"cache-{tag}"),
                                      overwrite=True, quiet=True, latency_windows=0))  # no Hz column: recall only
        q = next(iter(doc["queries"].values()))
        out[name] = {"recall_at": {m: r["recall_at"] for m, r in q["methods"].items()},
                     "num_queries": {m: r["num_evaluated"] for m, r in q["methods"].items()},
                     "info_precision": doc["info"]["precision"]["name"], "wall_s": time.perf_counter() - t0}
        print(f"{tag} {name}: {out[name]}", flush=True)
    return out


def demo_recall(tmp: pathlib.Path, route_seconds: float, window_ms: float) -> dict:
    data = tmp / "demo-data"
    S.generate_dataset(data, route_seconds=route_seconds, seed=0, fps=120.0, progress=False)
    ref, qry = S.default_traverses(0)
    w = write_random_weights(tmp / "demo-weights", seed=0, models=("ecdpt", "superevent", "depthanyevent"), small=True)
    kw = dict(dataset="brisbane", data_root=str(data), reference=ref.name, query=(qry.name,),
              method=("global", "eventgem", "eventgem-d"), window_ms=window_ms, tolerance_m=20.0, top_k=10,
              ransac_hypotheses=1000, batch_size=16, weights=str(pathlib.Path(w["ecdpt"]).parent))
    res = _recall(kw, tmp, "demo")
    res["settings"] = {"route_seconds": route_seconds, "window_ms": window_ms, "top_k": 10, "tolerance_m": 20.0,
                       "weights": "random-init (ECDPT 2 blocks, SuperEvent and Depth AnyEvent full size)"}
    return res


def speck_recall(tmp: pathlib.Path, apgem_dir: pathlib.Path) -> dict:
    kw = dict(dataset="frames", data_root=str(SHARED / "data" / "lens_speck_example"), reference="example-reference",
              query=("example-query",), method=("sad", "sparse-event-vpr", "apgem"),
              weights=str(pathlib.Path(apgem_dir).parent))
    res = _recall(kw, tmp, "speck")
    res["settings"] = {"methods": list(kw["method"]), "apgem_weights": "golden-spec (seeded random) AP-GeM"}
    return res


# --------------------------------------------------------------------------- report


def _fmt(v, p=4):
    return "-" if v is None else f"{v:.{p}f}"


def write_report(doc: dict, md: pathlib.Path) -> None:
    n = doc["networks"]
    lines = [
        "# bfloat16 against float32: what `--precision bfloat16` costs",
        "",
        f"`python experiments/precision_report.py` (demo route {doc['settings']['route_seconds']:g} s, "
        f"{doc['settings']['window_ms']:g} ms windows), jax {doc['jax']}, on the shared 2-core CPU (loaded by other "
        f"sessions; bfloat16 is emulated there, so no speed figure here: see 'Speed' below). Wall time per part: "
        + ", ".join(f"{k} {doc['wall_s_parts'][k] / 60:.1f} min" if k in doc["wall_s_parts"] else f"{k} not recorded"
                    for k in ("golden", "speck", "demo"))
        + (f" ({', '.join(doc['reused'])} from an earlier run of the same script, `--reuse`)" if doc["reused"] else "")
        + ".",
        "",
        "Sizes: the golden inputs as stored (ECDPT 3 windows, SuperEvent 3 MCTS windows, Depth AnyEvent 2 "
        "windows each, E2VID 3 voxel grids, EventVLAD 7 frames = 3 triplets, AP-GeM 5 images); the Speck pair "
        "100 reference x 100 query frames (80x80); the demo's generator (`eventgem demo`'s, seed 0) on a "
        f"{doc['settings']['route_seconds']:g} s route in {doc['settings']['window_ms']:g} ms windows "
        f"({next(iter(doc['demo']['float32']['num_queries'].values()))} queries: one query ranked differently "
        f"moves R@1 by {1 / next(iter(doc['demo']['float32']['num_queries'].values())):.2f}, so the 0.02 target "
        "asks for the same top-1 on every query).",
        "",
    ] + [f"Note: {n}" for n in doc.get("notes", [])] + ([""] if doc.get("notes") else []) + [
        "## Per network, on the golden inputs (`../shared/golden`, the golden-spec weights)",
        "",
        "Every network forced to bfloat16 (parameters float32, cast at use; the parts "
        "`eventgem_jax/precision.py` lists in float32).",
        "",
        "| network | inputs | measure | bfloat16 vs float32 | target | met |",
        "|---|---|---|---|---|---|",
    ]
    e = n["ecdpt"]
    ok_e = min(e["descriptor_cosine"]) >= TARGETS["ecdpt_cosine_min"]
    lines.append(f"| ECDPT + GeM | {e['windows']} windows | descriptor cosine: min (1 - cosine per window); "
                 f"max abs difference | {min(e['descriptor_cosine']):.7f} "
                 f"({', '.join(f'{1 - c:.1e}' for c in e['descriptor_cosine'])}); {e['max_abs_diff']:.1e} | "
                 f">= 0.995 every window | {'yes' if ok_e else 'NO'} |")
    s = n["superevent"]
    ok_s = min(s["keypoint_jaccard"]) >= TARGETS["superevent_jaccard_min"]
    lines.append(f"| SuperEvent | {s['windows']} MCTS, {s['keypoints_per_window']} keypoints each | keypoint-set "
                 f"Jaccard (per window) | {', '.join(f'{j:.3f}' for j in s['keypoint_jaccard'])} | >= 0.8 | "
                 f"{'yes' if ok_s else 'NO'} |")
    lines.append(f"| SuperEvent | common keypoints | min descriptor cosine (per window) | "
                 f"{', '.join(_fmt(c, 5) for c in s['min_descriptor_cosine_common'])} | - | - |")
    for name, label in (("depthanyevent", "Depth AnyEvent (DAv2)"), ("depthanyevent_recurrent", "RecDAv2")):
        d = n[name]
        lines.append(f"| {label} | 2 windows{' (state carried)' if 'rec' in name else ''} | depth error: max / mean "
                     f"abs (m), median relative; depth {d['depth_range_m'][0]:.2f}-{d['depth_range_m'][1]:.2f} m | "
                     f"{d['max_abs_depth_error_m']:.4f} / {d['mean_abs_depth_error_m']:.5f}, "
                     f"{d['median_rel_error']:.2e} | - | - |")
        lines.append(f"| {label} | window pair | depth re-rank SSIM score, float32 -> bfloat16 (change); SSIM of "
                     f"each window's bf16 map to its f32 map | {d['pair_ssim_float32']:.4f} -> "
                     f"{d['pair_ssim_bfloat16']:.4f} ({d['pair_ssim_change']:+.4f}); "
                     f"{', '.join(f'{v:.4f}' for v in d['ssim_bf16_vs_f32_same_window'])} | - | - |")
    v = n["e2vid"]
    lines.append(f"| E2VID | {v['windows']} voxel grids (state carried) | frame difference: max / mean abs in "
                 f"[0, 1] (max in 8-bit levels) | {v['max_abs_frame_diff']:.4f} / {v['mean_abs_frame_diff']:.5f} "
                 f"({v['max_abs_frame_diff_u8_levels']:.1f}) | - | - |")
    v = n["eventvlad"]
    lines.append(f"| EventVLAD | {v['windows']} triplets | descriptor cosine (min); denoised PNG max level diff | "
                 f"{min(v['descriptor_cosine']):.5f}; {v['denoised_png_max_level_diff']:.0f} | - | - |")
    v = n["apgem"]
    lines.append(f"| AP-GeM | {v['images']} images | whitened descriptor cosine (min) | "
                 f"{min(v['descriptor_cosine']):.5f} | - | - |")
    lines += ["", "## Recall@K, float32 -> bfloat16", ""]
    ok_demo = True
    for key, title in (("demo", "the demo's generated data"), ("speck", "the real Speck pair (LENS-free baselines)")):
        r = doc[key]
        lines += [f"{title}: " + "; ".join(f"{k.replace('_', ' ')} {v}" for k, v in r["settings"].items()) + ".", "",
                  "| method | queries | R@1 | R@5 | R@10 | R@1 change |", "|---|---|---|---|---|---|"]
        for m, rec in r["float32"]["recall_at"].items():
            b = r["bfloat16"]["recall_at"][m]
            d1 = b["1"] - rec["1"]
            if key == "demo" and abs(d1) > TARGETS["demo_r1_max_drop"]:
                ok_demo = False
            lines.append(f"| {m} | {r['float32']['num_queries'][m]} | {rec['1']:.3f} -> {b['1']:.3f} | "
                         f"{rec['5']:.3f} -> {b['5']:.3f} | {rec['10']:.3f} -> {b['10']:.3f} | {d1:+.3f} |")
        lines.append("")
    kept = doc["kept_float32"]
    lines += [
        "## Targets and what `--precision bfloat16` runs",
        "",
        f"- ECDPT+GeM cosine >= 0.995 on every window: {'met' if ok_e else 'MISSED'}.",
        f"- SuperEvent keypoint Jaccard >= 0.8: {'met' if ok_s else 'MISSED'}.",
        f"- Demo Recall@1 within 0.02 of float32 for every method: {'met' if ok_demo else 'MISSED'}.",
        f"- Networks kept float32 under `--precision bfloat16` (`eventgem_jax.precision.KEPT_FLOAT32`): "
        f"{', '.join(f'{k} ({v})' for k, v in kept.items()) if kept else 'none'}.",
        "",
        "The demo and golden weights are random-init / seeded random (no trained weights may ship), so the "
        "recall rows show how far bfloat16 moves a ranking, not EventGeM's accuracy; sad and sparse-event-vpr "
        "run no network, so their rows are equal by construction.",
        "",
        "## Speed",
        "",
        "Not measured: no GPU was lent to this session, and on CPU bfloat16 is emulated (slower than float32, "
        "which is why the backend policy keeps float32 unless `--precision bfloat16` is asked for). To fill the "
        "column on a GPU host: `python experiments/benchmarks/accelerator_check.py --out "
        "experiments/results/accelerator_check.json` (its table has `bf16 ms/window`, `bf16 speed-up` and the "
        "bfloat16 difference to float32 per network stage; it refuses to run unless the package's float32 pin is in "
        "force, and `tests/test_precision.py` reads HIGHEST back from the compiled graphs).",
        "",
    ]
    md.write_text("\n".join(lines))


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--route-seconds", type=float, default=30.0,
                    help="demo route (default 30: half of eventgem demo's, to halve the generation time)")
    ap.add_argument("--window-ms", type=float, default=1000.0,
                    help="demo windows (default 1000: as many windows as eventgem demo's 60 s route in 2000 ms "
                         "windows; one flipped query moves R@1 by 1 / queries)")
    ap.add_argument("--out", default=str(ROOT / "experiments" / "results" / "precision.md"))
    ap.add_argument("--parts", default="golden,speck,demo",
                    help="comma-separated parts to run (default all three; the report needs all)")
    ap.add_argument("--reuse", default=None, metavar="JSON",
                    help="take the parts not run from an earlier run's precision.json (the report says so)")
    args = ap.parse_args(argv)
    parts = set(args.parts.split(","))
    t_all = time.perf_counter()
    tmp = pathlib.Path(tempfile.mkdtemp(prefix="precision-report-"))
    doc = json.loads(pathlib.Path(args.reuse).read_text()) if args.reuse else {}
    doc.update({"jax": jax.__version__, "kept_float32": dict(precision.KEPT_FLOAT32), "targets": TARGETS,
                "settings": {"route_seconds": args.route_seconds, "window_ms": args.window_ms}})
    doc.setdefault("wall_s_parts", {})
    doc["reused"] = sorted({"golden", "speck", "demo"} - parts) if args.reuse else []
    if "golden" in parts:
        w = golden_weights(tmp)
    elif "speck" in parts:
        w = {"apgem": _apgem_weights(tmp)}
    for part, fn in (("golden", lambda: networks(w)), ("speck", lambda: speck_recall(tmp, w["apgem"])),
                     ("demo", lambda: demo_recall(tmp, args.route_seconds, args.window_ms))):
        if part in parts:
            t0 = time.perf_counter()
            doc["networks" if part == "golden" else part] = fn()
            doc["wall_s_parts"][part] = time.perf_counter() - t0
    doc["wall_s"] = time.perf_counter() - t_all
    out = pathlib.Path(args.out)
    out.with_suffix(".json").write_text(json.dumps(doc, indent=2))
    complete = all(k in doc for k in ("networks", "speck", "demo"))
    if complete:
        write_report(doc, out)
    print(f"wrote {out.with_suffix('.json')}" + (f" and {out}" if complete else ""))
    return 0


if __name__ == "__main__":
    sys.exit(main())
