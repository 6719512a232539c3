"""``eventgem``: global + keypoint re-rank of the top-k. Its models, compute and batch-1 path follow from its deploy chain
(:data:`eventgem_jax.deploy.common.CHAINS`, :mod:`eventgem_jax.evaluation.methods.network`)."""

from eventgem_jax.deploy.common import CHAINS
from eventgem_jax.evaluation.methods.network import chain_compute, chain_latency, chain_options
from eventgem_jax.evaluation.methods.registry import Method

METHOD = Method(name="eventgem", label="EventGeM", help="global + keypoint re-rank of the top-k",
                compute=chain_compute("eventgem"), models=CHAINS["eventgem"].models, options=chain_options("eventgem"),
                latency=chain_latency("eventgem"), rerank=False, demo=True)
