"""E2VID windows/s and AP-GeM images/s as ratios to the authors' PyTorch models, same process.

    python experiments/benchmarks/bench_e2vid_apgem.py [--parts e2vid,apgem,hz] [--batches 1,16]
        [--repeats 3] [--hz-windows 4] [--out experiments/results/bench_e2vid_apgem.json]

The torch references are rebuilt here from the published architectures (plain ``torch.nn``
for rpg_e2vid's ``E2VIDRecurrent``; timm's ``resnet101``, whose state-dict layout is
dirtorch's, plus GeM and the FC for AP-GeM), with random weights; the JAX models get the
same weights through the project's converters, and the outputs are compared once as a
sanity check. Both sides run float32 on the same threads (torch.set_num_threads = CPUs).

* e2vid: one grayscale pass at 260x346 (padded 264x352): network + unsharp mask + byte cast,
  the recurrent state carried; batch B = B independent streams, one window step a call.
* apgem: network (no whitening: float64 NumPy on the host, identical on both sides) on
  260x346 uint8 images (the E2VID frame size), batch 1 and 16.
* hz: per-query rate of ``e2vid-apgem`` as the paper times its methods (one window at a
  time, events in memory: voxel grid, E2VID with its state carried, AP-GeM, whitening, and the
  ranking against a 1000-image bank), random weights, 20k random events a 50 ms window.

Reports best and median seconds per item over the repeats (best is the closest to the
code's own speed on a shared machine).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import time

import jax
import jax.numpy as jnp
import numpy as np

from weights_convert.torch_setup import stub_torchvision_ops

H, W = 260, 346


def timed(fn, repeats):
    fn()
    out = []
    for _ in range(repeats):
        t = time.perf_counter()
        fn()
        out.append(time.perf_counter() - t)
    return np.array(out)


# --------------------------------------------------------------------------- torch references


def torch_e2vid(cfg):
    """rpg_e2vid E2VIDRecurrent (skip sum, ConvLSTM, BN, transposed-conv decoders), rebuilt from its
    published structure; state-dict keys are the authors'."""
    import torch
    from torch import nn

    class ConvLayer(nn.Module):
        def __init__(self, i, o, k, s, p, norm, relu):
            super().__init__()
            self.conv2d = nn.Conv2d(i, o, k, s, p, bias=norm is None)
            if norm == "BN":
                self.norm_layer = nn.BatchNorm2d(o, momentum=0.01)
            self.norm, self.relu = norm, relu

        def forward(self, x):
            x = self.conv2d(x)
            if self.norm == "BN":
                x = self.norm_layer(x)
            return torch.relu(x) if self.relu else x

    class ConvLSTM(nn.Module):
        def __init__(self, i, h):
            super().__init__()
            self.hidden = h
            self.Gates = nn.Conv2d(i + h, 4 * h, 3, padding=1)

        def forward(self, x, state):
            if state is None:
                z = torch.zeros(x.shape[0], self.hidden, *x.shape[2:])
                state = (z, z)
            h, c = state
            i, f, o, g = self.Gates(torch.cat((x, h), 1)).chunk(4, 1)
            c = torch.sigmoid(f) * c + torch.sigmoid(i) * torch.tanh(g)
            return torch.sigmoid(o) * torch.tanh(c), c

    class Recurrent(nn.Module):
        def __init__(self, i, o):
            super().__init__()
            self.conv = ConvLayer(i, o, 5, 2, 2, "BN", True)
            self.recurrent_block = ConvLSTM(o, o)

        def forward(self, x, s):
            return self.recurrent_block(self.conv(x), s)

    class Res(nn.Module):
        def __init__(self, c):
            super().__init__()
            self.conv1 = nn.Conv2d(c, c, 3, 1, 1, bias=False)
            self.bn1 = nn.BatchNorm2d(c)
            self.conv2 = nn.Conv2d(c, c, 3, 1, 1, bias=False)
            self.bn2 = nn.BatchNorm2d(c)

        def forward(self, x):
            return torch.relu(self.bn2(self.conv2(torch.relu(self.bn1(self.conv1(x))))) + x)

    class Up(nn.Module):
        def __init__(self, i, o):
            super().__init__()
            self.transposed_conv2d = nn.ConvTranspose2d(i, o, 5, 2, 2, output_padding=1, bias=False)
            self.norm_layer = nn.BatchNorm2d(o)

        def forward(self, x):
            return torch.relu(self.norm_layer(self.transposed_conv2d(x)))

    class UNet(nn.Module):
        def __init__(self):
            super().__init__()
            b, n = cfg.base_num_channels, cfg.num_encoders
            self.head = ConvLayer(cfg.num_bins, b, 5, 1, 2, None, True)
            self.encoders = nn.ModuleList([Recurrent(b * 2 ** i, b * 2 ** (i + 1)) for i in range(n)])
            self.resblocks = nn.ModuleList([Res(b * 2 ** n) for _ in range(cfg.num_residual_blocks)])
            self.decoders = nn.ModuleList([Up(b * 2 ** (i + 1), b * 2 ** i) for i in reversed(range(n))])
            self.pred = ConvLayer(b, 1, 1, 1, 0, "BN", False)

        def forward(self, x, states):
            x = self.head(x)
            head, blocks, new = x, [], []
            for enc, s in zip(self.encoders, states):
                h, c = enc(x, s)
                x = h
                blocks.append(h)
                new.append((h, c))
            for r in self.resblocks:
                x = r(x)
            for i, d in enumerate(self.decoders):
                x = d(x + blocks[-1 - i])
            return torch.sigmoid(self.pred(x + head)), new

    class E2VIDRecurrent(nn.Module):
        def __init__(self):
            super().__init__()
            self.unetrecurrent = UNet()

        def forward(self, x, states):
            return self.unetrecurrent(x, states)

    torch.manual_seed(0)
    m = E2VIDRecurrent().eval()
    with torch.no_grad():
        for mod in m.modules():
            if isinstance(mod, nn.BatchNorm2d):
                mod.running_mean.normal_(0, 0.1)
                mod.running_var.uniform_(0.5, 1.5)
    return m


