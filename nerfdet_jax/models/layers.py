"""The layers every network here is built from: 2D and 3D convolutions with interchangeable implementations, the
3D transposed convolution, and PyTorch-semantics BatchNorm.

The 3D convolutions work on channels-last volumes.

Volumes are [N, X, Y, Z, C]. The kernel parameter is 'kernel' [k, k, k, Cin, Cout] (the layout of flax nn.Conv), so a
checkpoint does not depend on which implementation computed it. Every implementation computes exactly the same
function (tests/test_layers.py checks values and gradients against a naive loop), they differ only in speed and memory:

  'xla'     lax.conv_general_dilated in 3D.
  'slices'  a sum over the kernel's k depth (z) slices of 2D convolutions over (x, y), with z folded into the batch:
            XLA:CPU's 3D convolution is far slower than its 2D one (docs/conventions.md).
  'stack2d' the k depth-shifted copies of the input concatenated on channels, then one 2D convolution with k * Cin
            input channels (one larger 2D convolution instead of k smaller ones; k times the input memory).
  'im2col'  all k^3 shifted copies gathered into patches [.., k^3 * Cin], then one matmul (k^3 times the input memory).
  'taps'    a sum over the k^3 kernel taps of (shifted input) @ kernel[tap]: k^3 matmuls, no patch tensor.
  'winograd'  Winograd's minimal filtering F(2x2x2, 3x3x3) (Lavin & Gray, 2016): each 4^3 input tile and the
            kernel are transformed, multiplied channel-wise as 64 matmuls, and the products transformed back to a
            2^3 output tile: 64 products per 8 outputs instead of 216. Stride-1 3x3x3 convolutions only; other
            shapes fall back to the direct implementation `auto_conv_impl` names for them on CPU.
  'winograd4' the same with F(4x4x4, 3x3x3): 216 products per 64 outputs (8x fewer than direct) and a smaller
            transformed tensor, at the price of larger transform constants (rounding error ~2e-6 relative rms in
            float32, ~8x that of a direct convolution; F(2, 3)'s is that of a direct convolution).
  'auto'    the fastest measured on the backend in use (benchmarks/conv3d.py): see `auto_conv_impl`.

Padding is symmetric zero padding on all three axes (PyTorch's Conv3d `padding=p`); the output size per axis is
floor((n + 2p - k) / s) + 1. The Winograd implementations compute the same function up to float rounding (the
transforms are exact in real arithmetic); tests/test_layers.py bounds the difference.
"""

from collections.abc import Callable
import functools
import math

import flax.linen as nn
import jax
from jax import lax
import jax.numpy as jnp
import numpy as np

Array = jnp.ndarray

CONV_IMPLS = ('xla', 'slices', 'stack2d', 'im2col', 'taps', 'winograd', 'winograd4')
TRANSPOSE_IMPLS = ('xla', 'matmul')

# conv2d and conv3d are compiled as one program per shape and settings: inside a jitted model they are inlined as
# any other function; run op by op (an eager model.apply) each is one dispatch instead of the hundreds of slices
# and adds of a Winograd transform.
_jit_per_shape = functools.partial(jax.jit, static_argnames=('strides', 'padding', 'impl'))


def auto_conv_impl(backend: str | None = None, kernel_size: int = 3, strides: int = 1,
                   dtype: jnp.dtype = jnp.float32, spatial_shape: tuple[int, ...] | None = None) -> str:
  """What impl='auto' runs for one convolution on `backend` (default: jax.default_backend()).

  GPU / TPU: 'xla' (cuDNN / the TPU convolution emitter). CPU (the measurements behind each threshold:
  benchmarks/HISTORY.md):
    stride-1 3x3x3 with >= 128 F(4, 3) output tiles -> 'winograd4' in float32, 'winograd' in bfloat16;
    stride-1 3x3x3 with >= 256 F(2, 3) tiles -> 'winograd';
    smaller stride-1 3x3x3 and strided 3x3x3 -> 'im2col';
    1x1x1 -> 'taps' (one matmul of the strided input).

  Args:
    backend: 'cpu', 'gpu', 'tpu' (None: the default backend).
    kernel_size, strides: of the convolution.
    dtype: its compute dtype.
    spatial_shape: its output (N, X, Y, Z), batch included, when known (None: taken as large).
  """
  backend = jax.default_backend() if backend is None else backend
  if backend != 'cpu':
    return 'xla'
  if kernel_size == 1:
    return 'taps'
  if kernel_size == 3 and strides == 1:
    if spatial_shape is None or _winograd_tiles(spatial_shape, 4) >= 128:
      return 'winograd4' if jnp.dtype(dtype) == jnp.float32 else 'winograd'
    if _winograd_tiles(spatial_shape, 2) >= 256:
      return 'winograd'
  return 'im2col'


