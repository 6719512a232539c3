"""Deployment: a reference traverse in, a bank out; a live or recorded stream in, places out.

``export`` builds reference banks, the per-window query as a chain of stage functions,
``jax.export`` artefacts, and the online localiser.
"""
