"""3D convolutions over channels-last volumes, with interchangeable implementations.

Volumes are [N, X, Y, Z, C]. The kernel parameter is 'kernel' [k, k, k, Cin, Cout] (the layout of flax nn.Conv), so a
checkpoint does not depend on which implementation computed it. Every implementation computes exactly the same
function (tests/test_conv3d.py checks values and gradients against a naive loop), they differ only in speed and memory:

  'xla'     lax.conv_general_dilated in 3D.
  'slices'  a sum over the kernel's k depth (z) slices of 2D convolutions over (x, y), with z folded into the batch:
            XLA:CPU's 3D convolution is far slower than its 2D one (DESIGN.md section 9).
  'stack2d' the k depth-shifted copies of the input concatenated on channels, then one 2D convolution with k * Cin
            input channels (one larger 2D convolution instead of k smaller ones; k times the input memory).
  'im2col'  all k^3 shifted copies gathered into patches [.., k^3 * Cin], then one matmul (k^3 times the input memory).
  'taps'    a sum over the k^3 kernel taps of (shifted input) @ kernel[tap]: k^3 matmuls, no patch tensor.
  'auto'    the fastest measured on the backend in use (benchmarks/conv3d.py): see `auto_conv_impl`.

Padding is symmetric zero padding on all three axes (PyTorch's Conv3d `padding=p`); the output size per axis is
floor((n + 2p - k) / s) + 1.
"""

from collections.abc import Callable
import math

import flax.linen as nn
import jax
from jax import lax
import jax.numpy as jnp

Array = jnp.ndarray

CONV_IMPLS = ('xla', 'slices', 'stack2d', 'im2col', 'taps')
TRANSPOSE_IMPLS = ('xla', 'matmul')


def auto_conv_impl(backend: str | None = None) -> str:
  """What impl='auto' runs on `backend` (default: jax.default_backend()), from benchmarks/conv3d.py.

  GPU / TPU: 'xla'. CPU: 'slices'. On 2 shared (heavily loaded) cores, the whole 3D neck at 40x40x16x256 in train
  mode took 11.7-12.4 s forward + backward with 'slices', 13.5 s with 'im2col' everywhere and 18 s with 'im2col'
  on all but the level-0 convolutions; forward alone 2.5-2.7 s with 'slices'. Single convolutions favoured 'im2col'
  in the backward (XLA's own stride-2 3D backward was 8-9x slower than both), but that did not carry over to the
  whole neck, and 'im2col' needs a k^3-times-larger temporary (0.7 GB at level 0).
  """
  backend = jax.default_backend() if backend is None else backend
  return 'slices' if backend == 'cpu' else 'xla'


def torch_conv_kernel_init(key, shape, dtype=jnp.float32):
  """PyTorch's Conv default: kaiming_uniform(a=sqrt(5)) == uniform(+-1/sqrt(fan_in)), fan_in = Cin * k^3.

  shape: [k, k, k, Cin, Cout].
  """
  return nn.initializers.variance_scaling(1.0 / 3.0, 'fan_in', 'uniform')(key, shape, dtype)


def _uniform(bound: float) -> Callable:
  def init(key, shape, dtype=jnp.float32):
    return jax.random.uniform(key, shape, dtype, -bound, bound)
  return init


def _resolve_impl(impl: str, known: tuple[str, ...], auto: str, what: str) -> str:
  if impl == 'auto':
    return auto
  if impl not in known:
    raise ValueError(f'{what}: impl={impl!r} is not one of {("auto",) + known}; set config.model.conv3d_impl '
                     'to one of them.')
  return impl


def _out_size(n: int, k: int, s: int, p: int) -> int:
  return (n + 2 * p - k) // s + 1


def _strided(x: Array, axis: int, start: int, count: int, stride: int) -> Array:
  """x[start : start + stride * (count - 1) + 1 : stride] along `axis` (a static strided slice)."""
  return lax.slice_in_dim(x, start, start + stride * (count - 1) + 1, stride, axis)


