"""The per-window query as a chain of stage functions, shared by the artefact and ``--weights``.

The **query** maps one padded event window and a bank to the window's place ranking:

* window: ``x, y`` int16, ``t`` int32 us since the window start, ``p`` uint8, ``valid`` bool,
  each ``(capacity,)``; ``t_len`` int32 the window length in us; the depth methods
  (eventgem-d, global+depth) with Tencode compat ``eventgem-0.1.0`` (the default) also ``t_norm`` (capacity,) float32, the
  events' absolute epoch nanoseconds cast to float32 on the host
  (:func:`eventgem_jax.frames.representations.tencode_compat_times`; 64-bit integers do not fit on
  every device).
* recurrent state (a depth method with a recurrent Depth AnyEvent, RecDAv2): ``depth_state_{i}_h``
  and ``depth_state_{i}_c``, i = 0..3 (level 4, the coarsest, first), each (1, h', w', 64)
  float32; zeros before the first window; the query returns the next state under the same
  names, and the localiser feeds it back window by window (manifest ``state`` lists them).
* bank: ``bank`` (N, 384) float32, ``bank_valid`` (N,) bool (rows past the real bank are
  padding and never win); eventgem and eventgem-d also ``bank_keypoints`` (N, k, 2),
  ``bank_kp_descriptors`` (N, k, 256), ``bank_kp_valid`` (N, k); eventgem-d and
  global+depth also ``bank_depth_thumbs`` (N, 28, 28), the bank's depth maps INTER_AREA-resized
  (:func:`eventgem_jax.rerank.fusion.depth_thumbnails`), computed once by
  :func:`eventgem_jax.deploy.bank.bank_inputs`. superevent-gem and eventgem-se (EventGeM HEAD
  0611d85): ``bank`` (N, 128) is the bank's SuperEvent GeM whitened and L2-normalised once, and
  the whitening fitted on it comes as ``whiten_mean`` (1, 128), ``whiten_components`` (128, 128)
  and ``whiten_scale`` (128,), padded with zero rows past its k components
  (:meth:`~eventgem_jax.rerank.whitening.Whitening.padded`); eventgem-se also the keypoints.
* outputs: ``descriptor`` (384,), ``indices`` (top_k,) int32 and ``scores`` (top_k,)
  float32, best first: cosine similarity (``global``, ties to the lowest index as
  ``lax.top_k``) or 1 - the re-ranked distance (``eventgem``: keypoint inliers;
  ``eventgem-d``: then depth SSIM; ``global+depth``: depth SSIM alone, the authors'
  ``--rerank_mode depth``), as :func:`eventgem_jax.pipeline.runners.eventgem_rank` ranks one
  query; plus the next recurrent state.

The stages pass named arrays: ``representations`` (window -> ``ecdpt_input`` (1, 224, 224, 2),
``mcts`` (1, 240, 320, 10), ``depth_input`` (1, 240, 346, 3), the Tencode after EventGeM's
8-bit PNG round trip), ``global`` (-> ``descriptor``; superevent-gem / eventgem-se: after a
``superevent`` stage, mcts -> ``gem`` (128,) and the keypoints of the same forward, the bank's
whitening of ``gem``), ``keypoints`` (-> ``q_keypoints``,
``q_kp_descriptors``, ``q_kp_valid``), ``depth`` (-> ``depth`` (240, 346) metres, the next
state), ``rank`` (-> ``indices``, ``scores``). Only ``representations`` sees the event
capacity; every later stage has fixed shapes. Each stage's outputs stay on the device as the
next stage's inputs. The artefact (:mod:`eventgem_jax.deploy.export`) serializes these stage
functions; :func:`live_query` (``--weights``) jit-compiles the same ones from the model code,
so both report the same stage names.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
from flax import nnx

from eventgem_jax.checkpoint import weights_fingerprint
from eventgem_jax.deploy.artefact import TIMINGS, QueryChain
from eventgem_jax.deploy.common import CHAINS, check_method
from eventgem_jax.errors import EventGemError
from eventgem_jax.frames import representations as R
from eventgem_jax.frames.build import KEYPOINT_SPEC, depth_spec
from eventgem_jax.models import depthanyevent, ecdpt, superevent
from eventgem_jax.models.gem import with_p
from eventgem_jax.pipeline import runners as PL
from eventgem_jax.pipeline.runners import RankConfig
from eventgem_jax.rerank import fusion as RR
from eventgem_jax.rerank.pairs import KeypointSet
from eventgem_jax.rerank.whitening import apply_whitening
from eventgem_jax.stages import depth as DE
from eventgem_jax.stages import keypoints as KP
from eventgem_jax.stages.superevent_global import GEM_P

WINDOW_INPUTS = ("x", "y", "t", "p", "valid", "t_len")
BANK_INPUTS = {"global": ("bank", "bank_valid"),
               "eventgem": ("bank", "bank_valid", "bank_keypoints", "bank_kp_descriptors", "bank_kp_valid"),
               "eventgem-d": ("bank", "bank_valid", "bank_keypoints", "bank_kp_descriptors", "bank_kp_valid",
                              "bank_depth_thumbs"),
               "global+depth": ("bank", "bank_valid", "bank_depth_thumbs"),
               "superevent-gem": ("bank", "bank_valid", "whiten_mean", "whiten_components", "whiten_scale"),
               "eventgem-se": ("bank", "bank_valid", "whiten_mean", "whiten_components", "whiten_scale",
                               "bank_keypoints", "bank_kp_descriptors", "bank_kp_valid")}
STAGES = {"global": ("representations", "global", "rank"),
          "eventgem": ("representations", "global", "keypoints", "rank"),
          "eventgem-d": ("representations", "global", "keypoints", "depth", "rank"),
          "global+depth": ("representations", "global", "depth", "rank"),
          "superevent-gem": ("representations", "superevent", "global", "rank"),
          "eventgem-se": ("representations", "superevent", "global", "rank")}
WHITEN_INPUTS = ("whiten_mean", "whiten_components", "whiten_scale")
QUERY_OUTPUTS = ("descriptor", "indices", "scores")


def state_names(n_levels: int = 4) -> tuple[str, ...]:
    """The recurrent depth state's input (and output) names, level 4 (coarsest) first as
    :class:`~eventgem_jax.models.depthanyevent.DepthAnyEvent` orders it: ConvLSTM hidden
    ``h`` and cell ``c`` maps, each (1, h', w', features) float32."""
    return tuple(f"depth_state_{i}_{hc}" for i in range(n_levels) for hc in ("h", "c"))


@dataclasses.dataclass(frozen=True)
class Stage:
    """One stage of the query chain: ``fn(*inputs) -> {output: array}``, pure, weights closed over."""

    name: str
    fn: object
    inputs: tuple[str, ...]


@dataclasses.dataclass(frozen=True)
class QuerySpec:
    """The per-window query of one method as a chain of :class:`Stage`\\ s, with the names of
    the chain's inputs (window, then recurrent state, then bank) and of its outputs."""

    method: str
    stages: tuple[Stage, ...]
    window_inputs: tuple[str, ...]
    state_inputs: tuple[str, ...]
    bank_inputs: tuple[str, ...]
    kp: tuple[int, int]  # keypoints per window, descriptor width (eventgem, eventgem-d)
    dim: int
    depth_compat: str | None
    state_shapes: tuple = ()

    @property
    def input_names(self) -> tuple[str, ...]:
        return self.window_inputs + self.state_inputs + self.bank_inputs

    @property
    def output_names(self) -> tuple[str, ...]:
        return QUERY_OUTPUTS + self.state_inputs

    def fused(self):
        """All stages composed into one function of :attr:`input_names` -> :attr:`output_names`."""
        stages, names, outs = self.stages, self.input_names, self.output_names

        def fn(*args):
            env = dict(zip(names, args))
            for st in stages:
                env.update(st.fn(*(env[k] for k in st.inputs)))
            return {k: env[k] for k in outs}

        return fn

    def signature(self, *, capacity: int, bank_size: int) -> dict:
        """``{name: (shape, dtype)}`` of the chain's inputs."""
        sig = {"x": ((capacity,), "int16"), "y": ((capacity,), "int16"), "t": ((capacity,), "int32"),
               "p": ((capacity,), "uint8"), "valid": ((capacity,), "bool"), "t_len": ((), "int32")}
        if "t_norm" in self.window_inputs:
            sig["t_norm"] = ((capacity,), "float32")
        for name, shape in zip(self.state_inputs, (s for s in self.state_shapes for _ in "hc")):
            sig[name] = (tuple(shape), "float32")
        sig.update(bank=((bank_size, self.dim), "float32"), bank_valid=((bank_size,), "bool"))
        if CHAINS[self.method].whitened:  # padded to dim components (Whitening.padded)
            sig.update(whiten_mean=((1, self.dim), "float32"), whiten_components=((self.dim, self.dim), "float32"),
                       whiten_scale=((self.dim,), "float32"))
        if CHAINS[self.method].keypoints:
            k, d = self.kp
            sig.update(bank_keypoints=((bank_size, k, 2), "float32"),
                       bank_kp_descriptors=((bank_size, k, d), "float32"), bank_kp_valid=((bank_size, k), "bool"))
        if CHAINS[self.method].depth:
            s = DEPTH_THUMB
            sig["bank_depth_thumbs"] = ((bank_size, s, s), "float32")
        return sig

    def stage_signatures(self, signature: dict) -> list[tuple[dict, dict]]:
        """Per stage (input signature, output signature), traced abstractly from ``signature``."""

        env = {k: jax.ShapeDtypeStruct(s, np.dtype(d)) for k, (s, d) in signature.items()}
        out = []
        for st in self.stages:
            res = jax.eval_shape(st.fn, *(env[k] for k in st.inputs))
            out.append(({k: (tuple(env[k].shape), str(env[k].dtype)) for k in st.inputs},
                        {k: (tuple(v.shape), str(v.dtype)) for k, v in res.items()}))
            env.update(res)
        return out


