"""Lifting and view statistics against hand-made cases and a naive float64 numpy loop over views."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax.test_util import check_grads

from nerfdet_jax import geometry
from nerfdet_jax import lifting
from nerfdet_jax.models.gmlp import GeometryMLP
from tests.helpers import look_at as _look_at
from tests.helpers import window_min


def _scene(n_views, height, width, channels, n_points, seed=0, stride=1):
  """Cameras on a circle looking at the origin, random maps, points near the origin plus some no view sees."""
  rng = np.random.default_rng(seed)
  world2cam = []
  for index in range(n_views):
    angle = 2 * np.pi * index / n_views + rng.uniform(-0.2, 0.2)
    eye = [2.5 * np.cos(angle), 2.5 * np.sin(angle), rng.uniform(0.3, 1.2)]
    world2cam.append(_look_at(eye, rng.normal(0.0, 0.2, 3)))
  world2cam = np.stack(world2cam).astype(np.float32)
  focal = 0.9 * width
  intrinsics = np.array([[focal, 0, (width - 1) / 2], [0, focal, (height - 1) / 2], [0, 0, 1]], np.float32)
  intrinsics = np.broadcast_to(intrinsics, (n_views, 3, 3)).copy()
  maps = rng.normal(size=(n_views, height // stride, width // stride, channels)).astype(np.float32)
  points = rng.uniform(-1.2, 1.2, (n_points, 3)).astype(np.float32)
  points[:3] = [[0.0, 0.0, 40.0], [0.0, 0.0, -40.0], [0.3, -0.2, 25.0]]  # far above / below: unseen
  return maps, world2cam, intrinsics, points


def _project_np(points, world2cam, intrinsics):
  cam = points.astype(np.float64) @ world2cam[:3, :3].T.astype(np.float64) + world2cam[:3, 3]
  pix = cam @ intrinsics.T.astype(np.float64)
  return pix[:, :2] / np.maximum(pix[:, 2:3], 1e-8), cam[:, 2]


def _lift_naive(features, world2cam, intrinsics, points, weights=None):
  """Stacked, per-view numpy loop of the nearest-pixel mean, weighted by `weights` [V, N] when given (sum seen w f /
  sum seen w): (mean, count of the views that see each point)."""
  n_views, height, width, channels = features.shape
  weights = np.ones((n_views, len(points))) if weights is None else weights
  total = np.zeros((len(points), channels))
  count = np.zeros(len(points))
  weight_sum = np.zeros(len(points))
  for view in range(n_views):
    uv, depth = _project_np(points, world2cam[view], intrinsics[view])
    for index in range(len(points)):
      u, v = np.round(uv[index])  # numpy rounds half to even, like torch
      if 0 <= u < width and 0 <= v < height and depth[index] > 0:
        total[index] += weights[view, index] * features[view, int(v), int(u)]
        weight_sum[index] += weights[view, index]
        count[index] += 1
  mean = np.where(weight_sum[:, None] > 0, total / np.where(weight_sum > 0, weight_sum, 1)[:, None], 0.0)
  return mean, count


def _bilinear_np(image, u, v):
  """Independent bilinear sample with border clamping, pixel centres at integers."""
  height, width = image.shape[:2]
  u = min(max(u, 0.0), width - 1.0)
  v = min(max(v, 0.0), height - 1.0)
  result = 0.0
  for row in (int(np.floor(v)), int(np.floor(v)) + 1):
    for column in (int(np.floor(u)), int(np.floor(u)) + 1):
      weight = max(0.0, 1 - abs(u - column)) * max(0.0, 1 - abs(v - row))
      if weight > 0:
        result = result + weight * image[min(row, height - 1), min(column, width - 1)].astype(np.float64)
  return result


def _statistics_naive(points, images, features, world2cam, intrinsics, stride, depth_scale=0.0):
  """Per point: gather the observed views' samples, then numpy mean / population variance over them; with
  `depth_scale` s the last feature channel is a depth map D, replaced by exp(-((z - D) / s)^2)."""
  height, width = images.shape[1:3]
  channels = images.shape[-1] + features.shape[-1]
  stats = np.zeros((len(points), 2 * channels))
  n_views = np.zeros(len(points))
  for index in range(len(points)):
    samples = []
    for view in range(len(images)):
      uv, depth = _project_np(points[index:index + 1], world2cam[view], intrinsics[view])
      u, v = uv[0]
      if 0 <= u <= width - 1 and 0 <= v <= height - 1 and depth[0] > 0:
        sampled = _bilinear_np(features[view], u / stride, v / stride)
        if depth_scale:
          sampled[-1] = np.exp(-((depth[0] - sampled[-1]) / depth_scale) ** 2)
        samples.append(np.concatenate([_bilinear_np(images[view], u, v), sampled]))
    n_views[index] = len(samples)
    if samples:
      samples = np.stack(samples)
      stats[index] = np.concatenate([samples.mean(0), np.exp(-samples.var(0))])
  return stats, n_views


# ---------------------------------------------------------------------------------------------- lift_views


def test_lift_hand_placed_cameras_and_round_half_even():
  # Camera 0 at the origin looking down +z; camera 1 shifted 1 m along x. f = 1, c = 0, so u = x / z exactly.
  intrinsics = np.broadcast_to(np.eye(3, dtype=np.float32), (2, 3, 3))
  world2cam = np.broadcast_to(np.eye(4, dtype=np.float32), (2, 4, 4)).copy()
  world2cam[1, 0, 3] = -1.0  # camera 1 sits at x = +1
  height, width = 4, 6
  features = np.zeros((2, height, width, 2), np.float32)
  features[..., 0] = np.arange(height * width).reshape(height, width)  # pixel id
  features[1, ..., 0] += 100.0
  features[..., 1] = 1.0
  points = np.array([
      [2.5, 1.5, 1.0],    # cam0 u=2.5 -> 2, v=1.5 -> 2 (half to even); cam1 u=1.5 -> 2, v -> 2
      [3.5, 0.5, 1.0],    # cam0 u=3.5 -> 4, v=0.5 -> 0; cam1 u=2.5 -> 2, v -> 0
      [6.5, 1.0, 1.0],    # cam0 u=6.5 -> 6 = w: outside; cam1 u=5.5 -> 6: outside
      [0.5, -0.5, 1.0],   # cam0 u -> 0, v=-0.5 -> -0: inside (like torch); cam1 u=-0.5 -> 0: inside
      [1.0, 1.0, -2.0],   # behind both cameras
  ], np.float32)
  mean, count = lifting.lift_views(features, world2cam, intrinsics, points)
  pixel_id = lambda v, u: v * width + u
  np.testing.assert_array_equal(count, [2, 2, 0, 2, 0])
  expected = [(pixel_id(2, 2) + pixel_id(2, 2) + 100) / 2, (pixel_id(0, 4) + pixel_id(0, 2) + 100) / 2, 0.0,
              (pixel_id(0, 0) + pixel_id(0, 0) + 100) / 2, 0.0]
  np.testing.assert_allclose(mean[:, 0], expected)
  np.testing.assert_allclose(mean[:, 1], [1, 1, 0, 1, 0])
  # The same rule, view by view: camera 1 sees point 1 (u = 2.5 -> 2) and not point 2 (u = 5.5 -> 6 = w).
  seen = np.asarray(lifting.lifted_views(world2cam, intrinsics, points, (height, width)))
  np.testing.assert_array_equal(seen, [[True, True, False, True, False]] * 2)


@pytest.mark.parametrize('remat', [True, False])
def test_lift_streaming_equals_naive_loop(remat):
  features, world2cam, intrinsics, points = _scene(5, 12, 16, 4, 64, seed=1)
  points = points.reshape(4, 4, 4, 3)
  mean, count = lifting.lift_views(features, world2cam, intrinsics, points, remat=remat)
  want_mean, want_count = _lift_naive(features, world2cam, intrinsics, points.reshape(-1, 3))
  assert mean.shape == (4, 4, 4, 4) and count.shape == (4, 4, 4)
  np.testing.assert_array_equal(count.reshape(-1), want_count)
  np.testing.assert_allclose(mean.reshape(-1, 4), want_mean, rtol=1e-5, atol=1e-6)
  # The scene has unseen points (mean 0, count 0) and points seen by several views.
  assert want_count[0] == 0 and np.all(np.asarray(mean).reshape(-1, 4)[:3] == 0) and want_count.max() >= 3


def test_lift_permutation_invariant_bf16_and_gradient():
  features, world2cam, intrinsics, points = _scene(4, 10, 12, 3, 40, seed=2)
  mean, count = lifting.lift_views(features, world2cam, intrinsics, points)
  order = np.array([2, 0, 3, 1])
  mean_p, count_p = lifting.lift_views(features[order], world2cam[order], intrinsics[order], points)
  np.testing.assert_allclose(mean_p, mean, rtol=1e-6, atol=1e-6)
  np.testing.assert_array_equal(count_p, count)
  # bfloat16 features: output in bfloat16, sums in float32 (so only the input rounding shows).
  mean_bf16, _ = lifting.lift_views(features.astype(jnp.bfloat16), world2cam, intrinsics, points)
  assert mean_bf16.dtype == jnp.bfloat16
  np.testing.assert_allclose(np.asarray(mean_bf16, np.float32), mean, atol=3e-2)

  weights = np.random.default_rng(3).normal(size=mean.shape).astype(np.float32)
  loss = lambda f: jnp.sum(lifting.lift_views(f, world2cam, intrinsics, points)[0] * weights)
  check_grads(loss, (features,), order=1, modes=['rev'], eps=1e-2, atol=1e-3, rtol=1e-3)
  # Closed form: d loss / d features[view, v, u] = sum over points hitting that pixel of weights / count.
  grad = np.asarray(jax.grad(loss)(jnp.asarray(features)))
  want = np.zeros_like(features, dtype=np.float64)
  for view in range(4):
    uv, depth = _project_np(points, world2cam[view], intrinsics[view])
    for index in range(len(points)):
      u, v = np.round(uv[index])
      if 0 <= u < 12 and 0 <= v < 10 and depth[index] > 0:
        want[view, int(v), int(u)] += weights[index] / count[index]
  np.testing.assert_allclose(grad, want, rtol=1e-5, atol=1e-6)
  assert np.abs(want).sum() > 0


def test_lift_rejects_mismatched_views():
  features, world2cam, intrinsics, points = _scene(3, 8, 8, 2, 5)
  with pytest.raises(ValueError, match='world2cam must be'):
    lifting.lift_views(features, world2cam[:2], intrinsics, points)


def test_lift_view_weights_weighted_mean_and_gradient():
  features, world2cam, intrinsics, points = _scene(5, 12, 16, 3, 48, seed=4)
  rng = np.random.default_rng(5)
  weights = rng.uniform(0.05, 1.0, (5, 48)).astype(np.float32)
  weights[:, 10] = 0.0                          # a seen point whose every view has weight 0: mean 0
  mean, count = lifting.lift_views(features, world2cam, intrinsics, points, view_weights=weights)
  plain_mean, plain_count = lifting.lift_views(features, world2cam, intrinsics, points)
  np.testing.assert_array_equal(count, plain_count)
  np.testing.assert_array_equal(np.asarray(lifting.lifted_views(world2cam, intrinsics, points, (12, 16))).sum(0),
                                count)
  assert plain_count[10] > 0 and np.all(np.asarray(mean)[10] == 0)
  np.testing.assert_allclose(mean, _lift_naive(features, world2cam, intrinsics, points, weights)[0],
                             rtol=1e-5, atol=1e-6)
  # Equal weights give the plain mean, whatever their value; unequal ones do not.
  equal = lifting.lift_views(features, world2cam, intrinsics, points, view_weights=np.full((5, 48), 0.3))[0]
  np.testing.assert_allclose(equal, plain_mean, rtol=1e-5, atol=1e-6)
  assert np.abs(np.asarray(mean) - plain_mean)[count >= 2].max() > 1e-2
  # Shaped like the points, behind the views.
  grid_mean, _ = lifting.lift_views(features, world2cam, intrinsics, points.reshape(6, 8, 3),
                                    view_weights=weights.reshape(5, 6, 8))
  np.testing.assert_allclose(np.asarray(grid_mean).reshape(48, 3), mean, rtol=1e-6)
  with pytest.raises(ValueError, match='view_weights must be'):
    lifting.lift_views(features, world2cam, intrinsics, points, view_weights=weights[:4])
  # Gradient in the features: d / d f[view, pixel] = sum over points hitting it of g w / sum w.
  upstream = rng.normal(size=mean.shape).astype(np.float32)
  loss = lambda f: jnp.sum(lifting.lift_views(f, world2cam, intrinsics, points, view_weights=weights)[0]
                           * upstream)
  grad = np.asarray(jax.grad(loss)(jnp.asarray(features)))
  want = np.zeros_like(features, dtype=np.float64)
  hit = [[None] * len(points) for _ in range(5)]
  for view in range(5):
    uv, depth = _project_np(points, world2cam[view], intrinsics[view])
    for index in range(len(points)):
      u, v = np.round(uv[index])
      if 0 <= u < 16 and 0 <= v < 12 and depth[index] > 0:
        hit[view][index] = (int(v), int(u))
  for index in range(len(points)):
    total = sum(weights[view, index] for view in range(5) if hit[view][index] is not None)
    for view in range(5):
      if hit[view][index] is not None and total > 0:
        want[(view,) + hit[view][index]] += upstream[index] * weights[view, index] / total
  np.testing.assert_allclose(grad, want, rtol=1e-4, atol=1e-6)


# ------------------------------------------------------------------------------------------- view_transmittance

_LATTICE_LOWER = np.array([-2.0, -2.0, -2.0], np.float32)


def _camera_centres(world2cam):
  return np.stack([-w[:3, :3].T.astype(np.float64) @ w[:3, 3] for w in world2cam])


def test_transmittance_of_a_uniform_medium_closed_form():
  # Everywhere the same opacity a per cell: T = (1 - a)^((|p - c| - skip) / s), s the mean spacing.
  spacing = (0.2, 0.25, 0.15)
  alpha = np.full((21, 17, 28), 0.3, np.float32)          # spans [-2, 2] x [-2, 2] x [-2, 2.05]
  world2cam = np.stack([_look_at([0.3, -0.2, 0.1], [1.0, 1.0, 0.0]),
                        _look_at([-0.5, 0.4, -0.3], [0.0, 0.0, 0.0])]).astype(np.float32)
  points = np.random.default_rng(0).uniform(-1.5, 1.5, (4, 10, 3)).astype(np.float32)
  cell = sum(spacing) / 3
  distance = np.linalg.norm(points[None] - _camera_centres(world2cam)[:, None, None], axis=-1)
  for skip, steps in ((None, 32), (0.0, 5), (0.5, 1)):
    transmittance = lifting.view_transmittance(alpha, _LATTICE_LOWER, spacing, world2cam, points, n_steps=steps,
                                               skip=skip)
    assert transmittance.shape == (2, 4, 10)
    length = np.maximum(distance - (cell if skip is None else skip), 0.0)
    np.testing.assert_allclose(transmittance, 0.7 ** (length / cell), rtol=2e-5, atol=1e-7)
  # A camera outside the lattice: only the part of the segment inside the box [-2, 2] x [-2, 2] x [-2, 2.05]
  # attenuates. From (-5, 0.5, 0.3) to points on the line y = 0.5, z = 0.3: the segment enters at x = -2.
  outside = _look_at([-5.0, 0.5, 0.3], [0.0, 0.5, 0.3])[None].astype(np.float32)
  line = np.array([[-2.5, 0.5, 0.3], [-1.0, 0.5, 0.3], [1.7, 0.5, 0.3]], np.float32)
  transmittance = lifting.view_transmittance(alpha, _LATTICE_LOWER, spacing, outside, line, n_steps=3)
  inside = np.maximum(line[:, 0] - cell + 2.0, 0.0)
  np.testing.assert_allclose(transmittance[0], 0.7 ** (inside / cell), rtol=2e-5)
  assert float(transmittance[0, 0]) == 1.0


def test_transmittance_through_a_wall_hides_what_is_behind_it():
  # An opaque wall on the lattice plane x = 0 (alpha 0.999 there, 0 elsewhere; read trilinearly it spans one cell
  # on each side). A camera at x = -1.5 sees the points in front of the wall and the wall itself (the last cell
  # before the point is skipped) and not the points behind it; a camera behind the wall sees the reverse.
  spacing = (0.2, 0.2, 0.2)
  alpha = np.zeros((21, 21, 21), np.float32)
  alpha[10] = 0.999
  world2cam = np.stack([_look_at([-1.5, 0.3, 0.2], [1.0, 0.0, 0.0]),
                        _look_at([1.6, -0.2, -0.1], [-1.0, 0.0, 0.0])]).astype(np.float32)
  points = np.array([[-0.6, -0.4, 0.1], [-0.25, 0.5, -0.3], [0.0, 0.2, 0.0], [0.6, -0.4, 0.1], [1.2, 0.0, 0.5]],
                    np.float32)
  transmittance = np.asarray(lifting.view_transmittance(alpha, _LATTICE_LOWER, spacing, world2cam, points))
  np.testing.assert_array_equal(transmittance[0, :3], 1.0)       # in front of the wall and on it
  assert transmittance[0, 3:].max() < 1e-2                       # behind it: about 1 - 0.999 = e^-6.9
  np.testing.assert_array_equal(transmittance[1, 3:], 1.0)
  assert transmittance[1, :2].max() < 1e-2
  # Outside the lattice the space is empty: a camera far outside, a point on the far side of the wall.
  far = _look_at([-30.0, 0.0, 0.0], [0.0, 0.0, 0.0])[None].astype(np.float32)
  outside = lifting.view_transmittance(alpha, _LATTICE_LOWER, spacing, far, np.array([[-1.0, 0.0, 0.0],
                                                                                       [1.0, 0.0, 0.0]]))
  assert float(outside[0, 0]) == 1.0 and float(outside[0, 1]) < 1e-2


def test_transmittance_gradient_in_the_opacity():
  rng = np.random.default_rng(6)
  spacing = (0.5, 0.5, 0.5)
  alpha = rng.uniform(0.05, 0.6, (6, 6, 6)).astype(np.float32)
  lower = np.array([-1.25, -1.25, -1.25], np.float32)
  world2cam = np.stack([_look_at([-0.9, -0.8, -0.7], [1.0, 1.0, 1.0]),
                        _look_at([0.9, -0.6, 0.8], [0.0, 0.0, 0.0])]).astype(np.float32)
  points = rng.uniform(-0.9, 1.0, (7, 3)).astype(np.float32)
  upstream = rng.normal(size=(2, 7)).astype(np.float32)
  loss = lambda a: jnp.sum(lifting.view_transmittance(a, lower, spacing, world2cam, points, n_steps=9) * upstream)
  check_grads(loss, (jnp.asarray(alpha, jnp.float64) if jax.config.jax_enable_x64 else alpha,), order=1,
              modes=['rev'], eps=1e-3, atol=2e-3, rtol=2e-3)
  assert np.abs(np.asarray(jax.grad(loss)(alpha))).sum() > 0
  with pytest.raises(ValueError, match='n_steps=0'):
    lifting.view_transmittance(alpha, lower, spacing, world2cam, points, n_steps=0)


# ---------------------------------------------------------------------------------------------- view_statistics


def test_bilinear_sampling_by_hand():
  image = np.arange(12, dtype=np.float32).reshape(3, 4, 1) ** 2  # value at (row r, col c) = (4 r + c)^2
  uv = np.array([[1.25, 0.5], [0.0, 0.0], [3.0, 2.0], [2.5, 1.75], [3.9, -0.3]], np.float32)
  got = np.asarray(lifting.bilinear_sample(image, uv))[:, 0]
  value = lambda r, c: float(4 * r + c) ** 2
  want = [
      0.5 * (0.75 * value(0, 1) + 0.25 * value(0, 2)) + 0.5 * (0.75 * value(1, 1) + 0.25 * value(1, 2)),
      value(0, 0),
      value(2, 3),  # the last pixel centre exactly
      0.25 * (0.5 * value(1, 2) + 0.5 * value(1, 3)) + 0.75 * (0.5 * value(2, 2) + 0.5 * value(2, 3)),
      value(0, 3),  # outside: border clamp
  ]
  np.testing.assert_allclose(got, want, rtol=1e-6)


def test_view_statistics_by_hand():
  # Two cameras, f = 1, c = 0 at image resolution 4 x 6; features 2 x 3 at stride 2.
  intrinsics = np.broadcast_to(np.eye(3, dtype=np.float32), (2, 3, 3))
  world2cam = np.broadcast_to(np.eye(4, dtype=np.float32), (2, 4, 4)).copy()
  world2cam[1, 0, 3] = -1.0  # camera 1 at x = +1
  images = np.zeros((2, 4, 6, 3), np.float32)
  images[0] = 0.2
  images[1] = 0.6
  images[1, :, :, 2] = np.arange(6) / 10  # blue ramps with u in view 1
  features = np.zeros((2, 2, 3, 1), np.float32)
  features[0, :, :, 0] = [[0, 2, 4], [0, 2, 4]]  # = u_feature * 2
  features[1, :, :, 0] = 10.0
  points = np.array([[3.0, 1.0, 1.0],    # cam0 (3, 1); cam1 (2, 1)
                     [5.5, 1.0, 1.0],    # cam0 u = 5.5 > W - 1: only cam1 at (4.5, 1)
                     [0.0, 0.0, -1.0],   # behind both
                     [5.0, 3.0, 1.0]],   # cam0 exactly at (W - 1, H - 1): observed; cam1 (4, 3)
                    np.float32)
  stats, n_views = lifting.view_statistics(points, images, features, world2cam, intrinsics, 2)
  np.testing.assert_array_equal(n_views, [2, 1, 0, 2])
  # Point 0: rgb (0.2, 0.2, 0.2) and (0.6, 0.6, 0.2); feature cam0 at u_f = 1.5 -> 3, cam1 -> 10.
  rgb_a, rgb_b = np.array([0.2, 0.2, 0.2]), np.array([0.6, 0.6, 0.2])
  np.testing.assert_allclose(stats[0, :3], (rgb_a + rgb_b) / 2, rtol=1e-6)
  np.testing.assert_allclose(stats[0, 3], 6.5, rtol=1e-6)
  np.testing.assert_allclose(stats[0, 4:7], np.exp(-((rgb_a - rgb_b) / 2) ** 2), rtol=1e-6)
  np.testing.assert_allclose(stats[0, 7], np.exp(-3.5 ** 2), rtol=1e-5)
  # Point 1: one view, variance 0 -> exp(-0) = 1; blue at u = 4.5 is 0.45.
  np.testing.assert_allclose(stats[1], [0.6, 0.6, 0.45, 10.0, 1, 1, 1, 1], rtol=1e-5)
  np.testing.assert_array_equal(stats[2], 0.0)
  # Point 3: features cam0 at (2.5, 1.5) -> border-clamped 4, cam1 10; blue 0.2 and 0.4.
  np.testing.assert_allclose(stats[3, :4], [0.4, 0.4, 0.3, 7.0], rtol=1e-5)


@pytest.mark.parametrize('remat', [True, False])
def test_view_statistics_equal_naive_masked_loop(remat):
  stride = 4
  features, world2cam, intrinsics, points = _scene(6, 24, 32, 5, 48, seed=4, stride=stride)
  images = np.random.default_rng(5).uniform(size=(6, 24, 32, 3)).astype(np.float32)
  stats, n_views = lifting.view_statistics(points, images, features, world2cam, intrinsics, stride, remat=remat)
  want_stats, want_views = _statistics_naive(points, images, features, world2cam, intrinsics, stride)
  assert stats.shape == (48, 16) and stats.dtype == jnp.float32
  np.testing.assert_array_equal(n_views, want_views)
  np.testing.assert_allclose(stats, want_stats, rtol=2e-5, atol=2e-5)
  assert np.all(np.asarray(stats)[want_views == 0] == 0) and (want_views == 0).sum() >= 3
  assert (want_views == 1).sum() + (want_views >= 2).sum() > 30


def test_view_statistics_permutation_and_large_offset():
  stride = 2
  features, world2cam, intrinsics, points = _scene(5, 16, 20, 3, 30, seed=6, stride=stride)
  # A large common offset with a small spread: raw float32 sums of x and x^2 would lose the variance.
  features = (300.0 + 0.05 * features).astype(np.float32)
  images = np.random.default_rng(7).uniform(size=(5, 16, 20, 3)).astype(np.float32)
  stats, n_views = lifting.view_statistics(points, images, features, world2cam, intrinsics, stride)
  want_stats, _ = _statistics_naive(points, images, features, world2cam, intrinsics, stride)
  np.testing.assert_allclose(stats, want_stats, rtol=1e-4, atol=1e-4)
  order = np.array([4, 2, 0, 1, 3])
  stats_p, n_views_p = lifting.view_statistics(points, images[order], features[order], world2cam[order],
                                               intrinsics[order], stride)
  np.testing.assert_allclose(stats_p, stats, rtol=1e-5, atol=1e-5)
  np.testing.assert_array_equal(n_views_p, n_views)


def _statistics_stacked(points, images, features, world2cam, intrinsics, stride):
  """Differentiable naive version: stack every view's samples, then a two-pass masked mean / variance."""
  height, width = images.shape[1:3]
  values, masks = [], []
  for view in range(images.shape[0]):
    uv, depth = geometry.project_points(points, world2cam[view], intrinsics[view])
    masks.append((uv[:, 0] >= 0) & (uv[:, 0] <= width - 1) & (uv[:, 1] >= 0) & (uv[:, 1] <= height - 1)
                 & (depth > 0))
    values.append(jnp.concatenate([lifting.bilinear_sample(images[view], uv),
                                   lifting.bilinear_sample(features[view], uv / stride)], -1))
  values, masks = jnp.stack(values), jnp.stack(masks)[..., None].astype(jnp.float32)
  count = jnp.maximum(masks.sum(0), 1.0)
  mean = (values * masks).sum(0) / count
  var = (((values - mean) ** 2) * masks).sum(0) / count
  seen = masks.sum(0) > 0
  return jnp.concatenate([jnp.where(seen, mean, 0), jnp.where(seen, jnp.exp(-var), 0)], -1)