def conv3d_xla(x: Array, kernel: Array, strides: int, padding: int) -> Array:
  """x: [N, X, Y, Z, Cin]; kernel: [k, k, k, Cin, Cout] -> [N, X', Y', Z', Cout] (cross-correlation, as PyTorch)."""
  return lax.conv_general_dilated(x, kernel, (strides,) * 3, [(padding, padding)] * 3,
                                  dimension_numbers=('NDHWC', 'DHWIO', 'NDHWC'))


def conv3d_slices(x: Array, kernel: Array, strides: int, padding: int) -> Array:
  """Same as `conv3d_xla`, as a sum over kernel depth slices of 2D convolutions with z folded into the batch."""
  n, _, _, depth, cin = x.shape
  k = kernel.shape[2]
  out_depth = _out_size(depth, k, strides, padding)
  # [N, Z, X, Y, C] once, so that each depth slice is a contiguous batch of 2D images.
  x = jnp.moveaxis(x, 3, 1)
  x = jnp.pad(x, ((0, 0), (padding, padding), (0, 0), (0, 0), (0, 0)))
  total = None
  for kz in range(k):
    planes = _strided(x, 1, kz, out_depth, strides)
    planes = planes.reshape((n * out_depth,) + planes.shape[2:4] + (cin,))
    part = lax.conv_general_dilated(planes, kernel[:, :, kz], (strides,) * 2, [(padding, padding)] * 2,
                                    dimension_numbers=('NHWC', 'HWIO', 'NHWC'))
    total = part if total is None else total + part
  total = total.reshape((n, out_depth) + total.shape[1:])
  return jnp.moveaxis(total, 1, 3)


def conv3d_stack2d(x: Array, kernel: Array, strides: int, padding: int) -> Array:
  """Same as `conv3d_xla`, as one 2D convolution over the k depth-shifted copies stacked on channels."""
  n, _, _, depth, cin = x.shape
  k, cout = kernel.shape[2], kernel.shape[4]
  out_depth = _out_size(depth, k, strides, padding)
  x = jnp.moveaxis(x, 3, 1)
  x = jnp.pad(x, ((0, 0), (padding, padding), (0, 0), (0, 0), (0, 0)))
  # Channel index kz * Cin + c, matching kernel[kx, ky, kz, c] reshaped to [k, k, k * Cin].
  stacked = jnp.concatenate([_strided(x, 1, kz, out_depth, strides) for kz in range(k)], axis=-1)
  stacked = stacked.reshape((n * out_depth,) + stacked.shape[2:4] + (k * cin,))
  out = lax.conv_general_dilated(stacked, kernel.reshape(k, k, k * cin, cout), (strides,) * 2,
                                 [(padding, padding)] * 2, dimension_numbers=('NHWC', 'HWIO', 'NHWC'))
  out = out.reshape((n, out_depth) + out.shape[1:])
  return jnp.moveaxis(out, 1, 3)


def _shifted_views(x: Array, k: int, strides: int, padding: int):
  """Yields ((a, b, c), x_pad[:, a::s, b::s, c::s] cropped to the output size) over all k^3 taps, a-major."""
  out_shape = [_out_size(n, k, strides, padding) for n in x.shape[1:4]]
  x = jnp.pad(x, ((0, 0),) + ((padding, padding),) * 3 + ((0, 0),))
  for a in range(k):
    xa = _strided(x, 1, a, out_shape[0], strides)
    for b in range(k):
      xab = _strided(xa, 2, b, out_shape[1], strides)
      for c in range(k):
        yield (a, b, c), _strided(xab, 3, c, out_shape[2], strides)


def conv3d_im2col(x: Array, kernel: Array, strides: int, padding: int) -> Array:
  """Same as `conv3d_xla`, as patches [N, X', Y', Z', k^3 * Cin] @ kernel.reshape(k^3 * Cin, Cout)."""
  k, cin, cout = kernel.shape[0], kernel.shape[3], kernel.shape[4]
  patches = jnp.concatenate([view for _, view in _shifted_views(x, k, strides, padding)], axis=-1)
  return patches @ kernel.reshape(k ** 3 * cin, cout)


