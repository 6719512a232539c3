"""LENS training: the authors' STDP and intrinsic threshold plasticity (AdamDHines/LENS @ f44a08c,
``lens/train_model.py`` + ``lens/src/blitnet.py``), one jit-compiled ``lax.scan`` over steps.

The rules, in the order the code applies them at every step (``shared/golden/lens/README.md``):

1. input ``x``: the feature layer sees the gamma-corrected analog rates of the reference frame
   (:func:`training_inputs`); the output layer sees ``clamp(W_f x - thr_f, 0, 1)`` of the frozen,
   trained feature layer.
2. ``y = W x`` (kept as ``noclp``), ``s = clamp(y - thr, 0, 1)``.
3. STDP. Feature layer: ``dW = eta * (0.5 - s_j) [x_i > 0] [s_j > 0]`` on excitatory synapses and
   its negative on inhibitory ones. Output layer (spike forcing): the target is 0.5 at the
   place's own neuron, ``dW = eta * (x_i / fire_rate_f_i) * clamp(target_j - s_j, 0, 1)`` on every
   connected synapse (the two minus signs of the inhibitory term cancel).
4. clamp to ``[1e-6, 10]`` / ``[-10, -1e-6]`` on the init-time excitatory / inhibitory masks.
5. ``thr += eta_ip (target - fire_rate)``, then ``thr = max(thr, 0)`` (target is 0 for the
   feature layer).
6. inhibitory homeostasis ``W += ((y_j * min(W, 0)) * eta) * 50``.
7. anneal after the step: every 10 steps ``eta = init * ((T - step) / T)**2`` with
   ``init_ip = 2 * eta_stdp`` (from the STDP rate, as the code does).

The feature layer trains for all its steps first, then the output layer; each epoch is a fresh
permutation of the reference frames.

**Float32 parity.** Training is chaotic (float64 and float32 part by ~10 % by the end), so the port
follows torch's float32 arithmetic operation by operation. The one reduction, ``W x``, is what
torch's ``Linear`` on one sample computes through MKL's SSE4.2 sgemm (the kernel the golden run's
AVX2-only CPU used): the first ``(K-1) % 4 + 1`` products summed in order into lane 0, the rest
in four strided lanes, then ``(l0 + l2) + (l1 + l3)`` (:func:`torch_sse_matvec`; found by the
FPRev pair test and checked on the golden inputs; it holds for rows in blocks of four, i.e. for
layer widths that are multiples of 4). XLA:CPU would contract ``a + b * c`` into one FMA (one
rounding where torch has two), so every product that feeds an add goes through :func:`rounded`,
and the lane sums run as a rolled loop (XLA re-associated the unrolled chain). Checked: every
golden snapshot and the final weights of both layers are bit-identical. ``exact_torch_order=False``
uses a plain ``jnp.dot`` instead (faster; drifts as any other float32 order does).
"""

from __future__ import annotations

import dataclasses
import functools
import inspect
import math

import jax
import jax.numpy as jnp
import numpy as np

from eventgem_jax.checkpoint import model_params
from eventgem_jax.errors import EventGemError
from eventgem_jax.models.lens import SPEC, Lens, LensConfig, frame_hw, rounded, subsample_index

__all__ = ["LensTrainConfig", "feature_outputs", "init_layer", "layer_consts", "layer_schedule", "params_from_layers",
           "run_layer_steps", "sample_orders", "torch_sse_matvec", "train", "training_inputs", "check_fits",
           "train_model", "architecture_defaults", "save_model"]

F32 = np.float32