DEPTH_THUMB = 28  # rerank.DepthRerankConfig().size


def query_spec(dirs, *, method: str, sensor_hw: tuple[int, int], top_k: int,
               compat: str | None = "eventgem-0.1.0", rank=None, gem_p: float | None = None) -> QuerySpec:
    """The query chain of ``method`` with the weights in ``dirs`` (see the module docstring);
    ``gem_p``: a fixed GeM exponent for the ECDPT descriptor in place of the weights' own
    (``evaluate --gem-p``; None: theirs).

    Every stage does what the offline pipeline (:mod:`eventgem_jax.pipeline.runners`) does for one
    window in a batch of one: histogram -> ECDPT input -> ECDPT + GeM; the ``eventgem`` MCTS
    -> SuperEvent -> keypoints; Tencode (``compat``; the 8-bit PNG round trip) -> Depth
    AnyEvent (the state carried in and out for a recurrent model) -> metres in [0, 80]; then
    :func:`~eventgem_jax.pipeline.runners.eventgem_rank`'s re-ranks of the global top ``top_k``
    (keypoint PRNG key ``fold_in(key(seed), 0)``, as a query batch of one starting at 0).
    """


    chain = check_method(method)
    rank = rank or RankConfig(match_filter=chain.match_filter)
    if chain.descriptor == "superevent":
        if gem_p is not None:
            raise EventGemError(f"a fixed GeM p is for the ECDPT descriptor; {method}'s is SuperEvent's")
        return _superevent_spec(dirs, method=method, sensor_hw=sensor_hw, top_k=top_k, rank=rank)
    h, w = sensor_hw
    e_model, _ = ecdpt.load(dirs["ecdpt"])
    if gem_p is not None:
        e_model = with_p(e_model, gem_p)
    dim = int(e_model.cfg.embed_dim)
    e_def, e_state = nnx.split(e_model)
    window = WINDOW_INPUTS
    needs_kp, needs_depth = chain.keypoints, chain.depth
    dspec = depth_spec(compat) if needs_depth else None
    if needs_depth and compat is not None:
        window = window + ("t_norm",)
    cfg = KEYPOINT_SPEC.mcts

    def representations(x, y, t, p, valid, t_len, t_norm=None):
        out = {}
        hist = R.histogram(x[None], y[None], p[None], valid[None], height=h, width=w)  # as iter_frames
        out["ecdpt_input"] = jax.vmap(R.ecdpt_input)(hist)
        if needs_kp:
            out["mcts"] = R.mcts(x, y, t, p, valid, t_end=t_len, height=h, width=w, cfg=cfg)[None]
        if needs_depth:
            frame = R.tencode(x, y, t, p, valid, height=h, width=w, max_rows=dspec.tencode_max_rows,
                              t_norm=t_norm, time_ordered=True)
            out["depth_input"] = R.tencode_depth_input(frame)[None]  # EventGeM's 8-bit PNG round trip
        return out

    def global_stage(ecdpt_input):
        return {"descriptor": nnx.merge(e_def, e_state)(ecdpt_input)[0]}

    stages = [Stage("representations", representations, window), Stage("global", global_stage, ("ecdpt_input",))]
    kp, states, shapes = (0, 0), (), ()
    if needs_kp:
        stage, kp = _keypoint_stage(dirs["superevent"], h, w)
        stages.append(stage)
    if needs_depth:
        stage, states, shapes = _depth_stage(dirs["depthanyevent"], dspec.frame_hw(h, w))
        stages.append(stage)
    stages.append(_rank_stage(rank, top_k, needs_kp=needs_kp, needs_depth=needs_depth))
    assert tuple(s.name for s in stages) == STAGES[method]
    return QuerySpec(method=method, stages=tuple(stages), window_inputs=window, state_inputs=states,
                     bank_inputs=BANK_INPUTS[method], kp=kp, dim=dim, depth_compat=compat if needs_depth else None,
                     state_shapes=shapes)