def conv3d_taps(x: Array, kernel: Array, strides: int, padding: int) -> Array:
  """Same as `conv3d_xla`, as a sum over the k^3 taps of shifted input @ kernel[a, b, c] ([Cin, Cout])."""
  k = kernel.shape[0]
  total = None
  for (a, b, c), view in _shifted_views(x, k, strides, padding):
    part = view @ kernel[a, b, c]
    total = part if total is None else total + part
  return total


_CONV_FNS = {'xla': conv3d_xla, 'slices': conv3d_slices, 'stack2d': conv3d_stack2d, 'im2col': conv3d_im2col,
             'taps': conv3d_taps}


def conv3d(x: Array, kernel: Array, strides: int = 1, padding: int = 0, impl: str = 'auto') -> Array:
  """3D cross-correlation (PyTorch Conv3d semantics, no bias), channels-last.

  Args:
    x: [N, X, Y, Z, Cin].
    kernel: [k, k, k, Cin, Cout] (cubic kernels only).
    strides: the same stride on all three axes.
    padding: symmetric zero padding on all three axes.
    impl: one of CONV_IMPLS or 'auto' (`auto_conv_impl` for jax.default_backend()).

  Returns:
    [N, X', Y', Z', Cout] with X' = floor((X + 2 padding - k) / strides) + 1 (same for Y, Z).
  """
  k = kernel.shape[0]
  if kernel.ndim != 5 or kernel.shape[:3] != (k, k, k) or kernel.shape[3] != x.shape[-1] or x.ndim != 5:
    raise ValueError(f'conv3d: expected x [N, X, Y, Z, Cin] and kernel [k, k, k, Cin, Cout], got x {x.shape} and '
                     f'kernel {kernel.shape}.')
  if any(_out_size(n, k, strides, padding) < 1 for n in x.shape[1:4]):
    raise ValueError(f'conv3d: volume {x.shape[1:4]} is smaller than kernel {k} with padding {padding}.')
  impl = _resolve_impl(impl, CONV_IMPLS, auto_conv_impl(), 'conv3d')
  return _CONV_FNS[impl](x, kernel, strides, padding)


def conv_transpose3d(x: Array, kernel: Array, strides: int = 2, impl: str = 'auto') -> Array:
  """3D transposed convolution (PyTorch ConvTranspose3d semantics, padding 0, no bias), channels-last.

  out[s i + a, s j + b, s l + c, o] += sum_cin x[i, j, l, cin] kernel[a, b, c, cin, o]: the kernel is PyTorch's
  weight [Cin, Cout, k, k, k] transposed to [k, k, k, Cin, Cout], without a spatial flip.

  Args:
    x: [N, X, Y, Z, Cin].
    kernel: [k, k, k, Cin, Cout].
    strides: the same stride on all axes.
    impl: 'xla' (lax.conv_general_dilated with input dilation; any k, s) or 'matmul' (k == s only: the windows do
      not overlap, so it is one per-voxel matmul to k^3 * Cout followed by a depth-to-space reshuffle); 'auto' is
      'matmul' when k == s, else 'xla'.

  Returns:
    [N, (X - 1) s + k, (Y - 1) s + k, (Z - 1) s + k, Cout].
  """
  k, cin, cout = kernel.shape[0], kernel.shape[3], kernel.shape[4]
  if kernel.ndim != 5 or kernel.shape[:3] != (k, k, k) or cin != x.shape[-1] or x.ndim != 5:
    raise ValueError(f'conv_transpose3d: expected x [N, X, Y, Z, Cin] and kernel [k, k, k, Cin, Cout], got x '
                     f'{x.shape} and kernel {kernel.shape}.')
  impl = _resolve_impl(impl, TRANSPOSE_IMPLS, 'matmul' if k == strides else 'xla', 'conv_transpose3d')
  if impl == 'xla':
    return lax.conv_general_dilated(x, kernel[::-1, ::-1, ::-1], (1, 1, 1), [(k - 1, k - 1)] * 3,
                                    lhs_dilation=(strides,) * 3, dimension_numbers=('NDHWC', 'DHWIO', 'NDHWC'))
  if k != strides:
    raise ValueError(f"conv_transpose3d: impl='matmul' needs kernel_size == strides, got {k} and {strides}; "
                     "use impl='xla'.")
  n, sx, sy, sz, _ = x.shape
  # [Cin, k, k, k, Cout] flattened so that each input voxel emits its k^3 output voxels' features.
  weight = jnp.moveaxis(kernel, 3, 0).reshape(cin, k ** 3 * cout)
  out = (x @ weight).reshape(n, sx, sy, sz, k, k, k, cout)
  out = out.transpose(0, 1, 4, 2, 5, 3, 6, 7)
  return out.reshape(n, sx * k, sy * k, sz * k, cout)


