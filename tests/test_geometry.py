"""Closed-form checks of the camera and grid conventions."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from nerfdet_jax import geometry


def _camera():
  rng = np.random.default_rng(0)
  angle = 0.3
  rot = np.array([[np.cos(angle), -np.sin(angle), 0], [np.sin(angle), np.cos(angle), 0], [0, 0, 1]])
  tilt = np.array([[1, 0, 0], [0, np.cos(1.7), -np.sin(1.7)], [0, np.sin(1.7), np.cos(1.7)]])
  cam2world = np.eye(4)
  cam2world[:3, :3] = rot @ tilt
  cam2world[:3, 3] = rng.normal(size=3)
  intrinsics = np.array([[577.0, 0.0, 319.5], [0.0, 578.0, 239.5], [0.0, 0.0, 1.0]])
  return cam2world, intrinsics


def test_project_then_ray_round_trip():
  cam2world, intrinsics = _camera()
  world2cam = np.linalg.inv(cam2world)
  pixels = np.array([[0.0, 0.0], [319.5, 239.5], [639.0, 479.0], [12.25, 400.75]])
  depth = np.array([0.5, 1.0, 3.0, 7.5])
  origins, directions = geometry.pixel_rays(pixels, intrinsics, cam2world)
  points = origins + directions * depth[:, None]
  uv, z = geometry.project_points(points, world2cam, intrinsics)
  np.testing.assert_allclose(uv, pixels, atol=1e-3)
  np.testing.assert_allclose(z, depth, rtol=1e-5)
  # Camera-z component of every direction is exactly 1.
  cam_dirs = directions @ cam2world[:3, :3]
  np.testing.assert_allclose(cam_dirs[:, 2], 1.0, rtol=1e-6)


def test_project_principal_point_and_behind():
  intrinsics = np.array([[100.0, 0, 50], [0, 200.0, 40], [0, 0, 1]])
  world2cam = np.eye(4)
  points = np.array([[0.0, 0.0, 2.0], [1.0, -0.5, 2.0], [0.0, 0.0, -1.0]])
  uv, z = geometry.project_points(points, world2cam, intrinsics)
  np.testing.assert_allclose(uv[0], [50, 40])
  np.testing.assert_allclose(uv[1], [50 + 100 * 0.5, 40 - 200 * 0.25])
  assert z[2] < 0 and np.all(np.isfinite(uv))


def test_voxel_points_match_original_layout():
  pts = geometry.voxel_points(jnp.array([0.0, 0.0, 0.5]), (40, 40, 16), (0.16, 0.16, 0.2))
  assert pts.shape == (40, 40, 16, 3)
  np.testing.assert_allclose(pts[0, 0, 0], [-3.2, -3.2, 0.5 - 1.6], atol=1e-6)
  np.testing.assert_allclose(pts[-1, -1, -1], [3.04, 3.04, 1.9], atol=1e-5)
  np.testing.assert_allclose(pts[1, 2, 3] - pts[0, 0, 0], [0.16, 0.32, 0.6], atol=1e-6)
  # Flattening is x-major with z fastest, as torch's 'ij' meshgrid.
  flat = pts.reshape(-1, 3)
  np.testing.assert_allclose(flat[1] - flat[0], [0, 0, 0.2], atol=1e-6)


def test_scale_intrinsics_and_invert_rigid():
  cam2world, intrinsics = _camera()
  scaled = geometry.scale_intrinsics(intrinsics, 0.5, 0.25)
  np.testing.assert_allclose(scaled[0], intrinsics[0] * 0.5)
  np.testing.assert_allclose(scaled[1], intrinsics[1] * 0.25)
  np.testing.assert_allclose(scaled[2], intrinsics[2])
  inv = geometry.invert_rigid(jnp.asarray(cam2world, jnp.float32))
  np.testing.assert_allclose(inv, np.linalg.inv(cam2world), atol=1e-5)


def test_projection_gradient_matches_finite_difference():
  cam2world, intrinsics = _camera()
  world2cam = jnp.asarray(np.linalg.inv(cam2world), jnp.float32)
  point = jnp.asarray(cam2world[:3, 3] + cam2world[:3, 2] * 2.0 + 0.1, jnp.float32)
  f = lambda p: geometry.project_points(p[None], world2cam, jnp.asarray(intrinsics, jnp.float32))[0][0, 0]
  grad = jax.grad(f)(point)
  eps = 1e-3
  fd = np.array([(f(point + eps * e) - f(point - eps * e)) / (2 * eps) for e in np.eye(3, dtype=np.float32)])
  np.testing.assert_allclose(grad, fd, rtol=2e-2)


def test_look_at_frame_and_roll():
  position, target = np.array([1.0, -2.0, 1.5]), np.array([-0.5, 1.0, 0.4])
  pose = geometry.look_at(position, target)
  rot = pose[:3, :3]
  np.testing.assert_allclose(rot.T @ rot, np.eye(3), atol=1e-12)
  assert np.linalg.det(rot) == pytest.approx(1.0)
  np.testing.assert_array_equal(pose[:3, 3], position)
  np.testing.assert_array_equal(pose[3], [0, 0, 0, 1])
  # The target lies on the optical axis: it projects onto the principal point, in front of the camera.
  intrinsics = np.array([[100.0, 0, 32], [0, 100.0, 24], [0, 0, 1]])
  pixel, depth = geometry.project_points(target[None], np.linalg.inv(pose), intrinsics)
  np.testing.assert_allclose(pixel[0], [32, 24], atol=1e-4)
  assert float(depth[0]) == pytest.approx(np.linalg.norm(target - position), rel=1e-6)
  # No roll: the image x axis is horizontal and y points down (negative world z component).
  assert abs(rot[2, 0]) < 1e-12 and rot[2, 1] < 0
  # A roll of 90 degrees turns x onto the unrolled y, and y onto -x; the view axis stays.
  rolled = geometry.look_at(position, target, np.pi / 2)
  np.testing.assert_allclose(rolled[:3, 0], rot[:, 1], atol=1e-12)
  np.testing.assert_allclose(rolled[:3, 1], -rot[:, 0], atol=1e-12)
  np.testing.assert_allclose(rolled[:3, 2], rot[:, 2], atol=1e-12)