def _superevent_spec(dirs, *, method: str, sensor_hw: tuple[int, int], top_k: int, rank) -> QuerySpec:
    """The query chain of ``superevent-gem`` / ``eventgem-se`` (EventGeM HEAD 0611d85): the
    ``eventgem`` MCTS; one SuperEvent forward (``superevent``: the GeM of its FPN map, ``gem``
    (128,), and for eventgem-se the keypoints of the same forward); ``global``: the bank's
    whitening applied to ``gem`` (:func:`~eventgem_jax.rerank.whitening.apply_whitening`, the
    function the offline similarity compiles) -> ``descriptor``; then the rank stage (cosine
    top-k, eventgem-se: the keypoint re-rank, mutual nearest neighbours by default)."""
    chain = CHAINS[method]
    h, w = sensor_hw
    cfg = KEYPOINT_SPEC.mcts
    se, _ = superevent.load(dirs["superevent"])
    se_def, se_state = nnx.split(se)
    top, left, _, _ = R.crop_offsets(R.mcts_rows(h, cfg), w, cfg.crop_multiple)
    k_kp = KP.default_top_k(*R.mcts_output_hw(h, w, cfg))
    dim = int(se.cfg.backbone_output_channels)

    def representations(x, y, t, p, valid, t_len):
        return {"mcts": R.mcts(x, y, t, p, valid, t_end=t_len, height=h, width=w, cfg=cfg)[None]}

    def forward(mcts):  # the offline stage's per-window body (KP.forward_window), batch of one
        q = KP.forward_window(nnx.merge(se_def, se_state), mcts[0], k=k_kp, offset=(top, left),
                              grid=se.cfg.grid_size, eps=se.cfg.descriptor_eps, gem_p=GEM_P)
        out = {"gem": q["gem"]}
        if chain.keypoints:
            out.update(q_keypoints=q["keypoints"], q_kp_descriptors=q["descriptors"], q_kp_valid=q["valid"])
        return out

    def global_stage(gem, whiten_mean, whiten_components, whiten_scale):
        return {"descriptor": apply_whitening(gem[None], whiten_mean, whiten_components, whiten_scale)[0]}

    stages = (Stage("representations", representations, WINDOW_INPUTS), Stage("superevent", forward, ("mcts",)),
              Stage("global", global_stage, ("gem",) + WHITEN_INPUTS),
              _rank_stage(rank, top_k, needs_kp=chain.keypoints, needs_depth=False))
    kp = (k_kp, int(se.cfg.descriptor_size)) if chain.keypoints else (0, 0)
    return QuerySpec(method=method, stages=stages, window_inputs=WINDOW_INPUTS, state_inputs=(),
                     bank_inputs=BANK_INPUTS[method], kp=kp, dim=dim, depth_compat=None)


