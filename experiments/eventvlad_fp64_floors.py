"""EventVLAD: the fp32-vs-fp64 noise floor of every golden tap, and where the port sits.

    python experiments/eventvlad_fp64_floors.py --authors-repo DIR --denoiser CKPT --netvlad TAR \
        --denoiser-weights DIR --netvlad-weights DIR [--out results.json]

The golden README states the floor (max |fp32 - fp64|) of the denoiser output, the
descriptors and the distances only. This recomputes every recorded tap in float64 with the
authors' own modules (``--authors-repo``: a checkout of alexjunholee/EventVLAD @ b02f7c5;
only imported, never copied) on the fixture's fp32 inputs, and reports per tap:

* ``fixture_vs_fp64``: the reference's own fp32 rounding (the floor);
* ``port_vs_fp64`` and ``port_vs_fixture``: this package's fp32 result (same inputs).

``sklearn`` (imported by the authors' ``netvlad.py`` for k-means at training time only) is
replaced by an empty stand-in when absent.
"""

from __future__ import annotations

import argparse
import json
import sys
import types

import numpy as np

GOLDEN = "../shared/golden/eventvlad/cases.npz"
MEAN = np.array([122.7449417, 114.9440994, 101.6417770], np.float32)
VGG_TAPS = ("conv5_3_relu", "pool5", "fc6_relu", "fc7_relu", "fc8")
VLAD_TAPS = ("assign_logits", "soft_assign", "vlad_intra")


def authors_modules(repo):
    try:
        import sklearn.neighbors  # noqa: F401
    except ImportError:
        sk, nb = types.ModuleType("sklearn"), types.ModuleType("sklearn.neighbors")
        nb.NearestNeighbors = object
        sys.modules.update({"sklearn": sk, "sklearn.neighbors": nb})
    sys.path.insert(0, repo)
    from networks.EventDenoiser import EventDenoiser
    from networks.EventVLAD import Imagenet_vgg
    from networks.netvlad import EmbedNet, NetVLAD

    return EventDenoiser, Imagenet_vgg, EmbedNet, NetVLAD


def fp64_reference(args, z):
    import torch
    import torch.nn.functional as F

    EventDenoiser, Imagenet_vgg, EmbedNet, NetVLAD = authors_modules(args.authors_repo)
    out = {}
    den = EventDenoiser(3, slope=0.2, dep_U=5, dep_S=5).eval()
    sd = torch.load(args.denoiser, map_location="cpu", weights_only=True)
    den.load_state_dict({k.replace("module.", "", 1): v for k, v in sd.items()}, strict=True)
    den = den.double()
    unet = den.ReconNet.unetrecurrent
    for n in ("ref", "qry"):
        x = torch.from_numpy(z[f"{n}_denoiser_input"].astype(np.float64))
        with torch.no_grad():
            out[f"{n}_denoiser_output"] = den(x).numpy()
            states, steps = None, []
            for b in range(3):  # ReconNet's own loop, keeping every bin's image
                img, states = unet(x[:1, b:b + 1], states)
                steps.append(img[0, 0].numpy())
        out[f"{n}_recon_steps_triplet0"] = np.stack(steps)
    ck = torch.load(args.netvlad, map_location="cpu", weights_only=True)["state_dict"]
    k, d = ck["pool.centroids"].shape
    net = EmbedNet(Imagenet_vgg(), NetVLAD(k, d, normalize_input=True)).eval()
    sd = {("base_model." + key[8:] if key.startswith("encoder.") else "net_vlad." + key[5:]): v for key, v in ck.items()}
    sd.setdefault("net_vlad.conv.bias", torch.zeros(k))
    net.load_state_dict(sd, strict=True)
    net = net.double()
    taps = {}
    base = net.base_model
    for name, mod in (("conv5_3_relu", base.relu5_3), ("pool5", base.pool5), ("fc6_relu", base.relu6),
                      ("fc7_relu", base.relu7), ("fc8", base.fc8)):
        mod.register_forward_hook(lambda m, i, o, name=name: taps.__setitem__(name, o.detach().numpy().copy()))
    for n in ("ref", "qry"):
        g = z[f"{n}_vgg_input_gray_u8"].astype(np.float32)
        x = torch.from_numpy((g[:, None] - MEAN[None, :, None, None]).astype(np.float64))
        with torch.no_grad():
            desc = net(x).reshape(len(g), -1)
            f8 = torch.from_numpy(taps["fc8"])
            xn = F.normalize(f8, dim=1)
            logits = F.conv2d(xn[:, :, None, None], net.net_vlad.conv.weight, net.net_vlad.conv.bias)[:, :, 0, 0]
            assign = F.softmax(logits, dim=1)
            resid = (xn[:, None, :] - net.net_vlad.centroids[None]) * assign[:, :, None]
            vlad = F.normalize(resid, dim=2)
        for t in VGG_TAPS:
            out[f"{n}_{t}"] = taps[t].reshape(z[f"{n}_{t}"].shape)
        out.update({f"{n}_assign_logits": logits.numpy(), f"{n}_soft_assign": assign.numpy(),
                    f"{n}_vlad_intra": vlad.numpy(), f"{n}_descriptor": desc.numpy()})
    out["distance_matrix"] = (1 - out["qry_descriptor"] @ out["ref_descriptor"].T).T
    return out


