"""FastIndoorImVoxelNeck: shapes at the real grid, parameter count from the layer list, and the full wiring with
against an independent numpy re-implementation with PyTorch BatchNorm3d semantics."""

import itertools

import flax
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from nerfdet_jax.models import neck3d


def _shapes(module, *args, **kwargs):
  return jax.eval_shape(lambda *args: module.init(jax.random.key(0), *args, **kwargs), *args)


def _count(tree):
  return sum(int(np.prod(leaf.shape)) for leaf in jax.tree_util.tree_leaves(tree))


def _param_count_from_layer_list(c, o):
  """docs/conventions.md: conv weights (no bias) + BN (gamma, beta) of FastIndoorImVoxelNeck(c, o, [1, 1, 1])."""
  conv = lambda cin, cout, k: cin * cout * k ** 3
  bn = lambda ch: 2 * ch

  def block(cin, cout, stride):
    total = conv(cin, cout, 3) + bn(cout) + conv(cout, cout, 3) + bn(cout)
    return total + (conv(cin, cout, 1) + bn(cout) if stride != 1 else 0)

  down = block(c, c, 1) + block(c, 2 * c, 2) + block(2 * c, 4 * c, 2)
  up = sum(conv(2 * ch, ch, 2) + bn(ch) + conv(ch, ch, 3) + bn(ch) for ch in (c, 2 * c))
  out = sum(conv(ch, o, 3) + bn(o) for ch in (c, 2 * c, 4 * c))
  return down + up + out


def test_real_grid_shapes_and_param_count():
  volume = jax.ShapeDtypeStruct((1, 40, 40, 16, 256), jnp.float32)
  neck = neck3d.FastIndoorImVoxelNeck(out_channels=128)
  variables = _shapes(neck, volume, train=False)
  assert _count(variables['params']) == _param_count_from_layer_list(256, 128)
  # Every BN has running mean and variance: one per (gamma, beta) pair.
  assert _count(variables['batch_stats']) == sum(
      int(np.prod(leaf.shape)) for path, leaf in flax.traverse_util.flatten_dict(variables['params']).items()
      if path[-1] in ('scale', 'bias'))
  outs = jax.eval_shape(lambda v, x: neck.apply(v, x, train=False), variables, volume)
  assert [o.shape for o in outs] == [(1, 40, 40, 16, 128), (1, 20, 20, 8, 128), (1, 10, 10, 4, 128)]
  assert set(variables['params']) == {'down_layer_0', 'down_layer_1', 'down_layer_2', 'up_block_1', 'up_block_2',
                                      'out_block_0', 'out_block_1', 'out_block_2'}
  # No bias on any convolution, as the original.
  kernels = [p for p in flax.traverse_util.flatten_dict(variables['params']) if p[-2] in ('conv', 'conv1', 'conv2',
                                                                                          'upsample',
                                                                                          'downsample_conv')]
  assert kernels and all(p[-1] == 'kernel' for p in kernels)
  bf16 = neck3d.FastIndoorImVoxelNeck(dtype=jnp.bfloat16)
  outs16 = jax.eval_shape(lambda v, x: bf16.apply(v, x, train=True, mutable=['batch_stats']), variables, volume)
  assert all(o.dtype == jnp.bfloat16 for o in outs16[0])
  assert all(s.dtype == jnp.float32 for s in jax.tree_util.tree_leaves(outs16[1]))


