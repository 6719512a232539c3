"""``global+depth``: global + depth SSIM re-rank of the top-k, no keypoints (the authors' --rerank_mode depth). Its models, compute and batch-1 path follow from its deploy chain
(:data:`eventgem_jax.deploy.common.CHAINS`, :mod:`eventgem_jax.evaluation.methods.network`)."""

from eventgem_jax.deploy.common import CHAINS
from eventgem_jax.evaluation.methods.network import chain_compute, chain_latency, chain_options
from eventgem_jax.evaluation.methods.registry import Method

METHOD = Method(name="global+depth", label="ECDPT+GeM + depth re-rank", help="global + depth SSIM re-rank of the top-k, no keypoints (the authors' --rerank_mode depth)",
                compute=chain_compute("global+depth"), models=CHAINS["global+depth"].models, options=chain_options("global+depth"),
                latency=chain_latency("global+depth"), rerank=False, demo=False)
