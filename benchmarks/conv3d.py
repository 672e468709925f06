"""Times every 3D convolution implementation at the 3D neck's real shapes; prints one JSON object per line.

  .venv/bin/python benchmarks/conv3d.py                      # all impls, all neck shapes, forward and backward
  .venv/bin/python benchmarks/conv3d.py --impls=xla,slices --shapes=level0 --repeats=3
  .venv/bin/python benchmarks/conv3d.py --shapes=neck         # the whole 3D neck per impl, and 'auto'

Each record: the case, the implementation, the compile time (lowering + XLA compile) and the median of `repeats`
timed runs after one warm-up, for the forward pass ('fwd') and for forward + gradients with respect to input and
kernel ('fwd_bwd'), plus the 1-minute load average before the case (the machine may be shared). The 'auto' choice
in nerfdet_jax/models/layers.py (auto_conv_impl) is made from these figures.
"""

import argparse
import json
import os
import statistics
import time

import jax
import jax.numpy as jnp
import numpy as np

from nerfdet_jax.models import layers as conv3d_lib
from nerfdet_jax.models import neck3d

# (name, input shape [N, X, Y, Z, Cin], Cout, kernel, stride, padding): every convolution of FastIndoorImVoxelNeck
# at the default 40 x 40 x 16 grid with 256 input channels.
CONV_CASES = (
    ('level0_3x3', (1, 40, 40, 16, 256), 256, 3, 1, 1),
    ('level0_out_3x3', (1, 40, 40, 16, 256), 128, 3, 1, 1),
    ('down1_3x3_s2', (1, 40, 40, 16, 256), 512, 3, 2, 1),
    ('down1_1x1_s2', (1, 40, 40, 16, 256), 512, 1, 2, 0),
    ('level1_3x3', (1, 20, 20, 8, 512), 512, 3, 1, 1),
    ('down2_3x3_s2', (1, 20, 20, 8, 512), 1024, 3, 2, 1),
    ('level2_3x3', (1, 10, 10, 4, 1024), 1024, 3, 1, 1),
)
NECK_INPUT = (1, 40, 40, 16, 256)
# (name, input shape, Cout): the up blocks' ConvTranspose3d k2 s2.
TRANSPOSE_CASES = (
    ('up2_t2x2_s2', (1, 10, 10, 4, 1024), 512),
    ('up1_t2x2_s2', (1, 20, 20, 8, 512), 256),
)


def _time(fn, args, repeats):
  start = time.perf_counter()
  compiled = jax.jit(fn).lower(*args).compile()
  compile_s = time.perf_counter() - start
  jax.block_until_ready(compiled(*args))
  times = []
  for _ in range(repeats):
    start = time.perf_counter()
    jax.block_until_ready(compiled(*args))
    times.append(time.perf_counter() - start)
  return compile_s, statistics.median(times), min(times)


def _bench(case, impl, op, x, kernel, repeats, dtype):
  x, kernel = x.astype(dtype), kernel.astype(dtype)

  def forward(x, kernel):
    return op(x, kernel, impl)

  def forward_backward(x, kernel):
    # A fixed random cotangent would need another input; sum of squares touches every output the same way.
    return jax.grad(lambda x, k: jnp.sum(jnp.square(forward(x, k).astype(jnp.float32))), argnums=(0, 1))(x, kernel)

  for mode, fn in (('fwd', forward), ('fwd_bwd', forward_backward)):
    load = os.getloadavg()[0]
    compile_s, median_s, min_s = _time(fn, (x, kernel), repeats)
    print(json.dumps({'case': case, 'impl': impl, 'mode': mode, 'dtype': jnp.dtype(dtype).name,
                      'input': list(x.shape), 'kernel': list(kernel.shape), 'compile_s': round(compile_s, 3),
                      'median_s': round(median_s, 4), 'min_s': round(min_s, 4), 'repeats': repeats,
                      'load1': round(load, 2), 'backend': jax.default_backend()}), flush=True)


def _bench_neck(impl, repeats, dtype):
  """The whole FastIndoorImVoxelNeck (train mode) at the real grid: what the 'auto' choice has to make fast."""
  x = jnp.asarray(np.random.default_rng(0).standard_normal(NECK_INPUT, np.float32))
  neck = neck3d.FastIndoorImVoxelNeck(128, conv_impl=impl, dtype=dtype)
  variables = jax.jit(lambda x: neck.init(jax.random.key(0), x, train=False))(x)

  def forward(params, x):
    outs, _ = neck.apply({'params': params, 'batch_stats': variables['batch_stats']}, x, train=True,
                         mutable=['batch_stats'])
    return outs

  def forward_backward(params, x):
    loss = lambda params: sum(jnp.sum(jnp.square(o.astype(jnp.float32))) for o in forward(params, x))
    return jax.grad(loss)(params)

  for mode, fn in (('fwd', forward), ('fwd_bwd', forward_backward)):
    load = os.getloadavg()[0]
    compile_s, median_s, min_s = _time(fn, (variables['params'], x), repeats)
    print(json.dumps({'case': 'neck', 'impl': impl, 'mode': mode, 'dtype': jnp.dtype(dtype).name,
                      'input': list(NECK_INPUT), 'compile_s': round(compile_s, 3), 'median_s': round(median_s, 4),
                      'min_s': round(min_s, 4), 'repeats': repeats, 'load1': round(load, 2),
                      'backend': jax.default_backend()}), flush=True)


def main():
  parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
  parser.add_argument('--impls', default=','.join(conv3d_lib.CONV_IMPLS + ('auto',)))
  parser.add_argument('--transpose_impls', default=','.join(conv3d_lib.TRANSPOSE_IMPLS))
  parser.add_argument('--shapes', default='', help='comma-separated substrings of case names; empty = all')
  parser.add_argument('--repeats', type=int, default=5)
  parser.add_argument('--dtype', default='float32', choices=('float32', 'bfloat16'))
  args = parser.parse_args()
  dtype = jnp.dtype(args.dtype)
  wanted = [s for s in args.shapes.split(',') if s]
  rng = np.random.default_rng(0)

  def selected(name):
    return not wanted or any(w in name for w in wanted)

  for name, shape, cout, k, stride, padding in CONV_CASES:
    if not selected(name):
      continue
    x = jnp.asarray(rng.standard_normal(shape, np.float32))
    kernel = jnp.asarray(rng.standard_normal((k, k, k, shape[-1], cout), np.float32) / np.sqrt(27 * shape[-1]))
    for impl in [i for i in args.impls.split(',') if i]:
      op = lambda x, w, impl, stride=stride, padding=padding: conv3d_lib.conv3d(x, w, stride, padding, impl)
      _bench(name, impl, op, x, kernel, args.repeats, dtype)
  for name, shape, cout in TRANSPOSE_CASES:
    if not selected(name):
      continue
    x = jnp.asarray(rng.standard_normal(shape, np.float32))
    kernel = jnp.asarray(rng.standard_normal((2, 2, 2, shape[-1], cout), np.float32) / np.sqrt(8 * cout))
    for impl in [i for i in args.transpose_impls.split(',') if i]:
      op = lambda x, w, impl: conv3d_lib.conv_transpose3d(x, w, 2, impl)
      _bench(name, impl, op, x, kernel, args.repeats, dtype)
  if selected('neck'):
    for impl in [i for i in args.impls.split(',') if i]:
      _bench_neck(impl, args.repeats, dtype)


if __name__ == '__main__':
  main()
