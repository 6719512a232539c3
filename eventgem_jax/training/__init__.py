"""Training: cached backbone features or reference frames in, trained parameters and logs out.

``gem``: the GeM exponent (and optional whitening) trained with optax on GPS-tagged traverses,
with orbax checkpoints and resume. ``lens``: the LENS spiking network's STDP and intrinsic
plasticity on a reference traverse's frames, bit-exact to the authors' float32 arithmetic.
"""
