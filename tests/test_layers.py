"""The layers (models/layers.py): every 3D convolution implementation against a naive numpy loop (values and
gradients), and BatchNorm against the PyTorch formula."""

import functools
import itertools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from nerfdet_jax.models import layers

# (input shape, Cout, kernel, stride, padding): stride 1 / 2, padding 0 / 1, kernel 1 / 3, odd and even sizes.
CASES = (
    ((2, 5, 6, 7, 3), 4, 3, 1, 1),
    ((1, 6, 5, 4, 2), 3, 3, 2, 1),
    ((1, 7, 6, 5, 3), 2, 3, 1, 0),
    ((1, 5, 6, 7, 2), 3, 3, 2, 0),
    ((2, 6, 5, 4, 3), 5, 1, 2, 0),
    ((1, 4, 4, 4, 2), 3, 1, 1, 1),
)


def _numpy_conv3d(x, kernel, stride, padding):
  """Direct definition: out[n, i, j, l, o] = sum over window and cin of x_pad * kernel, one output at a time."""
  x = np.pad(np.asarray(x, np.float64), ((0, 0),) + ((padding, padding),) * 3 + ((0, 0),))
  kernel = np.asarray(kernel, np.float64)
  k = kernel.shape[0]
  out_shape = [(size - k) // stride + 1 for size in x.shape[1:4]]
  out = np.zeros((x.shape[0], *out_shape, kernel.shape[-1]))
  for n, i, j, l in itertools.product(range(x.shape[0]), *[range(size) for size in out_shape]):
    window = x[n, i * stride:i * stride + k, j * stride:j * stride + k, l * stride:l * stride + k]
    out[n, i, j, l] = np.einsum('abci,abcio->o', window, kernel)
  return out


def _numpy_conv3d_vjp(x, kernel, cotangent, stride, padding):
  """Gradients of sum(cotangent * conv3d(x, kernel)) by scattering each output's cotangent back over its window."""
  x_pad = np.pad(np.asarray(x, np.float64), ((0, 0),) + ((padding, padding),) * 3 + ((0, 0),))
  kernel = np.asarray(kernel, np.float64)
  k = kernel.shape[0]
  grad_x = np.zeros_like(x_pad)
  grad_kernel = np.zeros_like(kernel)
  for n, i, j, l in itertools.product(*[range(size) for size in cotangent.shape[:4]]):
    sl = (n, slice(i * stride, i * stride + k), slice(j * stride, j * stride + k), slice(l * stride, l * stride + k))
    g = cotangent[n, i, j, l]
    grad_x[sl] += np.einsum('abcio,o->abci', kernel, g)
    grad_kernel += np.einsum('abci,o->abcio', x_pad[sl], g)
  inner = tuple(slice(padding, size - padding) for size in x_pad.shape[1:4])
  return grad_x[(slice(None),) + inner], grad_kernel


def _numpy_conv_transpose3d(x, kernel, stride):
  """PyTorch ConvTranspose3d (padding 0): every input voxel adds x[i] @ kernel[a, b, c] at s * i + (a, b, c)."""
  x = np.asarray(x, np.float64)
  kernel = np.asarray(kernel, np.float64)
  k = kernel.shape[0]
  out = np.zeros((x.shape[0], *[(size - 1) * stride + k for size in x.shape[1:4]], kernel.shape[-1]))
  for n, i, j, l in itertools.product(*[range(size) for size in x.shape[:4]]):
    for a, b, c in itertools.product(range(k), repeat=3):
      out[n, i * stride + a, j * stride + b, l * stride + c] += x[n, i, j, l] @ kernel[a, b, c]
  return out


def _random_case(shape, cout, k, seed=0):
  rng = np.random.default_rng(seed)
  x = rng.standard_normal(shape).astype(np.float32)
  kernel = rng.standard_normal((k, k, k, shape[-1], cout)).astype(np.float32)
  return x, kernel


@functools.partial(jax.jit, static_argnames=('stride', 'padding', 'impl'))
def _forward_and_grads(x, kernel, cotangent, stride, padding, impl):
  out, vjp = jax.vjp(lambda x, w: layers.conv3d(x, w, stride, padding, impl), x, kernel)
  return (out,) + vjp(cotangent)


@pytest.mark.parametrize('shape,cout,k,stride,padding', CASES)
def test_every_impl_matches_numpy_values_and_grads(shape, cout, k, stride, padding):
  x, kernel = _random_case(shape, cout, k)
  expected = _numpy_conv3d(x, kernel, stride, padding)
  cotangent = np.random.default_rng(1).standard_normal(expected.shape).astype(np.float32)
  expected_gx, expected_gk = _numpy_conv3d_vjp(x, kernel, cotangent, stride, padding)
  for impl in layers.CONV_IMPLS:
    out, grad_x, grad_kernel = _forward_and_grads(x, kernel, cotangent, stride=stride, padding=padding, impl=impl)
    assert out.shape == expected.shape, impl
    np.testing.assert_allclose(out, expected, rtol=1e-4, atol=1e-4, err_msg=impl)
    np.testing.assert_allclose(grad_x, expected_gx, rtol=1e-4, atol=1e-4, err_msg=impl)
    np.testing.assert_allclose(grad_kernel, expected_gk, rtol=1e-4, atol=1e-4, err_msg=impl)


def test_auto_resolves_to_a_known_impl_per_backend():
  auto = layers.auto_conv_impl
  assert auto('cpu', 3, 1, jnp.float32, (1, 40, 40, 16)) == 'winograd4'
  assert auto('cpu', 3, 1, jnp.float32, (1, 20, 20, 8)) == 'winograd'
  assert auto('cpu', 3, 1, jnp.bfloat16, (1, 40, 40, 16)) == 'winograd'
  assert auto('cpu', 3, 1, jnp.float32, (1, 10, 10, 4)) == 'im2col'
  assert auto('cpu', 3, 2) == 'im2col' and auto('cpu', 1, 2) == 'taps'
  assert layers.auto_conv_impl('gpu') == layers.auto_conv_impl('tpu') == 'xla'
  assert layers.auto_conv_impl() in layers.CONV_IMPLS
  x, kernel = _random_case((1, 4, 5, 6, 2), 3, 3)
  np.testing.assert_allclose(layers.conv3d(x, kernel, 1, 1, 'auto'), _numpy_conv3d(x, kernel, 1, 1),
                             rtol=1e-4, atol=1e-4)


@pytest.mark.parametrize('shape,cout,k,stride', [((2, 3, 2, 4, 3), 4, 2, 2), ((1, 2, 3, 2, 2), 3, 3, 2),
                                                 ((1, 3, 2, 2, 2), 2, 2, 1)])
def test_conv_transpose3d_matches_numpy(shape, cout, k, stride):
  x, kernel = _random_case(shape, cout, k, seed=2)
  expected = _numpy_conv_transpose3d(x, kernel, stride)
  impls = ['xla', 'matmul', 'auto'] if k == stride else ['xla', 'auto']
  outs = {}
  for impl in impls:
    outs[impl] = jax.jit(layers.conv_transpose3d, static_argnums=(2, 3))(x, kernel, stride, impl)
    np.testing.assert_allclose(outs[impl], expected, rtol=1e-4, atol=1e-4, err_msg=impl)
  if k == stride:
    # Gradients agree between the matmul + reshuffle and XLA's dilated convolution.
    cotangent = np.random.default_rng(3).standard_normal(expected.shape).astype(np.float32)
    grads = {impl: jax.grad(lambda x, w, impl=impl: jnp.sum(cotangent * layers.conv_transpose3d(x, w, stride,
                                                                                                      impl)),
                            argnums=(0, 1))(x, kernel) for impl in ('xla', 'matmul')}
    for a, b in zip(grads['xla'], grads['matmul']):
      np.testing.assert_allclose(a, b, rtol=1e-4, atol=1e-4)
  else:
    with pytest.raises(ValueError, match='kernel_size == strides'):
      layers.conv_transpose3d(x, kernel, stride, 'matmul')


def test_conv3d_module_params_init_and_bias():
  x = np.random.default_rng(4).standard_normal((1, 6, 6, 4, 64)).astype(np.float32)
  module = layers.Conv3D(32, use_bias=True, impl='slices')
  variables = module.init(jax.random.key(0), x)
  kernel, bias = variables['params']['kernel'], variables['params']['bias']
  assert kernel.shape == (3, 3, 3, 64, 32) and bias.shape == (32,) and kernel.dtype == jnp.float32
  # PyTorch default: uniform(+-1/sqrt(fan_in)), fan_in = 64 * 27, for weight and bias.
  bound = 1 / np.sqrt(64 * 27)
  assert np.abs(kernel).max() <= bound and np.abs(kernel).max() > 0.99 * bound
  np.testing.assert_allclose(np.std(kernel), bound / np.sqrt(3), rtol=0.02)
  assert np.abs(bias).max() <= bound and np.std(bias) > 0.3 * bound
  out = module.apply(variables, x)
  # padding None -> k // 2: same size, and the value is conv + bias.
  np.testing.assert_allclose(out, _numpy_conv3d(x[:, :, :, :, :], kernel, 1, 1) + np.asarray(bias),
                             rtol=1e-4, atol=1e-4)
  # Without bias there is no 'bias' parameter; explicit padding 0 shrinks the volume.
  no_bias = layers.Conv3D(8, kernel_size=3, padding=0)
  params = no_bias.init(jax.random.key(1), x)['params']
  assert set(params) == {'kernel'}
  assert no_bias.apply({'params': params}, x).shape == (1, 4, 4, 2, 8)


def test_conv3d_module_bfloat16_compute_float32_params():
  x, _ = _random_case((1, 4, 4, 4, 8), 8, 3, seed=5)
  module32 = layers.Conv3D(8, impl='slices')
  variables = module32.init(jax.random.key(0), x)
  out16 = layers.Conv3D(8, impl='slices', dtype=jnp.bfloat16).apply(variables, x)
  assert out16.dtype == jnp.bfloat16
  assert variables['params']['kernel'].dtype == jnp.float32
  out32 = module32.apply(variables, x)
  np.testing.assert_allclose(np.asarray(out16, np.float32), out32, rtol=0.05, atol=0.05)


def test_conv_transpose3d_module_init_and_value():
  x, _ = _random_case((1, 2, 3, 2, 16), 1, 1, seed=6)
  module = layers.ConvTranspose3D(8)
  params = module.init(jax.random.key(0), x)['params']
  kernel = params['kernel']
  assert set(params) == {'kernel'} and kernel.shape == (2, 2, 2, 16, 8)
  # PyTorch ConvTranspose3d takes fan_in from weight dim 1 (Cout * k^3).
  bound = 1 / np.sqrt(8 * 8)
  assert np.abs(kernel).max() <= bound and np.abs(kernel).max() > 0.95 * bound
  np.testing.assert_allclose(module.apply({'params': params}, x), _numpy_conv_transpose3d(x, kernel, 2),
                             rtol=1e-4, atol=1e-4)


def test_user_errors_are_clear():
  x, kernel = _random_case((1, 4, 4, 4, 2), 3, 3)
  with pytest.raises(ValueError, match='conv3d_impl'):
    layers.conv3d(x, kernel, 1, 1, 'fft')
  with pytest.raises(ValueError, match='Cin'):
    layers.conv3d(x[..., :1], kernel, 1, 1, 'xla')
  with pytest.raises(ValueError, match='smaller than kernel'):
    layers.conv3d(x[:, :2], kernel, 1, 0, 'xla')


def test_batch_norm_module_matches_pytorch_formula():
  x = np.random.default_rng(3).standard_normal((2, 3, 4, 5, 6)).astype(np.float32) * 2 + 1
  bn = layers.BatchNorm()
  variables = bn.init(jax.random.key(0), x, train=True)
  # Init does not touch the running statistics.
  np.testing.assert_array_equal(variables['batch_stats']['mean'], 0)
  np.testing.assert_array_equal(variables['batch_stats']['var'], 1)
  y, updates = bn.apply(variables, x, train=True, mutable=['batch_stats'])
  flat = x.reshape(-1, 6).astype(np.float64)
  np.testing.assert_allclose(y.reshape(-1, 6), (flat - flat.mean(0)) / np.sqrt(flat.var(0) + 1e-5), atol=1e-5)
  np.testing.assert_allclose(updates['batch_stats']['mean'], 0.1 * flat.mean(0), rtol=1e-5)
  np.testing.assert_allclose(updates['batch_stats']['var'], 0.9 + 0.1 * flat.var(0, ddof=1), rtol=1e-5)
