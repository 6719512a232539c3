"""Training: cached backbone features or reference frames in, trained parameters and logs out.

``tokens``: the frozen ECDPT backbone's token grids of a traverse, cached on disk under the
evaluation feature cache's key. ``gem``: the GeM exponent (and optional whitening) trained
with optax on GPS-tagged traverses, guarded against non-finite steps, with orbax checkpoints
and resume. ``lens``: the LENS spiking network's STDP and intrinsic plasticity on a reference
traverse's frames, bit-exact to the authors' float32 arithmetic.
"""
