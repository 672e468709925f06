"""The FCOS-style 3D detection head (the original's `ScanNetImVoxelHeadV2`), shared across the neck's levels."""

import math

import flax.linen as nn
import jax
import jax.numpy as jnp

from nerfdet_jax.models.conv3d import Conv3D

Array = jax.Array

# Classification prior of the original (mmcv `bias_init_with_prob(0.01)`): bias = -log((1 - p) / p) = -4.595.
CLS_PRIOR_PROB = 0.01
INIT_STD = 0.01


class ImVoxelHead(nn.Module):
  """Per-level centerness, face distances and class logits from three 3x3x3 convolutions shared by all levels.

  reg = exp(scale_l * conv(x)): the six distances (dx_min, dx_max, dy_min, dy_max, dz_min, dz_max) in metres from
  each location to the faces of its box, with one learned scalar `scale_l` (init 1) per level. All outputs are
  float32 whatever the compute dtype, so the exp and the losses never run in bfloat16.
  """
  n_classes: int                  # K class logits per location
  n_levels: int = 3               # number of input levels, one Scale parameter each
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
    conv = lambda features, use_bias, name, bias_init=None: Conv3D(
        features=features, kernel_size=3, use_bias=use_bias, impl=self.conv_impl, dtype=self.dtype,
        kernel_init=normal, bias_init=bias_init, name=name)
    centerness_conv = conv(1, False, 'centerness_conv')
    reg_conv = conv(6, False, 'reg_conv')
    cls_prior = -math.log((1.0 - CLS_PRIOR_PROB) / CLS_PRIOR_PROB)
    cls_conv = conv(self.n_classes, True, 'cls_conv', nn.initializers.constant(cls_prior))

    outputs = {'cls': [], 'ctr': [], 'reg': []}
    for level, x in enumerate(features):
      scale = self.param(f'scale_{level}', nn.initializers.ones, (), jnp.float32)
      outputs['ctr'].append(centerness_conv(x)[..., 0].astype(jnp.float32))
      outputs['reg'].append(jnp.exp(scale * reg_conv(x).astype(jnp.float32)))
      outputs['cls'].append(cls_conv(x).astype(jnp.float32))
    return outputs
