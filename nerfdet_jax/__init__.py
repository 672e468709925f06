"""nerfdet_jax: NeRF-Det (multi-view indoor 3D detection with a NeRF branch) in JAX / Flax."""

__version__ = '0.1.0'
