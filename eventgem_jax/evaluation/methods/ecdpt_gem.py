"""``global``: ECDPT ViT-S/16 + GeM, cosine similarity. Its models, compute and batch-1 path follow from its deploy chain
(:data:`eventgem_jax.deploy.common.CHAINS`, :mod:`eventgem_jax.evaluation.methods.network`)."""

from eventgem_jax.deploy.common import CHAINS
from eventgem_jax.evaluation.methods.network import chain_compute, chain_latency, chain_options
from eventgem_jax.evaluation.methods.registry import Method

METHOD = Method(name="global", label="ECDPT+GeM", help="ECDPT ViT-S/16 + GeM, cosine similarity",
                compute=chain_compute("global"), models=CHAINS["global"].models, options=chain_options("global"),
                latency=chain_latency("global"), rerank=False, demo=True)