def port_outputs(args, z):
    import jax
    import jax.numpy as jnp
    from flax import nnx

    from eventgem_jax.models import eventvlad as V
    from eventgem_jax.models import eventvlad_denoiser as Dn
    from eventgem_jax.stages.eventvlad import EventVLAD, distance_matrix

    den, _ = Dn.load(args.denoiser_weights)
    g, s = nnx.split(den)
    full = jax.jit(lambda s, x: nnx.merge(g, s)(x))
    steps = jax.jit(lambda s, x: nnx.merge(g, s).ReconNet(x, all_steps=True))
    ev = EventVLAD(den, V.load(args.netvlad_weights)[0])
    out = {}
    for n in ("ref", "qry"):
        x = jnp.asarray(z[f"{n}_denoiser_input"].transpose(0, 2, 3, 1))
        out[f"{n}_denoiser_output"] = np.asarray(full(s, x)).transpose(0, 3, 1, 2)
        out[f"{n}_recon_steps_triplet0"] = np.asarray(steps(s, x[:1]))[:, 0, ..., 0]
        desc, _, taps = ev.describe_png(z[f"{n}_denoised_u8"], trace=True)
        for t in VGG_TAPS + VLAD_TAPS:
            v = taps[t]
            out[f"{n}_{t}"] = v.transpose(0, 3, 1, 2) if v.ndim == 4 else v
        out[f"{n}_descriptor"] = desc
    out["distance_matrix"] = distance_matrix(out["ref_descriptor"], out["qry_descriptor"])
    return out


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--authors-repo", required=True)
    ap.add_argument("--denoiser", required=True, help="materialised denoiser_brisbane")
    ap.add_argument("--netvlad", required=True, help="materialised vgg16_eventvlad.tar")
    ap.add_argument("--denoiser-weights", required=True)
    ap.add_argument("--netvlad-weights", required=True)
    ap.add_argument("--golden", default=GOLDEN)
    ap.add_argument("--out")
    args = ap.parse_args()
    with np.load(args.golden) as f:
        z = {k: f[k] for k in f.files}
    ref64 = fp64_reference(args, z)
    port = port_outputs(args, z)
    rows = {}
    for key in sorted(ref64):
        rows[key] = {"fixture_vs_fp64": float(np.abs(z[key] - ref64[key]).max()),
                     "port_vs_fp64": float(np.abs(port[key] - ref64[key]).max()),
                     "port_vs_fixture": float(np.abs(port[key] - z[key]).max()),
                     "max_abs_value": float(np.abs(ref64[key]).max())}
        print(f"{key:28s} " + "  ".join(f"{k} {v:.3g}" for k, v in rows[key].items()))
    if args.out:
        with open(args.out, "w", encoding="utf-8") as f:
            json.dump({"command": " ".join(sys.argv), "taps": rows}, f, indent=2)


if __name__ == "__main__":
    main()
