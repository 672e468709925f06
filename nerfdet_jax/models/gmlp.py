"""The geometry MLP shared by the opacity field and the NeRF branch (the original's G-MLP + C-MLP)."""

import flax.linen as nn
import jax.numpy as jnp

from nerfdet_jax.rendering import positional_encoding

Array = jnp.ndarray


DENSITY_ACTIVATIONS = ('relu', 'softplus')
COLOR_MODES = ('mlp', 'residual', 'mean')


def density_activation(name: str):
  """The function that turns the sigma head's output into a density >= 0."""
  if name == 'relu':
    return nn.relu
  if name == 'softplus':
    return nn.softplus
  raise ValueError(f'config.nerf.density_activation must be one of {DENSITY_ACTIVATIONS}, got {name!r}.')


class GeometryMLP(nn.Module):
  """Density (G-MLP) and view-dependent colour (C-MLP) from a world point and its view statistics.

  input = [PE(point) (3 + 6 pe_freqs = 63), stats (70)] = 133 at the real sizes;
  trunk: `depth` x (Dense(width) + ReLU), then the skip concat [h, input] = 256 + 133 = 389 (the original's
  skip_layer=3 fires only after its last layer L3, with nothing after it in the trunk);
  sigma = activation(Dense(1)(trunk) + density_bias) with ReLU (the original) or softplus;
  colour: bottleneck Dense(width) (no activation), concat PE(direction) (3 + 6 dir_freqs = 27, on the
  unnormalised direction), Dense(color_width) + ReLU, Dense(3) + sigmoid (`color_mode` 'mlp'), or that logit
  on top of the sources' mean colour ('residual'), or the mean colour alone ('mean').
  Xavier-uniform kernels and zero biases everywhere, as the original. Initialise with directions so that the
  colour layers exist; calls with directions=None then compute only sigma.
  """
  width: int = 256         # trunk and bottleneck width
  depth: int = 4           # trunk layers; the skip concat follows the last one
  pe_freqs: int = 10       # frequencies of the point encoding (no pi factor)
  dir_freqs: int = 4       # frequencies of the direction encoding
  color_width: int = 128   # hidden width of the colour head
  density_activation: str = 'relu'  # 'relu' (the original) or 'softplus' (smooth, never dead)
  density_bias: float = 0.0  # added before the activation (the original: 0); < 0 starts the field transparent
  # 'mlp': the colour head alone (the original); 'residual': the colour head's logit added to the logit of the
  # sources' mean colour at the point (stats[..., :3]), so the field starts image-based and learns a view-dependent
  # correction; 'mean': the sources' mean colour itself (the colour head is not used).
  color_mode: str = 'mlp'
  dtype: jnp.dtype = jnp.float32  # compute dtype (the NeRF branch is float32 by design)

  def _dense(self, features: int, name: str) -> nn.Dense:
    return nn.Dense(features, dtype=self.dtype, kernel_init=nn.initializers.xavier_uniform(),
                    bias_init=nn.initializers.zeros, name=name)

  @nn.compact
  def __call__(self, points: Array, stats: Array, directions: Array | None = None) -> tuple[Array, Array | None]:
    """Field at points.

    Args:
      points: [N, 3] world metres (any leading shape [..., 3]).
      stats: [N, F] view statistics (`lifting.view_statistics`, F = 70 at the real sizes).
      directions: [N, 3] unnormalised ray directions (world frame), or None for density only.

    Returns:
      sigma: [N] >= 0 (per sample, no spacing).
      rgb: [N, 3] in (0, 1), or None when directions is None.
    """
    encoded = jnp.concatenate([positional_encoding(points.astype(jnp.float32), self.pe_freqs),
                               stats.astype(jnp.float32)], axis=-1)
    hidden = encoded
    for index in range(self.depth):
      hidden = nn.relu(self._dense(self.width, f'trunk_{index}')(hidden))
    trunk = jnp.concatenate([hidden, encoded.astype(hidden.dtype)], axis=-1)
    raw = self._dense(1, 'sigma_head')(trunk)[..., 0].astype(jnp.float32) + self.density_bias
    sigma = density_activation(self.density_activation)(raw)
    if directions is None:
      return sigma, None
    bottleneck = self._dense(self.width, 'bottleneck')(trunk)
    view = positional_encoding(directions.astype(jnp.float32), self.dir_freqs).astype(bottleneck.dtype)
    color_hidden = nn.relu(self._dense(self.color_width, 'color_hidden')(
        jnp.concatenate([bottleneck, view], axis=-1)))
    logits = self._dense(3, 'color_out')(color_hidden).astype(jnp.float32)
    if self.color_mode == 'mlp':
      return sigma, nn.sigmoid(logits)
    mean = jnp.clip(stats[..., :3].astype(jnp.float32), 1e-3, 1.0 - 1e-3)
    if self.color_mode == 'residual':
      return sigma, nn.sigmoid(jnp.log(mean) - jnp.log1p(-mean) + logits)
    if self.color_mode == 'mean':
      return sigma, mean
    raise ValueError(f'config.nerf.color_mode must be one of {COLOR_MODES}, got {self.color_mode!r}.')
