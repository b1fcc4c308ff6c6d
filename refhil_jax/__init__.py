"""refhil-jax: pure-JAX ReF-HIL (reference-centred critic + Human Action Fence) and baselines."""
from refhil_jax.agents import VARIANTS, make_agent

__all__ = ["VARIANTS", "make_agent"]
__version__ = "0.1.0"
