"""Rendering: closed forms of compositing, the sampling / ray-drawing rules, and scenes solvable by hand."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax.test_util import check_grads

from nerfdet_jax import lifting
from nerfdet_jax import rendering
from nerfdet_jax.models.gmlp import GeometryMLP
from tests.helpers import look_at
from tests.helpers import window_min


def _look_at32(eye, target):
  return look_at(eye, target, np.float32)


def _intrinsics(height, width, focal_scale=0.9):
  focal = focal_scale * width
  return np.array([[focal, 0, (width - 1) / 2], [0, focal, (height - 1) / 2], [0, 0, 1]], np.float32)


def _sources(n_views=4, height=24, width=32, channels=4, stride=4, seed=0):
  """Source cameras on a circle around the origin, looking at it, with random images and feature maps."""
  rng = np.random.default_rng(seed)
  world2cam = np.stack([_look_at32([3 * np.cos(a), 3 * np.sin(a), 0.8], [0, 0, 0.3])
                        for a in np.linspace(0, 2 * np.pi, n_views, endpoint=False) + 0.3])
  intrinsics = np.broadcast_to(_intrinsics(height, width), (n_views, 3, 3)).copy()
  images = rng.uniform(size=(n_views, height, width, 3)).astype(np.float32)
  features = rng.normal(size=(n_views, height // stride, width // stride, channels)).astype(np.float32)
  return images, features, world2cam, intrinsics, stride


def _observing_views_np(points, world2cam, intrinsics, height, width):
  """Independent count of the views that observe each point (inbound at image resolution, in front)."""
  count = np.zeros(len(points), int)
  for view in range(len(world2cam)):
    cam = points.astype(np.float64) @ world2cam[view, :3, :3].T + world2cam[view, :3, 3]
    pix = cam @ intrinsics[view].T.astype(np.float64)
    uv = pix[:, :2] / np.maximum(pix[:, 2:3], 1e-8)
    count += ((uv[:, 0] >= 0) & (uv[:, 0] <= width - 1) & (uv[:, 1] >= 0) & (uv[:, 1] <= height - 1)
              & (cam[:, 2] > 0))
  return count


# ---------------------------------------------------------------------------------------------- encoding


def test_positional_encoding_layout():
  x = np.array([[0.3, -1.1]], np.float32)
  a, b = x[0]
  want = [a, b, np.sin(a), np.sin(b), np.sin(2 * a), np.sin(2 * b), np.sin(4 * a), np.sin(4 * b),
          np.cos(a), np.cos(b), np.cos(2 * a), np.cos(2 * b), np.cos(4 * a), np.cos(4 * b)]
  np.testing.assert_allclose(rendering.positional_encoding(x, 3)[0], want, rtol=1e-6)
  assert rendering.positional_encoding(np.zeros((4, 7, 3), np.float32), 10).shape == (4, 7, 63)
  np.testing.assert_array_equal(rendering.positional_encoding(x, 0), x)


# ---------------------------------------------------------------------------------------------- compositing


def _render_np(sigma, rgb, t):
  """The original's formula with cumprod, float64."""
  alpha = 1 - np.exp(-np.asarray(sigma, np.float64))
  transmittance = np.concatenate([[1.0], np.cumprod(1 - alpha + 1e-10)[:-1]])
  weights = alpha * transmittance
  depth = np.clip((weights * t).sum() / (weights.sum() + 1e-8), t.min(), t.max())
  return (weights[:, None] * rgb).sum(0), depth, weights


def test_volume_render_closed_forms():
  t = np.linspace(0.5, 4.0, 8).astype(np.float32)
  rgb = np.random.default_rng(0).uniform(size=(8, 3)).astype(np.float32)
  # Nothing on the ray: black, transparent, depth finite inside [t_min, t_max].
  empty = rendering.volume_render(np.zeros(8, np.float32), rgb, t)
  np.testing.assert_array_equal(empty['rgb'], 0.0)
  assert float(empty['opacity']) == 0.0 and 0.5 <= float(empty['depth']) <= 4.0
  # Opaque at the first sample: its colour and depth.
  sigma = np.full(8, 3.0, np.float32)
  sigma[0] = 1e4
  hit = rendering.volume_render(sigma, rgb, t)
  np.testing.assert_allclose(hit['rgb'], rgb[0], rtol=1e-6)
  np.testing.assert_allclose(hit['depth'], 0.5, rtol=1e-6)
  np.testing.assert_allclose(hit['opacity'], 1.0, rtol=1e-6)
  # Two samples by hand.
  s1, s2, t2 = 0.7, 1.9, np.array([1.0, 3.0], np.float32)
  a1, a2 = 1 - np.exp(-s1), 1 - np.exp(-s2)
  w1, w2 = a1, a2 * (1 - a1 + 1e-10)
  two = rendering.volume_render(np.array([s1, s2], np.float32), rgb[:2], t2)
  np.testing.assert_allclose(two['weights'], [w1, w2], rtol=1e-6)
  np.testing.assert_allclose(two['rgb'], w1 * rgb[0] + w2 * rgb[1], rtol=1e-6)
  np.testing.assert_allclose(two['opacity'], w1 + w2, rtol=1e-6)
  np.testing.assert_allclose(two['depth'], (w1 * 1.0 + w2 * 3.0) / (w1 + w2 + 1e-8), rtol=1e-6)
  # Random densities against the original's cumprod formula.
  sigma = np.random.default_rng(1).exponential(0.3, 8).astype(np.float32)
  out = rendering.volume_render(sigma, rgb, t)
  want_rgb, want_depth, want_weights = _render_np(sigma, rgb, t)
  np.testing.assert_allclose(out['weights'], want_weights, rtol=1e-5, atol=1e-7)
  np.testing.assert_allclose(out['rgb'], want_rgb, rtol=1e-5)
  np.testing.assert_allclose(out['depth'], want_depth, rtol=1e-5)
  # The median depth: the first sample whose cumulative weight reaches half the opacity (numpy by hand).
  cumulative = np.cumsum(want_weights)
  assert float(out['median_depth']) == t[np.nonzero(cumulative >= 0.5 * cumulative[-1])[0][0]]
  assert float(empty['median_depth']) == 0.5 and float(hit['median_depth']) == 0.5