def _keypoint_stage(weights_dir, h: int, w: int):
    """The ``keypoints`` stage (the ``eventgem`` MCTS -> SuperEvent -> top-k keypoints, as the
    offline stage) and its (k, descriptor size)."""
    cfg = KEYPOINT_SPEC.mcts
    se, _ = superevent.load(weights_dir)
    se_def, se_state = nnx.split(se)
    se_cfg = se.cfg
    top, left, _, _ = R.crop_offsets(R.mcts_rows(h, cfg), w, cfg.crop_multiple)
    k_kp = KP.default_top_k(*R.mcts_output_hw(h, w, cfg))

    def keypoints(mcts):
        out = nnx.merge(se_def, se_state)(mcts)
        q = KP.extract(out["prob"][0], out["descriptors_raw"][0], k=k_kp, offset=(top, left),
                       grid=se_cfg.grid_size, eps=se_cfg.descriptor_eps)
        return {"q_keypoints": q["keypoints"], "q_kp_descriptors": q["descriptors"], "q_kp_valid": q["valid"]}

    return Stage("keypoints", keypoints, ("mcts",)), (k_kp, int(se_cfg.descriptor_size))


def _depth_stage(weights_dir, frame_hw):
    """The ``depth`` stage (Depth AnyEvent on the Tencode input, metres; a recurrent model's
    state carried in and out), its state input names and shapes."""
    dmodel, _ = depthanyevent.load(weights_dir)
    d_def, d_state = nnx.split(dmodel)
    net_hw = DE.network_size(*frame_hw, target_hw=(dmodel.cfg.input_size_height, dmodel.cfg.input_size_width))
    recurrent = dmodel.cfg.recurrent
    shapes = tuple(dmodel.state_shapes(1, net_hw)) if recurrent else ()
    states = state_names(len(shapes)) if recurrent else ()

    def depth(depth_input, *state):
        x = DE.preprocess(depth_input, net_hw)
        pairs = tuple((state[2 * i], state[2 * i + 1]) for i in range(len(state) // 2)) if recurrent else None
        d, new = nnx.merge(d_def, d_state)(x, pairs)
        out = {"depth": DE.postprocess(d, frame_hw)[0]}
        if recurrent:
            out.update(zip(states, (a for pair in new for a in pair)))
        return out

    return Stage("depth", depth, ("depth_input",) + states), states, shapes


def _rank_stage(rank, top_k: int, *, needs_kp: bool, needs_depth: bool):
    """The ``rank`` stage: the bank's cosine top ``top_k``, then the keypoint and / or depth
    re-ranks of :func:`~eventgem_jax.pipeline.runners.eventgem_rank` for a query batch of one."""
    rcfg = rank.keypoint_config(top_k)
    dcfg = RR.DepthRerankConfig()
    if dcfg.size != DEPTH_THUMB:
        raise EventGemError(f"depth thumbnails are {dcfg.size} px, the artefact layout expects {DEPTH_THUMB}")

    def rank_stage(descriptor, bank, bank_valid, *rest):
        sim = jnp.einsum("rd,d->r", bank, descriptor, precision=jax.lax.Precision.HIGHEST)
        sim = jnp.where(bank_valid, sim, -jnp.inf)  # padded bank rows never win
        scores, idx = jax.lax.top_k(sim, top_k)  # the shortlist; ties to the lowest index
        idx = idx.astype(jnp.int32)
        if not (needs_kp or needs_depth):
            return {"indices": idx, "scores": scores}
        i2, d2 = idx[None], (1.0 - scores)[None]
        if needs_kp:
            qk, qd, qv, bk, bd, bv = rest[:6]
            i2, d2 = RR.rerank_keypoints(rank.batch_key(0), i2, d2, KeypointSet(qk[None], qd[None], qv[None]),
                                         KeypointSet(bk, bd, bv), config=rcfg)
        if needs_depth:
            dq, thumbs = rest[-2:]
            i2, d2 = RR.rerank_depth_thumbs(i2, d2, RR.depth_thumbnails(dq[None], config=dcfg), thumbs, config=dcfg)
        return {"indices": i2[0], "scores": 1.0 - d2[0]}

    rank_in = ("descriptor", "bank", "bank_valid")
    if needs_kp:
        rank_in += ("q_keypoints", "q_kp_descriptors", "q_kp_valid", "bank_keypoints", "bank_kp_descriptors",
                    "bank_kp_valid")
    if needs_depth:
        rank_in += ("depth", "bank_depth_thumbs")
    return Stage("rank", rank_stage, rank_in)


def live_query(weights_root, *, sensor_hw: tuple[int, int], top_k: int, method: str = "global",
               timing: str = "stages", compat: str | None = "eventgem-0.1.0"):
    """The same query chain, jit-compiled from the Python model code (``--weights``), stage
    by stage (``timing="stages"``) or fused; the representation stage recompiles per
    event-capacity bucket. Returns (:class:`QueryChain`, weights fingerprint)."""


    chain = check_method(method)
    if timing not in TIMINGS:
        raise EventGemError(f"unknown timing {timing!r}; expected one of {', '.join(TIMINGS)}")
    dirs = PL.weights_dirs(weights_root, chain.models)
    spec = query_spec(dirs, method=method, sensor_hw=sensor_hw, top_k=top_k, compat=compat)
    if timing == "fused":
        stages = [("query", jax.jit(spec.fused()), spec.input_names)]
    else:
        stages = [(s.name, jax.jit(s.fn), s.inputs) for s in spec.stages]
    state = {k: (tuple(s), "float32") for k, s in zip(spec.state_inputs, (s for s in spec.state_shapes for _ in "hc"))}
    chain = QueryChain(stages, method=method, output_names=spec.output_names, state_signature=state,
                       what="--weights", depth_compat=spec.depth_compat)
    return chain, weights_fingerprint(dirs)


__all__ = ["BANK_INPUTS", "STAGES", "QuerySpec", "Stage", "live_query", "query_spec", "state_names"]
