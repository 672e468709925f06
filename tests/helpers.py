"""Small helpers shared by several test files."""

import numpy as np

from nerfdet_jax import geometry


def look_at(eye, target, dtype=np.float64) -> np.ndarray:
  """world2cam [4, 4] of an OpenCV camera at `eye` looking at `target`, world z up."""
  return np.linalg.inv(geometry.look_at(eye, target)).astype(dtype)
