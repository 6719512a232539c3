"""Training: cached backbone features in, trained parameters and logs out.

``gem``: the GeM exponent (and optional whitening) trained with optax on GPS-tagged traverses,
with orbax checkpoints and resume.
"""
