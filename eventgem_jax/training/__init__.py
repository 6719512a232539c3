"""Training: learning rules and loops that turn reference traverses into trained parameters.

In: frames or cached features of a reference traverse (and, for supervised heads, its ground
truth). Out: parameter trees written with :mod:`eventgem_jax.checkpoint`. ``lens``: the LENS
spiking network's STDP / intrinsic-plasticity training.
"""
