"""The faster paths compute what the plain ones do: the 2D convolution implementations against
lax.conv_general_dilated (values and both gradients, every shape ResNet / FPN use), Conv2D against flax nn.Conv
with the same parameters, the slice max-pool against nn.max_pool, and the head's fused convolution against three
separate ones. Differences are float rounding only (Winograd's transforms are exact in real arithmetic)."""

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from nerfdet_jax.models import layers
from nerfdet_jax.models import head as head_lib
from nerfdet_jax.models import resnet


def _reference(x, kernel, strides, padding):
  return jax.lax.conv_general_dilated(x, kernel, (strides, strides), [(padding, padding)] * 2,
                                      dimension_numbers=('NHWC', 'HWIO', 'NHWC'),
                                      precision=jax.lax.Precision.HIGHEST)


def _close(actual, expected, rel):
  actual, expected = np.asarray(actual, np.float64), np.asarray(expected, np.float64)
  scale = np.max(np.abs(expected)) + 1e-12
  assert actual.shape == expected.shape
  np.testing.assert_array_less(np.max(np.abs(actual - expected)) / scale, rel)


# (input [N, H, W, Cin], Cout, kernel, stride, padding): ResNet's stem, 3x3 stride 1 and 2, 1x1 stride 1 and 2,
# the FPN's 3x3, odd sizes so the Winograd tiles do not divide the output.
CASES = [((2, 17, 23, 3), 8, 7, 2, 3), ((2, 15, 13, 8), 16, 3, 1, 1), ((1, 15, 13, 8), 16, 3, 2, 1),
         ((2, 9, 11, 8), 12, 1, 1, 0), ((1, 9, 11, 8), 12, 1, 2, 0), ((1, 30, 40, 16), 16, 3, 1, 1)]


@pytest.mark.parametrize('impl', layers.CONV2D_IMPLS)
@pytest.mark.parametrize('shape,cout,k,stride,padding', CASES)
def test_conv2d_impls_match_lax_values_and_gradients(impl, shape, cout, k, stride, padding):
  rng = np.random.default_rng(0)
  x = jnp.asarray(rng.standard_normal(shape), jnp.float32)
  kernel = jnp.asarray(rng.standard_normal((k, k, shape[-1], cout)) / np.sqrt(k * k * shape[-1]), jnp.float32)
  expected, ref_vjp = jax.vjp(lambda a, b: _reference(a, b, stride, padding), x, kernel)
  actual, vjp = jax.vjp(lambda a, b: layers.conv2d(a, b, stride, padding, impl), x, kernel)
  # F(4, 3)'s larger transform constants round ~8x more than a direct convolution (still ~1e-6 relative).
  rel = 2e-5 if impl == 'winograd4' else 5e-6
  _close(actual, expected, rel)
  cotangent = jnp.asarray(rng.standard_normal(expected.shape), jnp.float32)
  for got, want in zip(vjp(cotangent), ref_vjp(cotangent)):
    _close(got, want, 5 * rel)


def test_auto_conv2d_choice():
  auto = layers.auto_conv2d_impl
  assert auto('gpu') == auto('tpu') == 'xla'
  assert auto('cpu', 3, 1, jnp.float32, (40, 60, 80)) == 'winograd4'
  assert auto('cpu', 3, 1, jnp.bfloat16, (40, 60, 80)) == 'winograd'
  assert auto('cpu', 7, 2) == auto('cpu', 3, 2) == auto('cpu', 1, 1) == 'xla_tapgrad'


@pytest.mark.parametrize('k,stride,use_bias', [(3, 1, True), (7, 2, False), (1, 2, False)])
def test_conv2d_module_equals_flax_conv(k, stride, use_bias):
  x = jnp.asarray(np.random.default_rng(1).standard_normal((2, 12, 14, 6)), jnp.float32)
  ours = layers.Conv2D(10, k, stride, padding=k // 2, use_bias=use_bias)
  params = ours.init(jax.random.key(0), x)
  theirs = nn.Conv(10, (k, k), (stride, stride), padding=[(k // 2, k // 2)] * 2, use_bias=use_bias,
                   precision=jax.lax.Precision.HIGHEST)
  assert jax.tree.map(jnp.shape, params) == jax.tree.map(jnp.shape, theirs.init(jax.random.key(0), x))
  _close(ours.apply(params, x), theirs.apply(params, x), 2e-5)


def test_slice_max_pool_equals_flax_max_pool():
  for shape in ((2, 9, 12, 3), (1, 8, 7, 4)):
    x = jnp.asarray(np.random.default_rng(2).standard_normal(shape), jnp.float32)
    expected = nn.max_pool(x, (3, 3), (2, 2), padding=((1, 1), (1, 1)))
    np.testing.assert_array_equal(resnet.max_pool_3x3_s2(x), expected)
    cotangent = jnp.ones(expected.shape)
    grad = jax.vjp(resnet.max_pool_3x3_s2, x)[1](cotangent)[0]
    reference = jax.vjp(lambda a: nn.max_pool(a, (3, 3), (2, 2), padding=((1, 1), (1, 1))), x)[1](cotangent)[0]
    np.testing.assert_allclose(grad, reference)


def test_head_fused_convolution_equals_three_convolutions():
  rng = np.random.default_rng(3)
  levels = [jnp.asarray(rng.standard_normal((1, n, n, m, 8)), jnp.float32) for n, m in ((8, 4), (4, 2), (2, 1))]
  head = head_lib.ImVoxelHead(n_classes=5, n_levels=3, conv_impl='xla')
  params = head.init(jax.random.key(0), levels)['params']
  out = head.apply({'params': params}, levels)
  for level, x in enumerate(levels):
    conv = lambda name: layers.conv3d(x, params[name]['kernel'], 1, 1, 'xla')
    np.testing.assert_allclose(out['ctr'][level], conv('centerness_conv')[..., 0], rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(out['reg'][level], jnp.exp(params[f'scale_{level}'] * conv('reg_conv')),
                               rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(out['cls'][level], conv('cls_conv') + params['cls_conv']['bias'], rtol=1e-5,
                               atol=1e-6)