def test_volume_render_median_depth_of_two_surfaces():
  """Weight split between two walls: the expected depth lies between them, the median on the heavier one."""
  t = np.linspace(1.0, 5.0, 9).astype(np.float32)                    # step 0.5
  rgb = np.zeros((9, 3), np.float32)
  # A half-transparent wall at t = 2 (alpha 0.4 with delta 1) in front of an opaque one at t = 4.
  sigma = np.zeros(9, np.float32)
  sigma[2], sigma[6] = -np.log(0.6), 1e4
  out = rendering.volume_render(sigma, rgb, t)
  np.testing.assert_allclose(np.asarray(out['weights'])[[2, 6]], [0.4, 0.6], rtol=1e-6)
  np.testing.assert_allclose(out['depth'], 0.4 * 2.0 + 0.6 * 4.0, rtol=1e-6)      # 3.2 m: no surface there
  assert float(out['median_depth']) == 4.0
  # The front wall more opaque (alpha 0.7): the median moves onto it, the mean to 0.7 * 2 + 0.3 * 4 = 2.6 m.
  sigma[2] = -np.log(0.3)
  out = rendering.volume_render(sigma, rgb, t)
  np.testing.assert_allclose(out['depth'], 2.6, rtol=1e-6)
  assert float(out['median_depth']) == 2.0
  # Clamped into the given bounds like the expected depth.
  bounded = rendering.volume_render(sigma, rgb, t, depth_bounds=(2.5, 5.0))
  assert float(bounded['median_depth']) == 2.5


@pytest.mark.parametrize('case', ['zero', 'first_1e4', 'all_1e30', 'all_1e4'])
def test_volume_render_gradients_finite_at_extreme_densities(case):
  t = np.linspace(0.2, 8.0, 64).astype(np.float32)
  sigma = {'zero': np.zeros(64), 'first_1e4': np.r_[1e4, np.zeros(63)], 'all_1e30': np.full(64, 1e30),
           'all_1e4': np.full(64, 1e4)}[case].astype(np.float32)
  rgb = np.full((64, 3), 0.5, np.float32)

  def loss(sigma, rgb):
    out = rendering.volume_render(sigma, rgb, t)
    return jnp.sum(out['rgb']) + out['depth'] + out['opacity'] + jnp.sum(out['weights'] ** 2)

  value, grads = jax.value_and_grad(loss, argnums=(0, 1))(sigma, rgb)
  assert np.isfinite(value)
  for grad in grads:
    assert np.all(np.isfinite(grad))


def test_volume_render_check_grads_moderate():
  rng = np.random.default_rng(2)
  sigma = rng.uniform(0.1, 2.0, 6).astype(np.float32)
  rgb = rng.uniform(size=(6, 3)).astype(np.float32)
  t = np.linspace(1.0, 3.0, 6).astype(np.float32)

  def loss(sigma, rgb):
    out = rendering.volume_render(sigma, rgb, t)
    return jnp.sum(out['rgb'] * np.array([1.0, -2.0, 0.5])) + out['depth'] + out['opacity']

  check_grads(loss, (sigma, rgb), order=1, modes=['rev'], eps=1e-3, atol=1e-2, rtol=1e-2)


# ---------------------------------------------------------------------------------------------- samples


