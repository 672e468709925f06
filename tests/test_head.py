"""The detection head: shapes on three levels, shared convolutions, init statistics, Scale per level, dtype."""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from nerfdet_jax.models import layers
from nerfdet_jax.models.head import ImVoxelHead

SIZES = [(8, 8, 4), (4, 4, 2), (2, 2, 1)]


def _features(channels, scenes=2, seed=0):
  rng = np.random.default_rng(seed)
  return [jnp.asarray(rng.normal(size=(scenes,) + size + (channels,)), jnp.float32) for size in SIZES]


def _key(seed):
  # XLA:CPU takes seconds to compile threefry for each new shape; the counter-based 'rbg' generator does not.
  return jax.random.key(seed, impl='rbg')


def test_shapes_shared_convs_and_scales():
  head = ImVoxelHead(n_classes=5, conv_impl='xla')
  features = _features(8)
  params = jax.jit(head.init)(_key(1), features)['params']
  apply = jax.jit(head.apply)
  out = apply({'params': params}, features)
  for level, size in enumerate(SIZES):
    assert out['cls'][level].shape == (2,) + size + (5,)
    assert out['ctr'][level].shape == (2,) + size
    assert out['reg'][level].shape == (2,) + size + (6,)
    assert (np.asarray(out['reg'][level]) > 0).all()
  assert sorted(params) == ['centerness_conv', 'cls_conv', 'reg_conv', 'scale_0', 'scale_1', 'scale_2']
  assert all(float(params[f'scale_{l}']) == 1.0 for l in range(3))
  # One set of conv weights serves every level: recompute level 2 with a reference convolution.
  x = features[2]
  ref = lambda name: layers.conv3d_xla(x, params[name]['kernel'], 1, 1)
  np.testing.assert_allclose(out['ctr'][2], ref('centerness_conv')[..., 0], rtol=1e-5, atol=1e-6)
  np.testing.assert_allclose(out['cls'][2], ref('cls_conv') + params['cls_conv']['bias'], rtol=1e-5, atol=1e-6)
  np.testing.assert_allclose(out['reg'][2], np.exp(ref('reg_conv')), rtol=1e-5)
  # reg = exp(scale_l * conv): scale_1 = 2 squares level 1 and leaves the others alone.
  scaled = dict(params, scale_1=jnp.float32(2.0))
  out2 = apply({'params': scaled}, features)
  np.testing.assert_allclose(out2['reg'][1], np.asarray(out['reg'][1]) ** 2, rtol=1e-5)
  np.testing.assert_array_equal(out2['reg'][0], out['reg'][0])
  np.testing.assert_array_equal(out2['cls'][1], out['cls'][1])
  grads = jax.jit(jax.grad(lambda p: sum(jnp.sum(r) for r in head.apply({'params': p}, features)['reg'])))(params)
  assert all(float(grads[f'scale_{l}']) != 0 for l in range(3))


def test_init_statistics_and_parameter_count():
  channels, n_classes = 128, 18
  head = ImVoxelHead(n_classes=n_classes)
  shapes = [jax.ShapeDtypeStruct((1,) + size + (channels,), jnp.float32) for size in SIZES]
  params = jax.jit(lambda k: head.init(k, [jnp.zeros(s.shape) for s in shapes]))(_key(3))['params']
  count = sum(p.size for p in jax.tree.leaves(params))
  assert count == 27 * channels * (1 + 6 + n_classes) + n_classes + 3
  assert 'bias' not in params['centerness_conv'] and 'bias' not in params['reg_conv']
  np.testing.assert_allclose(params['cls_conv']['bias'], -math.log(0.99 / 0.01), rtol=1e-6)
  np.testing.assert_allclose(params['cls_conv']['bias'], -4.59512, atol=1e-5)
  for name, cout in (('centerness_conv', 1), ('reg_conv', 6), ('cls_conv', n_classes)):
    kernel = np.asarray(params[name]['kernel'])
    assert kernel.shape == (3, 3, 3, channels, cout)
    # std 0.01 within sampling error (the smallest kernel has 3456 entries: ~1.2% relative error of the std).
    assert abs(kernel.std() - 0.01) < 0.0006 and abs(kernel.mean()) < 0.0006


def test_bfloat16_compute_returns_float32():
  head = ImVoxelHead(n_classes=4, dtype=jnp.bfloat16)
  features = [f.astype(jnp.bfloat16) for f in _features(8, scenes=1)]
  variables = jax.jit(head.init)(_key(0), features)
  out = jax.jit(head.apply)(variables, features)
  assert all(x.dtype == jnp.float32 for key in out for x in out[key])
  reference = jax.jit(ImVoxelHead(n_classes=4).apply)(variables, [f.astype(jnp.float32) for f in features])
  np.testing.assert_allclose(out['reg'][0], reference['reg'][0], rtol=3e-2)
  with pytest.raises(ValueError, match='n_levels=3'):
    head.apply(variables, features[:2])
