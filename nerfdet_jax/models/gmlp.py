"""The geometry MLP shared by the opacity field and the NeRF branch (the original's G-MLP + C-MLP).

`GeometryMLP` is the Linen module; `from_config` builds it from `config.nerf`; `field_fn(module, params, ...)` and
`density_fn(module, params, ...)` apply a parameter tree as pure functions, which is how the model evaluates it
inside `jax.vmap` / `lax.map` (lifting, ray rendering) and how code outside the model renders with a checkpoint's
`params['gmlp']`.

`StatisticsContext` (config.nerf.context_channels > 0; the original has none) gives the density a spatial
context: a small 3D CNN over the view statistics of a lattice around the scene, whose output `with_context`
samples trilinearly at every point the field is evaluated at and appends to the point's own statistics.
"""

import functools
from typing import Any

import flax.linen as nn
import jax
import jax.numpy as jnp
import ml_collections

from nerfdet_jax import errors
from nerfdet_jax import geometry
from nerfdet_jax import lifting
from nerfdet_jax.models import layers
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
  raise errors.ConfigError(f'config.nerf.density_activation must be one of {DENSITY_ACTIVATIONS}, got {name!r}.')


class GeometryMLP(nn.Module):
  """Density (G-MLP) and view-dependent colour (C-MLP) from a world point and its view statistics.

  input = [PE(point) (3 + 6 pe_freqs = 63), stats (70)] = 133 at the real sizes;
  trunk: `depth` x (Dense(width) + ReLU), then the skip concat [h, input] = 256 + 133 = 389 (the original's
  skip_layer=3 fires only after its last layer L3, with nothing after it in the trunk);
  sigma = activation(Dense(1)(trunk) + density_bias) with ReLU (the original) or softplus;
  colour: bottleneck Dense(width) (no activation), concat PE(direction) (3 + 6 dir_freqs = 27, on the
  unnormalised direction) and, with color_pe_freqs >= 0, PE(point) at those frequencies, Dense(color_width) +
  ReLU, Dense(3) + sigmoid (`color_mode` 'mlp'), or that logit on top of the sources' mean colour ('residual'), or
  the mean colour alone ('mean').
  Xavier-uniform kernels and zero biases everywhere, as the original. Initialise with directions so that the
  colour layers exist; calls with directions=None then compute only sigma.
  """
  width: int = 256         # trunk and bottleneck width
  depth: int = 4           # trunk layers; the skip concat follows the last one
  pe_freqs: int = 10       # frequencies of the point encoding (no pi factor)
  dir_freqs: int = 4       # frequencies of the direction encoding
  # >= 0: the colour head also reads PE(point) at these frequencies (so the trunk, hence the density, can take
  # fewer, e.g. pe_freqs=0, while the colour keeps the position); -1: it does not (the original).
  color_pe_freqs: int = -1
  color_width: int = 128   # hidden width of the colour head
  density_activation: str = 'relu'  # 'relu' (the original) or 'softplus' (smooth, never dead)
  density_bias: float = 0.0  # added before the activation (the original: 0); < 0 starts the field transparent
  # 'mlp': the colour head alone (the original); 'residual': the colour head's logit added to the logit of the
  # sources' mean colour at the point (stats[..., :3]), so the field starts image-based and learns a view-dependent
  # correction; 'mean': the sources' mean colour itself (the colour head is not used).
  color_mode: str = 'mlp'
  dtype: jnp.dtype = jnp.float32  # compute dtype (the NeRF branch is float32 by design)

  def parameters(self, stats_dim: int, with_color: bool) -> Any:
    """The parameter tree of this bound module (created at initialisation), for callers that apply it as a pure
    function (`field_fn`, `density_fn`) inside jax transforms. Runs the layers once on one zero point, so that the
    tree and its initial values are those of a normal call; the colour layers exist only `with_color`."""
    directions = jnp.zeros((1, 3), jnp.float32) if with_color else None
    self(jnp.zeros((1, 3), jnp.float32), jnp.zeros((1, stats_dim), jnp.float32), directions)
    return self.variables['params']

  def _dense(self, features: int, name: str) -> nn.Dense:
    return nn.Dense(features, dtype=self.dtype, kernel_init=nn.initializers.xavier_uniform(),
                    bias_init=nn.initializers.zeros, name=name)

  @nn.compact
  def __call__(self, points: Array, stats: Array, directions: Array | None = None,
               base_rgb: Array | None = None) -> tuple[Array, Array | None]:
    """Field at points.

    Args:
      points: [N, 3] world metres (any leading shape [..., 3]).
      stats: [N, F] view statistics (`lifting.view_statistics`, F = 70 at the real sizes).
      directions: [N, 3] unnormalised ray directions (world frame), or None for density only.
      base_rgb: [N, 3] the image-based colour that 'residual' corrects and 'mean' returns
        (`lifting.direction_weighted_colors`), or None: the sources' plain mean colour, stats[..., :3].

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
    color_inputs = [bottleneck, positional_encoding(directions.astype(jnp.float32), self.dir_freqs)]
    if self.color_pe_freqs >= 0:
      color_inputs.append(positional_encoding(points.astype(jnp.float32), self.color_pe_freqs))
    color_hidden = nn.relu(self._dense(self.color_width, 'color_hidden')(
        jnp.concatenate([x.astype(bottleneck.dtype) for x in color_inputs], axis=-1)))
    logits = self._dense(3, 'color_out')(color_hidden).astype(jnp.float32)
    if self.color_mode == 'mlp':
      return sigma, nn.sigmoid(logits)
    base = stats[..., :3] if base_rgb is None else base_rgb
    mean = jnp.clip(base.astype(jnp.float32), 1e-3, 1.0 - 1e-3)
    if self.color_mode == 'residual':
      return sigma, nn.sigmoid(jnp.log(mean) - jnp.log1p(-mean) + logits)
    if self.color_mode == 'mean':
      return sigma, mean
    raise errors.ConfigError(f'config.nerf.color_mode must be one of {COLOR_MODES}, got {self.color_mode!r}.')


def from_config(nerf: ml_collections.ConfigDict, **kwargs) -> GeometryMLP:
  """The G-MLP of `config.nerf` (mlp_width, mlp_depth, pe_freqs, dir_freqs, color_pe_freqs, color_width,
  density_activation, density_bias, color_mode); kwargs go to the module (e.g. its name)."""
  return GeometryMLP(width=nerf.mlp_width, depth=nerf.mlp_depth, pe_freqs=nerf.pe_freqs, dir_freqs=nerf.dir_freqs,
                     color_pe_freqs=nerf.color_pe_freqs, color_width=nerf.color_width,
                     density_activation=nerf.density_activation, density_bias=nerf.density_bias,
                     color_mode=nerf.color_mode, **kwargs)


def variance_scales(nerf: ml_collections.ConfigDict) -> lifting.VarianceScale:
  """The `variance_scale` argument of `lifting.view_statistics` for `config.nerf`: `variance_scale` on every
  channel, or (rgb_variance_scale, variance_scale) when `rgb_variance_scale` > 0, and with `view_depth_scale` > 0
  the triple (colour k, feature k, view_depth_scale) that reads the last mapped channel as a depth map."""
  if nerf.view_depth_scale < 0:
    raise errors.ConfigError(f'config.nerf.view_depth_scale must be >= 0 metres (0: no view depth), got '
                             f'{nerf.view_depth_scale}.')
  k_rgb = float(nerf.rgb_variance_scale) if nerf.rgb_variance_scale > 0 else float(nerf.variance_scale)
  if nerf.view_depth_scale > 0:
    return (k_rgb, float(nerf.variance_scale), float(nerf.view_depth_scale))
  if nerf.rgb_variance_scale > 0:
    return (k_rgb, float(nerf.variance_scale))
  return nerf.variance_scale


def mapped_channels(nerf: ml_collections.ConfigDict) -> int:
  """Channels of the per-view maps the statistics read: the `mapping` features and, with `view_depth_scale` > 0,
  the view depth map after them."""
  return int(nerf.feature_channels) + (1 if nerf.view_depth_scale > 0 else 0)


def color_sharpness(nerf: ml_collections.ConfigDict, value: float | None = None,
                    field: str = 'config.nerf.color_sharpness') -> float:
  """`config.nerf.color_sharpness` (or `value`, read from `field`), checked: >= 0, and > 0 only with a colour
  mode that reads the image-based colour ('residual' or 'mean')."""
  sharpness = float(nerf.color_sharpness if value is None else value)
  if sharpness < 0:
    raise errors.ConfigError(f'{field} must be >= 0 (0: the plain mean colour), got {sharpness}.')
  if sharpness > 0 and nerf.color_mode == 'mlp':
    raise errors.ConfigError(f'{field}={sharpness} weights the sources\' mean colour, which '
                             "config.nerf.color_mode='mlp' does not read: use 'residual' or 'mean', or set it to 0.")
  return sharpness


def init_params(module: GeometryMLP, rng: jax.Array, stats_dim: int, with_color: bool) -> Any:
  """A fresh parameter tree of `module` for `stats_dim` statistics (`GeometryMLP.parameters`)."""
  return module.init(rng, stats_dim, with_color, method=GeometryMLP.parameters)['params']


def field_fn(module: GeometryMLP, params: Any, points: Array, stats: Array,
             direction: Array, base_rgb: Array | None = None) -> tuple[Array, Array]:
  """(sigma [N], rgb [N, 3]) at points [N, 3] with statistics [N, F], seen along one ray direction [3] (or one
  per point, [N, 3]); base_rgb [N, 3] as `GeometryMLP.__call__`."""
  return module.apply({'params': params}, points, stats, jnp.broadcast_to(direction, points.shape), base_rgb)


def density_fn(module: GeometryMLP, params: Any, points: Array, stats: Array) -> Array:
  """sigma [N] at points [N, 3] with statistics [N, F] (the colour layers are not evaluated)."""
  return module.apply({'params': params}, points, stats, None)[0]


class StatisticsContext(nn.Module):
  """A context volume from the view statistics of a lattice: `layers` 3x3x3 convolutions (ReLU between them).

  Input [X, Y, Z, F]: `lifting.view_statistics` at the lattice points and the share of the source views that
  observe each point; output [X, Y, Z, channels]. The last convolution starts at zero (kernel and bias), so a
  model with the context starts as the per-point field it extends (but for the G-MLP's first layer, whose
  initial kernel is drawn for its C more inputs) and the context grows from the gradient of the field's losses.
  """
  channels: int = 16       # context channels appended to the G-MLP input
  layers: int = 3          # 3x3x3 convolutions: a receptive field of 2 * layers + 1 lattice points per axis
  conv_impl: str = 'auto'  # `layers.conv3d` implementation

  @nn.compact
  def __call__(self, grid: Array) -> Array:
    """grid: [X, Y, Z, F] or [S, X, Y, Z, F] (`context_inputs`) -> [(S,) X, Y, Z, channels]."""
    if self.layers < 1:
      raise errors.ConfigError(f'config.nerf.context_layers must be >= 1, got {self.layers}.')
    x = (grid if grid.ndim == 5 else grid[None]).astype(jnp.float32)
    for index in range(self.layers):
      last = index == self.layers - 1
      init = nn.initializers.zeros if last else nn.initializers.variance_scaling(2.0, 'fan_in', 'truncated_normal')
      x = layers.Conv3D(self.channels, 3, use_bias=True, impl=self.conv_impl, kernel_init=init,
                        bias_init=nn.initializers.zeros, name=f'conv_{index}')(x)
      if not last:
        x = nn.relu(x)
    return x if grid.ndim == 5 else x[0]


def context_lattice(origin: Array, n_voxels, voxel_size, subdivision: int) -> tuple[Array, Array, Array]:
  """The lattice of the context volume: the detector's voxel grid (`geometry.voxel_points`) with `subdivision`
  points per voxel edge along each axis, over the same extent.

  Returns:
    points [X s, Y s, Z s, 3] world metres, lower [3] (the lattice point (0, 0, 0)), spacing [3] metres.
  """
  if subdivision < 1:
    raise errors.ConfigError(f'config.nerf.context_subdivision must be >= 1, got {subdivision}.')
  counts = tuple(int(v) * subdivision for v in n_voxels)
  spacing = tuple(float(v) / subdivision for v in voxel_size)
  points = geometry.voxel_points(origin, counts, spacing)
  return points, points[0, 0, 0], jnp.asarray(spacing, jnp.float32)


def context_inputs(points: Array, images: Array, features: Array, world2cam: Array, intrinsics: Array,
                   feature_stride: float, variance_scale, remat: bool = True) -> Array:
  """The context CNN's input of one scene, [X, Y, Z, F + 1]: `lifting.view_statistics` at the lattice `points`
  [X, Y, Z, 3] (the other arguments as there) and the share of the source views that observe each point."""
  flat = jnp.reshape(points, (-1, 3))
  stats, n_views = lifting.view_statistics(flat, images, features, world2cam, intrinsics, feature_stride,
                                           variance_scale=variance_scale, remat=remat)
  grid = jnp.concatenate([stats, (n_views / images.shape[0])[:, None]], axis=-1)
  return jnp.reshape(grid, points.shape[:-1] + (grid.shape[-1],))


def with_context(fn, context: Array, lower: Array, spacing: Array):
  """`fn(points, stats, *rest)` (a `field_fn` or `density_fn` partial) with the context volume [X, Y, Z, C],
  sampled trilinearly at the points (0 outside the lattice whose point (0, 0, 0) is `lower` and whose spacing is
  `spacing`), appended to the statistics."""
  def wrapped(points, stats, *rest):
    flat = jnp.reshape(points, (-1, 3)).astype(jnp.float32)
    sampled = lifting.trilinear_sample_zeros(context, (flat - lower) / spacing)
    sampled = jnp.reshape(sampled, points.shape[:-1] + (context.shape[-1],))
    return fn(points, jnp.concatenate([stats.astype(jnp.float32), sampled], axis=-1), *rest)
  return wrapped


def context_from_config(nerf: ml_collections.ConfigDict, conv_impl: str = 'auto', **kwargs) -> StatisticsContext:
  """The `StatisticsContext` of `config.nerf` (context_channels, context_layers)."""
  return StatisticsContext(channels=nerf.context_channels, layers=nerf.context_layers, conv_impl=conv_impl,
                           **kwargs)


def input_width(nerf: ml_collections.ConfigDict, feature_channels: int) -> int:
  """Width of the G-MLP's per-point input besides the encoding, for statistics of RGB and `feature_channels`
  feature channels (the model's mapped features, the field probe's pooled colours): [rgb mean, feature mean, rgb
  exp(-var), feature exp(-var)], with `nerf.contrast_radius` > 0 the variance contrast, and with
  `nerf.context_channels` > 0 the context volume's channels."""
  return (lifting.statistics_width(feature_channels, nerf.contrast_radius, color_channels(nerf))
          + max(int(nerf.context_channels), 0))