def test_stratified_samples():
  grid = rendering.stratified_samples(None, 5, 0.2, 8.0)
  np.testing.assert_allclose(grid, np.linspace(0.2, 8.0, 5), rtol=1e-6)
  assert rendering.stratified_samples(None, 5, 0.2, 8.0, batch_shape=(3,)).shape == (3, 5)
  draws = np.asarray(rendering.stratified_samples(jax.random.key(0), 5, 0.2, 8.0, batch_shape=(4000,)))
  edges = np.array([0.2, 1.175, 3.125, 5.075, 7.025, 8.0])  # first bin from near, last to far, midpoints between
  lower, upper = edges[:-1], edges[1:]
  assert np.all(draws >= lower - 1e-6) and np.all(draws <= upper + 1e-6)
  assert np.all(np.diff(draws, axis=-1) >= 0)
  # Uniform within each bin: the mean is the bin centre (std of the mean ~ width / sqrt(12 * 4000)).
  np.testing.assert_allclose(draws.mean(0), (lower + upper) / 2, atol=0.05)
  np.testing.assert_allclose(draws.std(0), (upper - lower) / np.sqrt(12), rtol=0.05)
  assert not np.allclose(draws[0], draws[1])


# ---------------------------------------------------------------------------------------------- drawing rays


def _targets(n_views=3, height=12, width=16, seed=0):
  rng = np.random.default_rng(seed)
  images = rng.integers(0, 256, (n_views, height, width, 3), dtype=np.uint8)
  world2cam = np.stack([_look_at32([rng.normal(), rng.normal(), 1.0], [0, 0, 0.5]) for _ in range(n_views)])
  intrinsics = np.stack([_intrinsics(height, width, s) for s in (0.8, 1.0, 1.2)[:n_views]])
  return images, intrinsics, world2cam


def test_draw_rays_geometry_colour_and_margin():
  images, intrinsics, world2cam = _targets()
  margin, n_rays = 2, 200  # of 3 * 8 * 12 = 288 candidates
  rays = jax.jit(rendering.draw_rays, static_argnums=(4, 5))(jax.random.key(1), images, intrinsics, world2cam,
                                                              n_rays, margin)
  view, pixels = np.asarray(rays['view']), np.asarray(rays['pixels'])
  u, v = pixels[:, 0].astype(int), pixels[:, 1].astype(int)
  np.testing.assert_array_equal(pixels, np.stack([u, v], -1))  # pixel centres are integers
  assert np.all((u >= margin) & (u < 16 - margin) & (v >= margin) & (v < 12 - margin))
  assert len({(a, b, c) for a, b, c in zip(view, u, v)}) == n_rays  # without replacement
  assert len(set(view)) == 3  # pooled over the views
  np.testing.assert_allclose(rays['rgb'], images[view, v, u] / 255.0, rtol=1e-6)
  assert np.all(rays['valid']) and np.all(np.asarray(rays['depth']) == 0)
  rotation, translation = world2cam[view, :3, :3], world2cam[view, :3, 3]
  cam_dirs = np.einsum('rij,rj->ri', rotation, rays['directions'])
  np.testing.assert_allclose(cam_dirs[:, 2], 1.0, rtol=1e-5)
  cam_origins = np.einsum('rij,rj->ri', rotation, rays['origins']) + translation
  np.testing.assert_allclose(cam_origins, 0.0, atol=1e-5)
  # The ray through depth 2 projects back onto the pixel centre.
  cam_points = 2.0 * cam_dirs
  uv = np.einsum('rij,rj->ri', intrinsics[view], cam_points)
  np.testing.assert_allclose(uv[:, :2] / uv[:, 2:], pixels, atol=1e-3)
  # Drawing every candidate covers each exactly once.
  every = rendering.draw_rays(jax.random.key(2), images, intrinsics, world2cam, 288, margin)
  keys = {(a, b, c) for a, (b, c) in zip(np.asarray(every['view']), np.asarray(every['pixels']).astype(int))}
  assert len(keys) == 288
  with pytest.raises(ValueError, match='n_rays=289 exceeds'):
    rendering.draw_rays(jax.random.key(2), images, intrinsics, world2cam, 289, margin)
  with pytest.raises(TypeError, match='target_images must be uint8'):
    rendering.draw_rays(jax.random.key(2), images / 255.0, intrinsics, world2cam, 10, margin)


def test_draw_rays_uniform_over_candidates():
  images, intrinsics, world2cam = _targets(n_views=2, height=8, width=10)
  draw = jax.jit(jax.vmap(lambda k: rendering.draw_rays(k, images, intrinsics[:2], world2cam, 20, 1)['pixels']))
  pixels = np.asarray(draw(jax.random.split(jax.random.key(3), 3000))).astype(int)
  views = np.asarray(jax.jit(jax.vmap(
      lambda k: rendering.draw_rays(k, images, intrinsics[:2], world2cam, 20, 1)['view']))(
          jax.random.split(jax.random.key(3), 3000)))
  flat = (views * 6 + (pixels[..., 1] - 1)) * 8 + (pixels[..., 0] - 1)
  counts = np.bincount(flat.reshape(-1), minlength=96)
  expected = 3000 * 20 / 96  # 625 each; binomial std ~ 24
  assert counts.min() > expected - 6 * 24 and counts.max() < expected + 6 * 24