def test_view_statistics_gradients():
  stride = 2
  features, world2cam, intrinsics, points = _scene(4, 12, 16, 2, 20, seed=8, stride=stride)
  images = np.random.default_rng(9).uniform(size=(4, 12, 16, 3)).astype(np.float32)
  weights = np.random.default_rng(10).normal(size=(20, 10)).astype(np.float32)

  def loss(fn, pts, img, feat):
    stats = fn(pts, img, feat, world2cam, intrinsics, stride)
    stats = stats[0] if isinstance(stats, tuple) else stats
    return jnp.sum(stats * weights)

  streamed = lambda p, i, f: loss(lifting.view_statistics, p, i, f)
  stacked = lambda p, i, f: loss(_statistics_stacked, p, i, f)
  grads = jax.jit(jax.grad(streamed, argnums=(0, 1, 2)))(points, images, features)
  want = jax.jit(jax.grad(stacked, argnums=(0, 1, 2)))(points, images, features)
  for got, expected in zip(grads, want):
    assert np.all(np.isfinite(got)) and np.abs(expected).sum() > 0
    np.testing.assert_allclose(got, expected, rtol=1e-4, atol=1e-5)
  check_grads(jax.jit(lambda f: streamed(points, images, f)), (features,), order=1, modes=['rev'], eps=1e-2,
              atol=2e-2, rtol=2e-2)