@dataclasses.dataclass(frozen=True, kw_only=True)
class LensTrainConfig:
    """Hyper-parameters of the authors' ``main.py`` (defaults as there)."""

    epochs_feature: int = 128
    epochs_output: int = 128
    thr_range_feature: tuple[float, float] = (0.0, 0.75)
    fire_rate_feature: tuple[float, float] = (0.4, 0.6)
    ip_rate_feature: float = 0.02
    stdp_rate_feature: float = 0.01
    thr_range_output: tuple[float, float] = (0.0, 0.5)
    fire_rate_output: tuple[float, float] = (0.5, 0.5)
    ip_rate_output: float = 0.02
    stdp_rate_output: float = 0.01
    p_feature: tuple[float, float] = (0.35, 0.75)  # excitatory, inhibitory connection probability
    p_output: tuple[float, float] = (1.0, 1.0)
    exact_torch_order: bool = True

    def to_dict(self) -> dict:
        return {k: list(v) if isinstance(v, tuple) else v for k, v in dataclasses.asdict(self).items()}


# --------------------------------------------------------------------------- arithmetic


def torch_sse_matvec(w: jax.Array, x: jax.Array, zero: jax.Array | None = None) -> jax.Array:
    """``w @ x`` in the summation order of torch ``Linear`` on one sample (MKL SSE4.2 sgemm).

    Args:
      w: (n, K) float32 (the authors' (out, in) layout); x: (K,) float32.
      zero: a traced ``uint32`` 0 (see :func:`rounded`); ``None`` under no jit.

    Returns:
      (n,) float32.
    """
    return _sse_matvec_t(w.T, x, zero)


def _sse_matvec_t(wt, x, zero):
    """:func:`torch_sse_matvec` of the transposed (K, n) weights: every add is over contiguous rows."""
    k = wt.shape[0]
    p = wt * x[:, None]
    if zero is not None:
        p = rounded(p, zero)
    peel = (k - 1) % 4 + 1
    s0 = p[0]
    for i in range(1, peel):
        s0 = s0 + p[i]
    rest = p[peel:].reshape(-1, 4, p.shape[1])
    if rest.shape[0] == 0:
        return s0
    # A rolled loop over the 4-wide blocks: XLA does not re-associate adds across iterations
    # (an unrolled chain lets its simplifier move the s0 add).
    first = jnp.concatenate([(s0 + rest[0, 0])[None], rest[0, 1:]])
    lanes, _ = jax.lax.scan(lambda acc, blk: (acc + blk, None), first, rest[1:])
    return (lanes[0] + lanes[2]) + (lanes[1] + lanes[3])


def _matvec_t(wt, x, exact: bool, zero=None):
    """``W x`` from the transposed (K, n) weights."""
    return _sse_matvec_t(wt, x, zero) if exact else jnp.dot(x, wt, precision=jax.lax.Precision.HIGHEST)


def training_inputs(frames, dims: int) -> np.ndarray:
    """(n, dims*dims) float32: the authors' training vectors of uint8 frames (n, H, W) (square in
    v0.1.1; W x H as :func:`~eventgem_jax.models.lens.subsample_index`).

    ``img = conv(uint8/255) * 255`` at the subsampled pixels, ``gamma = log(127.5) / log(mean)``,
    ``img = clip(img ** gamma, 0, 255) / 255`` (gamma skipped where ``log`` fails, as there).
    torch casts ``gamma`` to float32 and evaluates the power with SLEEF's vectorised ``powf``
    (1-ulp accurate); here it is float64 ``pow`` with the float32 exponent, rounded to float32,
    which matches the authors' values except for about 0.5 % of them, by one ulp.
    """
    frames = np.asarray(frames)
    if frames.ndim != 3 or frames.dtype != np.uint8:
        raise EventGemError(f"LENS training frames must be uint8 (n, H, W), got {frames.shape} {frames.dtype}")
    idx = subsample_index(frames.shape[1:], dims)
    img = (frames.reshape(len(frames), -1)[:, idx].astype(F32) / F32(255)) * F32(255)
    out = np.empty_like(img)
    for n, v in enumerate(img):
        mean = float(np.float32(v.astype(np.float64).mean()))
        try:
            gamma = math.log(0.5 * 255) / math.log(mean)
            g32 = np.float64(F32(gamma))
            with np.errstate(divide="ignore"):  # mean < 1: gamma < 0 and 0 ** gamma = inf, clipped to 255 as torch
                v = np.clip(np.power(v.astype(np.float64), g32).astype(F32), F32(0), F32(255))
        except (ValueError, ZeroDivisionError):
            pass
        out[n] = v / F32(255)
    return out


