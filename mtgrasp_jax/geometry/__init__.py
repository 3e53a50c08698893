"""Box and grasp conventions and their transforms.

Importable without JAX: every function takes an ``xp`` array module argument (``numpy`` by
default, ``jax.numpy`` inside jitted code), so the jitted model and the NumPy runtime share one
definition of each convention.
"""