def test_draw_rays_depth_filter_and_fill():
  images, intrinsics, world2cam = _targets()
  rng = np.random.default_rng(4)
  depth = np.where(rng.uniform(size=(3, 12, 16)) < 0.5, rng.uniform(0.5, 5, (3, 12, 16)), 0).astype(np.float32)
  rays = rendering.draw_rays(jax.random.key(5), images, intrinsics, world2cam, 100, 2, depth)
  view, pixels = np.asarray(rays['view']), np.asarray(rays['pixels']).astype(int)
  got_depth = depth[view, pixels[:, 1], pixels[:, 0]]
  assert np.all(got_depth > 0) and np.all(rays['valid'])
  np.testing.assert_allclose(rays['depth'], got_depth)
  assert len({(a, b, c) for a, (b, c) in zip(view, pixels)}) == 100
  # Only 7 valid pixels for 20 rays: each valid one is drawn 2 or 3 times, none of the others.
  sparse = np.zeros_like(depth)
  spots = [(0, 3, 4), (0, 9, 13), (1, 2, 2), (1, 5, 6), (2, 8, 9), (2, 4, 11), (2, 7, 3)]
  for index, spot in enumerate(spots):
    sparse[spot] = 1.0 + index
  rays = rendering.draw_rays(jax.random.key(6), images, intrinsics, world2cam, 20, 2, sparse)
  drawn = [(a, c, b) for a, (b, c) in zip(np.asarray(rays['view']), np.asarray(rays['pixels']).astype(int))]
  counts = {spot: drawn.count(spot) for spot in spots}
  assert set(drawn) == set(spots) and set(counts.values()) <= {2, 3}
  assert np.all(rays['valid'])
  np.testing.assert_allclose(sorted(set(np.asarray(rays['depth']).tolist())), np.arange(1, 8))
  # No valid pixel at all: every ray is marked invalid.
  none = rendering.draw_rays(jax.random.key(7), images, intrinsics, world2cam, 20, 2, np.zeros_like(depth))
  assert not np.any(none['valid'])


# ---------------------------------------------------------------------------------------------- rendering rays


def test_render_ray_solvable_scene():
  """A wall of density at world z = 2 seen by a camera looking down +z: depth 2 and the colour there."""
  images, features, world2cam, intrinsics, stride = _sources()
  # Target camera at (0.1, -0.2, 0) looking along +z (rotation identity): t equals world z.
  origin = np.array([0.1, -0.2, 0.0], np.float32)
  direction = np.array([0.05, 0.02, 1.0], np.float32)
  t = np.linspace(0.5, 4.5, 17).astype(np.float32)  # step 0.25: the wall sits exactly on sample 6 (t = 2)

  def field_fn(points, stats, ray_direction):
    sigma = jnp.where(points[:, 2] >= 2.0 - 1e-4, 1e3, 0.0)
    # Colour = the mean RGB over the observing views, so the view statistics show through.
    return sigma, stats[:, :3] + 0.0 * ray_direction

  out = jax.jit(lambda *a: rendering.render_ray(field_fn, *a, stride))(origin, direction, t, images, features,
                                                                       world2cam, intrinsics)
  wall = origin + 2.0 * direction
  stats, _ = lifting.view_statistics(wall[None], images, features, world2cam, intrinsics, stride)
  np.testing.assert_allclose(out['depth'], 2.0, rtol=1e-6)
  np.testing.assert_allclose(out['median_depth'], 2.0, rtol=1e-6)
  np.testing.assert_allclose(out['rgb'], stats[0, :3], rtol=1e-5)
  np.testing.assert_allclose(out['opacity'], 1.0, rtol=1e-6)
  np.testing.assert_allclose(out['weights'][6], 1.0, rtol=1e-6)
  assert np.all(np.asarray(out['weights'])[:6] == 0)