def bench_e2vid(batches, repeats):
    import torch
    import torch.nn.functional as F

    from eventgem_jax.models import e2vid as E
    from eventgem_jax.stages import e2vid as R
    from weights_convert import e2vid as conv

    cfg = E.E2VIDConfig()
    tm = torch_e2vid(cfg)
    sd = {k: v.detach().numpy() for k, v in tm.state_dict().items()}
    jm = E.SPEC.from_params(conv.convert_state_dict(sd, cfg), cfg)
    kern = torch.from_numpy(R.gkern())[None, None]
    pad = torch.nn.ReflectionPad2d((3, 3, 2, 2))
    rows = []
    for b in batches:
        rng = np.random.default_rng(1)
        vox = rng.standard_normal((b, H, W, 5)).astype(np.float32) * (rng.random((b, H, W, 5)) < 0.2)
        xt = torch.from_numpy(vox.transpose(0, 3, 1, 2).copy())
        state_t = [None] * cfg.num_encoders

        def run_torch():
            nonlocal state_t
            with torch.no_grad():
                img, state_t = tm(pad(xt), state_t)
                img = 1.3 * img - 0.3 * F.conv2d(img, kern, padding=2)
                return (255.0 * img).clamp_(0, 255).byte()[:, 0, 2:262, 3:349].numpy()

        graphdef, params = jax.tree.map(lambda a: a, __import__("flax").nnx.split(jm))
        state_j = E.init_state(cfg, b, (264, 352))
        crop = R.Crop(H, W, cfg.num_encoders)

        @jax.jit
        def step(params, x, state):
            model = __import__("flax").nnx.merge(graphdef, params)
            return R._pass(model, x, state, crop)

        xj = jnp.asarray(vox)

        def run_jax():
            nonlocal state_j
            out, state_j = step(params, xj, state_j)
            return np.asarray(out)

        # sanity: first window from zero state, same bytes up to float rounding flips
        state_t, state_j = [None] * cfg.num_encoders, E.init_state(cfg, b, (264, 352))
        d = np.abs(run_torch().astype(int) - run_jax().astype(int))
        tt, tj = timed(run_torch, repeats) / b, timed(run_jax, repeats) / b
        rows.append({"part": "e2vid", "batch": b, "torch_s_per_window": [float(tt.min()), float(np.median(tt))],
                     "jax_s_per_window": [float(tj.min()), float(np.median(tj))],
                     "ratio_best": float(tt.min() / tj.min()), "ratio_median": float(np.median(tt) / np.median(tj)),
                     "sanity_bytes_differing": int(np.count_nonzero(d)), "sanity_max_byte_diff": int(d.max())})
        print(json.dumps(rows[-1]), flush=True)
    return rows


def torch_apgem():
    import timm
    import torch

    class APGeM(torch.nn.Module):
        def __init__(self):
            super().__init__()
            self.body = timm.create_model("resnet101", pretrained=False, num_classes=0, global_pool="")
            self.p = torch.nn.Parameter(torch.tensor([3.23]))
            self.fc = torch.nn.Linear(2048, 2048)

        def forward(self, x):
            x = self.body(x)
            x = torch.nn.functional.adaptive_avg_pool2d(x.clamp(min=1e-6).pow(self.p), 1).pow(1.0 / self.p)
            x = self.fc(x.flatten(1))
            return torch.nn.functional.normalize(x, p=2, dim=-1)

    torch.manual_seed(0)
    m = APGeM().eval()
    with torch.no_grad():
        for mod in m.modules():
            if isinstance(mod, torch.nn.BatchNorm2d):
                mod.running_var.uniform_(0.5, 1.5)
                mod.weight.normal_(0.2, 0.02)
    return m