# --------------------------------------------------------------------------- initial state


def init_layer(key, n_in: int, n_out: int, *, thr_range, fire_range, p, eta_ip: float, eta_stdp: float) -> dict:
    """A layer's initial state drawn as ``blitnet.SNNLayer`` draws it (with a JAX key).

    ``thr ~ U(thr_range)``; ``fire_rate[i] = lo + (hi - lo) / n_out * (i + 1)``; ``W = exc + inh``
    with ``exc ~ N(0.5, 1/6)`` clipped >= 0 and ``inh ~ N(-0.5, 1/6)`` clipped <= 0, each zeroed
    with probability ``1 - p`` and divided by the L1 norm of its **last row** (one scalar).
    """
    k_thr, k_exc, k_inh, k_pe, k_pi = jax.random.split(key, 5)
    thr = np.asarray(jax.random.uniform(k_thr, (1, n_out), jnp.float32, thr_range[0], thr_range[1]))
    lo, hi = float(fire_range[0]), float(fire_range[1])
    step = (hi - lo) / n_out
    fire = np.array([[lo + step * (i + 1) for i in range(n_out)]], F32) if (lo, hi) != (0.0, 0.0) \
        else np.zeros((1, n_out), F32)

    def weights(k_w, k_p, mean, prob, sign):
        w = np.asarray(jax.random.normal(k_w, (n_out, n_in), jnp.float32)) * F32(1 / 6) + F32(mean)
        w = np.maximum(w, F32(0)) if sign > 0 else np.minimum(w, F32(0))
        w = np.where(np.asarray(jax.random.uniform(k_p, (n_out, n_in))) > prob, F32(0), w).astype(F32)
        nrm = np.abs(w[-1]).sum(dtype=F32)
        return (w / (nrm if nrm != 0 else F32(1))).astype(F32)

    w = weights(k_exc, k_pe, 0.5, p[0], +1) + weights(k_inh, k_pi, -0.5, p[1], -1)
    return {"w": w, "thr": thr, "fire_rate": fire, "exc": w > 0, "inh": w < 0,
            "eta_ip": F32(eta_ip), "eta_stdp": F32(eta_stdp)}


def sample_orders(key, epochs: int, n: int) -> np.ndarray:
    """(epochs, n) int32: a fresh permutation of the n reference frames per epoch."""
    keys = jax.random.split(key, epochs)
    return np.stack([np.asarray(jax.random.permutation(k, n)) for k in keys]).astype(np.int32)


def layer_schedule(eta_ip0, eta_stdp0, n_steps: int) -> tuple[np.ndarray, np.ndarray]:
    """(eta_ip, eta_stdp), each (n_steps,) float32: the rates used at every step.

    Step 0 uses the layer's initial rates; after step m with ``m % 10 == 0`` they become
    ``init * pt`` with ``pt = ((T - m) / T)**2`` (Python float), ``init_ip = 2 * eta_stdp0``,
    ``init_stdp = eta_stdp0``, multiplied in float32 as torch's ``mul(tensor, float)`` does.
    """
    init_ip, init_stdp = F32(eta_stdp0) * F32(2), F32(eta_stdp0)
    ip, stdp = np.empty(n_steps, F32), np.empty(n_steps, F32)
    cur_ip, cur_stdp = F32(eta_ip0), F32(eta_stdp0)
    for m in range(n_steps):
        ip[m], stdp[m] = cur_ip, cur_stdp
        if m % 10 == 0:
            pt = F32(((n_steps - m) / n_steps) ** 2)
            cur_ip, cur_stdp = F32(init_ip * pt), F32(init_stdp * pt)
    return ip, stdp