def test_render_rays_observed_and_valid_rules_and_vmap():
  images, features, world2cam, intrinsics, stride = _sources()
  rng = np.random.default_rng(8)
  # Rays from outside the ring of cameras through the scene, some grazing it, some missing it.
  origins = rng.uniform(-4, 4, (24, 3)).astype(np.float32)
  origins[:, 2] = rng.uniform(0, 1.5, 24)
  targets = rng.uniform(-0.8, 0.8, (24, 3)).astype(np.float32)
  targets[:12] = rng.uniform(-6, 6, (12, 3))
  directions = ((targets - origins) / 3.0).astype(np.float32)
  t = np.asarray(rendering.stratified_samples(jax.random.key(9), 16, 0.2, 8.0, batch_shape=(24,)))
  mlp = GeometryMLP(width=16, depth=2, pe_freqs=2, dir_freqs=1, color_width=8)
  params = mlp.init(jax.random.key(0), np.zeros((1, 3)), np.zeros((1, 14)), np.zeros((1, 3)))['params']
  field_fn = lambda p, s, d: mlp.apply({'params': params}, p, s, jnp.broadcast_to(d, p.shape))
  out = jax.jit(lambda *a: rendering.render_rays(field_fn, *a, stride, 2, 9))(
      origins, directions, t, images, features, world2cam, intrinsics)
  points = origins[:, None] + t[..., None] * directions[:, None]
  n_views = _observing_views_np(points.reshape(-1, 3), world2cam, intrinsics, 24, 32).reshape(24, 16)
  np.testing.assert_array_equal(out['observed'], n_views >= 2)
  np.testing.assert_array_equal(out['valid'], (n_views >= 2).sum(-1) >= 9)
  assert 0 < np.sum(out['valid']) < 24  # both outcomes occur
  assert out['rgb'].shape == (24, 3) and out['weights'].shape == (24, 16)
  # vmap == a loop of render_ray; and a shared t [S] == the same t broadcast.
  one_ray = jax.jit(lambda o, d, ray_t: rendering.render_ray(field_fn, o, d, ray_t, images, features, world2cam,
                                                            intrinsics, stride))
  for ray in (0, 13, 20):
    one = one_ray(origins[ray], directions[ray], t[ray])
    for key in ('rgb', 'depth', 'opacity', 'weights'):
      np.testing.assert_allclose(out[key][ray], one[key], rtol=1e-4, atol=1e-6)

  @jax.jit
  def shared_and_tiled(ray_t):
    render = lambda tt: rendering.render_rays(field_fn, origins[:3], directions[:3], tt, images, features,
                                              world2cam, intrinsics, stride)['rgb']
    return render(ray_t), render(jnp.tile(ray_t, (3, 1)))

  shared, tiled = shared_and_tiled(t[0])
  np.testing.assert_allclose(shared, tiled, rtol=1e-6)

  def loss(gmlp_params, feature_maps):
    fn = lambda p, s, d: mlp.apply({'params': gmlp_params}, p, s, jnp.broadcast_to(d, p.shape))
    rendered = rendering.render_rays(fn, origins, directions, t, images, feature_maps, world2cam, intrinsics, stride)
    return jnp.sum(rendered['valid'][:, None] * (rendered['rgb'] - 0.5) ** 2)

  param_grads, feature_grads = jax.jit(jax.grad(loss, argnums=(0, 1)))(params, features)
  assert all(np.all(np.isfinite(g)) for g in jax.tree_util.tree_leaves(param_grads))
  assert np.all(np.isfinite(feature_grads)) and np.abs(feature_grads).sum() > 0


def test_render_image_equals_rays_through_pixel_centres():
  images, features, world2cam, intrinsics, stride = _sources(n_views=3)
  target_world2cam = _look_at32([2.0, -2.0, 1.0], [0, 0, 0.3])
  target_intrinsics = _intrinsics(6, 8)

  def field_fn(points, stats, direction):
    return jnp.sum(stats, -1) * 0.1, stats[:, :3] * (1.0 + 0.0 * direction)

  out = jax.jit(lambda *a: rendering.render_image(field_fn, target_intrinsics, target_world2cam, (6, 8), 0.5, 5.0,
                                                  12, *a, stride, chunk=7, margin=1))(
                                                      images, features, world2cam, intrinsics)
  assert out['rgb'].shape == (4, 6, 3) and out['depth'].shape == (4, 6) and out['valid'].shape == (4, 6)
  rows, columns = np.meshgrid(np.arange(1, 5), np.arange(1, 7), indexing='ij')
  pixels = np.stack([columns, rows], -1).reshape(-1, 2).astype(np.float32)
  cam2world = np.linalg.inv(target_world2cam)
  cam_dirs = np.stack([(pixels[:, 0] - target_intrinsics[0, 2]) / target_intrinsics[0, 0],
                       (pixels[:, 1] - target_intrinsics[1, 2]) / target_intrinsics[1, 1], np.ones(24)], -1)
  directions = (cam_dirs @ cam2world[:3, :3].T).astype(np.float32)
  origins = np.broadcast_to(cam2world[:3, 3], (24, 3)).astype(np.float32)
  want = jax.jit(lambda *a: rendering.render_rays(field_fn, *a, stride))(
      origins, directions, np.linspace(0.5, 5.0, 12, dtype=np.float32), images, features, world2cam, intrinsics)
  np.testing.assert_allclose(out['rgb'].reshape(-1, 3), want['rgb'], rtol=1e-4, atol=1e-6)
  np.testing.assert_allclose(out['depth'].reshape(-1), want['depth'], rtol=1e-4)
  np.testing.assert_allclose(out['median_depth'].reshape(-1), want['median_depth'], rtol=1e-6)
  np.testing.assert_array_equal(out['valid'].reshape(-1), want['valid'])
  assert np.any(out['opacity'] > 0.1)


