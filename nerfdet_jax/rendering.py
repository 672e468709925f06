"""The NeRF branch: positional encoding, ray drawing, stratified samples, volume rendering, per-ray rendering.

Rays follow `geometry.py`: directions are not normalised, their camera-z component is 1, so the sample parameter t
is camera depth in metres. Pixel centres are at integer (u, v); the original adds +0.5 to the pixel index when it
builds target rays (a half-pixel shift between its rays and its projections) which we drop.

Everything is computed in float32. The per-ray function `render_ray` is written for one ray and `jax.vmap`-ed over
rays (`render_rays`) or `lax.map`-ed in chunks (`render_image`); the view statistics it needs stream over the source
views (`lifting.view_statistics`), so nothing of shape [rays, samples, views, channels] is ever built.
"""

from collections.abc import Callable, Sequence

import jax
import jax.numpy as jnp

from nerfdet_jax import errors
from nerfdet_jax import geometry
from nerfdet_jax import lifting

Array = jnp.ndarray
# field_fn(points [S, 3], stats [S, F], direction [3]) -> (sigma [S], rgb [S, 3]).
FieldFn = Callable[[Array, Array, Array], tuple[Array, Array]]

# The original's 1e-10 inside the transmittance product, kept so that T never reaches exactly 0 after one sample.
_TRANSMITTANCE_EPS = 1e-10


def positional_encoding(x: Array, num_freqs: int) -> Array:
  """NeRF encoding without a pi factor: [x, sin(2^k x) for k < F, cos(2^k x) for k < F].

  Frequency-major, the D coordinates inside each frequency (the original's SinusoidalEncoder; it writes cos as
  sin(. + pi / 2)).

  Args:
    x: [..., D] (world metres for points, the unnormalised direction for view encodings).
    num_freqs: F >= 0.

  Returns:
    [..., D * (1 + 2 F)].
  """
  if num_freqs == 0:
    return x
  scales = 2.0 ** jnp.arange(num_freqs, dtype=x.dtype)
  scaled = jnp.reshape(x[..., None, :] * scales[:, None], x.shape[:-1] + (num_freqs * x.shape[-1],))
  return jnp.concatenate([x, jnp.sin(scaled), jnp.cos(scaled)], axis=-1)


def sample_spacing(t: Array, direction: Array) -> Array:
  """Metres between consecutive samples of one ray: delta_i = (t_{i+1} - t_i) |direction|, the last sample's
  delta repeating the one before it (no infinite background segment: nothing lies behind the far plane indoors).

  Args:
    t: [S] increasing sample depths (camera z), S >= 2.
    direction: [3] the ray direction (camera-z 1, so |direction| >= 1 converts depth steps into path length).

  Returns:
    [S] float32 metres.
  """
  steps = jnp.diff(t.astype(jnp.float32))
  steps = jnp.concatenate([steps, steps[-1:]])
  return steps * jnp.linalg.norm(direction.astype(jnp.float32))


def volume_render(sigma: Array, rgb: Array, t: Array, deltas: Array | None = None,
                  depth_bounds: tuple[Array, Array] | None = None) -> dict[str, Array]:
  """Alpha compositing along ONE ray.

  alpha_i = 1 - exp(-sigma_i delta_i); T_i = prod_{j<i} (1 - alpha_j + 1e-10), T_0 = 1; w_i = alpha_i T_i. With
  `deltas=None`, delta_i = 1: the original's IBRNet-style rendering (no sample spacing, no background). The product
  is an exclusive cumulative sum of log(exp(-sigma_j delta_j) + 1e-10) (the same number), whose gradient stays
  finite for sigma = 0 and for huge sigma, where cumprod's would not.

  Args:
    sigma: [S] densities >= 0 (per sample without deltas, per metre with them).
    rgb: [S, 3] colours.
    t: [S] sample depths along the ray, metres (camera z).
    deltas: [S] metres of path each sample stands for (`sample_spacing`), or None.
    depth_bounds: (low, high) to clamp the depth to instead of this ray's [min t, max t] (the original clamps to
      the range of the whole ray batch: `render_rays(batch_depth_clamp=True)`).

  Returns:
    dict(rgb [3] = sum w c, depth [] = sum w t / (sum w + 1e-8) clamped, weights [S], opacity [] = sum w,
    median_depth [] = the first t_i whose cumulative weight reaches half of sum w, clamped likewise (t_0 when
    sum w = 0; piecewise constant in sigma, so without a useful gradient: an evaluation quantity)).
    The expected depth of a ray whose weight is split between two surfaces lies between them, where there is
    nothing; the median depth lies on the one that holds more of the weight.
  """
  optical = sigma.astype(jnp.float32)
  if deltas is not None:
    optical = optical * deltas.astype(jnp.float32)
  alpha = -jnp.expm1(-optical)
  log_pass = jnp.logaddexp(-optical, jnp.log(_TRANSMITTANCE_EPS))
  log_transmittance = jnp.concatenate([jnp.zeros((1,), jnp.float32), jnp.cumsum(log_pass)[:-1]])
  weights = alpha * jnp.exp(log_transmittance)
  opacity = jnp.sum(weights)
  depth = jnp.sum(weights * t) / (opacity + 1e-8)
  low, high = (jnp.min(t), jnp.max(t)) if depth_bounds is None else depth_bounds
  depth = jnp.clip(depth, low, high)
  median = jnp.argmax(jnp.cumsum(weights) >= 0.5 * opacity)
  median_depth = jnp.clip(jax.lax.stop_gradient(jnp.asarray(t, jnp.float32)[median]), low, high)
  return dict(rgb=jnp.sum(weights[:, None] * rgb.astype(jnp.float32), axis=0), depth=depth, weights=weights,
              opacity=opacity, median_depth=median_depth)