# --------------------------------------------------------------------------- the step


def _step(consts, exact, force, zero, carry, xs):
    # Layout inside the scan: w is (n_in, n_out) (torch's W transposed, as the authors' tiles
    # are), so the products of W x and every update are over contiguous rows.
    w, thr = carry
    x, target, eta_ip, eta_stdp = xs
    y = _matvec_t(w, x, exact, zero)
    s = jnp.clip(y - thr, F32(0), F32(1))
    exc, inh = consts["exc"], consts["inh"]
    if force:
        xs_target = jnp.zeros_like(thr).at[target].set(F32(0.5))
        xdiff = jnp.clip(xs_target - s, F32(0), F32(1))
        mpre = x / consts["prev_fire_rate"]
        dw = rounded((mpre[:, None] * xdiff[None, :]) * eta_stdp, zero)
        w = w + jnp.where(exc | inh, dw, F32(0))
    else:
        xs_target = jnp.zeros_like(thr)
        a = rounded((F32(0.5) - s) * eta_stdp, zero)[None, :]
        b = rounded((F32(0.5) - s) * (eta_stdp * F32(-1)), zero)[None, :]
        active = (x > 0)[:, None] & (s > 0)[None, :]
        w = w + jnp.where(exc & active, a, F32(0))
        w = w + jnp.where(inh & active, b, F32(0))
    w = jnp.where(exc, jnp.clip(w, F32(1e-6), F32(10)), w)
    w = jnp.where(inh, jnp.clip(w, F32(-10), F32(-1e-6)), w)
    thr_new = thr + rounded(eta_ip * (xs_target - consts["fire_rate"]), zero)
    thr_new = jnp.where(thr_new < 0, F32(0), thr_new)
    thr = jnp.where(consts["have_rate"] & (eta_ip > 0), thr_new, thr)
    homeo = rounded(((y[None, :] * jnp.minimum(w, F32(0))) * eta_stdp) * F32(50), zero)
    w = jnp.where(jnp.any(w != 0) & (eta_stdp != 0), w + homeo, w)
    return (w, thr), None


@functools.partial(jax.jit, static_argnames=("exact", "force"), donate_argnums=(1,))
def run_layer_steps(consts: dict, carry, inputs, idx, eta_ip, eta_stdp, zero, *, exact: bool = True,
                    force: bool = False):
    """Runs ``len(idx)`` training steps of one layer (jit, ``lax.scan``).

    Args:
      consts: ``exc``, ``inh`` (n_out, n_in) bool masks, ``fire_rate`` (n_out,), ``have_rate`` ()
        bool, and for the output layer ``prev_fire_rate`` (n_in,).
      carry: ``(w (n_out, n_in), thr (n_out,))``, donated.
      inputs: (n_places, n_in) the layer's input vector of every reference frame.
      idx: (steps,) int32 the frame of each step (also the forced output neuron).
      eta_ip, eta_stdp: (steps,) the rates of each step (:func:`layer_schedule`).
      zero: ``uint32`` 0, traced (see :func:`rounded`).
      exact: torch's summation order for ``W x``; force: the output layer's spike forcing.

    Returns:
      the carry after the steps.
    """
    def body(c, xs):
        i, a, b = xs
        return _step(consts_t, exact, force, zero, c, (inputs[i], i, a, b))

    consts_t = {**consts, "exc": consts["exc"].T, "inh": consts["inh"].T}
    (w, thr), _ = jax.lax.scan(body, (carry[0].T, carry[1]), (idx, eta_ip, eta_stdp))
    return w.T, thr


def layer_consts(layer: dict, prev_fire_rate=None) -> dict:
    fire = np.asarray(layer["fire_rate"], F32).reshape(-1)
    c = {"exc": jnp.asarray(layer["exc"]), "inh": jnp.asarray(layer["inh"]), "fire_rate": jnp.asarray(fire),
         "have_rate": jnp.asarray(bool(fire[0] > 0))}
    if prev_fire_rate is not None:
        c["prev_fire_rate"] = jnp.asarray(np.asarray(prev_fire_rate, F32).reshape(-1))
    return c