def _np_conv3d(x, kernel, stride, padding):
  """Sum over kernel taps of strided shifted input @ kernel tap, float64."""
  x = np.pad(x, ((0, 0),) + ((padding, padding),) * 3 + ((0, 0),))
  k = kernel.shape[0]
  out_shape = [(size - k) // stride + 1 for size in x.shape[1:4]]
  out = 0.0
  for a, b, c in itertools.product(range(k), repeat=3):
    view = x[:, a:a + stride * out_shape[0]:stride, b:b + stride * out_shape[1]:stride,
             c:c + stride * out_shape[2]:stride]
    out = out + view @ kernel[a, b, c]
  return out


def _np_conv_transpose_2x(x, kernel):
  out = np.zeros((x.shape[0], *[2 * s for s in x.shape[1:4]], kernel.shape[-1]))
  for a, b, c in itertools.product(range(2), repeat=3):
    out[:, a::2, b::2, c::2] = x @ kernel[a, b, c]
  return out


class _NumpyNeck:
  """The neck written out by hand from docs/conventions.md, with PyTorch BatchNorm3d semantics."""

  def __init__(self, params, stats, train):
    self.params, self.stats, self.train = params, stats, train
    self.new_stats = {}

  def bn(self, x, path):
    p = self.params
    s = self.stats
    for key in path:
      p, s = p[key], s[key]
    if self.train:
      mean = x.mean(axis=(0, 1, 2, 3))
      var = x.var(axis=(0, 1, 2, 3))
      n = x.size // x.shape[-1]
      self.new_stats[path] = (0.9 * s['mean'] + 0.1 * mean, 0.9 * s['var'] + 0.1 * var * n / (n - 1))
    else:
      mean, var = s['mean'], s['var']
    return (x - mean) / np.sqrt(var + 1e-5) * p['scale'] + p['bias']

  def kernel(self, path):
    p = self.params
    for key in path:
      p = p[key]
    return np.asarray(p['kernel'], np.float64)

  def block(self, x, name, stride):
    relu = lambda v: np.maximum(v, 0)
    path = (name, 'block_0')
    out = relu(self.bn(_np_conv3d(x, self.kernel(path + ('conv1',)), stride, 1), path + ('norm1',)))
    out = self.bn(_np_conv3d(out, self.kernel(path + ('conv2',)), 1, 1), path + ('norm2',))
    if stride != 1:
      x = self.bn(_np_conv3d(x, self.kernel(path + ('downsample_conv',)), stride, 0), path + ('downsample_norm',))
    return relu(out + x)

  def __call__(self, x):
    relu = lambda v: np.maximum(v, 0)
    d0 = self.block(x, 'down_layer_0', 1)
    d1 = self.block(d0, 'down_layer_1', 2)
    d2 = self.block(d1, 'down_layer_2', 2)

    def out_block(v, i):
      return relu(self.bn(_np_conv3d(v, self.kernel((f'out_block_{i}', 'conv')), 1, 1), (f'out_block_{i}', 'norm')))

    def up_block(v, i):
      v = relu(self.bn(_np_conv_transpose_2x(v, self.kernel((f'up_block_{i}', 'upsample'))),
                       (f'up_block_{i}', 'upsample_norm')))
      return relu(self.bn(_np_conv3d(v, self.kernel((f'up_block_{i}', 'conv')), 1, 1), (f'up_block_{i}', 'norm')))

    out2 = out_block(d2, 2)
    u1 = up_block(d2, 2) + d1
    out1 = out_block(u1, 1)
    u0 = up_block(u1, 1) + d0
    out0 = out_block(u0, 0)
    return [out0, out1, out2]


def _random_variables(shapes, seed):
  """Numpy values for an eval_shape'd variable tree (no RNG compilation): kernels ~ N(0, 1 / fan_in), BN affine
  and running statistics away from their init so that every one of them matters."""
  rng = np.random.default_rng(seed)
  flat = {}
  for path, leaf in flax.traverse_util.flatten_dict(shapes).items():
    if path[-1] == 'kernel':
      value = rng.standard_normal(leaf.shape) / np.sqrt(np.prod(leaf.shape[:-1]))
    elif path[-1] in ('scale', 'var'):
      value = rng.uniform(0.5, 1.5, leaf.shape)
    else:
      value = 0.2 * rng.standard_normal(leaf.shape)
    flat[path] = value.astype(np.float32)
  return flax.traverse_util.unflatten_dict(flat)


def _small_case(seed=0):
  x = np.random.default_rng(seed).standard_normal((2, 8, 4, 4, 4)).astype(np.float32)
  neck = neck3d.FastIndoorImVoxelNeck(out_channels=3)
  variables = _random_variables(_shapes(neck, x, train=False), seed + 1)
  return x, neck, variables


@pytest.mark.parametrize('train', [True, False])
def test_neck_matches_numpy_wiring_and_batch_norm(train):
  x, neck, variables = _small_case()
  params64 = jax.tree_util.tree_map(lambda p: np.asarray(p, np.float64), variables['params'])
  stats64 = jax.tree_util.tree_map(lambda p: np.asarray(p, np.float64), variables['batch_stats'])
  reference = _NumpyNeck(params64, stats64, train)
  expected = reference(np.asarray(x, np.float64))
  if train:
    outs, updates = jax.jit(lambda v, x: neck.apply(v, x, train=True, mutable=['batch_stats']))(variables, x)
    flat = flax.traverse_util.flatten_dict(updates['batch_stats'])
    assert len(reference.new_stats) == len(flat) // 2 == 15
    for path, (mean, var) in reference.new_stats.items():
      np.testing.assert_allclose(flat[path + ('mean',)], mean, rtol=1e-4, atol=1e-5, err_msg=str(path))
      np.testing.assert_allclose(flat[path + ('var',)], var, rtol=1e-4, atol=1e-5, err_msg=str(path))
      assert not np.allclose(flat[path + ('var',)], flax.traverse_util.flatten_dict(
          variables['batch_stats'])[path + ('var',)])
  else:
    outs = jax.jit(lambda v, x: neck.apply(v, x, train=False))(variables, x)
  assert [o.shape for o in outs] == [(2, 8, 4, 4, 3), (2, 4, 2, 2, 3), (2, 2, 1, 1, 3)]
  for got, want in zip(outs, expected):
    np.testing.assert_allclose(got, want, rtol=1e-4, atol=1e-4)


def test_conv_impls_give_the_same_neck_values_and_grads():
  x, _, variables = _small_case(seed=2)

  def loss(params, x, impl):
    neck = neck3d.FastIndoorImVoxelNeck(out_channels=3, conv_impl=impl)
    outs, _ = neck.apply({'params': params, 'batch_stats': variables['batch_stats']}, x, train=True,
                         mutable=['batch_stats'])
    return sum(jnp.sum(jnp.sin(o)) for o in outs)

  results = {impl: jax.jit(jax.value_and_grad(loss, argnums=(0, 1)), static_argnums=2)(variables['params'], x, impl)
             for impl in ('xla', 'slices', 'im2col')}
  for impl in ('slices', 'im2col'):
    np.testing.assert_allclose(results[impl][0], results['xla'][0], rtol=1e-5)
    for a, b in zip(jax.tree_util.tree_leaves(results[impl][1]), jax.tree_util.tree_leaves(results['xla'][1])):
      np.testing.assert_allclose(a, b, rtol=1e-3, atol=1e-4)
  assert np.abs(results['xla'][1][1]).max() > 0


def test_grid_not_divisible_by_four_is_a_clear_error():
  neck = neck3d.FastIndoorImVoxelNeck(out_channels=4)
  with pytest.raises(ValueError, match=r'config\.model\.n_voxels'):
    neck.init(jax.random.key(0), np.zeros((1, 8, 6, 4, 2), np.float32), train=False)