class Conv3D(nn.Module):
  """3D convolution (PyTorch Conv3d semantics) on [N, X, Y, Z, Cin] -> [N, X', Y', Z', features]."""
  features: int                           # output channels
  kernel_size: int = 3                    # cubic kernel edge k
  strides: int = 1                        # the same stride on x, y, z
  padding: int | None = None              # symmetric zero padding; None -> k // 2 ('same' for odd k at stride 1)
  use_bias: bool = False
  impl: str = 'auto'                      # one of CONV_IMPLS or 'auto'; the value computed does not depend on it
  dtype: jnp.dtype = jnp.float32          # computation dtype; parameters stay float32
  kernel_init: Callable = torch_conv_kernel_init
  bias_init: Callable | None = None       # None -> PyTorch default uniform(+-1/sqrt(Cin * k^3))

  @nn.compact
  def __call__(self, x: Array) -> Array:
    k = self.kernel_size
    cin = x.shape[-1]
    kernel = self.param('kernel', self.kernel_init, (k, k, k, cin, self.features), jnp.float32)
    padding = k // 2 if self.padding is None else self.padding
    y = conv3d(x.astype(self.dtype), kernel.astype(self.dtype), self.strides, padding, self.impl)
    if self.use_bias:
      bias_init = self.bias_init or _uniform(1.0 / math.sqrt(cin * k ** 3))
      bias = self.param('bias', bias_init, (self.features,), jnp.float32)
      y = y + bias.astype(self.dtype)
    return y


class ConvTranspose3D(nn.Module):
  """3D transposed convolution (PyTorch ConvTranspose3d, padding 0): [N, X, Y, Z, Cin] ->
  [N, (X - 1) s + k, (Y - 1) s + k, (Z - 1) s + k, features] ([N, 2X, 2Y, 2Z, features] for the default k = s = 2).
  See `conv_transpose3d` for the kernel layout (PyTorch's weight transposed, not flipped)."""
  features: int                           # output channels
  kernel_size: int = 2                    # cubic kernel edge k
  strides: int = 2                        # the same stride on x, y, z
  use_bias: bool = False
  impl: str = 'auto'                      # 'xla' | 'matmul' | 'auto'
  dtype: jnp.dtype = jnp.float32          # computation dtype; parameters stay float32

  @nn.compact
  def __call__(self, x: Array) -> Array:
    k = self.kernel_size
    # PyTorch computes the transposed conv's fan_in from weight dim 1, i.e. Cout * k^3: bound 1/sqrt(Cout * k^3).
    bound = 1.0 / math.sqrt(self.features * k ** 3)
    kernel = self.param('kernel', _uniform(bound), (k, k, k, x.shape[-1], self.features), jnp.float32)
    y = conv_transpose3d(x.astype(self.dtype), kernel.astype(self.dtype), self.strides, self.impl)
    if self.use_bias:
      bias = self.param('bias', _uniform(bound), (self.features,), jnp.float32)
      y = y + bias.astype(self.dtype)
    return y
