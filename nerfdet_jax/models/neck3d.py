"""The 3D neck (ImVoxelNet's FastIndoorImVoxelNeck, used unchanged by NeRF-Det): a small 3D ResNet encoder-decoder
that turns the [S, X, Y, Z, C] voxel volume into three levels at voxel strides 1, 2, 4.

Wiring (docs/conventions.md, "What the original does"), C = input channels, O = out_channels:
  d0 = down_layer_0(x)   BasicBlock3dV2 C -> C, stride 1                    [S, X, Y, Z, C]
  d1 = down_layer_1(d0)  BasicBlock3dV2 C -> 2C, stride 2                   [S, X/2, Y/2, Z/2, 2C]
  d2 = down_layer_2(d1)  BasicBlock3dV2 2C -> 4C, stride 2                  [S, X/4, Y/4, Z/4, 4C]
  out2 = out_block_2(d2);  u1 = up_block_2(d2) + d1;  out1 = out_block_1(u1);  u0 = up_block_1(u1) + d0;
  out0 = out_block_0(u0): the up path carries the summed u_i, not out_i. Returns [out0, out1, out2], finest first.
Extra blocks per level (n_blocks[i] > 1) are stride-1 BasicBlock3dV2 at the level's width, as the original.
All convolutions have no bias and PyTorch's default init. BatchNorm is ordinary per-device BatchNorm3d (no
cross-device statistics: the original trains with one scene per GPU and no SyncBN).
"""

from collections.abc import Sequence

import flax.linen as nn
import jax.numpy as jnp

from nerfdet_jax import errors
from nerfdet_jax.models.layers import BatchNorm, Conv3D, ConvTranspose3D

Array = jnp.ndarray


class BasicBlock3dV2(nn.Module):
  """conv3^3(stride) - BN - ReLU - conv3^3 - BN, + shortcut (conv1^3(stride) + BN when stride != 1, else identity),
  ReLU. [S, X, Y, Z, Cin] -> [S, X/stride, Y/stride, Z/stride, features]."""
  features: int                           # output channels
  stride: int = 1
  conv_impl: str = 'auto'                 # see nerfdet_jax.models.conv3d
  dtype: jnp.dtype = jnp.float32          # computation dtype; parameters stay float32

  @nn.compact
  def __call__(self, x: Array, train: bool) -> Array:
    if self.stride == 1 and x.shape[-1] != self.features:
      # The original has no projection shortcut at stride 1 either; its residual add would fail the same way.
      raise ValueError(f'BasicBlock3dV2: stride 1 needs equal channels, got {x.shape[-1]} -> {self.features}.')
    conv = lambda features, k, stride, name: Conv3D(features, k, stride, impl=self.conv_impl, dtype=self.dtype,
                                                    name=name)
    out = conv(self.features, 3, self.stride, 'conv1')(x)
    out = nn.relu(BatchNorm(dtype=self.dtype, name='norm1')(out, train))
    out = conv(self.features, 3, 1, 'conv2')(out)
    out = BatchNorm(dtype=self.dtype, name='norm2')(out, train)
    identity = x
    if self.stride != 1:
      identity = conv(self.features, 1, self.stride, 'downsample_conv')(x)
      identity = BatchNorm(dtype=self.dtype, name='downsample_norm')(identity, train)
    return nn.relu(out + identity.astype(out.dtype))


class DownLayer(nn.Module):
  """`count` BasicBlock3dV2 ('block_0', ...); the first has `stride` and doubles the channels when stride is 2."""
  count: int = 1                          # blocks in this level
  stride: int = 1                         # of the first block (1 for level 0, 2 below)
  conv_impl: str = 'auto'                 # see nerfdet_jax.models.conv3d
  dtype: jnp.dtype = jnp.float32          # computation dtype; parameters stay float32

  @nn.compact
  def __call__(self, x: Array, train: bool) -> Array:
    channels = x.shape[-1] * self.stride
    for index in range(self.count):
      stride = self.stride if index == 0 else 1
      x = BasicBlock3dV2(channels, stride, self.conv_impl, self.dtype, name=f'block_{index}')(x, train)
    return x


