"""GeometryMLP: layer widths of the original, xavier init, output ranges, and the forward pass by hand."""

import jax
import jax.numpy as jnp
import ml_collections
import numpy as np
import pytest

from nerfdet_jax import errors
from nerfdet_jax import geometry
from nerfdet_jax.models import gmlp as gmlp_lib
from nerfdet_jax.models.gmlp import GeometryMLP
from nerfdet_jax.rendering import positional_encoding
from tests import helpers


def _init(mlp, n=5, n_stats=70, seed=0):
  rng = np.random.default_rng(seed)
  points = rng.normal(size=(n, 3)).astype(np.float32)
  stats = rng.uniform(size=(n, n_stats)).astype(np.float32)
  directions = rng.normal(size=(n, 3)).astype(np.float32)
  params = mlp.init(jax.random.key(seed), points, stats, directions)['params']
  return params, points, stats, directions


def test_real_size_kernel_shapes():
  params, *_ = _init(GeometryMLP())
  shapes = {name: layer['kernel'].shape for name, layer in params.items()}
  assert shapes == {
      'trunk_0': (133, 256), 'trunk_1': (256, 256), 'trunk_2': (256, 256), 'trunk_3': (256, 256),
      'sigma_head': (389, 1),         # skip concat 256 + 133 after the last trunk layer
      'bottleneck': (389, 256),
      'color_hidden': (283, 128),     # 256 + 27 (direction encoding, 4 frequencies)
      'color_out': (128, 3)}


def test_xavier_uniform_init_and_zero_bias():
  params, *_ = _init(GeometryMLP())
  for name, layer in params.items():
    fan_in, fan_out = layer['kernel'].shape
    bound = np.sqrt(6.0 / (fan_in + fan_out))
    kernel = np.asarray(layer['kernel'])
    np.testing.assert_array_equal(layer['bias'], 0.0)
    assert np.abs(kernel).max() <= bound
    if kernel.size >= 30000:
      # Uniform(-b, b): std b / sqrt(3), and the extremes come close to the bound.
      np.testing.assert_allclose(kernel.std(), bound / np.sqrt(3), rtol=0.03)
      assert np.abs(kernel).max() > 0.99 * bound


def _numpy_field(params, points, stats, directions, depth, pe_freqs, dir_freqs, color_pe_freqs):
  """(sigma, rgb) of GeometryMLP's 'mlp' colour mode in float64 numpy, written from its docstring."""
  p = jax.tree_util.tree_map(lambda x: np.asarray(x, np.float64), params)
  dense = lambda name, x: x @ p[name]['kernel'] + p[name]['bias']
  relu = lambda x: np.maximum(x, 0)
  encoded = np.concatenate([np.asarray(positional_encoding(points, pe_freqs), np.float64), stats], -1)
  hidden = encoded
  for index in range(depth):
    hidden = relu(dense(f'trunk_{index}', hidden))
  trunk = np.concatenate([hidden, encoded], -1)
  color_inputs = [dense('bottleneck', trunk), np.asarray(positional_encoding(directions, dir_freqs))]
  if color_pe_freqs >= 0:
    color_inputs.append(np.asarray(positional_encoding(points, color_pe_freqs)))
  color = relu(dense('color_hidden', np.concatenate(color_inputs, -1)))
  return relu(dense('sigma_head', trunk))[:, 0], 1 / (1 + np.exp(-dense('color_out', color)))


# (pe_freqs, color_pe_freqs): the original's colour head, and PE 0 in the trunk with PE(point, 2) in the colour head.
@pytest.mark.parametrize('pe_freqs,color_pe_freqs', [(3, -1), (0, 2)])
def test_forward_matches_a_numpy_transcription(pe_freqs, color_pe_freqs):
  mlp = GeometryMLP(width=16, depth=3, pe_freqs=pe_freqs, dir_freqs=2, color_pe_freqs=color_pe_freqs,
                    color_width=8)
  params, points, stats, directions = _init(mlp, n_stats=6, seed=1)
  width_in = 16 + (3 + 6 * 2) + (3 + 6 * color_pe_freqs if color_pe_freqs >= 0 else 0)
  assert params['color_hidden']['kernel'].shape[0] == width_in
  # Random biases so that a wrong bias path would show (the init ones are 0).
  params = jax.tree_util.tree_map(
      lambda x: x + 0.1 * np.random.default_rng(x.size).normal(size=x.shape).astype(np.float32), params)
  sigma, rgb = mlp.apply({'params': params}, points, stats, directions)
  want_sigma, want_rgb = _numpy_field(params, points, stats, directions, 3, pe_freqs, 2, color_pe_freqs)
  np.testing.assert_allclose(sigma, want_sigma, rtol=1e-4, atol=1e-5)
  np.testing.assert_allclose(rgb, want_rgb, rtol=1e-4, atol=1e-5)
  # Density only: same sigma, no colour.
  sigma_only, none = mlp.apply({'params': params}, points, stats, None)
  assert none is None
  np.testing.assert_allclose(sigma_only, sigma, rtol=1e-6)