def test_voxel_opacity_with_hand_density():
  stride = 2
  features, world2cam, intrinsics, points = _scene(3, 12, 16, 2, 24, seed=11, stride=stride)
  images = np.random.default_rng(12).uniform(size=(3, 12, 16, 3)).astype(np.float32)
  grid = points.reshape(2, 3, 4, 3)
  density_fn = lambda p, s: jnp.sum(s, axis=-1) + 0.1 * p[:, 0] ** 2
  alpha, n_views = lifting.voxel_opacity(density_fn, grid, images, features, world2cam, intrinsics, stride)
  stats, want_views = _statistics_naive(points, images, features, world2cam, intrinsics, stride)
  sigma = stats.sum(-1) + 0.1 * points[:, 0].astype(np.float64) ** 2
  assert alpha.shape == (2, 3, 4) and n_views.shape == (2, 3, 4)
  np.testing.assert_allclose(alpha.reshape(-1), 1 - np.exp(-sigma), rtol=1e-5, atol=1e-6)
  np.testing.assert_array_equal(n_views.reshape(-1), want_views)
  # Gradients are not stopped: they reach the feature maps.
  grad = jax.grad(lambda f: jnp.sum(lifting.voxel_opacity(density_fn, grid, images, f, world2cam, intrinsics,
                                                          stride)[0]))(features)
  assert np.all(np.isfinite(grad)) and np.abs(grad).sum() > 0