# ---------------------------------------------------------------------------------------------- memory


def test_nerf_branch_memory_does_not_grow_with_views():
  """Forward + backward (w.r.t. the G-MLP parameters and the feature maps) of 256 rays x 32 samples.

  Compiled temp memory at V = 100 within 1.3x of V = 20 with 240x320 images and 60x80x32 features. We compare
  temp_size, not argument size: the V source maps themselves (and their gradient) scale with V.
  """
  spec = jax.ShapeDtypeStruct
  mlp = GeometryMLP(width=64, depth=4, color_width=32)
  params = jax.eval_shape(lambda: mlp.init(jax.random.key(0), jnp.zeros((1, 3)), jnp.zeros((1, 70)),
                                           jnp.zeros((1, 3))))['params']

  def loss(gmlp_params, features, images, world2cam, intrinsics, origins, directions, t):
    fn = lambda p, s, d: mlp.apply({'params': gmlp_params}, p, s, jnp.broadcast_to(d, p.shape))
    out = rendering.render_rays(fn, origins, directions, t, images, features, world2cam, intrinsics, 4)
    return jnp.sum(out['rgb'] ** 2) + jnp.sum(out['depth'])

  def temp(views):
    compiled = jax.jit(jax.value_and_grad(loss, argnums=(0, 1))).lower(
        params, spec((views, 60, 80, 32), jnp.float32), spec((views, 240, 320, 3), jnp.float32),
        spec((views, 4, 4), jnp.float32), spec((views, 3, 3), jnp.float32), spec((256, 3), jnp.float32),
        spec((256, 3), jnp.float32), spec((256, 32), jnp.float32)).compile()
    return compiled.memory_analysis().temp_size_in_bytes

  assert temp(100) <= 1.3 * temp(20)


# ---------------------------------------------------------------------------------------------- spacing, coarse-to-fine


def test_sample_spacing_and_rendering_with_deltas():
  t = np.array([1.0, 1.5, 2.5, 4.0], np.float32)
  direction = np.array([0.3, -0.4, 1.0], np.float32)       # |d| = sqrt(1.25)
  deltas = np.asarray(rendering.sample_spacing(t, direction))
  np.testing.assert_allclose(deltas, np.array([0.5, 1.0, 1.5, 1.5]) * np.sqrt(1.25), rtol=1e-6)
  sigma = np.array([0.4, 2.0, 0.1, 3.0], np.float32)
  rgb = np.random.default_rng(4).uniform(size=(4, 3)).astype(np.float32)
  out = rendering.volume_render(sigma, rgb, t, deltas)
  # The same as the spacing-free rendering of the optical depths sigma * delta.
  want_rgb, want_depth, want_weights = _render_np(sigma * deltas, rgb, t)
  np.testing.assert_allclose(out['weights'], want_weights, rtol=1e-5, atol=1e-7)
  np.testing.assert_allclose(out['rgb'], want_rgb, rtol=1e-5)
  np.testing.assert_allclose(out['depth'], want_depth, rtol=1e-5)
  # One sample: alpha = 1 - exp(-sigma delta).
  one = rendering.volume_render(np.array([2.0], np.float32), rgb[:1], t[:1], np.array([0.3], np.float32))
  np.testing.assert_allclose(one['opacity'], 1 - np.exp(-0.6), rtol=1e-6)


def test_distortion_closed_forms_and_against_integration():
  t = np.array([1.0, 1.5, 2.0, 2.5, 3.0], np.float32)
  deltas = np.full(5, 0.5, np.float32)
  unit = np.array([0, 0, 1, 0, 0], np.float32)
  # A unit weight in one interval: the expected distance of two uniform points in it, delta / 3.
  np.testing.assert_allclose(rendering.distortion(unit, t, deltas), 0.5 / 3, rtol=1e-6)
  # Halves 1.5 m apart: 2 * 0.25 * 1.5 + (0.25 + 0.25) * 0.5 / 3.
  halves = np.array([0.5, 0, 0, 0.5, 0], np.float32)
  np.testing.assert_allclose(rendering.distortion(halves, t, deltas), 0.75 + 0.5 * 0.5 / 3, rtol=1e-6)
  np.testing.assert_allclose(rendering.distortion(np.zeros(5, np.float32), t, deltas), 0.0)
  # Any weights on tiling intervals: E|X - Y| for X, Y drawn from the piecewise-constant density, integrated on a
  # fine grid (an independent computation of the same number).
  weights = np.random.default_rng(0).uniform(size=5).astype(np.float32) * 0.3
  x = np.linspace(0.75, 3.25, 5001)[:-1] + 0.25 / 1000
  density = weights[np.minimum(((x - 0.75) / 0.5).astype(int), 4)] / 0.5
  mass = density * (x[1] - x[0])
  want = np.sum(mass[:, None] * mass[None, :] * np.abs(x[:, None] - x[None, :]))
  np.testing.assert_allclose(rendering.distortion(weights, t, deltas), want, rtol=1e-3)
  check_grads(lambda w: rendering.distortion(w, t, deltas), (weights,), order=1, modes=('rev',), atol=1e-2,
              rtol=1e-2)
  # The weight pulled together costs less than the same weight spread: the gradient moves weight inwards.
  grad = jax.grad(lambda w: rendering.distortion(w, t, deltas))(halves)
  assert float(grad[1]) < float(grad[0]) and float(grad[2]) < float(grad[4])


