"""Small helpers shared by several test files."""

import numpy as np


def look_at(eye, target, dtype=np.float64) -> np.ndarray:
  """world2cam [4, 4] of an OpenCV camera at `eye` looking at `target`, world z up."""
  forward = np.asarray(target, np.float64) - np.asarray(eye, np.float64)
  forward /= np.linalg.norm(forward)
  right = np.cross(forward, [0.0, 0.0, 1.0])
  right /= np.linalg.norm(right)
  down = np.cross(forward, right)
  cam2world = np.eye(4)
  cam2world[:3, :3] = np.stack([right, down, forward], axis=1)
  cam2world[:3, 3] = eye
  return np.linalg.inv(cam2world).astype(dtype)
