"""mtgrasp-jax: multi-task detection, grasp and manipulation-relationship network in JAX/Flax.

Importing the package imports nothing heavy (no JAX): the NumPy runtime under
``mtgrasp_jax.runtime`` and the conventions under ``mtgrasp_jax.geometry`` and
``mtgrasp_jax.labels`` must work in a robot process without JAX.
"""

__version__ = "0.1.0"