def test_view_statistics_rejects_uint8_images():
  features, world2cam, intrinsics, points = _scene(2, 8, 8, 2, 4)
  with pytest.raises(TypeError, match='divide uint8 images by 255'):
    lifting.view_statistics(points, np.zeros((2, 8, 8, 3), np.uint8), features, world2cam, intrinsics, 1)


# ---------------------------------------------------------------------------------------------- memory


def _temp_bytes(fn, *shapes):
  """Compiled scratch memory (temp_size: buffers the program allocates besides its arguments and outputs)."""
  return jax.jit(fn).lower(*shapes).compile().memory_analysis().temp_size_in_bytes


def test_lift_and_opacity_memory_does_not_grow_with_views():
  """Forward + backward compiled temp memory at V = 100 within 1.3x of V = 20, at the real grid and map sizes.

  temp_size is compared, not argument size: the V feature maps themselves (and their gradient) scale with V.
  """
  spec = jax.ShapeDtypeStruct
  points = spec((40, 40, 16, 3), jnp.float32)

  def lift_grad(remat):
    def loss(features, world2cam, intrinsics, pts):
      mean, count = lifting.lift_views(features, world2cam, intrinsics, pts, remat=remat)
      return jnp.sum(mean ** 2) + jnp.sum(count)
    return jax.value_and_grad(loss)

  def lift_temp(views, remat=True):
    return _temp_bytes(lift_grad(remat), spec((views, 60, 80, 256), jnp.float32), spec((views, 4, 4), jnp.float32),
                       spec((views, 3, 3), jnp.float32), points)

  assert lift_temp(100) <= 1.3 * lift_temp(20)
  # The measure does see per-view residuals: without the checkpointed body the backward stores them.
  assert lift_temp(100, remat=False) > 2 * lift_temp(20, remat=False)

  mlp = GeometryMLP(width=32, depth=2, color_width=16)
  params = jax.eval_shape(lambda: mlp.init(jax.random.key(0), jnp.zeros((1, 3)), jnp.zeros((1, 70)),
                                           jnp.zeros((1, 3))))['params']

  def opacity_loss(gmlp_params, images, features, world2cam, intrinsics, pts):
    density_fn = lambda p, s: mlp.apply({'params': gmlp_params}, p, s, None)[0]
    alpha, _ = lifting.voxel_opacity(density_fn, pts, images, features, world2cam, intrinsics, 4)
    return jnp.sum(alpha)

  def opacity_temp(views):
    return _temp_bytes(jax.value_and_grad(opacity_loss, argnums=(0, 2)), params,
                       spec((views, 240, 320, 3), jnp.float32), spec((views, 60, 80, 32), jnp.float32),
                       spec((views, 4, 4), jnp.float32), spec((views, 3, 3), jnp.float32), points)

  assert opacity_temp(100) <= 1.3 * opacity_temp(20)