def test_density_nonnegative_colour_in_open_unit_interval():
  mlp = GeometryMLP()
  params, *_ = _init(mlp)
  rng = np.random.default_rng(2)
  points = rng.normal(0, 3, (512, 3)).astype(np.float32)
  stats = rng.normal(0, 5, (512, 70)).astype(np.float32)
  directions = rng.normal(size=(512, 3)).astype(np.float32)
  sigma, rgb = jax.jit(lambda *a: mlp.apply({'params': params}, *a))(points, stats, directions)
  assert sigma.shape == (512,) and rgb.shape == (512, 3)
  assert np.all(sigma >= 0) and np.any(sigma > 0) and np.any(sigma == 0)
  assert np.all(rgb > 0) and np.all(rgb < 1)


def test_density_activation_and_bias():
  relu = GeometryMLP(width=16, depth=2, pe_freqs=2, dir_freqs=1, color_width=8)
  params, points, stats, directions = _init(relu, n_stats=10)
  for activation, bias in (('softplus', -1.0), ('relu', 0.5)):
    mlp = GeometryMLP(width=16, depth=2, pe_freqs=2, dir_freqs=1, color_width=8, density_activation=activation,
                      density_bias=bias)
    raw = np.asarray(_raw_sigma(relu, params, points, stats))
    sigma, _ = mlp.apply({'params': params}, points, stats, None)
    want = np.log1p(np.exp(raw + bias)) if activation == 'softplus' else np.maximum(raw + bias, 0.0)
    np.testing.assert_allclose(sigma, want, rtol=1e-5, atol=1e-7)
  with pytest.raises(ValueError, match='density_activation'):
    GeometryMLP(density_activation='exp').apply({'params': _init(GeometryMLP())[0]}, points, np.zeros((5, 70)))


def _raw_sigma(mlp, params, points, stats):
  """The sigma head's output before the activation, recomputed by hand from the trunk."""
  encoded = np.concatenate([positional_encoding(points, mlp.pe_freqs), stats], -1)
  hidden = encoded
  for index in range(mlp.depth):
    layer = params[f'trunk_{index}']
    hidden = np.maximum(hidden @ layer['kernel'] + layer['bias'], 0.0)
  trunk = np.concatenate([hidden, encoded], -1)
  return (trunk @ params['sigma_head']['kernel'] + params['sigma_head']['bias'])[:, 0]


def test_colour_modes():
  base = GeometryMLP(width=16, depth=2, pe_freqs=2, dir_freqs=1, color_width=8)
  params, points, stats, directions = _init(base, n_stats=10)
  stats = np.asarray(stats).copy()
  stats[0, :3] = [0.0, 1.0, 0.5]                              # clipped into [1e-3, 1 - 1e-3]
  mean = np.clip(stats[:, :3], 1e-3, 1 - 1e-3)
  _, plain = base.apply({'params': params}, points, stats, directions)
  logit = lambda x: np.log(x) - np.log1p(-x)
  for mode in ('residual', 'mean'):
    _, rgb = GeometryMLP(width=16, depth=2, pe_freqs=2, dir_freqs=1, color_width=8, color_mode=mode).apply(
        {'params': params}, points, stats, directions)
    want = mean if mode == 'mean' else 1 / (1 + np.exp(-(logit(mean) + logit(np.asarray(plain, np.float64)))))
    np.testing.assert_allclose(rgb, want, rtol=1e-4, atol=1e-6)
    # A given image-based colour (the rays' direction-weighted one) replaces the statistics' mean; the density
    # does not change.
    base_rgb = np.random.default_rng(3).uniform(0.1, 0.9, (len(points), 3)).astype(np.float32)
    sigma_given, rgb = GeometryMLP(width=16, depth=2, pe_freqs=2, dir_freqs=1, color_width=8,
                                   color_mode=mode).apply({'params': params}, points, stats, directions, base_rgb)
    want = base_rgb if mode == 'mean' else 1 / (1 + np.exp(-(logit(base_rgb) + logit(np.asarray(plain, np.float64)))))
    np.testing.assert_allclose(rgb, want, rtol=1e-4, atol=1e-6)
    np.testing.assert_array_equal(sigma_given, base.apply({'params': params}, points, stats, directions)[0])
  # A residual head that outputs 0 renders the sources' mean colour.
  zero = jax.tree.map(np.asarray, params)
  zero['color_out'] = {'kernel': np.zeros_like(zero['color_out']['kernel']),
                       'bias': np.zeros_like(zero['color_out']['bias'])}
  _, rgb = GeometryMLP(width=16, depth=2, pe_freqs=2, dir_freqs=1, color_width=8, color_mode='residual').apply(
      {'params': zero}, points, stats, directions)
  np.testing.assert_allclose(rgb, mean, rtol=1e-5)