def distortion(weights: Array, t: Array, deltas: Array) -> Array:
  """The distortion of one ray's weights (mip-NeRF 360, eq. 15), in metres.

  L = sum_ij w_i w_j |t_i - t_j| + 1/3 sum_i w_i^2 delta_i: the first term is small when the weight sits in one
  place along the ray, the second when it sits in short intervals. It is the expected distance between two points
  drawn from the piecewise-constant weight distribution (each sample's weight spread uniformly over its interval
  of length delta_i around t_i), so it is 0 only for no weight at all; for a unit weight in one interval it is
  delta / 3, for a unit weight spread evenly over a length l it tends to l / 3.

  Args:
    weights: [S] compositing weights.
    t: [S] sample depths, metres.
    deltas: [S] each sample's interval length, metres (`sample_spacing` or the steps between samples).

  Returns:
    scalar float32.
  """
  w = weights.astype(jnp.float32)
  t = t.astype(jnp.float32)
  between = jnp.sum(w[:, None] * w[None, :] * jnp.abs(t[:, None] - t[None, :]))
  return between + jnp.sum(jnp.square(w) * deltas.astype(jnp.float32)) / 3.0


def stratified_samples(rng: Array | None, n_samples: int, near: float, far: float, *,
                       batch_shape: Sequence[int] = ()) -> Array:
  """Sample depths on [near, far]: the inclusive linspace, or with `rng` jittered within each sample's bin.

  With an rng each sample is uniform between the midpoints of its neighbours (the first bin starts at `near`, the
  last ends at `far`), independently per sample and per ray; `rng=None` is the deterministic grid (evaluation).

  Args:
    rng: a jax.random key, or None.
    n_samples: S.
    near, far: metres (camera depth).
    batch_shape: leading shape for independent draws, e.g. (R,) for one row per ray.

  Returns:
    t: [*batch_shape, S] float32, increasing along the last axis.
  """
  grid = jnp.linspace(near, far, n_samples, dtype=jnp.float32)
  shape = tuple(batch_shape) + (n_samples,)
  if rng is None:
    return jnp.broadcast_to(grid, shape)
  mids = 0.5 * (grid[1:] + grid[:-1])
  lower = jnp.concatenate([grid[:1], mids])
  upper = jnp.concatenate([mids, jnp.full((1,), far, jnp.float32)])
  return lower + (upper - lower) * jax.random.uniform(rng, shape, jnp.float32)