def test_variance_scale_and_voxel_spacing_by_hand():
  stride = 2
  features, world2cam, intrinsics, points = _scene(3, 12, 16, 2, 24, seed=13, stride=stride)
  images = np.random.default_rng(14).uniform(size=(3, 12, 16, 3)).astype(np.float32)
  plain, n_views = lifting.view_statistics(points, images, features, world2cam, intrinsics, stride)
  scaled, _ = lifting.view_statistics(points, images, features, world2cam, intrinsics, stride, variance_scale=40.0)
  half = plain.shape[1] // 2
  seen = np.asarray(n_views) > 0
  # The means do not change; exp(-k var) = exp(-var)^k where some view sees the point, 0 where none does.
  np.testing.assert_allclose(scaled[:, :half], plain[:, :half], rtol=1e-6)
  np.testing.assert_allclose(np.asarray(scaled[:, half:])[seen], np.asarray(plain[:, half:])[seen] ** 40.0,
                             rtol=2e-4, atol=1e-7)
  np.testing.assert_array_equal(np.asarray(scaled)[~seen], 0.0)
  assert np.any(np.asarray(scaled[:, half:])[seen] < 0.9 * np.asarray(plain[:, half:])[seen])

  # A pair scales the colour channels and the feature channels apart: (k_rgb, k_features).
  pair, _ = lifting.view_statistics(points, images, features, world2cam, intrinsics, stride,
                                    variance_scale=(40.0, 1.0))
  np.testing.assert_allclose(pair[:, :half], plain[:, :half], rtol=1e-6)
  np.testing.assert_allclose(pair[:, half:half + 3], scaled[:, half:half + 3], rtol=1e-6, atol=1e-7)
  np.testing.assert_allclose(pair[:, half + 3:], plain[:, half + 3:], rtol=1e-6, atol=1e-7)

  density_fn = lambda p, s: jnp.sum(s, axis=-1)
  alpha, _ = lifting.voxel_opacity(density_fn, points, images, features, world2cam, intrinsics, stride,
                                   variance_scale=40.0, spacing=0.25)
  sigma = np.asarray(scaled, np.float64).sum(-1)
  np.testing.assert_allclose(alpha, 1 - np.exp(-0.25 * sigma), rtol=1e-5, atol=1e-6)


# ---------------------------------------------------------------------------------------------- variance contrast


def test_variance_contrast_by_hand_and_against_a_loop():
  floor = lifting.CONTRAST_FLOOR
  variance = np.array([0.5, 0.01, 0.2, 0.2, 0.0], np.float32)
  # radius 1: window minima 0.01, 0.01, 0.01, 0.0, 0.0
  want = (np.array([0.01, 0.01, 0.01, 0.0, 0.0]) + floor) / (variance.astype(np.float64) + floor)
  np.testing.assert_allclose(lifting.variance_contrast(jnp.asarray(variance), 1), want, rtol=1e-6)
  # radius 2 reaches the 0 from position 2 on, and the 0.01 from 0 and 1.
  want2 = (np.array([0.01, 0.01, 0.0, 0.0, 0.0]) + floor) / (variance.astype(np.float64) + floor)
  np.testing.assert_allclose(lifting.variance_contrast(jnp.asarray(variance), 2), want2, rtol=1e-6)
  rng = np.random.default_rng(3)
  grid = rng.exponential(0.01, (4, 5, 3)).astype(np.float32)
  for radius in (1, 2):
    got = np.asarray(lifting.variance_contrast(jnp.asarray(grid), radius))
    want = (window_min(grid, radius) + floor) / (grid + floor)
    np.testing.assert_allclose(got, want, rtol=1e-6)
    assert np.all((got > 0) & (got <= 1)) and got.reshape(-1)[np.argmin(grid)] == 1.0
  # Computed from the images alone: no gradient through it.
  grad = jax.grad(lambda v: jnp.sum(lifting.variance_contrast(v, 1)))(jnp.asarray(grid))
  assert np.all(np.asarray(grad) == 0)
  with pytest.raises(ValueError, match='radius >= 1'):
    lifting.variance_contrast(jnp.asarray(grid), 0)


def _rgb_variance_naive(points, images, world2cam, intrinsics):
  """Per point: the population variance of the observed views' bilinear RGB samples, averaged over R, G, B
  (None where no view sees the point)."""
  height, width = images.shape[1:3]
  out = []
  for point in points:
    samples = []
    for view in range(len(images)):
      uv, depth = _project_np(point[None], world2cam[view], intrinsics[view])
      u, v = uv[0]
      if 0 <= u <= width - 1 and 0 <= v <= height - 1 and depth[0] > 0:
        samples.append(_bilinear_np(images[view], u, v))
    out.append(np.stack(samples).var(0).mean() if samples else None)
  return out


@pytest.mark.parametrize('variance_scale', [1.0, (50.0, 1.0)])
def test_rgb_variance_reads_back_the_statistics(variance_scale):
  features, world2cam, intrinsics, points = _scene(3, 12, 16, 2, 24, seed=5, stride=2)
  images = np.random.default_rng(6).uniform(size=(3, 12, 16, 3)).astype(np.float32)
  stats, n_views = lifting.view_statistics(points, images, features, world2cam, intrinsics, 2,
                                           variance_scale=variance_scale)
  got = np.asarray(lifting.rgb_variance(stats, n_views, variance_scale))
  want = _rgb_variance_naive(points, images, world2cam, intrinsics)
  assert any(w is None for w in want) and sum(w is not None for w in want) > 10
  for g, w in zip(got, want):
    if w is None:
      assert g == 1.0                  # unseen: never a local minimum
    else:
      np.testing.assert_allclose(g, w, rtol=2e-3, atol=2e-6)