@functools.partial(jax.jit, static_argnames=("exact",))
def _feature_outputs(w_f, thr_f, inputs, zero, *, exact: bool):
    y = jax.vmap(lambda x: _matvec_t(w_f.T, x, exact, zero))(inputs)
    return jnp.clip(y - thr_f.reshape(1, -1), F32(0), F32(1))


def feature_outputs(w_f, thr_f, inputs, *, exact: bool = True) -> jax.Array:
    """(n, FN) ``clamp(W_f x - thr_f, 0, 1)`` of every training vector (the output layer's input)."""
    return _feature_outputs(jnp.asarray(w_f, jnp.float32), jnp.asarray(thr_f, jnp.float32),
                            jnp.asarray(inputs, jnp.float32), jnp.uint32(0), exact=exact)


def _train_one(layer, inputs, order, *, exact, force, prev_fire_rate=None, chunk=1600, progress=None):
    steps = order.reshape(-1).astype(np.int32)
    ip, stdp = layer_schedule(layer["eta_ip"], layer["eta_stdp"], len(steps))
    consts = layer_consts(layer, prev_fire_rate)
    carry = (jnp.asarray(layer["w"], jnp.float32), jnp.asarray(np.asarray(layer["thr"]).reshape(-1), jnp.float32))
    inputs = jnp.asarray(inputs, jnp.float32)
    for a in range(0, len(steps), chunk):
        sl = slice(a, a + chunk)
        carry = run_layer_steps(consts, carry, inputs, jnp.asarray(steps[sl]), jnp.asarray(ip[sl]),
                                jnp.asarray(stdp[sl]), jnp.uint32(0), exact=exact, force=force)
        if progress is not None:
            progress(len(steps[sl]))
    return {"w": np.asarray(carry[0]), "thr": np.asarray(carry[1]).reshape(1, -1)}


def train(inputs, cfg: LensConfig, tcfg: LensTrainConfig = LensTrainConfig(), *, key=None, init=None,
          orders=None, progress=None) -> dict:
    """Trains LENS on the reference traverse: the feature layer, then the output layer.

    Args:
      inputs: (n_places, IN) training vectors (:func:`training_inputs`).
      cfg: the network (``n_places`` must equal the number of vectors).
      tcfg: hyper-parameters.
      key: JAX key for the initial state and the per-epoch orders (when not given).
      init: ``{"feature": layer, "output": layer}`` initial states (as :func:`init_layer` returns)
        instead of drawing them.
      orders: ``{"feature": (epochs, n), "output": (epochs, n)}`` sample orders instead of drawing.
      progress: called with the number of steps done after every chunk.

    Returns:
      ``{"feature": {"w", "thr"}, "output": {"w", "thr"}}`` float32 numpy, (out, in) layout.
    """
    inputs = np.asarray(inputs, F32)
    if inputs.shape != (cfg.n_places, cfg.n_input):
        raise EventGemError(f"LENS training needs {cfg.n_places} reference vectors of {cfg.n_input} values "
                            f"(the model's places and input size), got shape {inputs.shape}")
    if (init is None or orders is None) and key is None:
        raise EventGemError("LENS training needs a key (seed) to draw its initial state and sample order")
    keys = jax.random.split(key, 4) if key is not None else [None] * 4
    if init is None:
        init = {"feature": init_layer(keys[0], cfg.n_input, cfg.n_feature, thr_range=tcfg.thr_range_feature,
                                      fire_range=tcfg.fire_rate_feature, p=tcfg.p_feature,
                                      eta_ip=tcfg.ip_rate_feature, eta_stdp=tcfg.stdp_rate_feature),
                "output": init_layer(keys[1], cfg.n_feature, cfg.n_places, thr_range=tcfg.thr_range_output,
                                     fire_range=tcfg.fire_rate_output, p=tcfg.p_output,
                                     eta_ip=tcfg.ip_rate_output, eta_stdp=tcfg.stdp_rate_output)}
    if orders is None:
        orders = {"feature": sample_orders(keys[2], tcfg.epochs_feature, cfg.n_places),
                  "output": sample_orders(keys[3], tcfg.epochs_output, cfg.n_places)}
    exact = tcfg.exact_torch_order
    feat = _train_one(init["feature"], inputs, np.asarray(orders["feature"]), exact=exact, force=False,
                      progress=progress)
    h = feature_outputs(feat["w"], feat["thr"], inputs, exact=exact)
    out = _train_one(init["output"], h, np.asarray(orders["output"]), exact=exact, force=True,
                     prev_fire_rate=init["feature"]["fire_rate"], progress=progress)
    return {"feature": feat, "output": out}