def draw_rays(rng: Array, target_images: Array, target_intrinsics: Array, target_world2cam: Array, n_rays: int,
              margin: int, target_depth: Array | None = None, pixel_offset: float = 0.0) -> dict[str, Array]:
  """Draws training rays from the pixels of all target views pooled, without replacement, on device.

  Candidate pixels have u in [margin, W - margin) and v in [margin, H - margin); with `target_depth` only those
  with depth > 0. The draw takes the `n_rays` candidates with the largest iid uniform keys (a uniformly random
  subset). If fewer than `n_rays` candidates are valid, the valid ones are repeated in their random order to fill
  the batch (so each is used about equally often); `valid` is False only when no pixel at all has depth > 0.
  The ray goes through the pixel centre (integer coordinates), or `pixel_offset` beyond it (the original's 0.5:
  `config.model.original.ray_pixel_offset`); the colour and depth are those at the integer pixel either way.

  Args:
    rng: a jax.random key.
    target_images: [Vt, H, W, 3] uint8 RGB.
    target_intrinsics: [Vt, 3, 3] at image resolution.
    target_world2cam: [Vt, 4, 4] world -> camera.
    n_rays: R.
    margin: pixels excluded at each border.
    target_depth: [Vt, H, W] metres, 0 where missing, or None.

  Returns:
    dict(origins [R, 3] world metres, directions [R, 3] world frame with camera-z 1, rgb [R, 3] float32 in
    [0, 1], depth [R] metres (0 without target_depth), pixels [R, 2] float32 (u, v), view [R] int32,
    valid [R] bool).
  """
  target_images = jnp.asarray(target_images)
  if target_images.dtype != jnp.uint8:
    raise TypeError(f'target_images must be uint8 RGB (the batch contract), got dtype {target_images.dtype}.')
  n_views, height, width = target_images.shape[:3]
  crop_h, crop_w = height - 2 * margin, width - 2 * margin
  if crop_h <= 0 or crop_w <= 0:
    raise errors.ConfigError(f'margin={margin} leaves no pixels in {height}x{width} target images: lower nerf.margin.')
  n_candidates = n_views * crop_h * crop_w
  if n_rays > n_candidates:
    raise errors.ConfigError(f'n_rays={n_rays} exceeds the {n_candidates} candidate pixels of {n_views} target views '
                             f'({crop_h}x{crop_w} each after the margin): lower nerf.n_rays.')
  keys = jax.random.uniform(rng, (n_candidates,), jnp.float32)
  if target_depth is not None:
    target_depth = jnp.asarray(target_depth)
    if target_depth.shape != (n_views, height, width):
      raise ValueError(f'target_depth must be [Vt, H, W] = {(n_views, height, width)}, got {target_depth.shape}.')
    crop_valid = (target_depth[:, margin:height - margin, margin:width - margin] > 0).reshape(-1)
    keys = jnp.where(crop_valid, keys, -1.0)
    n_valid = jnp.sum(crop_valid)
  else:
    n_valid = jnp.asarray(n_candidates)
  _, order = jax.lax.top_k(keys, n_rays)
  # The valid candidates come first in `order`; cycle through them when there are fewer than n_rays.
  flat = order[jnp.arange(n_rays) % jnp.maximum(jnp.minimum(n_valid, n_rays), 1)]
  view = (flat // (crop_h * crop_w)).astype(jnp.int32)
  within = flat % (crop_h * crop_w)
  row = margin + within // crop_w
  column = margin + within % crop_w
  pixels = jnp.stack([column, row], axis=-1).astype(jnp.float32)
  rgb = target_images[view, row, column].astype(jnp.float32) / 255.0
  if target_depth is not None:
    depth = target_depth[view, row, column].astype(jnp.float32)
    valid = depth > 0
  else:
    depth = jnp.zeros((n_rays,), jnp.float32)
    valid = jnp.ones((n_rays,), bool)
  cam2world = geometry.invert_rigid(jnp.asarray(target_world2cam, jnp.float32))[view]
  origins, directions = jax.vmap(geometry.pixel_rays)(pixels + pixel_offset,
                                                      jnp.asarray(target_intrinsics, jnp.float32)[view], cam2world)
  return dict(origins=origins, directions=directions, rgb=rgb, depth=depth, pixels=pixels, view=view,
              valid=valid)


def sample_pdf(edges: Array, weights: Array, u: Array) -> Array:
  """Inverse-CDF samples of the piecewise-constant density `weights` on the bins between `edges`.

  Args:
    edges: [B + 1] increasing bin edges (depths).
    weights: [B] >= 0 (a small floor is added, so an empty ray samples its bins uniformly).
    u: [N] in [0, 1): a deterministic grid or uniform draws.

  Returns:
    [N] depths inside [edges[0], edges[-1]], gradient stopped (the samples are where to look, not a function
    of the field to train).
  """
  edges = jnp.asarray(edges, jnp.float32)
  weights = jax.lax.stop_gradient(jnp.asarray(weights, jnp.float32)) + 1e-5
  cdf = jnp.concatenate([jnp.zeros((1,), jnp.float32), jnp.cumsum(weights) / jnp.sum(weights)])
  cdf = cdf.at[-1].set(1.0)
  index = jnp.searchsorted(cdf, u, side='right')
  below = jnp.clip(index - 1, 0, edges.shape[0] - 1)
  above = jnp.clip(index, 0, edges.shape[0] - 1)
  cdf_below, cdf_above = cdf[below], cdf[above]
  span = jnp.where(cdf_above - cdf_below < 1e-8, 1.0, cdf_above - cdf_below)
  fraction = (u - cdf_below) / span
  return jax.lax.stop_gradient(edges[below] + fraction * (edges[above] - edges[below]))


def importance_grid(n_samples: int) -> Array:
  """The deterministic u of `sample_pdf` at evaluation: bin centres (i + 0.5) / n of [0, 1)."""
  return (jnp.arange(n_samples, dtype=jnp.float32) + 0.5) / n_samples


def render_ray(field_fn: FieldFn, origin: Array, direction: Array, t: Array, images: Array, features: Array,
               world2cam: Array, intrinsics: Array, feature_stride: float, min_views: int = 2,
               min_observed_samples: int = 9, *, variance_scale: lifting.VarianceScale = 1.0, spacing: bool = False,
               fine_u: Array | None = None, original_hw: Sequence[int] | None = None,
               depth_bounds: tuple[Array, Array] | None = None, contrast_radius: int = 0,
               color_sharpness: float = 0.0, remat: bool = True) -> dict[str, Array]:
  """Renders ONE ray from the source views: view statistics at its samples -> field -> volume rendering.

  With `fine_u` (coarse-to-fine, one shared field as the original's unused fine pass would have it), the coarse
  weights place len(fine_u) more samples (`sample_pdf` on the bins between the coarse samples' midpoints) and the
  ray is rendered again from all samples, sorted; the coarse rendering is returned as well.

  points = origin + t * direction; a sample is observed if at least `min_views` source views see it; the ray is
  valid (enters the loss) if at least `min_observed_samples` samples are observed (the original's "> 8 of 64").
  As the original, sigma and rgb of unobserved samples are not zeroed: the masks act only in the loss.

  Args:
    field_fn: pure function (points [S, 3], stats [S, F], direction [3]) -> (sigma [S], rgb [S, 3]); see
      `render_rays` for how to build one from GeometryMLP parameters. With color_sharpness > 0 it is called with
      a fourth argument, the image-based colours [S, 3] (`models.gmlp.field_fn`'s base_rgb).
    origin: [3] world metres.
    direction: [3] world frame, camera-z 1 in its target camera (t is camera depth).
    t: [S] sample depths, metres.
    images, features, world2cam, intrinsics, feature_stride, variance_scale, remat: the source views and the
      statistics, as `lifting.view_statistics` (images float RGB in [0, 1]).
    min_views, min_observed_samples: the observed / valid rules.
    spacing: alpha = 1 - exp(-sigma delta) with the samples' spacing in metres (`sample_spacing`); False: the
      original's 1 - exp(-sigma).
    fine_u: [Sf] in [0, 1) (`importance_grid` at evaluation, sorted uniform draws in training), or None.
    original_hw: the unpadded image size: the statistics are then the original's
      (`lifting.original_ray_statistics`; `features` sliced to original_hw // stride, `variance_scale` unused).
    depth_bounds: as `volume_render`.
    contrast_radius: > 0: the field's statistics get one more channel, `lifting.variance_contrast` of the colour
      variance over +-radius samples along the ray (over all samples in depth order with fine_u); 0: none (the
      original). Not with original_hw.
    color_sharpness: > 0: the field's image-based colour (the base of `color_mode` 'residual' / 'mean') is
      `lifting.direction_weighted_colors` with this sharpness, the sources weighted by how close they look along
      the ray; 0: the plain mean of the statistics. Not with original_hw.

  Returns:
    dict(rgb [3], depth [], median_depth [], opacity [], weights [S (+ Sf)], t [S (+ Sf)] (the weights' sample
    depths, sorted), distortion [] (`distortion` of the weights over the camera depths t, deltas the steps of
    t), observed [S] bool, valid [] bool) and, with
    fine_u, coarse_rgb [3], coarse_depth [] of the coarse samples alone. The observed / valid rules use the
    coarse samples.
  """
  def statistics(ts):
    points = origin[None, :] + ts[:, None] * direction[None, :]
    if original_hw is not None:
      stats, n_views = lifting.original_ray_statistics(points, images, features, world2cam, intrinsics,
                                                       tuple(original_hw), remat=remat)
      return points, stats, n_views, None
    if color_sharpness > 0:
      # One pass over the sources for the statistics and the image-based colour.
      return points, *lifting.view_statistics_and_colors(points, direction, images, features, world2cam,
                                                         intrinsics, feature_stride, color_sharpness,
                                                         variance_scale=variance_scale, remat=remat)
    stats, n_views = lifting.view_statistics(points, images, features, world2cam, intrinsics, feature_stride,
                                             variance_scale=variance_scale, remat=remat)
    return points, stats, n_views, None

  if contrast_radius > 0 and original_hw is not None:
    raise ValueError('contrast_radius needs the statistics of lifting.view_statistics, not the original\'s '
                     '(original_hw).')
  if color_sharpness > 0 and original_hw is not None:
    raise ValueError('color_sharpness weights the sources of lifting.view_statistics, not the original\'s '
                     'statistics (original_hw).')

  def composite(ts, points, stats, n_views, base):
    stats = lifting.with_variance_contrast(stats, n_views, contrast_radius, ts.shape, variance_scale)
    sigma, rgb = field_fn(points, stats, direction) if base is None else field_fn(points, stats, direction, base)
    out = volume_render(sigma, rgb, ts, sample_spacing(ts, direction) if spacing else None, depth_bounds)
    steps = jnp.diff(ts.astype(jnp.float32))
    out['distortion'] = distortion(out['weights'], ts, jnp.concatenate([steps, steps[-1:]]))
    return out

  points, stats, n_views, base = statistics(t)
  out = composite(t, points, stats, n_views, base)
  observed = n_views >= min_views
  if fine_u is not None:
    fine_t = sample_pdf(0.5 * (t[1:] + t[:-1]), out['weights'][1:-1], fine_u)
    fine_points, fine_stats, fine_views, fine_base = statistics(fine_t)
    order = jnp.argsort(jnp.concatenate([t, fine_t]))
    all_t = jnp.concatenate([t, fine_t])[order]
    coarse = out
    out = composite(all_t, jnp.concatenate([points, fine_points])[order],
                    jnp.concatenate([stats, fine_stats])[order], jnp.concatenate([n_views, fine_views])[order],
                    None if base is None else jnp.concatenate([base, fine_base])[order])
    out['coarse_rgb'], out['coarse_depth'] = coarse['rgb'], coarse['depth']
    out['t'] = all_t
  else:
    out['t'] = jnp.asarray(t, jnp.float32)
  out['observed'] = observed
  out['valid'] = jnp.sum(observed) >= min_observed_samples
  return out


def render_rays(field_fn: FieldFn, origins: Array, directions: Array, t: Array, images: Array, features: Array,
                world2cam: Array, intrinsics: Array, feature_stride: float, min_views: int = 2,
                min_observed_samples: int = 9, *, variance_scale: lifting.VarianceScale = 1.0, spacing: bool = False,
                fine_u: Array | None = None, original_hw: Sequence[int] | None = None,
                batch_depth_clamp: bool = False, contrast_radius: int = 0, color_sharpness: float = 0.0,
                remat: bool = True) -> dict[str, Array]:
  """`render_ray` vmapped over rays (the source views are shared, not copied per ray).

  `field_fn` must be a pure function of arrays so that vmap applies; close it over the parameters:

    field_fn = functools.partial(models.gmlp.field_fn, models.gmlp.from_config(config.nerf), params['gmlp'])
    out = render_rays(field_fn, rays['origins'], rays['directions'], t, images, features, world2cam, intrinsics, 4)

  Args:
    origins, directions: [R, 3].
    t: [R, S] (one row per ray, e.g. stratified) or [S] (shared).
    fine_u: [R, Sf], [Sf] (shared) or None.
    batch_depth_clamp: clamp every ray's depth to the range of all rays' samples (the original) instead of its own.
    the rest: as `render_ray`.

  Returns:
    dict(rgb [R, 3], depth [R], opacity [R], weights [R, S], t [R, S] (the weights' sample depths),
    distortion [R], observed [R, S] bool, valid [R] bool).
  """
  bounds = (jnp.min(t), jnp.max(t)) if batch_depth_clamp else None

  def one_ray(origin, direction, ray_t, ray_u):
    return render_ray(field_fn, origin, direction, ray_t, images, features, world2cam, intrinsics,
                      feature_stride, min_views, min_observed_samples, variance_scale=variance_scale,
                      spacing=spacing, fine_u=ray_u, original_hw=original_hw, depth_bounds=bounds,
                      contrast_radius=contrast_radius, color_sharpness=color_sharpness, remat=remat)

  u_axis = None if fine_u is None or fine_u.ndim == 1 else 0
  return jax.vmap(one_ray, in_axes=(0, 0, 0 if t.ndim == 2 else None, u_axis))(origins, directions, t, fine_u)


def render_image(field_fn: FieldFn, intrinsics: Array, world2cam: Array, image_hw: Sequence[int], near: float,
                 far: float, n_samples: int, images: Array, features: Array, source_world2cam: Array,
                 source_intrinsics: Array, feature_stride: float, chunk: int, margin: int = 0,
                 min_views: int = 2, min_observed_samples: int = 9, *, variance_scale: lifting.VarianceScale = 1.0,
                 spacing: bool = False, n_importance: int = 0, original_hw: Sequence[int] | None = None,
                 pixel_offset: float = 0.0, contrast_radius: int = 0,
                 color_sharpness: float = 0.0) -> dict[str, Array]:
  """Renders every pixel of one (target) view with deterministic samples, `chunk` rays at a time.

  Rays go through the pixel centres of the margin-cropped image (u in [margin, W - margin), v likewise); chunks
  run under `lax.map(..., batch_size=chunk)`, so memory is bounded by the chunk, not by the image.

  Args:
    field_fn: as `render_ray`.
    intrinsics: [3, 3] of the rendered view, at `image_hw`.
    world2cam: [4, 4] of the rendered view.
    image_hw: (H, W) of the rendered view.
    near, far, n_samples: the deterministic samples (metres of camera depth).
    images, features, source_world2cam, source_intrinsics, feature_stride: the source views, as
      `lifting.view_statistics`.
    chunk: rays per chunk.
    margin: pixels cropped at each border.
    min_views, min_observed_samples, variance_scale, spacing: as `render_ray`.
    n_importance: fine samples per ray on `importance_grid` (0: the coarse samples only).
    original_hw: as `render_ray`.
    pixel_offset: added to the pixel coordinates of the rays (the original's 0.5).
    contrast_radius, color_sharpness: as `render_ray`.

  Returns:
    dict(rgb [H', W', 3], depth [H', W'], median_depth [H', W'] (`volume_render`), opacity [H', W'],
    valid [H', W'] bool), H' = H - 2 margin, W' likewise.
  """
  height, width = image_hw
  crop_h, crop_w = height - 2 * margin, width - 2 * margin
  if crop_h <= 0 or crop_w <= 0:
    raise ValueError(f'margin={margin} leaves no pixels in a {height}x{width} image.')
  rows, columns = jnp.meshgrid(jnp.arange(margin, height - margin, dtype=jnp.float32),
                               jnp.arange(margin, width - margin, dtype=jnp.float32), indexing='ij')
  pixels = jnp.stack([columns, rows], axis=-1).reshape(-1, 2)
  cam2world = geometry.invert_rigid(jnp.asarray(world2cam, jnp.float32))
  origins, directions = geometry.pixel_rays(pixels + pixel_offset, jnp.asarray(intrinsics, jnp.float32), cam2world)
  t = stratified_samples(None, n_samples, near, far)
  fine_u = importance_grid(n_importance) if n_importance > 0 else None

  def one_ray(ray):
    out = render_ray(field_fn, ray[0], ray[1], t, images, features, source_world2cam, source_intrinsics,
                     feature_stride, min_views, min_observed_samples, variance_scale=variance_scale,
                     spacing=spacing, fine_u=fine_u, original_hw=original_hw, contrast_radius=contrast_radius,
                     color_sharpness=color_sharpness)
    return {key: out[key] for key in ('rgb', 'depth', 'median_depth', 'opacity', 'valid')}

  out = jax.lax.map(one_ray, (origins, directions), batch_size=chunk)
  return {key: jnp.reshape(value, (crop_h, crop_w) + value.shape[1:]) for key, value in out.items()}
