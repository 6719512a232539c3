"""eventgem-jax: a JAX reimplementation of EventGeM (Hines et al.) for event-based VPR."""

from eventgem_jax import backend  # noqa: F401 - pins full-float32 matmuls on every backend (backend.py)
from eventgem_jax.errors import EventGemError
from eventgem_jax.events.container import Events

__version__ = "0.1.0"

__all__ = ["EventGemError", "Events", "__version__"]
