"""The FCOS-style 3D detection head (the original's `ScanNetImVoxelHeadV2`), shared across the neck's levels."""

from collections.abc import Callable
import math

import flax.linen as nn
import jax
import jax.numpy as jnp

from nerfdet_jax.models.layers import conv3d

Array = jax.Array

# Classification prior of the original (mmcv `bias_init_with_prob(0.01)`): bias = -log((1 - p) / p) = -4.595.
CLS_PRIOR_PROB = 0.01
INIT_STD = 0.01


class ImVoxelHead(nn.Module):
  """Per-level centerness, face distances and class logits from three 3x3x3 convolutions shared by all levels.

  reg = exp(scale_l * conv(x)): the six distances (dx_min, dx_max, dy_min, dy_max, dz_min, dz_max) in metres from
  each location to the faces of its box, with one learned scalar `scale_l` (init 1) per level. `oriented=True`
  (the original's `SunRgbdImVoxelHeadV2`) adds a 7th output, the box's yaw in radians, unscaled and without exp;
  the distances are then along the box's own axes (`boxes.decode_oriented`). All outputs are
  float32 whatever the compute dtype, so the exp and the losses never run in bfloat16.
  """
  n_classes: int                  # K class logits per location
  n_levels: int = 3               # number of input levels, one Scale parameter each
  oriented: bool = False          # 7 regression outputs: the 6 distances in the box's own frame + a raw yaw
  conv_impl: str = 'auto'         # Conv3D implementation (same values whichever)
  dtype: jnp.dtype = jnp.float32  # compute dtype of the convolutions

  @nn.compact
  def __call__(self, features: list[Array]) -> dict[str, list[Array]]:
    """Applies the head to every level.

    Args:
      features: list over levels (finest first) of [S, X_l, Y_l, Z_l, C] neck features.

    Returns:
      dict of lists over levels, float32: cls [S, X_l, Y_l, Z_l, K] logits, ctr [S, X_l, Y_l, Z_l] centerness
      logits, reg [S, X_l, Y_l, Z_l, 6] positive distances in metres.
    """
    if len(features) != self.n_levels:
      raise ValueError(f'ImVoxelHead was built for n_levels={self.n_levels} but got {len(features)} feature '
                       'levels; set n_levels to the number of 3D-neck outputs.')
    normal = nn.initializers.normal(INIT_STD)
    channels = features[0].shape[-1]
    # The three convolutions' parameters, under the original's names; they are applied as ONE convolution with
    # 1 + 6 (7) + K output channels (the same values: output channels are independent), which reads and transforms
    # each level once instead of three times.
    cls_prior = -math.log((1.0 - CLS_PRIOR_PROB) / CLS_PRIOR_PROB)
    kernels, biases = [], []
    n_reg = 7 if self.oriented else 6
    for name, width, bias_init in (('centerness_conv', 1, None), ('reg_conv', n_reg, None),
                                   ('cls_conv', self.n_classes, nn.initializers.constant(cls_prior))):
      kernel, bias = _ConvParams(width, channels, normal, bias_init, name=name)()
      kernels.append(kernel)
      biases.append(bias if bias is not None else jnp.zeros((width,), jnp.float32))
    kernel = jnp.concatenate(kernels, axis=-1).astype(self.dtype)
    bias = jnp.concatenate(biases).astype(self.dtype)

    outputs = {'cls': [], 'ctr': [], 'reg': []}
    for level, x in enumerate(features):
      scale = self.param(f'scale_{level}', nn.initializers.ones, (), jnp.float32)
      if x.shape[-1] != channels:
        raise ValueError(f'ImVoxelHead: every level must have {channels} channels (level 0), level {level} has '
                         f'{x.shape[-1]}.')
      out = conv3d(x.astype(self.dtype), kernel, 1, 1, self.conv_impl) + bias
      outputs['ctr'].append(out[..., 0].astype(jnp.float32))
      distances = jnp.exp(scale * out[..., 1:7].astype(jnp.float32))
      if self.oriented:
        distances = jnp.concatenate([distances, out[..., 7:8].astype(jnp.float32)], axis=-1)
      outputs['reg'].append(distances)
      outputs['cls'].append(out[..., 1 + n_reg:].astype(jnp.float32))
    return outputs


class _ConvParams(nn.Module):
  """The parameters of one 3x3x3 Conv3D (same names, shapes and initialisation), returned instead of applied."""
  features: int                   # output channels
  in_features: int                # input channels
  kernel_init: Callable
  bias_init: Callable | None      # None: no bias

  @nn.compact
  def __call__(self) -> tuple[Array, Array | None]:
    kernel = self.param('kernel', self.kernel_init, (3, 3, 3, self.in_features, self.features), jnp.float32)
    bias = None
    if self.bias_init is not None:
      bias = self.param('bias', self.bias_init, (self.features,), jnp.float32)
    return kernel, bias
