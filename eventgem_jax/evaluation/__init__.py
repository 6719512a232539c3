"""Offline evaluation: two (or more) traverses in, Recall@K, Hz, figures and reports out.

``datasets`` opens the dataset layouts; ``groundtruth`` turns poses into ground-truth matrices;
``metrics`` computes Recall@K; ``baselines`` the weight-free baselines' features; ``pipeline``
runs whole traverses through the stages in compiled batches; ``feature_cache`` stores their
features on disk (resume); ``methods`` is the method registry; ``run`` evaluates a set of
methods and writes the results folder; ``reports`` and ``plots`` its tables and figures.
"""