def test_render_ray_distortion_matches_its_weights():
  images, features, world2cam, intrinsics, stride = _sources()
  t = jnp.linspace(0.5, 4.0, 12)
  field = lambda points, stats, direction: (jnp.exp(-jnp.sum(jnp.square(points - 1.0), -1)) * 3.0,
                                            jnp.full(points.shape, 0.5))
  out = rendering.render_ray(field, jnp.zeros(3), jnp.asarray([0.3, 0.2, 1.0]), t, images, features, world2cam,
                             intrinsics, stride)
  steps = np.diff(np.asarray(t))
  want = rendering.distortion(out['weights'], t, np.concatenate([steps, steps[-1:]]))
  np.testing.assert_allclose(out['distortion'], want, rtol=1e-6)
  assert float(out['distortion']) > 0


def test_sample_pdf_closed_forms():
  edges = np.array([0.0, 1.0, 2.0, 4.0], np.float32)
  u = np.asarray(rendering.importance_grid(8))
  np.testing.assert_allclose(u, (np.arange(8) + 0.5) / 8)
  # All the weight in the middle bin: every sample inside [1, 2], spread linearly in u (up to the 1e-5 floor).
  inside = np.asarray(rendering.sample_pdf(edges, np.array([0.0, 1.0, 0.0], np.float32), u))
  np.testing.assert_allclose(inside, 1.0 + u, atol=1e-4)
  # Weights proportional to the bin widths: the samples are the linear map of u onto [0, 4].
  uniform = np.asarray(rendering.sample_pdf(edges, np.array([1.0, 1.0, 2.0], np.float32), u))
  np.testing.assert_allclose(uniform, 4.0 * u, rtol=1e-5)
  # No gradient flows into the weights (the samples only say where to look).
  grad = jax.grad(lambda w: jnp.sum(rendering.sample_pdf(edges, w, u)))(np.array([1.0, 2.0, 3.0], np.float32))
  np.testing.assert_array_equal(grad, 0.0)


def test_render_ray_coarse_to_fine_finds_a_thin_wall():
  """A thin slab of density [1.9, 2.05] m holding one coarse sample (2.0): the coarse pass puts the surface at
  that sample, the fine samples that its weights place find the slab's front, and the fine depth moves there; the
  coarse outputs are the plain rendering of the coarse samples."""
  images, features, world2cam, intrinsics, stride = _sources()
  origin = np.array([0.1, -0.2, 0.0], np.float32)
  direction = np.array([0.05, 0.02, 1.0], np.float32)
  t = np.linspace(0.5, 4.5, 9).astype(np.float32)            # step 0.5: 2.0 is a sample

  def field_fn(points, stats, ray_direction):
    z = points[:, 2]
    sigma = jnp.where((z >= 1.9) & (z <= 2.05), 50.0, 0.0)
    return sigma, stats[:, :3] + 0.0 * ray_direction

  render = lambda u: rendering.render_ray(field_fn, origin, direction, t, images, features, world2cam, intrinsics,
                                          stride, spacing=True, fine_u=u)
  plain = jax.jit(lambda: render(None))()
  fine = jax.jit(render)(rendering.importance_grid(16))
  np.testing.assert_allclose(fine['coarse_rgb'], plain['rgb'], rtol=1e-6)
  np.testing.assert_allclose(fine['coarse_depth'], plain['depth'], rtol=1e-6)
  assert fine['weights'].shape == (9 + 16,)
  # The rays' z equals t (camera along +z): the coarse depth is the sample at 2.0, the fine one the slab's front.
  np.testing.assert_allclose(plain['depth'], 2.0, atol=1e-3)
  assert 1.89 <= float(fine['depth']) <= 1.96, float(fine['depth'])
  assert 1.89 <= float(fine['median_depth']) <= 2.0 and float(plain['median_depth']) == 2.0
  assert float(fine['opacity']) > 0.99


