"""nsjax: a neuro-symbolic trajectory planner in JAX/Flax."""

__version__ = "0.1.0"
