"""nerfdet_jax: NeRF-Det (multi-view indoor 3D detection with a NeRF branch) in JAX / Flax."""

__version__ = '0.1.0'


def __getattr__(name):
  # `nerfdet_jax.Predictor` without importing JAX on `import nerfdet_jax`.
  if name in ('Predictor', 'Detections'):
    from nerfdet_jax import predictor  # pylint: disable=import-outside-toplevel
    return getattr(predictor, name)
  raise AttributeError(f'module {__name__!r} has no attribute {name!r}')