def params_from_layers(layers: dict) -> dict:
    """The NNX parameter tree of :class:`eventgem_jax.models.lens.Lens` from trained layers."""
    return {name: {"w": {"kernel": np.ascontiguousarray(np.asarray(layers[k]["w"], F32).T)},
                   "thr": np.asarray(layers[k]["thr"], F32).reshape(1, -1)}
            for name, k in (("feature_layer", "feature"), ("output_layer", "output"))}


# --------------------------------------------------------------------------- trained models


def check_fits(cfg: LensConfig, *, n_reference: int, roi, what: str = "LENS model") -> None:
    """Raises unless the model has one place per reference frame and its input size is what
    frames of ``roi`` (a square side, or (height, width)) subsample to."""
    if cfg.n_places != n_reference:
        raise EventGemError(f"{what} ({cfg.name}) has {cfg.n_places} places but the reference traverse has "
                            f"{n_reference} frames: LENS needs a model trained on this reference")
    h, w = frame_hw(roi)
    try:
        subsample_index((h, w), cfg.dims)
    except EventGemError:
        raise EventGemError(f"{what} ({cfg.name}) takes {cfg.dims}x{cfg.dims} inputs, which {h}x{w} frames "
                            f"do not subsample to") from None


def train_model(frames, *, seed: int = 0, dims: int = 10, feature_multiplier: float = 2.0,
                tcfg: LensTrainConfig = LensTrainConfig(), timebin: int = 250, progress=None) -> Lens:
    """A LENS model trained (from a seeded initial state) on reference frames (n, H, W) uint8.

    Architecture as the authors' ``main.py`` derives it: ``IN = dims**2``,
    ``FN = int(IN * feature_multiplier)``, ``DB = n``.
    """
    frames = np.asarray(frames)
    cfg = LensConfig(n_input=dims * dims, n_feature=int(dims * dims * feature_multiplier),
                     n_places=len(frames), timebin=timebin)
    check_fits(cfg, n_reference=len(frames), roi=frames.shape[1:], what="the requested LENS network")
    x = training_inputs(frames, cfg.dims)
    layers = train(x, cfg, tcfg, key=jax.random.key(int(seed)), progress=progress)
    return SPEC.from_params(params_from_layers(layers), cfg)


def architecture_defaults() -> dict:
    """:func:`train_model`'s architecture settings and their defaults (``dims``,
    ``feature_multiplier``), read from its signature so that a cache key of a trained model
    never repeats them by hand."""
    params = inspect.signature(train_model).parameters
    return {k: params[k].default for k in ("dims", "feature_multiplier")}


def save_model(directory, model: Lens, *, source: str, source_sha256: str | None = None,
               overwrite: bool = False) -> None:
    """Writes a model as a weights folder that :func:`eventgem_jax.models.lens.load` reads."""
    SPEC.save(directory, model_params(model), model.cfg, source=source, source_sha256=source_sha256,
              overwrite=overwrite)