class UpBlock(nn.Module):
  """ConvTranspose3d(k2, s2) - BN - ReLU - conv3^3 - BN - ReLU: [S, X, Y, Z, Cin] -> [S, 2X, 2Y, 2Z, features]."""
  features: int                           # output channels
  conv_impl: str = 'auto'                 # see nerfdet_jax.models.conv3d
  dtype: jnp.dtype = jnp.float32          # computation dtype; parameters stay float32

  @nn.compact
  def __call__(self, x: Array, train: bool) -> Array:
    # ConvTranspose3D has only 'xla' and 'matmul'; 'matmul' is exact for k2 s2 and is what 'auto' picks there.
    transpose_impl = 'xla' if self.conv_impl == 'xla' else 'auto'
    x = ConvTranspose3D(self.features, 2, 2, impl=transpose_impl, dtype=self.dtype, name='upsample')(x)
    x = nn.relu(BatchNorm(dtype=self.dtype, name='upsample_norm')(x, train))
    x = Conv3D(self.features, 3, impl=self.conv_impl, dtype=self.dtype, name='conv')(x)
    return nn.relu(BatchNorm(dtype=self.dtype, name='norm')(x, train))


class OutBlock(nn.Module):
  """conv3^3 - BN - ReLU: [S, X, Y, Z, Cin] -> [S, X, Y, Z, features]."""
  features: int                           # output channels
  conv_impl: str = 'auto'                 # see nerfdet_jax.models.conv3d
  dtype: jnp.dtype = jnp.float32          # computation dtype; parameters stay float32

  @nn.compact
  def __call__(self, x: Array, train: bool) -> Array:
    x = Conv3D(self.features, 3, impl=self.conv_impl, dtype=self.dtype, name='conv')(x)
    return nn.relu(BatchNorm(dtype=self.dtype, name='norm')(x, train))


class FastIndoorImVoxelNeck(nn.Module):
  """[S, X, Y, Z, C] voxel features -> [out0 [S, X, Y, Z, O], out1 [S, X/2, Y/2, Z/2, O], out2 [S, X/4, Y/4, Z/4, O]].

  X, Y and Z must be divisible by 4 (the up path adds a 2x transposed convolution to the level above). Submodules
  are named as the original's (down_layer_i, up_block_i, out_block_i), so a PyTorch state_dict maps by name.
  """
  out_channels: int = 128                 # O, channels of every output level
  n_blocks: Sequence[int] = (1, 1, 1)     # BasicBlock3dV2 per level (the first of levels 1, 2 has stride 2)
  conv_impl: str = 'auto'                 # 3D conv implementation: 'auto' | 'xla' | 'slices' | ... (same values)
  dtype: jnp.dtype = jnp.float32          # computation dtype; parameters and BN statistics stay float32

  @nn.compact
  def __call__(self, x: Array, train: bool) -> list[Array]:
    if x.ndim != 5:
      raise ValueError(f'FastIndoorImVoxelNeck expects [S, X, Y, Z, C] volumes, got shape {x.shape}.')
    levels = len(self.n_blocks)
    factor = 2 ** (levels - 1)
    if any(size % factor for size in x.shape[1:4]):
      raise errors.ConfigError(
          f'The voxel grid {tuple(x.shape[1:4])} must be divisible by {factor} on every axis for the '
          f'{levels}-level 3D neck: set config.model.n_voxels to multiples of {factor} '
          '(e.g. (40, 40, 16)).')
    x = x.astype(self.dtype)
    down = []
    for level, count in enumerate(self.n_blocks):
      x = DownLayer(count, 1 if level == 0 else 2, self.conv_impl, self.dtype, name=f'down_layer_{level}')(x, train)
      down.append(x)
    outs = [None] * levels
    for level in reversed(range(levels)):
      if level < levels - 1:
        x = UpBlock(x.shape[-1] // 2, self.conv_impl, self.dtype, name=f'up_block_{level + 1}')(x, train)
        x = down[level] + x
      outs[level] = OutBlock(self.out_channels, self.conv_impl, self.dtype, name=f'out_block_{level}')(x, train)
    return outs
