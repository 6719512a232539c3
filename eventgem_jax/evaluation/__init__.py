"""Offline evaluation: two (or more) traverses in, Recall@K, AUC-PR, Hz, figures and reports out.

``datasets`` opens the dataset layouts; ``groundtruth`` turns poses into ground-truth matrices;
``baselines`` holds the weight-free baselines' numerics; ``methods/`` is one module per method
and the registry derived from them; ``context`` is what a method sees (the options, the two
traverses, the run's shared state and feature memo); ``run`` evaluates a set of methods on one
reference and any number of queries and writes the results folder; ``latency_path`` is a
method's batch-1 path and ``latency`` times it one window at a time (the paper's Hz);
``reports`` and ``plots`` its tables and figures; ``predictions`` the per-query predictions CSV
and the saved global descriptors. Recall@K and the precision-recall metrics are
:mod:`eventgem_jax.metrics`; the
traverse runners and the feature cache are :mod:`eventgem_jax.pipeline`.
"""