def color_channels(nerf: ml_collections.ConfigDict) -> int:
  """Colour channels per source pixel that the statistics read: RGB, or `nerf.patch_radius`'s patch of it."""
  return lifting.patch_channels(int(nerf.patch_radius))


def statistics_images(nerf: ml_collections.ConfigDict, images: Array) -> Array:
  """The source images [..., H, W, 3] as the statistics read them: `lifting.patch_colors` with
  `nerf.patch_radius` and `nerf.patch_step` (radius 0: the images)."""
  return lifting.patch_colors(images, int(nerf.patch_radius), int(nerf.patch_step))


def context_input_width(feature_channels: int, color_channels: int = 3) -> int:
  """Channels of the context CNN's input: the view statistics and the observed share of the views."""
  return lifting.statistics_width(feature_channels, color_channels=color_channels) + 1


def scene_field_fn(nerf: ml_collections.ConfigDict, fields: dict[str, Any], scene: int = 0):
  """The field of scene `scene` of a model's `return_fields` output: `field_fn` over its G-MLP parameters, with
  the scene's context volume when the model has one (config.nerf.context_channels > 0)."""
  fn = functools.partial(field_fn, from_config(nerf), fields['gmlp'])
  if 'context' in fields:
    fn = with_context(fn, fields['context'][scene], fields['context_lower'][scene], fields['context_spacing'])
  return fn