def _winograd_tiles(shape: tuple[int, ...], tile: int) -> int:
  """Number of F(tile, 3) output tiles of an output (N, *spatial): N * prod(ceil(size / tile))."""
  return shape[0] * math.prod(-(-size // tile) for size in shape[1:])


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


# Winograd F(m, 3) matrices in 1D: out = AT @ ((G @ g) * (BT @ d)) for an input tile d of m + 2 values and a 3-tap
# filter g (a correlation, as convolutions in networks); 3D applies each along x, y, z. They are the Toom-Cook
# construction on interpolation points plus the point at infinity (Lavin & Gray, 2016): F(2, 3) on 0, 1, -1;
# F(4, 3) on 0, 1, -1, 1/2, -2 rather than the usual 0, +-1, +-2, which halves its float32 rounding error (the
# point choice of Barabasz et al., 2020).
_WINOGRAD = {
    2: (np.array([[1, 0, -1, 0], [0, 1, 1, 0], [0, -1, 1, 0], [0, 1, 0, -1]], np.float64),
        np.array([[1, 0, 0], [1 / 2, 1 / 2, 1 / 2], [1 / 2, -1 / 2, 1 / 2], [0, 0, 1]], np.float64),
        np.array([[1, 1, 1, 0], [0, 1, -1, -1]], np.float64)),
    4: (np.array([[1, -3 / 2, -2, 3 / 2, 1, 0], [0, -1, 1 / 2, 5 / 2, 1, 0], [0, 1, -5 / 2, 1 / 2, 1, 0],
                  [0, -2, -1, 2, 1, 0], [0, 1 / 2, -1, -1 / 2, 1, 0], [0, 1, -3 / 2, -2, 3 / 2, 1]], np.float64),
        np.array([[1, 0, 0], [1 / 3, 1 / 3, 1 / 3], [-1 / 3, 1 / 3, -1 / 3], [-16 / 15, -8 / 15, -4 / 15],
                  [1 / 15, -2 / 15, 4 / 15], [0, 0, 1]], np.float64),
        np.array([[1, 1, 1, 1, 1, 0], [0, 1, -1, 1 / 2, -2, 0], [0, 1, 1, 1 / 4, 4, 0], [0, 1, -1, 1 / 8, -8, 1]],
                 np.float64)),
}


def _linear_combination(coefficients, parts):
  """sum_i coefficients[i] * parts[i], skipping zero coefficients and multiplying only by values other than +-1."""
  total = None
  for coefficient, part in zip(coefficients, parts):
    if coefficient == 0:
      continue
    term = part if coefficient == 1 else -part if coefficient == -1 else part * float(coefficient)
    total = term if total is None else total + term
  return total


def _winograd_kernel(kernel: Array, tile: int) -> Array:
  """kernel [3] * d + [Cin, Cout] -> G g G^T on every axis: [(tile + 2)^d, Cin, Cout], the transformed taps
  ordered with the LAST spatial axis major (the order `winograd_conv` stacks its input components in)."""
  _, g, _ = _WINOGRAD[tile]
  dims = kernel.ndim - 2
  alpha = tile + 2
  # One [alpha^d, 3^d] Kronecker matrix applied as a single matmul (a d-factor einsum is several times slower).
  letters = 'abcdef'[:dims]
  kron = np.einsum(','.join(f'{p.upper()}{p}' for p in letters) + '->' + letters.upper()[::-1] + letters,
                   *([g] * dims)).reshape(alpha ** dims, 3 ** dims)
  cin, cout = kernel.shape[-2], kernel.shape[-1]
  return (jnp.asarray(kron, kernel.dtype) @ kernel.reshape(3 ** dims, cin * cout)).reshape(alpha ** dims, cin, cout)


def winograd_conv(x: Array, kernel: Array, padding: int, tile: int = 2) -> Array:
  """Stride-1 3^d cross-correlation by Winograd F(tile^d, 3^d), channels-last, d = 2 or 3 spatial axes.

  The input is cut into overlapping (tile + 2)^d tiles at stride `tile` (the output padded up to a multiple of
  `tile` on each axis, then cropped). The input, kernel and output transforms run in float32 whatever the input
  dtype; the (tile + 2)^d channel matmuls run in the kernel's dtype with float32 accumulation. Every step is a
  slice, an add or a matmul, so the gradient (by autodiff) is matmuls too.

  Args:
    x: [N, *spatial, Cin].
    kernel: [3] * d + [Cin, Cout].
    padding: symmetric zero padding on every spatial axis.
    tile: 2 (F(2, 3)) or 4 (F(4, 3)).

  Returns:
    [N, *(spatial + 2 padding - 2), Cout] in the kernel's dtype.
  """
  bt, _, at = _WINOGRAD[tile]
  dims = x.ndim - 2
  alpha = tile + 2
  n, cin, cout = x.shape[0], x.shape[-1], kernel.shape[-1]
  spatial = x.shape[1:-1]
  out_shape = [_out_size(size, 3, 1, padding) for size in spatial]
  tiles = [-(-size // tile) for size in out_shape]
  # Pad so that the last tile of each axis is complete: tile * tiles + 2 input positions.
  x = jnp.pad(x.astype(jnp.float32),
              ((0, 0),) + tuple((padding, tile * t + 2 - size - padding) for t, size in zip(tiles, spatial))
              + ((0, 0),))
  # Input transform BT d along each spatial axis in turn; each stacks its alpha components on a new leading axis,
  # so the result is [alpha (axis d), ..., alpha (axis 1), N, T_1, ..., T_d, Cin] with no transpose.
  transformed = x
  for axis_index, count in enumerate(tiles):
    axis = 2 * axis_index + 1   # the spatial axis, behind the axis_index leading component axes
    taps = [_strided(transformed, axis, a, count, tile) for a in range(alpha)]
    transformed = jnp.stack([_linear_combination(row, taps) for row in bt], axis=0)
  compute_dtype = kernel.dtype
  transformed = transformed.reshape(alpha ** dims, -1, cin).astype(compute_dtype)
  weights = _winograd_kernel(kernel.astype(jnp.float32), tile).astype(compute_dtype)
  products = lax.dot_general(transformed, weights, (((2,), (1,)), ((0,), (0,))),
                             preferred_element_type=jnp.float32)
  products = products.reshape((alpha,) * dims + (n,) + tuple(tiles) + (cout,))
  for axis in range(dims):
    parts = [lax.index_in_dim(products, i, axis, keepdims=False) for i in range(alpha)]
    products = jnp.stack([_linear_combination(row, parts) for row in at], axis=axis)
  # [tile (axis d), ..., tile (axis 1), N, T_1, ..., T_d, Cout] -> [N, T_1, tile, ..., T_d, tile, Cout].
  order = [dims] + [axis for i in range(1, dims + 1) for axis in (dims + i, dims - i)] + [2 * dims + 1]
  out = products.transpose(order).reshape((n,) + tuple(tile * t for t in tiles) + (cout,))
  return out[(slice(None),) + tuple(slice(0, size) for size in out_shape)].astype(compute_dtype)


def conv3d_winograd(x: Array, kernel: Array, strides: int, padding: int, tile: int = 2) -> Array:
  """Same as `conv3d_xla` for stride-1 3x3x3 kernels, by Winograd F(tile^3, 3^3) (`winograd_conv`); other shapes
  fall back to the direct implementation that `auto_conv_impl('cpu', ...)` names for them."""
  k = kernel.shape[0]
  if k != 3 or strides != 1:
    fallback = auto_conv_impl('cpu', k, strides)
    return _CONV_FNS[fallback](x, kernel, strides, padding)
  return winograd_conv(x, kernel, padding, tile)


def conv3d_winograd4(x: Array, kernel: Array, strides: int, padding: int) -> Array:
  """`conv3d_winograd` with F(4^3, 3^3) tiles."""
  return conv3d_winograd(x, kernel, strides, padding, tile=4)


_CONV_FNS = {'xla': conv3d_xla, 'slices': conv3d_slices, 'stack2d': conv3d_stack2d, 'im2col': conv3d_im2col,
             'taps': conv3d_taps, 'winograd': conv3d_winograd, 'winograd4': conv3d_winograd4}


# ------------------------------------------------------------------------------------------------ 2D

CONV2D_IMPLS = ('xla', 'xla_tapgrad', 'winograd', 'winograd4')


def auto_conv2d_impl(backend: str | None = None, kernel_size: int = 3, strides: int = 1,
                     dtype: jnp.dtype = jnp.float32, spatial_shape: tuple[int, ...] | None = None) -> str:
  """What impl='auto' runs for one 2D convolution (the backbone's and the FPN's).

  GPU / TPU: 'xla'. CPU: stride-1 3x3 -> 'winograd4' in float32 when the output has at least 128 4x4 tiles over
  the batch ('winograd' in bfloat16 or below), everything else 'xla_tapgrad' (XLA's forward, matmul gradients:
  XLA:CPU's own kernel gradient is several times its forward; benchmarks/HISTORY.md).
  Arguments as `auto_conv_impl` (spatial_shape: the output (N, H, W)).
  """
  backend = jax.default_backend() if backend is None else backend
  if backend != 'cpu':
    return 'xla'
  if kernel_size == 3 and strides == 1:
    large = spatial_shape is None or _winograd_tiles(spatial_shape, 4) >= 128
    return 'winograd4' if large and jnp.dtype(dtype) == jnp.float32 else 'winograd'
  return 'xla_tapgrad'


def _conv2d_xla(x: Array, kernel: Array, strides: int, padding: int) -> Array:
  return lax.conv_general_dilated(x, kernel, (strides, strides), [(padding, padding)] * 2,
                                  dimension_numbers=('NHWC', 'HWIO', 'NHWC'))


@functools.partial(jax.custom_vjp, nondiff_argnums=(2, 3))
def _conv2d_tapgrad(x: Array, kernel: Array, strides: int, padding: int) -> Array:
  return _conv2d_xla(x, kernel, strides, padding)


def _conv2d_tapgrad_fwd(x, kernel, strides, padding):
  return _conv2d_xla(x, kernel, strides, padding), (x, kernel)


def _conv2d_tapgrad_bwd(strides, padding, residuals, cotangent):
  x, kernel = residuals
  kh, kw, cin, cout = kernel.shape
  n, height, width, _ = x.shape
  _, out_h, out_w, _ = cotangent.shape
  flat_cotangent = cotangent.reshape(-1, cout)
  window = lambda a, b: (slice(None), slice(a, a + strides * (out_h - 1) + 1, strides),
                         slice(b, b + strides * (out_w - 1) + 1, strides))
  if strides == 1:
    # A stride-1 transposed convolution is a forward convolution: XLA's own input gradient is as fast.
    grad_x = jax.vjp(lambda x: _conv2d_xla(x, kernel, strides, padding), x)[1](cotangent)[0]
  else:
    # XLA:CPU's input gradient of a strided convolution (an input-dilated convolution) is several times its
    # forward; as one matmul to per-tap input gradients and their overlap-add it is close to the forward.
    tap_grads = (flat_cotangent @ kernel.reshape(kh * kw * cin, cout).T).reshape(n, out_h, out_w, kh * kw, cin)
    full_h, full_w = height + 2 * padding, width + 2 * padding
    zero = jnp.zeros((), tap_grads.dtype)
    grad_padded = None
    for a in range(kh):
      for b in range(kw):
        # Tap (a, b) read x_pad[a + s i, b + s j]: its gradient goes back there (a strided pad; the adds fuse).
        placed = lax.pad(tap_grads[:, :, :, a * kw + b], zero,
                         ((0, 0, 0), (a, full_h - a - strides * (out_h - 1) - 1, strides - 1),
                          (b, full_w - b - strides * (out_w - 1) - 1, strides - 1), (0, 0, 0)))
        grad_padded = placed if grad_padded is None else grad_padded + placed
    grad_x = grad_padded[:, padding:padding + height, padding:padding + width].astype(x.dtype)
  x = jnp.pad(x, ((0, 0), (padding, padding), (padding, padding), (0, 0)))
  taps = []
  for a in range(kh):
    for b in range(kw):
      # grad kernel[a, b] = sum over every output position of (input under tap (a, b))^T cotangent.
      taps.append(lax.dot_general(x[window(a, b)].reshape(-1, cin), flat_cotangent, (((0,), (0,)), ((), ())),
                                  preferred_element_type=jnp.float32))
  grad_kernel = jnp.stack(taps).reshape(kernel.shape).astype(kernel.dtype)
  return grad_x, grad_kernel


_conv2d_tapgrad.defvjp(_conv2d_tapgrad_fwd, _conv2d_tapgrad_bwd)


@_jit_per_shape
def conv2d(x: Array, kernel: Array, strides: int = 1, padding: int = 0, impl: str = 'auto') -> Array:
  """2D cross-correlation (PyTorch Conv2d semantics, no bias), channels-last, with selectable implementations.

  'xla': lax.conv_general_dilated and its autodiff gradient. 'xla_tapgrad': the same forward and input gradient,
  the kernel gradient as one matmul per kernel tap (custom VJP); a 1x1 kernel is one matmul outright.
  'winograd' / 'winograd4': `winograd_conv` for stride-1 3x3 kernels (other shapes as 'xla_tapgrad'). All
  compute the same function up to float rounding.

  Args:
    x: [N, H, W, Cin].
    kernel: [kh, kw, Cin, Cout] (flax nn.Conv's layout).
    strides: the same stride on both axes.
    padding: symmetric zero padding on both axes.
    impl: one of CONV2D_IMPLS or 'auto' (`auto_conv2d_impl`).

  Returns:
    [N, H', W', Cout] with H' = floor((H + 2 padding - kh) / strides) + 1 (same for W).
  """
  if x.ndim != 4 or kernel.ndim != 4 or kernel.shape[2] != x.shape[-1]:
    raise ValueError(f'conv2d: expected x [N, H, W, Cin] and kernel [kh, kw, Cin, Cout], got x {x.shape} and '
                     f'kernel {kernel.shape}.')
  kh, kw = kernel.shape[:2]
  out_shape = (_out_size(x.shape[1], kh, strides, padding), _out_size(x.shape[2], kw, strides, padding))
  if min(out_shape) < 1:
    raise ValueError(f'conv2d: image {x.shape[1:3]} is smaller than kernel {(kh, kw)} with padding {padding}.')
  impl = _resolve_impl(impl, CONV2D_IMPLS, auto_conv2d_impl(None, kh, strides, x.dtype, (x.shape[0],) + out_shape),
                       'conv2d')
  if impl == 'xla':
    return _conv2d_xla(x, kernel, strides, padding)
  if impl.startswith('winograd') and (kh, kw, strides) == (3, 3, 1):
    return winograd_conv(x, kernel, padding, 4 if impl == 'winograd4' else 2)
  if (kh, kw, padding) == (1, 1, 0):
    # A 1x1 convolution is one matmul of the (strided) pixels; its gradients are matmuls too.
    # (2D operands: XLA then contracts the kernel gradient without transposing a whole activation.)
    pixels = _strided(_strided(x, 1, 0, out_shape[0], strides), 2, 0, out_shape[1], strides)
    out = pixels.reshape(-1, pixels.shape[-1]) @ kernel[0, 0]
    return out.reshape(pixels.shape[:-1] + (kernel.shape[-1],))
  return _conv2d_tapgrad(x, kernel, strides, padding)


class Conv2D(nn.Module):
  """2D convolution with flax nn.Conv's parameters ('kernel' [k, k, Cin, Cout], 'bias' [Cout]) and symmetric
  padding, computed by `conv2d` (so a checkpoint does not depend on the implementation)."""
  features: int                           # output channels
  kernel_size: int = 3                    # square kernel edge k
  strides: int = 1
  padding: int = 0                        # symmetric zero padding
  use_bias: bool = True
  impl: str = 'auto'                      # one of CONV2D_IMPLS or 'auto'
  dtype: jnp.dtype = jnp.float32          # computation dtype; parameters stay float32
  kernel_init: Callable = nn.initializers.lecun_normal()
  bias_init: Callable = nn.initializers.zeros

  @nn.compact
  def __call__(self, x: Array) -> Array:
    k = self.kernel_size
    kernel = self.param('kernel', self.kernel_init, (k, k, x.shape[-1], self.features), jnp.float32)
    y = conv2d(x.astype(self.dtype), kernel.astype(self.dtype), self.strides, self.padding, self.impl)
    if self.use_bias:
      bias = self.param('bias', self.bias_init, (self.features,), jnp.float32)
      y = y + bias.astype(self.dtype)
    return y


# ------------------------------------------------------------------------------------------------ 3D

@_jit_per_shape
def conv3d(x: Array, kernel: Array, strides: int = 1, padding: int = 0, impl: str = 'auto') -> Array:
  """3D cross-correlation (PyTorch Conv3d semantics, no bias), channels-last.

  Args:
    x: [N, X, Y, Z, Cin].
    kernel: [k, k, k, Cin, Cout] (cubic kernels only).
    strides: the same stride on all three axes.
    padding: symmetric zero padding on all three axes.
    impl: one of CONV_IMPLS or 'auto' (`auto_conv_impl` for jax.default_backend() and this convolution's
      kernel size, stride, dtype and output size).

  Returns:
    [N, X', Y', Z', Cout] with X' = floor((X + 2 padding - k) / strides) + 1 (same for Y, Z).
  """
  k = kernel.shape[0]
  if kernel.ndim != 5 or kernel.shape[:3] != (k, k, k) or kernel.shape[3] != x.shape[-1] or x.ndim != 5:
    raise ValueError(f'conv3d: expected x [N, X, Y, Z, Cin] and kernel [k, k, k, Cin, Cout], got x {x.shape} and '
                     f'kernel {kernel.shape}.')
  if any(_out_size(n, k, strides, padding) < 1 for n in x.shape[1:4]):
    raise ValueError(f'conv3d: volume {x.shape[1:4]} is smaller than kernel {k} with padding {padding}.')
  out_shape = (x.shape[0],) + tuple(_out_size(n, k, strides, padding) for n in x.shape[1:4])
  impl = _resolve_impl(impl, CONV_IMPLS, auto_conv_impl(None, k, strides, x.dtype, out_shape), 'conv3d')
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


class BatchNorm(nn.Module):
  """PyTorch BatchNorm (1d/2d/3d) over every axis but the last, channels-last.

  train=True normalises with the batch mean and biased variance and, outside init, updates the running statistics
  as PyTorch does: running = (1 - momentum) running + momentum batch, with the *unbiased* batch variance (flax's
  nn.BatchNorm uses the biased one). train=False uses the running statistics. Statistics are computed in float32.
  Variables: params 'scale' [C] (1), 'bias' [C] (0); batch_stats 'mean' [C] (0), 'var' [C] (1).
  """
  momentum: float = 0.1                   # PyTorch convention (flax momentum 0.9)
  epsilon: float = 1e-5
  dtype: jnp.dtype = jnp.float32          # output dtype

  @nn.compact
  def __call__(self, x: Array, train: bool) -> Array:
    channels = x.shape[-1]
    scale = self.param('scale', nn.initializers.ones, (channels,), jnp.float32)
    bias = self.param('bias', nn.initializers.zeros, (channels,), jnp.float32)
    running_mean = self.variable('batch_stats', 'mean', jnp.zeros, (channels,), jnp.float32)
    running_var = self.variable('batch_stats', 'var', jnp.ones, (channels,), jnp.float32)
    x32 = x.astype(jnp.float32)
    if train:
      axes = tuple(range(x.ndim - 1))
      count = x.size // channels
      mean = jnp.mean(x32, axis=axes)
      var = jnp.mean(jnp.square(x32 - mean), axis=axes)
      if not self.is_initializing():
        unbiased = var * (count / max(count - 1, 1))
        running_mean.value = (1 - self.momentum) * running_mean.value + self.momentum * mean
        running_var.value = (1 - self.momentum) * running_var.value + self.momentum * unbiased
    else:
      mean, var = running_mean.value, running_var.value
    y = (x32 - mean) * (scale * jnp.reciprocal(jnp.sqrt(var + self.epsilon))) + bias
    return y.astype(self.dtype)