def test_context_cnn_starts_at_zero_and_matches_a_reference_convolution():
  net = gmlp_lib.StatisticsContext(channels=4, layers=3)
  grid = np.random.default_rng(0).uniform(size=(6, 5, 4, 7)).astype(np.float32)
  params = net.init(jax.random.key(0), grid)['params']
  assert sorted(params) == ['conv_0', 'conv_1', 'conv_2']
  assert params['conv_0']['kernel'].shape == (3, 3, 3, 7, 4)
  np.testing.assert_array_equal(np.asarray(net.apply({'params': params}, grid)), 0.0)
  # Any parameters: the same as the reference, with and without a leading scene axis.
  params = jax.tree.map(lambda x: 0.3 * jax.random.normal(jax.random.key(x.size), x.shape), params)
  want = helpers.reference_context(params, grid, 3)
  np.testing.assert_allclose(np.asarray(net.apply({'params': params}, grid)), want, rtol=1e-4, atol=1e-5)
  batched = net.apply({'params': params}, np.stack([grid, grid]))
  np.testing.assert_allclose(np.asarray(batched[1]), want, rtol=1e-4, atol=1e-5)


def test_context_lattice_covers_the_detector_grid():
  origin = jnp.asarray([0.3, -0.2, 0.5], jnp.float32)
  n_voxels, size = (6, 4, 3), (0.2, 0.25, 0.3)
  voxels = np.asarray(geometry.voxel_points(origin, n_voxels, size))
  points, lower, spacing = gmlp_lib.context_lattice(origin, n_voxels, size, 1)
  np.testing.assert_allclose(np.asarray(points), voxels, atol=1e-6)
  np.testing.assert_allclose(np.asarray(lower), voxels[0, 0, 0], atol=1e-6)
  points, lower, spacing = gmlp_lib.context_lattice(origin, n_voxels, size, 2)
  assert points.shape == (12, 8, 6, 3)
  np.testing.assert_allclose(np.asarray(points)[::2, ::2, ::2], voxels, atol=1e-6)
  np.testing.assert_allclose(np.asarray(spacing), np.asarray(size) / 2, rtol=1e-6)
  with pytest.raises(ValueError, match='context_subdivision'):
    gmlp_lib.context_lattice(origin, n_voxels, size, 0)


def test_with_context_appends_the_sampled_context():
  """At the lattice points the field reads the context's values; half-way between two points their mean; the
  wrapped function's other arguments pass through."""
  context = np.random.default_rng(1).normal(size=(3, 4, 2, 5)).astype(np.float32)
  lower, spacing = np.array([1.0, -1.0, 0.0], np.float32), np.array([0.5, 0.25, 0.2], np.float32)
  seen = {}

  def fn(points, stats, direction):
    seen['stats'], seen['direction'] = stats, direction
    return jnp.sum(stats, -1), None

  wrapped = gmlp_lib.with_context(fn, jnp.asarray(context), jnp.asarray(lower), jnp.asarray(spacing))
  index = np.array([[0, 0, 0], [2, 3, 1], [1, 2, 0]], np.float32)
  between = np.array([[0.5, 1.0, 1.0]], np.float32)
  points = np.concatenate([index, between]) * spacing + lower
  stats = np.arange(8, dtype=np.float32).reshape(4, 2)
  wrapped(jnp.asarray(points), jnp.asarray(stats), 'd')
  got = np.asarray(seen['stats'])
  assert seen['direction'] == 'd' and got.shape == (4, 7)
  np.testing.assert_array_equal(got[:, :2], stats)
  np.testing.assert_allclose(got[:3, 2:], context[tuple(index.astype(int).T)], rtol=1e-5, atol=1e-6)
  np.testing.assert_allclose(got[3, 2:], 0.5 * (context[0, 1, 1] + context[1, 1, 1]), rtol=1e-5, atol=1e-6)


def test_color_sharpness_is_checked_against_the_colour_mode():
  nerf = ml_collections.ConfigDict(dict(color_sharpness=0.0, color_mode='mlp'))
  assert gmlp_lib.color_sharpness(nerf) == 0.0
  nerf.color_sharpness = 8
  with pytest.raises(errors.ConfigError, match="color_mode='mlp' does not read"):
    gmlp_lib.color_sharpness(nerf)
  nerf.color_mode = 'residual'
  assert gmlp_lib.color_sharpness(nerf) == 8.0
  nerf.color_sharpness = -1.0
  with pytest.raises(errors.ConfigError, match='must be >= 0'):
    gmlp_lib.color_sharpness(nerf)
