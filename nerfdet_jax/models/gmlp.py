"""The geometry MLP shared by the opacity field and the NeRF branch (the original's G-MLP + C-MLP)."""

import flax.linen as nn
import jax.numpy as jnp

from nerfdet_jax.rendering import positional_encoding

Array = jnp.ndarray


class GeometryMLP(nn.Module):
  """Density (G-MLP) and view-dependent colour (C-MLP) from a world point and its view statistics.

  input = [PE(point) (3 + 6 pe_freqs = 63), stats (70)] = 133 at the real sizes;
  trunk: `depth` x (Dense(width) + ReLU), then the skip concat [h, input] = 256 + 133 = 389 (the original's
  skip_layer=3 fires only after its last layer L3, with nothing after it in the trunk);
  sigma = ReLU(Dense(1)(trunk));
  colour: bottleneck Dense(width) (no activation), concat PE(direction) (3 + 6 dir_freqs = 27, on the
  unnormalised direction), Dense(color_width) + ReLU, Dense(3) + sigmoid.
  Xavier-uniform kernels and zero biases everywhere, as the original. Initialise with directions so that the
  colour layers exist; calls with directions=None then compute only sigma.
  """
  width: int = 256         # trunk and bottleneck width
  depth: int = 4           # trunk layers; the skip concat follows the last one
  pe_freqs: int = 10       # frequencies of the point encoding (no pi factor)
  dir_freqs: int = 4       # frequencies of the direction encoding
  color_width: int = 128   # hidden width of the colour head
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
    sigma = nn.relu(self._dense(1, 'sigma_head')(trunk))[..., 0].astype(jnp.float32)
    if directions is None:
      return sigma, None
    bottleneck = self._dense(self.width, 'bottleneck')(trunk)
    view = positional_encoding(directions.astype(jnp.float32), self.dir_freqs).astype(bottleneck.dtype)
    color_hidden = nn.relu(self._dense(self.color_width, 'color_hidden')(
        jnp.concatenate([bottleneck, view], axis=-1)))
    rgb = nn.sigmoid(self._dense(3, 'color_out')(color_hidden)).astype(jnp.float32)
    return sigma, rgb