def test_voxel_opacity_with_the_variance_contrast():
  stride = 2
  features, world2cam, intrinsics, points = _scene(3, 12, 16, 2, 24, seed=11, stride=stride)
  images = np.random.default_rng(12).uniform(size=(3, 12, 16, 3)).astype(np.float32)
  grid = points.reshape(2, 3, 4, 3)
  seen_before = lambda p, s: 5.0 * s[:, -1]
  alpha, _ = lifting.voxel_opacity(seen_before, grid, images, features, world2cam, intrinsics, stride,
                                   contrast_radius=1)
  variance = np.array([1.0 if w is None else w for w in _rgb_variance_naive(points, images, world2cam,
                                                                            intrinsics)]).reshape(2, 3, 4)
  contrast = (window_min(variance, 1) + lifting.CONTRAST_FLOOR) / (variance + lifting.CONTRAST_FLOOR)
  np.testing.assert_allclose(alpha, 1 - np.exp(-5.0 * contrast), rtol=2e-3, atol=1e-6)
  # The other channels are the statistics as before.
  widths = []
  lifting.voxel_opacity(lambda p, s: widths.append(s.shape[-1]) or s[:, 0], grid, images, features, world2cam,
                        intrinsics, stride, contrast_radius=1)
  assert widths == [2 * (3 + 2) + 1]
  with pytest.raises(ValueError, match='voxel grid'):
    lifting.voxel_opacity(seen_before, points, images, features, world2cam, intrinsics, stride, contrast_radius=1)


def test_scalar_trilinear_equals_the_general_sampler_and_its_gradient():
  """The one-channel sampler of the views' transmittance (a zero-padded lattice, clamped coordinates) against
  `trilinear_sample_zeros` (tested by hand above): inside, over the last cell, beyond on every side, at the
  lattice points and on the lattice's far planes; the gradients on the lattice likewise."""
  rng = np.random.default_rng(8)
  grid = rng.uniform(0.0, 2.0, (5, 4, 3)).astype(np.float32)
  coords = np.concatenate([rng.uniform(-2.5, 7.0, (300, 3)) * [1.0, 0.8, 0.6],
                           np.array([[0, 0, 0], [4, 3, 2], [4, 0, 1], [2, 3, 2], [4.5, 1, 1], [-0.5, -0.5, 2]])]
                          ).astype(np.float32)
  want = lifting.trilinear_sample_zeros(jnp.asarray(grid)[..., None], jnp.asarray(coords))[:, 0]
  got = lifting._trilinear_scalar_zeros(jnp.asarray(grid), jnp.asarray(coords))  # pylint: disable=protected-access
  np.testing.assert_allclose(got, want, rtol=1e-6, atol=1e-6)
  assert np.count_nonzero(np.asarray(want) == 0) > 10 and np.count_nonzero(np.asarray(want)) > 100
  upstream = rng.normal(size=len(coords)).astype(np.float32)
  grad_want = jax.grad(lambda g: jnp.sum(lifting.trilinear_sample_zeros(g[..., None], coords)[:, 0] * upstream))(
      jnp.asarray(grid))
  grad_got = jax.grad(lambda g: jnp.sum(
      lifting._trilinear_scalar_zeros(g, coords) * upstream))(jnp.asarray(grid))  # pylint: disable=protected-access
  np.testing.assert_allclose(grad_got, grad_want, rtol=1e-5, atol=1e-5)


def test_trilinear_sample_zeros_by_hand():
  """A lattice of an affine function is reproduced exactly inside; corners outside count 0, so the value fades over
  the last cell and is 0 a cell beyond; the gradient on the lattice is the trilinear weights."""
  sizes = (4, 5, 3)
  i, j, k = np.meshgrid(*[np.arange(n, dtype=np.float32) for n in sizes], indexing='ij')
  grid = np.stack([1.0 + 2.0 * i - 0.5 * j + 3.0 * k, -i + k], axis=-1).astype(np.float32)
  rng = np.random.default_rng(0)
  coords = rng.uniform(0.0, 1.0, size=(50, 3)) * (np.asarray(sizes) - 1)
  got = np.asarray(lifting.trilinear_sample_zeros(jnp.asarray(grid), jnp.asarray(coords, jnp.float32)))
  want = np.stack([1.0 + 2.0 * coords[:, 0] - 0.5 * coords[:, 1] + 3.0 * coords[:, 2],
                   -coords[:, 0] + coords[:, 2]], axis=-1)
  np.testing.assert_allclose(got, want, rtol=1e-5, atol=1e-5)
  # Lattice points: exact values.
  index = np.array([[0, 0, 0], [3, 4, 2], [1, 2, 1]], np.float32)
  np.testing.assert_array_equal(
      np.asarray(lifting.trilinear_sample_zeros(jnp.asarray(grid), jnp.asarray(index))),
      grid[tuple(index.astype(int).T)])
  # A quarter cell before the first plane keeps 3/4 of it; a cell beyond the lattice is 0 on any axis.
  edge = np.array([[-0.25, 2.0, 1.0], [1.0, 4.5, 1.0], [-1.0, 2.0, 1.0], [1.0, 2.0, 3.0], [9.0, -7.0, 1.0]],
                  np.float32)
  got = np.asarray(lifting.trilinear_sample_zeros(jnp.asarray(grid), jnp.asarray(edge)))
  np.testing.assert_allclose(got[0], 0.75 * grid[0, 2, 1], rtol=1e-6)
  np.testing.assert_allclose(got[1], 0.5 * grid[1, 4, 1], rtol=1e-6)
  np.testing.assert_array_equal(got[2:], 0.0)
  # d(sum of one sample)/d(grid) = its eight trilinear weights (summing to 1 inside).
  point = jnp.asarray([[1.25, 2.5, 0.75]], jnp.float32)
  weights = jax.grad(lambda g: jnp.sum(lifting.trilinear_sample_zeros(g, point)[:, 0]))(jnp.asarray(grid))
  weights = np.asarray(weights)[..., 0]
  assert weights[1, 2, 0] == pytest.approx(0.75 * 0.5 * 0.25)
  assert weights[2, 3, 1] == pytest.approx(0.25 * 0.5 * 0.75)
  assert np.count_nonzero(weights) == 8 and weights.sum() == pytest.approx(1.0)


# ------------------------------------------------------------------------------- direction_weighted_colors


def _weighted_colors_naive(points, directions, images, world2cam, intrinsics, sharpness):
  """Per point: the observed views' bilinear colours weighted by exp(k (cos - 1)), in float64."""
  height, width = images.shape[1:3]
  colors, counts = np.zeros((len(points), 3)), np.zeros(len(points))
  for index in range(len(points)):
    ray = directions[index] / np.linalg.norm(directions[index])
    total, weights = np.zeros(3), 0.0
    for view in range(len(images)):
      uv, depth = _project_np(points[index:index + 1], world2cam[view], intrinsics[view])
      u, v = uv[0]
      if 0 <= u <= width - 1 and 0 <= v <= height - 1 and depth[0] > 0:
        centre = -world2cam[view, :3, :3].T.astype(np.float64) @ world2cam[view, :3, 3]
        seen = points[index] - centre
        weight = np.exp(sharpness * (ray @ seen / np.linalg.norm(seen) - 1.0))
        total += weight * _bilinear_np(images[view], u, v)
        weights += weight
        counts[index] += 1
    if weights > 0:
      colors[index] = total / weights
  return colors, counts