def test_render_ray_variance_contrast_along_the_ray():
  """With contrast_radius the field reads one more statistic per sample: the colour variance's contrast over
  +-radius samples of its ray (computed here from the statistics by a loop); with fine samples, over all samples in
  depth order. The image statistics are random, so the variance varies along the ray."""
  images, features, world2cam, intrinsics, stride = _sources()
  origin = np.array([0.1, -0.2, -1.0], np.float32)
  direction = np.array([0.05, 0.02, 1.0], np.float32)
  t = np.linspace(0.5, 3.0, 17).astype(np.float32)

  def field_fn(points, stats, ray_direction):
    return 3.0 * stats[:, -1], stats[:, :3] + 0.0 * ray_direction

  render = lambda ts, radius, u=None: jax.jit(lambda: rendering.render_ray(
      field_fn, origin, direction, ts, images, features, world2cam, intrinsics, stride, fine_u=u,
      contrast_radius=radius))()
  out = render(t, 2)
  points = origin[None] + t[:, None] * direction[None]
  stats, n_views = lifting.view_statistics(points, images, features, world2cam, intrinsics, stride)
  variance = np.asarray(lifting.rgb_variance(stats, n_views), np.float64)
  seen = np.asarray(n_views) > 0              # the last samples leave the sources' views: variance 1 there
  assert np.ptp(variance[seen]) > 1e-3 and 0 < np.sum(~seen) < len(t) and np.all(variance[~seen] == 1.0)
  contrast = (window_min(variance, 2) + lifting.CONTRAST_FLOOR) / (variance + lifting.CONTRAST_FLOOR)
  assert 0.0 < contrast.min() < 0.5 and contrast.max() == 1.0
  rgb, depth, weights = _render_np(3.0 * contrast, np.asarray(stats[:, :3], np.float64), t)
  np.testing.assert_allclose(out['rgb'], rgb, rtol=1e-4, atol=1e-6)
  np.testing.assert_allclose(out['depth'], depth, rtol=1e-4)
  np.testing.assert_allclose(out['weights'], weights, rtol=1e-4, atol=1e-7)
  # Coarse to fine: the fine rendering is the plain rendering of the merged, sorted samples.
  fine_u = rendering.importance_grid(8)
  fine = render(t, 2, fine_u)
  fine_t = rendering.sample_pdf(0.5 * (t[1:] + t[:-1]), out['weights'][1:-1], fine_u)
  merged = render(np.sort(np.concatenate([t, np.asarray(fine_t)])), 2)
  np.testing.assert_allclose(fine['rgb'], merged['rgb'], rtol=1e-5, atol=1e-7)
  np.testing.assert_allclose(fine['depth'], merged['depth'], rtol=1e-5)
  np.testing.assert_allclose(fine['coarse_rgb'], out['rgb'], rtol=1e-6)
  with pytest.raises(ValueError, match='original'):
    rendering.render_ray(field_fn, origin, direction, t, images, features, world2cam, intrinsics, stride,
                         original_hw=(24, 32), contrast_radius=1)


def test_render_ray_with_direction_weighted_colours():
  """With color_sharpness the field gets a fourth argument, the sources' colours weighted by the ray's direction
  (`lifting.direction_weighted_colors`, at each sample): a field that returns them renders their composite; with
  fine samples, the composite over the merged, sorted samples."""
  images, features, world2cam, intrinsics, stride = _sources()
  origin = np.array([0.1, -0.2, -1.0], np.float32)
  direction = np.array([0.05, 0.02, 1.0], np.float32)
  t = np.linspace(0.5, 3.0, 17).astype(np.float32)

  def field_fn(points, stats, ray_direction, base):
    return 1.0 + points[:, 2], base + 0.0 * ray_direction

  render = lambda ts, u=None: jax.jit(lambda: rendering.render_ray(
      field_fn, origin, direction, ts, images, features, world2cam, intrinsics, stride, fine_u=u,
      color_sharpness=20.0))()
  out = render(t)
  points = origin[None] + t[:, None] * direction[None]
  colors, _ = lifting.direction_weighted_colors(points, direction, images, world2cam, intrinsics, 20.0)
  stats, _ = lifting.view_statistics(points, images, features, world2cam, intrinsics, stride)
  assert np.abs(np.asarray(colors) - np.asarray(stats[:, :3])).max() > 0.05   # not the plain mean
  rgb, depth, _ = _render_np(1.0 + np.asarray(points[:, 2], np.float64), np.asarray(colors, np.float64), t)
  np.testing.assert_allclose(out['rgb'], rgb, rtol=1e-5, atol=1e-6)
  np.testing.assert_allclose(out['depth'], depth, rtol=1e-5)
  fine_u = rendering.importance_grid(8)
  fine = render(t, fine_u)
  fine_t = rendering.sample_pdf(0.5 * (t[1:] + t[:-1]), out['weights'][1:-1], fine_u)
  merged = render(np.sort(np.concatenate([t, np.asarray(fine_t)])))
  np.testing.assert_allclose(fine['rgb'], merged['rgb'], rtol=1e-5, atol=1e-7)
  with pytest.raises(ValueError, match='original'):
    rendering.render_ray(field_fn, origin, direction, t, images, features, world2cam, intrinsics, stride,
                         original_hw=(24, 32), color_sharpness=1.0)
