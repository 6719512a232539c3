"""``eventgem-d``: eventgem + depth SSIM re-rank. Its models, compute and batch-1 path follow from its deploy chain
(:data:`eventgem_jax.deploy.common.CHAINS`, :mod:`eventgem_jax.evaluation.methods.network`)."""

from eventgem_jax.deploy.common import CHAINS
from eventgem_jax.evaluation.methods.network import chain_compute, chain_latency, chain_options
from eventgem_jax.evaluation.methods.registry import Method

METHOD = Method(name="eventgem-d", label="EventGeM-D", help="eventgem + depth SSIM re-rank",
                compute=chain_compute("eventgem-d"), models=CHAINS["eventgem-d"].models, options=chain_options("eventgem-d"),
                latency=chain_latency("eventgem-d"), rerank=False, demo=True)
