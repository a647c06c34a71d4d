"""jaxfml: on-the-fly active flow control via flow map learning, in JAX."""

__version__ = "0.1.0"
