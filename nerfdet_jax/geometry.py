"""Cameras and grids: the conventions every other module follows.

World frame: the ScanNet axis-aligned frame, metres, z up.
Cameras: `cam2world` 4x4 as in ScanNet pose files, OpenCV axes (x right, y down, z forward); code that projects
  takes `world2cam = inv(cam2world)`, which the data pipeline computes once.
Intrinsics: 3x3 at the resolution of the image they go with. Pixel coordinates are continuous, the centre of pixel
  (row i, column j) is at (u, v) = (j, i) (OpenCV), so rounding a projection gives the pixel index. Resizing an
  image by (sx, sy) scales row 0 of K by sx and row 1 by sy; a feature map of stride s uses K scaled by 1/s.
Rays: directions are not normalised; their camera-z component is 1, so the sample parameter t is camera depth.

All functions but `look_at` are pure jnp, jittable and differentiable, and work on numpy inputs too; `look_at`
builds cameras on the host (numpy, float64) for the room generator, the benchmarks and the tests.
"""

from collections.abc import Sequence

import jax.numpy as jnp
import numpy as np

Array = jnp.ndarray


def transform_points(points: Array, matrix: Array) -> Array:
  """Applies a 4x4 rigid / affine transform. points: [..., 3]; matrix: [4, 4] -> [..., 3]."""
  return points @ matrix[:3, :3].T + matrix[:3, 3]


def project_points(points: Array, world2cam: Array, intrinsics: Array,
                   min_depth: float = 1e-8) -> tuple[Array, Array]:
  """Projects world points into one camera.

  Args:
    points: [N, 3] world metres (any leading shape [..., 3] works).
    world2cam: [4, 4] world -> camera (OpenCV axes).
    intrinsics: [3, 3] pinhole matrix at the resolution of the target image / feature map.
    min_depth: the perspective division uses max(depth, min_depth), so points behind the camera give finite
      (meaningless) pixels; callers mask them with `depth > 0`.

  Returns:
    uv: [N, 2] pixel coordinates (u = column, v = row; pixel centres at integers).
    depth: [N] camera z in metres (negative behind the camera).
  """
  cam = transform_points(points, world2cam)
  depth = cam[..., 2]
  pix = cam @ intrinsics.T
  uv = pix[..., :2] / jnp.maximum(pix[..., 2:3], min_depth)
  return uv, depth


def pixel_rays(pixels: Array, intrinsics: Array, cam2world: Array) -> tuple[Array, Array]:
  """Rays through pixel coordinates of one camera.

  Args:
    pixels: [N, 2] (u, v) pixel coordinates; integers are pixel centres.
    intrinsics: [3, 3] at the image resolution.
    cam2world: [4, 4] camera -> world.

  Returns:
    origins: [N, 3] world metres (the camera centre, repeated).
    directions: [N, 3] world frame, not normalised: camera-z component 1, so a point at parameter t lies at
      camera depth t.
  """
  fx, fy = intrinsics[0, 0], intrinsics[1, 1]
  cx, cy = intrinsics[0, 2], intrinsics[1, 2]
  skew = intrinsics[0, 1]
  y = (pixels[..., 1] - cy) / fy
  x = (pixels[..., 0] - cx - skew * y) / fx
  cam_dirs = jnp.stack([x, y, jnp.ones_like(x)], axis=-1)
  directions = cam_dirs @ cam2world[:3, :3].T
  origins = jnp.broadcast_to(cam2world[:3, 3], directions.shape)
  return origins, directions


def voxel_points(origin: Array, n_voxels: Sequence[int], voxel_size: Sequence[float]) -> Array:
  """Lattice points of the voxel grid, as the original's `get_points`.

  Point (i, j, k) = origin - n_voxels / 2 * voxel_size + (i, j, k) * voxel_size: the lower corners of cells of a
  grid centred on `origin` (so the grid spans [origin - n/2 vs, origin + (n/2 - 1) vs] in points).

  Args:
    origin: [3] world metres.
    n_voxels: (X, Y, Z).
    voxel_size: (sx, sy, sz) metres.

  Returns:
    [X, Y, Z, 3] world metres, 'ij' order (x-major, z fastest when flattened).
  """
  n = jnp.asarray(n_voxels, jnp.float32)
  size = jnp.asarray(voxel_size, jnp.float32)
  axes = [jnp.arange(count, dtype=jnp.float32) for count in n_voxels]
  grid = jnp.stack(jnp.meshgrid(*axes, indexing='ij'), axis=-1)
  return jnp.asarray(origin, jnp.float32) - n / 2 * size + grid * size


def scale_intrinsics(intrinsics: Array, sx: float, sy: float | None = None) -> Array:
  """Intrinsics for an image resized by (sx, sy): row 0 times sx, row 1 times sy. intrinsics: [..., 3, 3]."""
  sy = sx if sy is None else sy
  scale = jnp.asarray([sx, sy, 1.0], dtype=jnp.result_type(intrinsics, jnp.float32))
  return intrinsics * scale[:, None]


def invert_rigid(matrix: Array) -> Array:
  """Inverse of a rigid 4x4 transform [..., 4, 4] (rotation + translation), exact up to rounding."""
  rot = matrix[..., :3, :3]
  trans = matrix[..., :3, 3]
  rot_t = jnp.swapaxes(rot, -1, -2)
  inv_trans = -jnp.einsum('...ij,...j->...i', rot_t, trans)
  top = jnp.concatenate([rot_t, inv_trans[..., None]], axis=-1)
  bottom = jnp.broadcast_to(jnp.asarray([0.0, 0.0, 0.0, 1.0], matrix.dtype), top.shape[:-2] + (1, 4))
  return jnp.concatenate([top, bottom], axis=-2)


def look_at(position, target, roll: float = 0.0) -> np.ndarray:
  """cam2world [4, 4] (numpy float64) of an OpenCV camera at `position` [3] looking at `target` [3], world z up,
  rolled by `roll` radians about its view axis (positive turns the image's x axis towards its y axis).

  The camera's x axis is forward x z_world (horizontal: no roll at roll=0), y = forward x x points down.
  The room generator's cameras are made by this function: its arithmetic is part of the generated data
  (`data.synthetic.GENERATOR_VERSION`).
  """
  position = np.asarray(position, np.float64)
  forward = np.asarray(target, np.float64) - position
  forward /= np.linalg.norm(forward)
  right = np.cross(forward, [0.0, 0.0, 1.0])
  right /= np.linalg.norm(right)
  down = np.cross(forward, right)
  if roll:
    cos, sin = np.cos(roll), np.sin(roll)
    right, down = cos * right + sin * down, -sin * right + cos * down
  pose = np.eye(4)
  pose[:3, 0], pose[:3, 1], pose[:3, 2], pose[:3, 3] = right, down, forward, position
  return pose