def test_direction_weighted_colors_by_hand():
  # Camera 0 at the origin, camera 1 at x = +1, both looking down +z; f = 1, c = 0; constant colours per view.
  intrinsics = np.broadcast_to(np.eye(3, dtype=np.float32), (2, 3, 3))
  world2cam = np.broadcast_to(np.eye(4, dtype=np.float32), (2, 4, 4)).copy()
  world2cam[1, 0, 3] = -1.0
  images = np.zeros((2, 4, 6, 3), np.float32)
  images[0], images[1] = 0.2, 0.6
  points = np.array([[1.0, 1.0, 1.0],     # seen by both: from cam0 along (1, 1, 1), from cam1 along (0, 1, 1)
                     [0.0, 0.0, -1.0]],   # behind both
                    np.float32)
  ray = np.array([1.0, 1.0, 1.0], np.float32)  # the rendered ray looks along camera 0's line of sight
  cos1 = 2.0 / (np.sqrt(3.0) * np.sqrt(2.0))
  for k in (0.0, 1.0, 7.0):
    colors, count = lifting.direction_weighted_colors(points, ray, images, world2cam, intrinsics, k)
    w0, w1 = 1.0, np.exp(k * (cos1 - 1.0))
    np.testing.assert_allclose(colors[0], (0.2 * w0 + 0.6 * w1) / (w0 + w1), rtol=1e-6)
    np.testing.assert_array_equal(colors[1], 0.0)
    np.testing.assert_array_equal(count, [2, 0])
  # k = 0 is the plain mean of view_statistics.
  features = np.zeros((2, 4, 6, 1), np.float32)
  stats, _ = lifting.view_statistics(points, images, features, world2cam, intrinsics, 1)
  colors, _ = lifting.direction_weighted_colors(points, ray, images, world2cam, intrinsics, 0.0)
  np.testing.assert_allclose(colors, stats[:, :3], rtol=1e-6)
  # A sharpness far beyond float32's exp range keeps the best-aligned view's colour, finite.
  colors, _ = lifting.direction_weighted_colors(points, ray, images, world2cam, intrinsics, 1e4)
  np.testing.assert_allclose(colors[0], [0.2, 0.2, 0.2], rtol=1e-6)
  with pytest.raises(ValueError, match='sharpness must be >= 0'):
    lifting.direction_weighted_colors(points, ray, images, world2cam, intrinsics, -1.0)


@pytest.mark.parametrize('remat', [True, False])
def test_direction_weighted_colors_equal_naive_loop_and_gradient(remat):
  _, world2cam, intrinsics, points = _scene(6, 24, 32, 1, 40, seed=7)
  images = np.random.default_rng(8).uniform(size=(6, 24, 32, 3)).astype(np.float32)
  directions = np.random.default_rng(9).normal(size=(40, 3)).astype(np.float32)
  fn = jax.jit(lambda im: lifting.direction_weighted_colors(points, directions, im, world2cam, intrinsics, 6.0,
                                                            remat=remat))
  colors, count = fn(images)
  want, want_count = _weighted_colors_naive(points, directions, images, world2cam, intrinsics, 6.0)
  np.testing.assert_array_equal(count, want_count)
  np.testing.assert_allclose(colors, want, rtol=1e-5, atol=1e-6)
  assert (want_count == 0).sum() >= 3 and (want_count >= 2).sum() > 20
  # The colours are linear in the images: the gradient of their sum is the weight of each view's samples.
  check_grads(lambda im: fn(im)[0], (images,), order=1, modes=['rev'], atol=1e-2, rtol=1e-2)
  grad = jax.grad(lambda im: jnp.sum(fn(im)[0]))(images)
  np.testing.assert_allclose(np.sum(grad), 3 * (want_count > 0).sum(), rtol=1e-4)


def _patch_naive(images, radius, step):
  """Pixel by pixel: the RGB at (row + dy step, column + dx step), indices clamped into the image, the offset
  (0, 0) first, then the others row by row."""
  n_views, height, width, _ = images.shape
  offsets = [(0, 0)] + [(dy, dx) for dy in range(-radius, radius + 1) for dx in range(-radius, radius + 1)
                        if (dy, dx) != (0, 0)]
  out = np.zeros((n_views, height, width, 3 * len(offsets)), images.dtype)
  for view in range(n_views):
    for row in range(height):
      for column in range(width):
        for index, (dy, dx) in enumerate(offsets):
          r = min(max(row + dy * step, 0), height - 1)
          c = min(max(column + dx * step, 0), width - 1)
          out[view, row, column, 3 * index:3 * index + 3] = images[view, r, c]
  return out


@pytest.mark.parametrize('radius, step', [(1, 1), (1, 2), (2, 1)])
def test_patch_colors_against_a_pixel_loop(radius, step):
  images = np.random.default_rng(radius * 10 + step).uniform(size=(2, 5, 7, 3)).astype(np.float32)
  got = np.asarray(lifting.patch_colors(jnp.asarray(images), radius, step))
  assert got.shape == (2, 5, 7, lifting.patch_channels(radius))
  np.testing.assert_array_equal(got, _patch_naive(images, radius, step))
  np.testing.assert_array_equal(got[..., :3], images)          # the pixel's own colour first
  # By hand, one pixel of a 1-view id image at radius 1, step 2: (row 1, column 0) reads rows -1 -> 0, 1, 3 and
  # columns -2 -> 0, 0, 2.
  ids = np.arange(5 * 7, dtype=np.float32).reshape(1, 5, 7, 1).repeat(3, -1)
  patch = np.asarray(lifting.patch_colors(jnp.asarray(ids), 1, 2))[0, 1, 0, ::3]
  np.testing.assert_array_equal(patch, [7, 0, 0, 2, 7, 9, 21, 21, 23])
  np.testing.assert_array_equal(lifting.patch_colors(jnp.asarray(images), 0), images)
  with pytest.raises(ValueError, match='patch_radius'):
    lifting.patch_colors(jnp.asarray(images), -1)
  with pytest.raises(ValueError, match='patch_step'):
    lifting.patch_colors(jnp.asarray(images), 1, 0)


@pytest.mark.parametrize('remat', [True, False])
def test_view_statistics_of_patch_colours_equal_the_naive_loop(remat):
  """Patch colours in the place of the images: the mean and exp(-k var) of every patch channel over the views
  that observe the point, the colour k for all of them; the colour read back, the direction-weighted colour and
  the colour variance are the pixel's own."""
  stride = 4
  features, world2cam, intrinsics, points = _scene(6, 24, 32, 5, 48, seed=4, stride=stride)
  images = np.random.default_rng(5).uniform(size=(6, 24, 32, 3)).astype(np.float32)
  patches = _patch_naive(images, 1, 2)
  k_rgb, k_features = 3.0, 0.5
  stats, n_views = lifting.view_statistics(points, jnp.asarray(patches), features, world2cam, intrinsics, stride,
                                           variance_scale=(k_rgb, k_features), remat=remat)
  want, want_views = _statistics_naive(points, patches, features, world2cam, intrinsics, stride)
  width = lifting.statistics_width(5, color_channels=27)
  assert stats.shape == (48, width) == (48, 2 * (27 + 5))
  np.testing.assert_array_equal(n_views, want_views)
  half = width // 2
  np.testing.assert_allclose(stats[:, :half], want[:, :half], rtol=2e-5, atol=2e-5)
  scale = np.concatenate([np.full(27, k_rgb), np.full(5, k_features)])
  seen = want_views > 0
  want_spread = np.where(seen[:, None], want[:, half:] ** scale, 0.0)     # exp(-var)^k = exp(-k var)
  np.testing.assert_allclose(stats[:, half:], want_spread, rtol=2e-5, atol=2e-5)
  plain, _ = lifting.view_statistics(points, jnp.asarray(images), features, world2cam, intrinsics, stride,
                                     variance_scale=(k_rgb, k_features), remat=remat)
  np.testing.assert_allclose(stats[:, :3], plain[:, :3], rtol=1e-5, atol=1e-6)
  np.testing.assert_allclose(lifting.rgb_variance(stats, n_views, (k_rgb, k_features)),
                             lifting.rgb_variance(plain, n_views, (k_rgb, k_features)), rtol=1e-4, atol=1e-6)
  directions = np.random.default_rng(9).normal(size=(48, 3)).astype(np.float32)
  colors, _ = lifting.direction_weighted_colors(points, directions, jnp.asarray(patches), world2cam, intrinsics,
                                                6.0, remat=remat)
  want_colors, _ = lifting.direction_weighted_colors(points, directions, jnp.asarray(images), world2cam,
                                                     intrinsics, 6.0, remat=remat)
  np.testing.assert_allclose(colors, want_colors, rtol=1e-5, atol=1e-6)
  with pytest.raises(ValueError, match=r'patch_colors'):
    lifting.view_statistics(points, jnp.asarray(patches[..., :4]), features, world2cam, intrinsics, stride)


