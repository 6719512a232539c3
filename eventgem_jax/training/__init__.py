"""Training: cached backbone features in, trained parameters and logs out.

``tokens``: the frozen ECDPT backbone's token grids of a traverse, cached on disk under the
evaluation feature cache's key. ``gem``: the GeM exponent (and optional whitening) trained
with optax on GPS-tagged traverses, guarded against non-finite steps, with orbax checkpoints
and resume.
"""
