"""Feature pyramid (mmdet FPN) reduced to the one level NeRF-Det uses: P2, stride 4.

The original builds P2..P5 and keeps only P2 (`self.neck(x)[0]`); the P3-P5 output convolutions are dead weights,
so they are not created here. The top-down path still runs through every lateral, as P2 depends on all of them.
"""

from collections.abc import Sequence

import flax.linen as nn
import jax.numpy as jnp
import numpy as np

from nerfdet_jax.models.layers import Conv2D

Array = jnp.ndarray

# mmdet's xavier_init(distribution='uniform'): gain 1, bias 0.
xavier_uniform = nn.initializers.xavier_uniform()


def nearest_indices(in_size: int, out_size: int) -> np.ndarray:
  """Source indices of PyTorch's F.interpolate(mode='nearest', size=out_size) along one axis: [out_size] int.

  PyTorch computes floor(i * float32(in / out)) clamped to in - 1 (with the exact 2x case as i // 2, which the
  formula reproduces).
  """
  scale = np.float32(in_size / out_size)
  index = np.floor(np.arange(out_size, dtype=np.float32) * scale).astype(np.int64)
  return np.minimum(index, in_size - 1)


def resize_nearest(x: Array, size: tuple[int, int]) -> Array:
  """Nearest-neighbour resize to an explicit size, as PyTorch's F.interpolate(size=size, mode='nearest').

  x: [N, h, w, C] -> [N, size[0], size[1], C]. Giving the target size (not a factor) is what makes odd sizes line up
  with the lateral they are added to (e.g. 8 -> 15 rows).
  """
  rows = nearest_indices(x.shape[1], size[0])
  cols = nearest_indices(x.shape[2], size[1])
  return jnp.take(jnp.take(x, rows, axis=1), cols, axis=2)


class FPN(nn.Module):
  """mmdet FPN (lateral 1x1 convs with bias, nearest top-down upsampling + addition, 3x3 output conv with bias, no
  norm or activation), P2 only.

  Input: the backbone stages (C2, C3, C4, C5), [N, h_i, w_i, C_i] with h_{i+1} = ceil(h_i / 2).
  Output: P2 [N, h_2, w_2, out_channels] (stride 4 in image pixels).
  """
  out_channels: int = 256                 # channels of every lateral and of P2
  dtype: jnp.dtype = jnp.float32          # computation dtype; parameters stay float32

  @nn.compact
  def __call__(self, features: Sequence[Array]) -> Array:
    def conv(kernel, name):
      # nn.Conv's parameters and value, computed by conv3d.conv2d (faster gradients on CPU).
      return Conv2D(self.out_channels, kernel, padding=kernel // 2, use_bias=True, kernel_init=xavier_uniform,
                    bias_init=nn.initializers.zeros, dtype=self.dtype, name=name)

    # mmdet names: lateral_convs.i / fpn_convs.0.
    laterals = [conv(1, f'lateral_convs_{i}')(x.astype(self.dtype)) for i, x in enumerate(features)]
    top_down = laterals[-1]
    for lateral in reversed(laterals[:-1]):
      top_down = lateral + resize_nearest(top_down, lateral.shape[1:3])
    return conv(3, 'fpn_convs_0')(top_down)