@pytest.mark.parametrize('remat', [True, False])
def test_view_statistics_and_colors_equal_the_two_scans(remat):
  # The fused scan (one projection per point and view) gives both functions' values and their gradients.
  stride = 2
  features, world2cam, intrinsics, points = _scene(5, 24, 32, 4, 50, seed=11, stride=stride)
  images = np.random.default_rng(12).uniform(size=(5, 24, 32, 3)).astype(np.float32)
  directions = np.random.default_rng(13).normal(size=(50, 3)).astype(np.float32)
  k, scale = 9.0, (30.0, 2.0)
  weights_stats = np.random.default_rng(14).normal(size=(50, 2 * 7)).astype(np.float32)
  weights_colors = np.random.default_rng(15).normal(size=(50, 3)).astype(np.float32)

  def fused(im, f):
    stats, n_views, colors = lifting.view_statistics_and_colors(points, directions, im, f, world2cam, intrinsics,
                                                                stride, k, variance_scale=scale, remat=remat)
    return stats, n_views, colors

  def apart(im, f):
    stats, n_views = lifting.view_statistics(points, im, f, world2cam, intrinsics, stride, variance_scale=scale,
                                             remat=remat)
    colors, color_views = lifting.direction_weighted_colors(points, directions, im, world2cam, intrinsics, k,
                                                            remat=remat)
    np.testing.assert_array_equal(n_views, color_views)
    return stats, n_views, colors

  got, want = jax.jit(fused)(images, features), apart(images, features)
  np.testing.assert_allclose(got[0], want[0], rtol=1e-6, atol=1e-7)
  np.testing.assert_array_equal(got[1], want[1])
  np.testing.assert_allclose(got[2], want[2], rtol=1e-6, atol=1e-7)
  assert (want[1] == 0).sum() >= 3 and (want[1] >= 2).sum() > 20
  colors_naive, _ = _weighted_colors_naive(points, directions, images, world2cam, intrinsics, k)
  np.testing.assert_allclose(got[2], colors_naive, rtol=1e-5, atol=1e-6)

  def loss(fn, im, f):
    stats, _, colors = fn(im, f)
    return jnp.sum(stats * weights_stats) + jnp.sum(colors * weights_colors)

  got_grads = jax.grad(lambda im, f: loss(fused, im, f), argnums=(0, 1))(images, features)
  want_grads = jax.grad(lambda im, f: loss(apart, im, f), argnums=(0, 1))(images, features)
  for g, w in zip(got_grads, want_grads):
    assert np.abs(w).max() > 0
    np.testing.assert_allclose(g, w, rtol=1e-5, atol=1e-6)


# ------------------------------------------------------------------------------------------------ view depth


def _depth_scene():
  """`_scene` whose last feature channel is a depth map of 1-4 m (the views stand 2.5 m from the origin)."""
  stride = 4
  features, world2cam, intrinsics, points = _scene(5, 24, 32, 4, 40, seed=7, stride=stride)
  features[..., -1] = np.random.default_rng(8).uniform(1.0, 4.0, features.shape[:-1])
  images = np.random.default_rng(9).uniform(size=(5, 24, 32, 3)).astype(np.float32)
  return images, features, world2cam, intrinsics, points, stride


@pytest.mark.parametrize('remat', [True, False])
def test_view_depth_agreement_replaces_the_depth_channel(remat):
  images, features, world2cam, intrinsics, points, stride = _depth_scene()
  stats, n_views = lifting.view_statistics(points, images, features, world2cam, intrinsics, stride,
                                           variance_scale=(1.0, 1.0, 0.5), remat=remat)
  want, want_views = _statistics_naive(points, images, features, world2cam, intrinsics, stride, depth_scale=0.5)
  np.testing.assert_array_equal(n_views, want_views)
  np.testing.assert_allclose(stats, want, rtol=2e-5, atol=2e-5)
  # The other channels are those without the view depth; the agreement spans (0, 1) at the observed points.
  plain, _ = lifting.view_statistics(points, images, features, world2cam, intrinsics, stride)
  channels = 3 + features.shape[-1]
  keep = [c for c in range(2 * channels) if c not in (channels - 1, 2 * channels - 1)]
  np.testing.assert_allclose(np.asarray(stats)[:, keep], np.asarray(plain)[:, keep], rtol=1e-6, atol=1e-6)
  agreement = np.asarray(stats)[want_views > 0, channels - 1]
  assert agreement.min() < 0.2 and agreement.max() > 0.5 and np.all((agreement > 0) & (agreement <= 1))
  with pytest.raises(ValueError, match='view depth scale must be > 0'):
    lifting.view_statistics(points, images, features, world2cam, intrinsics, stride, variance_scale=(1, 1, 0))


def test_view_depth_agreement_by_hand_and_its_gradient():
  # One camera at the origin looking down +z, a constant depth map of 2 m: a point at z = 2 agrees fully, at
  # z = 2.5 (s = 0.5 off) exp(-1); d/dD of exp(-((z - D) / s)^2) = 2 (z - D) / s^2 exp(-((z - D) / s)^2).
  world2cam = np.eye(4, dtype=np.float32)[None]
  intrinsics = np.array([[[10.0, 0, 3.5], [0, 10.0, 3.5], [0, 0, 1]]], np.float32)
  images = np.full((1, 8, 8, 3), 0.5, np.float32)
  points = np.array([[0.0, 0.0, 2.0], [0.0, 0.0, 2.5], [0.1, -0.1, 1.0]], np.float32)

  def agreement(depth_value):
    features = jnp.full((1, 8, 8, 1), depth_value, jnp.float32)
    stats, _ = lifting.view_statistics(points, images, features, world2cam, intrinsics, 1.0,
                                       variance_scale=(1.0, 1.0, 0.5))
    return stats[:, 3]

  np.testing.assert_allclose(agreement(2.0), [1.0, np.exp(-1.0), np.exp(-4.0)], rtol=1e-6)
  grad = jax.jacobian(agreement)(2.0)
  np.testing.assert_allclose(grad, [0.0, 2 * 0.5 / 0.25 * np.exp(-1.0), 2 * -1.0 / 0.25 * np.exp(-4.0)],
                             rtol=1e-5, atol=1e-7)


def test_view_depth_error_against_a_loop():
  images, features, world2cam, intrinsics, points, stride = _depth_scene()
  depth_maps = features[..., -1]
  error, n_views = lifting.view_depth_error(points, depth_maps, world2cam, intrinsics, images.shape[1:3], stride)
  height, width = images.shape[1:3]
  for index, point in enumerate(points):
    errors = []
    for view in range(len(images)):
      uv, depth = _project_np(point[None], world2cam[view], intrinsics[view])
      u, v = uv[0]
      if 0 <= u <= width - 1 and 0 <= v <= height - 1 and depth[0] > 0:
        errors.append(abs(_bilinear_np(depth_maps[view][..., None], u / stride, v / stride)[0] - depth[0]))
    assert n_views[index] == len(errors)
    np.testing.assert_allclose(error[index], np.mean(errors) if errors else 0.0, rtol=1e-5, atol=1e-5)
  assert np.sum(np.asarray(n_views) == 0) >= 3 and np.sum(np.asarray(n_views) >= 2) > 20