def bench_apgem(batches, repeats):
    import torch

    from eventgem_jax.models import apgem as A
    from weights_convert import apgem as conv
    from weights_convert.safe_pickle import PCAFields

    tm = torch_apgem()
    sd = {("adpool.p" if k == "p" else k.removeprefix("body.")): v.detach().numpy() for k, v in tm.state_dict().items()}
    pca = PCAFields()
    pca.__setstate__({"mean_": np.zeros(2048), "components_": np.eye(2048), "explained_variance_": np.ones(2048),
                      "whiten": True})
    params, _ = conv.convert_checkpoint({"state_dict": sd, "pca": {"Landmarks_clean": pca}})
    jm = A.SPEC.from_params(params)
    mean = torch.tensor(A.IMAGENET_MEAN).view(1, 3, 1, 1)
    std = torch.tensor(A.IMAGENET_STD).view(1, 3, 1, 1)
    rows = []
    for b in batches:
        imgs = np.random.default_rng(2).integers(0, 256, (b, H, W, 3), dtype=np.uint8)

        def run_torch():
            with torch.inference_mode():
                x = torch.from_numpy(imgs).permute(0, 3, 1, 2).float().div(255)
                return tm((x - mean) / std).numpy()

        def run_jax():
            return np.asarray(A.forward(jm, imgs))

        diff = float(np.abs(run_torch() - run_jax()).max())
        tt, tj = timed(run_torch, repeats) / b, timed(run_jax, repeats) / b
        row = {"part": "apgem", "batch": b, "torch_s_per_image": [float(tt.min()), float(np.median(tt))],
               "jax_s_per_image": [float(tj.min()), float(np.median(tj))],
               "ratio_best": float(tt.min() / tj.min()), "ratio_median": float(np.median(tt) / np.median(tj)),
               "sanity_max_abs_diff": diff}
        rows.append(row)
        print(json.dumps(rows[-1]), flush=True)
    return rows


def bench_hz(windows, repeats, bank=1000, events_per_window=20_000):
    """Per-query seconds of e2vid-apgem, one window at a time, events in memory -> voxel grid ->
    E2VID (state carried) -> AP-GeM -> whitening -> ranking against a ``bank``-image reference bank."""
    from flax import nnx

    from eventgem_jax.events import Events
    from eventgem_jax.frames import voxel
    from eventgem_jax.frames.windows import time_windows
    from eventgem_jax.models import apgem as A
    from eventgem_jax.models import e2vid as E
    from eventgem_jax.stages import e2vid as R

    rng = np.random.default_rng(0)
    n = events_per_window * (windows + 1)
    ev = Events(x=rng.integers(0, W, n).astype(np.uint16), y=rng.integers(0, H, n).astype(np.uint16),
                t=np.sort(rng.integers(0, 50_000 * (windows + 1), n)).astype(np.int64),
                p=rng.integers(0, 2, n).astype(np.uint8), height=H, width=W)
    wins = list(time_windows([ev], window_us=50_000, offset_us=0))[:windows + 1]
    model = E.E2VID(E.E2VIDConfig(), rngs=nnx.Rngs(0))
    net = A.APGeM(A.APGeMConfig(), rngs=nnx.Rngs(1))
    net.whitening = A.Whitening(np.zeros(2048), np.linalg.qr(rng.normal(size=(2048, 2048)))[0], np.ones(2048))
    ref = rng.normal(size=(bank, 2048)).astype(np.float32)
    ref /= np.linalg.norm(ref, axis=1, keepdims=True)
    mask = jnp.asarray(voxel.hot_pixel_mask(None, H, W))
    state = None

    def query(w):
        nonlocal state
        vox = R._voxels_grid([w], mask, (H, W), model.cfg.num_bins)
        out, state = R.reconstruct_voxels(model, vox, state)
        desc = A.describe(net, R.frames_from_outputs(out))
        return np.argsort(-(ref @ desc[0]))

    query(wins[0])  # compile
    secs = []
    for _ in range(repeats):
        for w in wins[1:]:
            t = time.perf_counter()
            query(w)
            secs.append(time.perf_counter() - t)
    secs = np.array(secs)
    row = {"part": "hz", "windows": len(secs), "events_per_window": events_per_window, "bank": bank,
           "s_per_query": [float(secs.min()), float(np.median(secs))], "hz_best": float(1 / secs.min()),
           "hz_median": float(1 / np.median(secs)), "paper_hz_gpu": 27.17}
    print(json.dumps(row), flush=True)
    return [row]


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--parts", default="e2vid,apgem")
    ap.add_argument("--batches", default="1,16")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--hz-windows", type=int, default=4)
    ap.add_argument("--out")
    args = ap.parse_args()
    stub_torchvision_ops()
    import torch

    torch.set_num_threads(os.cpu_count())
    batches = [int(b) for b in args.batches.split(",")]
    rows = []
    parts = args.parts.split(",")
    if "e2vid" in parts:
        rows += bench_e2vid(batches, args.repeats)
    if "apgem" in parts:
        rows += bench_apgem(batches, args.repeats)
    if "hz" in parts:
        rows += bench_hz(args.hz_windows, args.repeats)
    rec = {"machine": platform.processor() or platform.machine(), "cpus": os.cpu_count(),
           "jax": jax.__version__, "torch": torch.__version__, "backend": jax.default_backend(), "rows": rows}
    if args.out:
        with open(args.out, "w") as f:
            json.dump(rec, f, indent=2)
    print(json.dumps(rec, indent=2))


if __name__ == "__main__":
    main()
