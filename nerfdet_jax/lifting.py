"""Multi-view back-projection and per-point view statistics, streamed over the views.

Both functions run a `lax.scan` over the source views that carries running sums, so neither the forward pass nor
the backward pass holds a per-view volume (`[V, X, Y, Z, C]` or `[rays, samples, V, C]`); with `remat=True` the scan
body is wrapped in `jax.checkpoint`, so the backward pass recomputes each view's projection and gathers instead of
storing them, and its memory does not grow with V either. Sums are accumulated in float32 whatever the input dtype.

Conventions are those of `geometry.py`: world metres, `world2cam` [V, 4, 4] (OpenCV axes), intrinsics [V, 3, 3] at
the resolution of the map they project into, pixel centres at integer (u, v) = (column, row).
"""

from collections.abc import Callable, Sequence

import jax
import jax.numpy as jnp

from nerfdet_jax import geometry

Array = jnp.ndarray


def _check_views(name: str, maps: Array, world2cam: Array, intrinsics: Array) -> None:
  """Static shape checks shared by the public functions (they run once, at trace time)."""
  if maps.ndim != 4:
    raise ValueError(f'{name} must be [V, H, W, C], got shape {maps.shape}.')
  n_views = maps.shape[0]
  if world2cam.shape != (n_views, 4, 4):
    raise ValueError(f'world2cam must be [V, 4, 4] with V = {n_views} (the views of {name}), '
                     f'got shape {world2cam.shape}.')
  if intrinsics.shape != (n_views, 3, 3):
    raise ValueError(f'intrinsics must be [V, 3, 3] with V = {n_views} (the views of {name}), '
                     f'got shape {intrinsics.shape}.')


def _scan_views(body: Callable, init, xs, remat: bool):
  """lax.scan over the leading (view) axis of `xs`, the body checkpointed when `remat`."""
  if remat:
    # prevent_cse=False is safe inside scan (the loop already keeps the recomputation apart).
    body = jax.checkpoint(body, prevent_cse=False)
  carry, _ = jax.lax.scan(body, init, xs)
  return carry


def _nearest_pixel(points: Array, world2cam: Array, intrinsics: Array, height: int,
                   width: int) -> tuple[Array, Array]:
  """`lift_views`' rule for one view: (seen [N] bool, the nearest pixel's flat index [N] int32)."""
  uv, depth = geometry.project_points(points, world2cam, intrinsics)
  pixel = jnp.round(uv)
  u, v = pixel[:, 0], pixel[:, 1]
  seen = (u >= 0) & (u < width) & (v >= 0) & (v < height) & (depth > 0)
  # Clip before the integer cast: points near the camera plane project to huge coordinates.
  column = jnp.clip(u, 0, width - 1).astype(jnp.int32)
  row = jnp.clip(v, 0, height - 1).astype(jnp.int32)
  return seen, row * width + column


def lifted_views(world2cam: Array, intrinsics: Array, points: Array, hw: Sequence[int]) -> Array:
  """Which views `lift_views` reads at each point, for maps of size hw = (h, w): [V, ...] bool."""
  flat = jnp.reshape(points, (-1, 3)).astype(jnp.float32)
  seen = jax.vmap(lambda w, k: _nearest_pixel(flat, w, k, int(hw[0]), int(hw[1]))[0])(world2cam, intrinsics)
  return jnp.reshape(seen, (world2cam.shape[0],) + points.shape[:-1])


def lift_views(features: Array, world2cam: Array, intrinsics: Array, points: Array, *,
               view_weights: Array | None = None, remat: bool = True) -> tuple[Array, Array]:
  """Mean of the nearest-pixel features over the views that see each point (the original's `backproject`).

  Each point is projected into every view; the feature at the nearest pixel (rounding half to even, like
  torch.round) counts if 0 <= u < w, 0 <= v < h and the point is in front of the camera (depth > 0). The result is
  the mean over the views that count, 0 where none does. Gradients flow to `features` (the rounding makes the
  result piecewise constant in the cameras and points). With `view_weights` w [V, ...] the mean is weighted:
  sum_v seen_v w_v f_v / sum_v seen_v w_v (0 where that denominator is 0), e.g. each view's transmittance to the
  point (`view_transmittance`); `count` is still the number of views that see the point.

  Args:
    features: [V, h, w, C] feature maps (any float dtype; the sums are float32).
    world2cam: [V, 4, 4] world -> camera.
    intrinsics: [V, 3, 3] at the feature-map resolution (image K scaled by 1 / stride with
      `geometry.scale_intrinsics`).
    points: [..., 3] world metres, e.g. the [X, Y, Z, 3] voxel points.
    view_weights: optional [V, ...] (the views, then `points`' leading shape) non-negative weights.
    remat: checkpoint the per-view scan body (backward memory independent of V).

  Returns:
    mean: [..., C] in `features.dtype`, 0 where count == 0.
    count: [...] float32, the number of views that see the point.
  """
  _check_views('features', features, world2cam, intrinsics)
  n_views, height, width, channels = features.shape
  lead_shape = points.shape[:-1]
  flat_points = jnp.reshape(points, (-1, 3)).astype(jnp.float32)
  flat_features = jnp.reshape(features, (n_views, height * width, channels))
  n_points = flat_points.shape[0]
  if view_weights is None:
    flat_weights = None
  elif view_weights.shape != (n_views,) + lead_shape:
    raise ValueError(f'view_weights must be [V, ...] = {(n_views,) + lead_shape} (the views, then the points), '
                     f'got shape {view_weights.shape}.')
  else:
    flat_weights = jnp.reshape(view_weights, (n_views, n_points)).astype(jnp.float32)

  def body(carry, view):
    feature_sum, count, weight_sum = carry
    view_features, view_world2cam, view_intrinsics, view_weight = view
    seen, pixel_index = _nearest_pixel(flat_points, view_world2cam, view_intrinsics, height, width)
    gathered = jnp.take(view_features, pixel_index, axis=0, mode='clip').astype(jnp.float32)
    if view_weight is None:
      feature_sum = feature_sum + jnp.where(seen[:, None], gathered, 0.0)
    else:
      weight = jnp.where(seen, view_weight, 0.0)
      feature_sum = feature_sum + weight[:, None] * gathered
      weight_sum = weight_sum + weight
    return (feature_sum, count + seen.astype(jnp.float32), weight_sum), None

  init = (jnp.zeros((n_points, channels), jnp.float32), jnp.zeros((n_points,), jnp.float32),
          jnp.zeros((n_points,), jnp.float32))
  feature_sum, count, weight_sum = _scan_views(body, init, (flat_features, world2cam, intrinsics, flat_weights),
                                               remat)
  total = count if flat_weights is None else weight_sum
  mean = jnp.where(total[:, None] > 0, feature_sum / jnp.where(total > 0, total, 1.0)[:, None], 0.0)
  return (jnp.reshape(mean.astype(features.dtype), lead_shape + (channels,)),
          jnp.reshape(count, lead_shape))


def view_transmittance(alpha: Array, lower: Array, spacing: Sequence[float], world2cam: Array, points: Array, *,
                       n_steps: int = 32, skip: float | None = None, remat: bool = True) -> Array:
  """Transmittance of the opacity lattice from each camera to each point: how much of a view reaches the point.

  `alpha` is the opacity of one lattice cell of matter at each lattice point (the voxel opacity, whose alpha is
  1 - exp(-sigma s) over the mean edge s), so a segment of length l through a region of opacity a lets
  (1 - a)^(l / s) through. The segment from view v's camera centre to the point, shortened by `skip` at the
  point's end (so that the point's own surface does not hide it) and clipped to the lattice's box (outside it the
  space is empty), is sampled at `n_steps` midpoints, where the optical depth per cell tau = -log(1 - alpha) =
  sigma s is read trilinearly: T_v = exp(-sum_j tau_j * (l / n_steps) / s), with l the length of the clipped
  segment and s the mean of `spacing`. (Interpolating the density, not alpha, as volume rendering does: one
  opaque lattice plane read as alpha would let through e^-2 of the light whatever its opacity.) Alpha is clipped
  at 1 - 1e-6.
  Gradients flow to `alpha` (and the points / cameras).

  Args:
    alpha: [X, Y, Z] opacity in [0, 1] at the lattice points lower + (i, j, k) * spacing.
    lower: [3] world metres of lattice point (0, 0, 0).
    spacing: (sx, sy, sz) metres between lattice points.
    world2cam: [V, 4, 4] world -> camera.
    points: [..., 3] world metres.
    n_steps: samples per segment.
    skip: metres left out at the point's end; None: the mean spacing (one cell).
    remat: checkpoint the per-view scan body.

  Returns:
    [V, ...] float32 in (0, 1]: 1 where nothing opaque lies between the camera and the point.
  """
  if alpha.ndim != 3:
    raise ValueError(f'alpha must be an [X, Y, Z] lattice, got shape {alpha.shape}.')
  if world2cam.ndim != 3 or world2cam.shape[1:] != (4, 4):
    raise ValueError(f'world2cam must be [V, 4, 4], got shape {world2cam.shape}.')
  if n_steps < 1:
    raise ValueError(f'n_steps={n_steps}: use at least one sample per segment.')
  cell = float(sum(spacing) / len(spacing))
  skip = cell if skip is None else float(skip)
  lead_shape = points.shape[:-1]
  flat_points = jnp.reshape(points, (-1, 3)).astype(jnp.float32)
  size = jnp.asarray(spacing, jnp.float32)
  lower = jnp.asarray(lower, jnp.float32)
  depth_per_cell = -jnp.log1p(-jnp.clip(alpha.astype(jnp.float32), 0.0, 1.0 - 1e-6))
  fractions = (jnp.arange(n_steps, dtype=jnp.float32) + 0.5) / n_steps
  upper = lower + (jnp.asarray(alpha.shape, jnp.float32) - 1.0) * size

  def body(carry, view_world2cam):
    rotation, translation = view_world2cam[:3, :3], view_world2cam[:3, 3]
    centre = -rotation.T @ translation
    offset = flat_points - centre
    distance = jnp.sqrt(jnp.sum(offset * offset, axis=-1))
    # The segment centre + t * offset, t in [0, reach]: up to `skip` before the point, then clipped to the box.
    reach = jnp.maximum(distance - skip, 0.0) / jnp.maximum(distance, 1e-9)
    safe = jnp.where(jnp.abs(offset) > 1e-9, offset, 1e-9)
    t_lo, t_hi = (lower - centre) / safe, (upper - centre) / safe
    enter = jnp.clip(jnp.max(jnp.minimum(t_lo, t_hi), axis=-1), 0.0, reach)
    leave = jnp.clip(jnp.min(jnp.maximum(t_lo, t_hi), axis=-1), enter, reach)
    t = enter[:, None] + (leave - enter)[:, None] * fractions[None, :]
    # The samples in lattice index units: (centre - lower) / spacing + t * offset / spacing.
    coords = ((centre - lower) / size) + (offset / size)[:, None, :] * t[..., None]
    tau = _trilinear_scalar_zeros(depth_per_cell, jnp.reshape(coords, (-1, 3)))
    length = (leave - enter) * distance
    optical_depth = jnp.sum(jnp.reshape(tau, (-1, n_steps)), axis=-1) * (length / (n_steps * cell))
    return carry, jnp.exp(-optical_depth)

  if remat:
    body = jax.checkpoint(body, prevent_cse=False)
  _, transmittance = jax.lax.scan(body, (), world2cam.astype(jnp.float32))
  return jnp.reshape(transmittance, (world2cam.shape[0],) + lead_shape)


def visibility_weights(alpha: Array, points: Array, spacing: Sequence[float], world2cam: Array, floor: float, *,
                       n_steps: int = 32, remat: bool = True) -> Array:
  """`lift_views`' view_weights of `model.view_visibility`: f + (1 - f) T_v, T_v each view's
  `view_transmittance` to the lattice points `points` [X, Y, Z, 3] through their opacity `alpha` [X, Y, Z]
  (the lattice's lower corner is points[0, 0, 0]), f = `floor` the weight of a view the opacity hides."""
  transmittance = view_transmittance(alpha, points[0, 0, 0], spacing, world2cam, points, n_steps=n_steps,
                                     remat=remat)
  return floor + (1.0 - floor) * transmittance


def bilinear_sample(image: Array, uv: Array) -> Array:
  """Bilinear sample of one map at continuous pixel coordinates, pixel centres at integers.

  This is grid_sample(align_corners=True) in our pixel units. Coordinates are clamped into [0, w - 1] x [0, h - 1]
  (border padding): the original pads with zeros, which only matters outside the map, where our callers mask the
  samples, except for the last 1 - 1/stride pixel of a stride-s feature map, which we extend rather than fade.

  Args:
    image: [h, w, C] any float dtype.
    uv: [N, 2] (u = column, v = row) pixel coordinates.

  Returns:
    [N, C] float32.
  """
  height, width, channels = image.shape
  flat = jnp.reshape(image, (height * width, channels))
  u = jnp.clip(uv[:, 0], 0.0, width - 1.0)
  v = jnp.clip(uv[:, 1], 0.0, height - 1.0)
  # The lower corner stays <= size - 2 so that u == w - 1 exactly takes the upper corner with weight 1.
  u0 = jnp.clip(jnp.floor(u), 0, max(width - 2, 0))
  v0 = jnp.clip(jnp.floor(v), 0, max(height - 2, 0))
  du = (u - u0)[:, None]
  dv = (v - v0)[:, None]
  c0 = u0.astype(jnp.int32)
  r0 = v0.astype(jnp.int32)
  c1 = jnp.minimum(c0 + 1, width - 1)
  r1 = jnp.minimum(r0 + 1, height - 1)

  def tap(row, column):
    return jnp.take(flat, row * width + column, axis=0, mode='clip').astype(jnp.float32)

  top = tap(r0, c0) * (1.0 - du) + tap(r0, c1) * du
  bottom = tap(r1, c0) * (1.0 - du) + tap(r1, c1) * du
  return top * (1.0 - dv) + bottom * dv


# k of exp(-k var): one for every channel, or (k_rgb, k_features), or (k_rgb, k_features, s): the last feature
# channel is then a per-view depth map, read as the agreement exp(-((z - D) / s)^2) (`view_statistics`).
VarianceScale = float | tuple[float, float] | tuple[float, float, float]


def view_depth_agreement(depth: Array, view_depth: Array, scale: float) -> Array:
  """exp(-((z - D) / s)^2): 1 where a point's depth z in a view is the depth D that view's map gives at its
  projection, exp(-1) at s metres off."""
  return jnp.exp(-jnp.square((depth - view_depth) / scale))


def split_variance_scale(variance_scale: VarianceScale) -> tuple[VarianceScale, float]:
  """(the k of exp(-k var), the view depth's scale s; 0 without a view depth) of a `VarianceScale`."""
  if isinstance(variance_scale, (tuple, list)) and len(variance_scale) == 3:
    k_rgb, k_features, scale = (float(v) for v in variance_scale)
    if scale <= 0:
      raise ValueError(f'the view depth scale must be > 0 metres (config.nerf.view_depth_scale), got {scale}.')
    return (k_rgb, k_features), scale
  return variance_scale, 0.0


def _observe(points: Array, world2cam: Array, intrinsics: Array, height: int, width: int,
             with_depth: bool = False) -> tuple[Array, ...]:
  """Pixel coordinates [N, 2] of points [N, 3] in one view and whether the view observes each one: inside the image
  (0 <= u <= W - 1, 0 <= v <= H - 1, at image resolution) and in front of the camera (the statistics' rule); with
  `with_depth` also the points' depths [N] in the view."""
  uv, depth = geometry.project_points(points, world2cam, intrinsics)
  u, v = uv[:, 0], uv[:, 1]
  observed = (u >= 0) & (u <= width - 1) & (v >= 0) & (v <= height - 1) & (depth > 0)
  return (uv, observed, depth) if with_depth else (uv, observed)


def view_depth_error(points: Array, view_depth: Array, world2cam: Array, intrinsics: Array, image_hw: Sequence[int],
                     stride: float) -> tuple[Array, Array]:
  """How far each view's depth map is from known surface points: the mean over the views that observe a point
  (the rule of `view_statistics`, at image size `image_hw`) of |D_v(u, v) - z_v|, D_v bilinearly sampled from the
  stride-s map at the point's projection and z_v the point's depth in view v. A point hidden from a view by a
  nearer surface still counts there (nothing here knows the occluders), so the error is an upper bound where
  surfaces hide each other.

  Args:
    points: [N, 3] world metres (the true surface points of target pixels).
    view_depth: [V, h, w] metres, the views' depth maps at stride `stride`.
    world2cam, intrinsics: [V, 4, 4], [V, 3, 3] (at image resolution).
    image_hw: (H, W) of the images the intrinsics are for.
    stride: image pixels per map pixel.

  Returns:
    error: [N] float32 metres, 0 where no view observes the point.
    n_views: [N] float32, the views that observe each point.
  """
  height, width = image_hw
  points = points.astype(jnp.float32)

  def one_view(depth_map, w2c, intr):
    uv, observed, depth = _observe(points, w2c, intr, height, width, with_depth=True)
    sampled = bilinear_sample(depth_map[..., None], uv / stride)[:, 0]
    return jnp.where(observed, jnp.abs(sampled - depth), 0.0), observed.astype(jnp.float32)

  errors, seen = jax.vmap(one_view)(view_depth.astype(jnp.float32), world2cam, intrinsics)
  n_views = jnp.sum(seen, axis=0)
  return jnp.sum(errors, axis=0) / jnp.maximum(n_views, 1.0), n_views


def view_statistics(points: Array, images: Array, features: Array, world2cam: Array, intrinsics: Array,
                    feature_stride: float, *, variance_scale: VarianceScale = 1.0,
                    remat: bool = True) -> tuple[Array, Array]:
  """Masked mean and exp(-k variance) over views of bilinearly sampled RGB and features (the G-MLP input).

  One function serves the voxel points (opacity) and the NeRF ray samples, so both use one projection convention.
  Each point is projected once per view at image resolution; the image is sampled at (u, v) and the stride-s
  feature map at (u, v) / s (that is, with intrinsics / s), both bilinearly (`bilinear_sample`). A point is
  observed in a view if 0 <= u <= W - 1, 0 <= v <= H - 1 (image resolution) and depth > 0.

  Differences from the original: its ray path sums the variance over ALL views, including those that miss the
  point, and its voxel path adds the `mapping` bias of the views that miss into the mean and samples voxels at
  the nearest pixel; here mean and variance are taken over the observed views only, for voxels and rays alike,
  with bilinear sampling for both. Where no view observes a point, mean and exp(-var) are 0 (the original sets
  var = 1e6 there).

  The variance comes from running sums of (x - c) and (x - c)^2 with c the per-channel mean of the maps over all
  views and pixels (a constant, gradient stopped): the sums are linear in each view's samples, so the backward
  pass needs no per-view state, and the shift keeps float32 cancellation at the scale of the spread of the
  values, not of their offset.

  Args:
    points: [N, 3] world metres.
    images: [V, H, W, 3] float RGB in [0, 1], or their `patch_colors` [V, H, W, 3 P] (the colour channels then
      are the patch's, the pixel's own first).
    features: [V, h, w, Cf] float feature maps at stride `feature_stride` (the 32-ch `mapping` of P2).
    world2cam: [V, 4, 4] world -> camera.
    intrinsics: [V, 3, 3] at image resolution.
    feature_stride: image pixels per feature pixel (4 for P2).
    variance_scale: k in exp(-k var). The original's k = 1 leaves the RGB term within a per cent of 1 for any
      plausible spread of colours in [0, 1] (a variance of 0.005, a metre off a textured surface, gives 0.995);
      k ~ 1 / (typical variance) spreads it over (0, 1). A pair (k_rgb, k_features) scales the colour and the
      feature channels apart (the learnt features' variances are not on the colours' scale). A triple (k_rgb,
      k_features, s) also makes the last feature channel a depth map D (metres) of each view: in its place each
      view contributes `view_depth_agreement(z, D(u, v), s)`, z the point's depth in that view, so its mean
      says how many sources' maps put a surface at the point.
    remat: checkpoint the per-view scan body (backward memory independent of V).

  Returns:
    stats: [N, 2 * (3 + Cf)] float32 = [rgb_mean(3), feat_mean(Cf), exp(-k rgb_var)(3), exp(-k feat_var)(Cf)],
      population variance (divided by the number of observing views); with patch colours 3 P in the place of
      each 3, the colour k for all of them.
    n_views: [N] float32, the number of views that observe each point.
  """
  stats, n_views, _ = _scan_statistics(points, images, features, world2cam, intrinsics, feature_stride,
                                       variance_scale, None, 0.0, remat)
  return stats, n_views


def direction_weighted_colors(points: Array, directions: Array, images: Array, world2cam: Array,
                              intrinsics: Array, sharpness: float, *, remat: bool = True) -> tuple[Array, Array]:
  """The sources' colours at each point, weighted by how close each source's viewing direction is to the ray's.

  An image-based colour in the manner of IBRNet's blending: a source v that observes the point p (the rule of
  `view_statistics`) gets the weight exp(k (cos theta_v - 1)), theta_v the angle between the rendered ray's
  direction and the direction from v's camera centre to p; the colour is the weighted mean of the bilinearly
  sampled source colours. k = 0 gives the plain mean of `view_statistics`; a large k the colour of the source
  that looks along the ray. Where the point is off the surface, a source near the target's viewpoint sees, at the
  point's projection, almost what the target sees along the ray (little parallax), where the plain mean mixes
  the colours of distant views that see the point at other pixels: the weighted colour is sharper where the depth
  is wrong. The weights are normalised on the fly (a running maximum, as an online softmax), so any k is exact in
  float32. No gradient flows to the weights (points and cameras are data); it flows to `images`.

  Args:
    points: [N, 3] world metres.
    directions: [3] (one ray) or [N, 3] world-frame directions of the rendered rays (any length).
    images: [V, H, W, 3] float RGB in [0, 1].
    world2cam: [V, 4, 4] world -> camera.
    intrinsics: [V, 3, 3] at image resolution.
    sharpness: k >= 0.
    remat: checkpoint the per-view scan body.

  Returns:
    colors: [N, 3] float32, 0 where no view observes the point.
    n_views: [N] float32, the views that observe each point.
  """
  _, n_views, colors = _scan_statistics(points, images, None, world2cam, intrinsics, 1.0, 1.0, directions,
                                        sharpness, remat)
  return colors, n_views


def view_statistics_and_colors(points: Array, directions: Array, images: Array, features: Array,
                               world2cam: Array, intrinsics: Array, feature_stride: float, sharpness: float, *,
                               variance_scale: VarianceScale = 1.0,
                               remat: bool = True) -> tuple[Array, Array, Array]:
  """`view_statistics` and `direction_weighted_colors` in one scan over the views: each point is projected into
  each view and its colour sampled there once for both (the NeRF rays' samples with an image-based colour).

  Args: those of the two functions (`directions` and `sharpness` of `direction_weighted_colors`).

  Returns:
    stats, n_views: as `view_statistics`.
    colors: [N, 3] as `direction_weighted_colors`.
  """
  return _scan_statistics(points, images, features, world2cam, intrinsics, feature_stride, variance_scale,
                          directions, sharpness, remat)


def _scan_statistics(points: Array, images: Array, features: Array | None, world2cam: Array, intrinsics: Array,
                     feature_stride: float, variance_scale: VarianceScale, directions: Array | None,
                     sharpness: float, remat: bool) -> tuple[Array | None, Array, Array | None]:
  """The one scan behind the three public functions: the moments of the colours and features (when `features`
  is given) and the direction-weighted colours (when `directions` is given), over the views that observe each
  point. Returns (stats or None, n_views, colors or None)."""
  _check_views('images', images, world2cam, intrinsics)
  if images.shape[-1] < 3 or images.shape[-1] % 3:
    raise ValueError(f'images must be RGB [V, H, W, 3] (or `patch_colors` of it, [V, H, W, 3 P]), got shape '
                     f'{images.shape}.')
  if not jnp.issubdtype(images.dtype, jnp.floating):
    raise TypeError(f'images must be float RGB in [0, 1], got dtype {images.dtype}: divide uint8 images by 255.')
  if features is not None and (features.ndim != 4 or features.shape[0] != images.shape[0]):
    raise ValueError(f'features must be [V, h, w, Cf] with V = {images.shape[0]} (the views of images), '
                     f'got shape {features.shape}.')
  if directions is not None and sharpness < 0:
    raise ValueError(f'sharpness must be >= 0 (config.nerf.color_sharpness), got {sharpness}.')
  height, width = images.shape[1:3]
  n_points = points.shape[0]
  points = points.astype(jnp.float32)
  variance_scale, depth_scale = split_variance_scale(variance_scale)
  if depth_scale > 0 and (features is None or features.shape[-1] < 1):
    raise ValueError('a view depth scale needs the depth map as the last feature channel; the features have '
                     f'shape {None if features is None else features.shape}.')
  init = {'count': jnp.zeros((n_points,), jnp.float32)}
  xs = {'image': images, 'world2cam': world2cam, 'intrinsics': intrinsics}

  n_colors = images.shape[-1]
  if features is not None:
    n_channels = n_colors + features.shape[-1]
    shift = jax.lax.stop_gradient(jnp.concatenate([
        jnp.mean(images, axis=(0, 1, 2), dtype=jnp.float32),
        jnp.mean(features, axis=(0, 1, 2), dtype=jnp.float32)]))
    if depth_scale > 0:
      shift = shift.at[-1].set(0.5)       # the agreement, in (0, 1], replaces the depth map's channel
    inv_stride = 1.0 / feature_stride
    init['value_sum'] = jnp.zeros((n_points, n_channels), jnp.float32)
    init['square_sum'] = jnp.zeros((n_points, n_channels), jnp.float32)
    xs['features'] = features
  if directions is not None:
    rays = jnp.broadcast_to(jnp.asarray(directions, jnp.float32), points.shape)
    rays = rays / jnp.maximum(jnp.linalg.norm(rays, axis=-1, keepdims=True), 1e-12)
    xs['centre'] = geometry.invert_rigid(world2cam.astype(jnp.float32))[:, :3, 3]
    init['color_sum'] = jnp.zeros((n_points, 3), jnp.float32)
    init['weight_sum'] = jnp.zeros((n_points,), jnp.float32)
    # The running maximum starts at the lowest possible score (-2k), so the first observing view never
    # rescales the zero sums by an overflowing factor.
    init['top'] = jnp.full((n_points,), -2.0 * sharpness, jnp.float32)

  def body(carry, view):
    uv, observed, depth = _observe(points, view['world2cam'], view['intrinsics'], height, width,
                                   with_depth=True)
    color = bilinear_sample(view['image'], uv)
    new = {'count': carry['count'] + observed.astype(jnp.float32)}
    if features is not None:
      sampled = bilinear_sample(view['features'], uv * inv_stride)
      if depth_scale > 0:
        agreement = view_depth_agreement(depth, sampled[:, -1], depth_scale)
        sampled = jnp.concatenate([sampled[:, :-1], agreement[:, None]], axis=-1)
      values = jnp.concatenate([color, sampled], axis=-1)
      centred = jnp.where(observed[:, None], values - shift, 0.0)
      new['value_sum'] = carry['value_sum'] + centred
      new['square_sum'] = carry['square_sum'] + centred * centred
    if directions is not None:
      # Online softmax over the views of k (cos theta - 1): the sums are rescaled when the maximum rises.
      top = carry['top']
      seen_from = points - view['centre']
      seen_from = seen_from / jnp.maximum(jnp.linalg.norm(seen_from, axis=-1, keepdims=True), 1e-12)
      score = jnp.where(observed, sharpness * (jnp.sum(rays * seen_from, axis=-1) - 1.0), top)
      new_top = jnp.maximum(top, score)
      decay = jnp.exp(top - new_top)
      weight = jnp.where(observed, jnp.exp(score - new_top), 0.0)
      new['color_sum'] = (carry['color_sum'] * decay[:, None]
                          + weight[:, None] * color[:, :3].astype(jnp.float32))
      new['weight_sum'] = carry['weight_sum'] * decay + weight
      new['top'] = new_top
    return new, None

  sums = _scan_views(body, init, xs, remat)
  count = sums['count']
  seen = count[:, None] > 0
  stats = colors = None
  if features is not None:
    inv_count = 1.0 / jnp.maximum(count, 1.0)[:, None]
    centred_mean = sums['value_sum'] * inv_count
    variance = jnp.maximum(sums['square_sum'] * inv_count - centred_mean * centred_mean, 0.0)
    mean = jnp.where(seen, centred_mean + shift, 0.0)
    if isinstance(variance_scale, (tuple, list)):
      k_rgb, k_features = variance_scale
      scale = jnp.concatenate([jnp.full((n_colors,), k_rgb, jnp.float32),
                               jnp.full((n_channels - n_colors,), k_features, jnp.float32)])
    else:
      scale = variance_scale
    exp_neg_var = jnp.where(seen, jnp.exp(-scale * variance), 0.0)
    stats = jnp.concatenate([mean, exp_neg_var], axis=-1)
  if directions is not None:
    colors = jnp.where(seen, sums['color_sum'] / jnp.maximum(sums['weight_sum'], 1e-30)[:, None], 0.0)
  return stats, count, colors


# Added to both sides of the variance ratio of `variance_contrast`: a colour variance (of values in [0, 1]) below
# this, a standard deviation of 0.01 (2.6 grey levels), counts as consistent (JPEG noise, untextured surfaces).
CONTRAST_FLOOR = 1e-4


def rgb_variance(stats: Array, n_views: Array, variance_scale: VarianceScale = 1.0) -> Array:
  """The colour variance of each point, averaged over R, G and B, read back from `view_statistics` output.

  Args:
    stats: [..., F] `view_statistics` statistics (exp(-k var) of the colours at [F/2 : F/2 + 3]).
    n_views: [...] the views that observe each point.
    variance_scale: the k the statistics were computed with (its colour k for a pair).

  Returns:
    [...] float32: mean over the channels of -log(exp(-k var)) / k; 1 (four times the largest variance values
    in [0, 1] can have) where no view observes the point, so that such a point is never a local minimum.
  """
  k_rgb = variance_scale[0] if isinstance(variance_scale, (tuple, list)) else variance_scale
  half = stats.shape[-1] // 2
  exp_neg_var = stats[..., half:half + 3].astype(jnp.float32)
  variance = -jnp.log(jnp.maximum(exp_neg_var, 1e-30)) / k_rgb
  return jnp.where(n_views > 0, jnp.mean(variance, axis=-1), 1.0)


def variance_contrast(variance: Array, radius: int, floor: float = CONTRAST_FLOOR) -> Array:
  """How close each point is to the most view-consistent point around it: (min_w var + f) / (var + f).

  The minimum runs over a window of +-`radius` positions along every axis of `variance` (one axis: the samples of
  a ray; three: the voxel grid), clipped at the borders. The ratio is 1 where the point is the window's lowest
  variance (a surface seen by the sources lies at a local minimum of the colour variance along the rays through
  it) and falls towards 0 where a nearby point is far more consistent. The per-point statistics cannot express
  this comparison; `view_statistics` followed by this gives the G-MLP one input that can. Computed from the
  images alone, so no gradient flows through it.

  Args:
    variance: [S] or [X, Y, Z] (any rank) colour variances, e.g. `rgb_variance`.
    radius: window half-width in positions (>= 1).
    floor: added to numerator and denominator (`CONTRAST_FLOOR`).

  Returns:
    float32 array of variance's shape in (0, 1].
  """
  if radius < 1:
    raise ValueError(f'variance_contrast needs radius >= 1, got {radius}.')
  variance = jax.lax.stop_gradient(variance.astype(jnp.float32))
  window = (2 * radius + 1,) * variance.ndim
  lowest = jax.lax.reduce_window(variance, jnp.inf, jax.lax.min, window, (1,) * variance.ndim, 'SAME')
  return (lowest + floor) / (variance + floor)


def statistics_width(feature_channels: int, contrast_radius: int = 0, color_channels: int = 3) -> int:
  """Channels per point of `view_statistics` (mean and exp(-k var) of the `color_channels` colours, 3 or those
  of `patch_colors`, and of the features) and, with contrast_radius > 0, the contrast `with_variance_contrast`
  appends."""
  return 2 * (color_channels + feature_channels) + (1 if contrast_radius > 0 else 0)


def patch_channels(radius: int) -> int:
  """Colour channels per pixel of `patch_colors` at this radius (3 at radius 0: the pixel's own RGB)."""
  if radius < 0:
    raise ValueError(f'the patch radius must be >= 0 (config.nerf.patch_radius), got {radius}.')
  return 3 * (2 * radius + 1) ** 2


def patch_colors(images: Array, radius: int, step: int = 1) -> Array:
  """Each pixel's RGB followed by the RGB of the pixels around it: a patch descriptor the statistics read.

  The (2 r + 1)^2 pixels at offsets (dx, dy) * step, dx, dy in [-r, r], row by row, the pixel itself first (so
  channels 0-2 stay its colour, which the mean colour, the direction-weighted colour and the colour variance of
  `rgb_variance` read); offsets past the border repeat the border pixel. Fed to `view_statistics` in the place of
  the images, the statistics get the mean and exp(-k var) over the views of every patch channel: where the
  projections of a point land on the same surface, the whole patch agrees across the views, which a single pixel
  of a smooth texture cannot say; a point off the surface gets patches shifted by the parallax, and their
  variance grows with the texture's gradient as well as its values.

  Args:
    images: [..., H, W, 3] float RGB.
    radius: r >= 0 (0 returns the images).
    step: pixels between the patch's samples, >= 1.

  Returns:
    [..., H, W, 3 (2 r + 1)^2], the images' dtype.
  """
  patch_channels(radius)
  if step < 1:
    raise ValueError(f'the patch step must be >= 1 pixel (config.nerf.patch_step), got {step}.')
  if radius == 0:
    return images
  if images.shape[-1] != 3:
    raise ValueError(f'patch_colors needs RGB images [..., H, W, 3], got shape {images.shape}.')
  height, width = images.shape[-3:-1]
  reach = radius * step
  pad = [(0, 0)] * (images.ndim - 3) + [(reach, reach), (reach, reach), (0, 0)]
  padded = jnp.pad(images, pad, mode='edge')
  offsets = [(0, 0)] + [(dy, dx) for dy in range(-radius, radius + 1) for dx in range(-radius, radius + 1)
                        if (dy, dx) != (0, 0)]
  shifted = [padded[..., reach + dy * step:reach + dy * step + height, reach + dx * step:reach + dx * step + width, :]
             for dy, dx in offsets]
  return jnp.concatenate(shifted, axis=-1)


def with_variance_contrast(stats: Array, n_views: Array, radius: int, shape: Sequence[int],
                           variance_scale: VarianceScale = 1.0) -> Array:
  """`stats` [N, F] of N points that form an array of `shape` (a ray's samples [S], the voxel grid [X, Y, Z]) with
  their `variance_contrast` over +-radius positions appended: [N, F + 1]; radius 0 returns stats unchanged."""
  if radius <= 0:
    return stats
  variance = jnp.reshape(rgb_variance(stats, n_views, variance_scale), tuple(shape))
  return jnp.concatenate([stats, jnp.reshape(variance_contrast(variance, radius), (-1, 1))], axis=-1)


def voxel_opacity(density_fn: Callable[[Array, Array], Array], points: Array, images: Array, features: Array,
                  world2cam: Array, intrinsics: Array, feature_stride: float, *,
                  variance_scale: VarianceScale = 1.0, spacing: float | None = None,
                  contrast_radius: int = 0, remat: bool = True) -> tuple[Array, Array]:
  """Opacity of each voxel point from the shared G-MLP density: alpha = 1 - exp(-sigma * spacing).

  No sigmoid and no temperature, as the original (which has no spacing: `spacing=None` means 1); gradients are
  not stopped, so the detection loss trains the G-MLP, the `mapping` and the backbone through alpha. The caller
  multiplies alpha into the `lift_views` mean and zeroes the voxels no view sees (there the statistics are 0 and
  alpha is meaningless).

  Args:
    density_fn: pure function (points [N, 3], stats [N, 2 * (3 + Cf)]) -> sigma [N] >= 0, e.g.
      `functools.partial(models.gmlp.density_fn, models.gmlp.from_config(config.nerf), params['gmlp'])`.
    points: [X, Y, Z, 3] world metres (any leading shape works).
    images, features, world2cam, intrinsics, feature_stride, variance_scale, remat: as `view_statistics`.
    spacing: the length (metres) over which a voxel's density is integrated, e.g. the NeRF samples' spacing so
      that a voxel and a ray sample at the same point get the same alpha; None: alpha = 1 - exp(-sigma).
    contrast_radius: > 0: the statistics get one more channel, `variance_contrast` of the colour variance over
      +-radius voxels along each grid axis (points must then be the grid, [X, Y, Z, 3]); 0: none (the original).

  Returns:
    alpha: [X, Y, Z] float32 in [0, 1).
    n_views: [X, Y, Z] float32, views that observe each point (view_statistics' rule, not lift_views' count).
  """
  lead_shape = points.shape[:-1]
  flat_points = jnp.reshape(points, (-1, 3))
  stats, n_views = view_statistics(flat_points, images, features, world2cam, intrinsics, feature_stride,
                                   variance_scale=variance_scale, remat=remat)
  if contrast_radius > 0 and len(lead_shape) != 3:
    raise ValueError(f'contrast_radius needs the voxel grid as points [X, Y, Z, 3], got shape {points.shape}.')
  stats = with_variance_contrast(stats, n_views, contrast_radius, lead_shape, variance_scale)
  sigma = jnp.reshape(density_fn(flat_points, stats), (-1,)).astype(jnp.float32)
  if spacing is not None:
    sigma = sigma * spacing
  # -expm1(-sigma) == 1 - exp(-sigma), exact for small sigma.
  alpha = -jnp.expm1(-sigma)
  return jnp.reshape(alpha, lead_shape), jnp.reshape(n_views, lead_shape)


def _mean_and_spread(view_values: Callable, views, n_points: int, n_channels: int, remat: bool):
  """The original's two-pass statistics over the views: view_values(view) -> (values [N, C], weight [N] of the
  view in the mean, counted [N] of the view in n). Returns (mean = sum weight * values / (n + 1e-8),
  spread = the sum over ALL views of (values - mean)^2, n)."""

  def sum_body(carry, view):
    value_sum, count = carry
    values, weight, counted = view_values(view)
    return (value_sum + values * weight[:, None], count + counted), None

  value_sum, count = _scan_views(sum_body, (jnp.zeros((n_points, n_channels), jnp.float32),
                                            jnp.zeros((n_points,), jnp.float32)), views, remat)
  mean = value_sum / (count[:, None] + 1e-8)

  def square_body(square_sum, view):
    values = view_values(view)[0]
    return square_sum + (values - mean) ** 2, None

  return mean, _scan_views(square_body, jnp.zeros((n_points, n_channels), jnp.float32), views, remat), count


def original_voxel_statistics(points: Array, colors: Array, mapped: Array, mapping_bias: Array, world2cam: Array,
                              intrinsics: Array, feature_stride: int, *, remat: bool = True) -> tuple[Array, Array]:
  """The G-MLP input at voxel points exactly as the original computes it (`config.model.original.voxel_statistics`).

  Per view, a point is projected at image resolution and at the feature stride and read at the nearest pixel
  (rounded half to even), each with its own bounds (0 <= u < w, 0 <= v < h, depth > 0) on the maps as given (the
  caller slices them to the unpadded image, as the original does). A view that misses the point contributes 0 to
  the colour and the `mapping` bias to the features (the original maps the zero-filled per-view volume through its
  Linear layer). With n the number of views whose FEATURE projection sees the point:
    mean = sum over ALL views / (n + 1e-8),  var = sum over ALL views of (x - mean)^2 / (n + 1e-8),
  var = 1e6 where n == 0, and the statistics are interleaved per channel, [mean_0, exp(-var_0), mean_1, ...] (the
  original concatenates mean and exp(-var) along the grid's x axis, which its flattening turns into an interleave).

  Args:
    points: [N, 3] world metres.
    colors: [V, H, W, 3] float colours (the original's: BGR after the uint8 round trip, in [0, 1]).
    mapped: [V, h, w, Cf] the `mapping` of P2 at every pixel (Linear, so mapping(P2 at a pixel) = mapped there).
    mapping_bias: [Cf] the `mapping` bias.
    world2cam: [V, 4, 4]; intrinsics: [V, 3, 3] at image resolution; feature_stride: pixels per feature pixel.
    remat: checkpoint the per-view scan bodies.

  Returns:
    stats: [N, 2 * (3 + Cf)] interleaved as above; n_views: [N] float32.
  """
  _check_views('colors', colors, world2cam, intrinsics)
  feat_intrinsics = geometry.scale_intrinsics(intrinsics, 1.0 / feature_stride)
  points = points.astype(jnp.float32)
  bias = mapping_bias.astype(jnp.float32)

  def nearest(maps, world2cam_v, intrinsics_v):
    height, width = maps.shape[:2]
    uv, depth = geometry.project_points(points, world2cam_v, intrinsics_v)
    pixel = jnp.round(uv)
    u, v = pixel[:, 0], pixel[:, 1]
    seen = (u >= 0) & (u < width) & (v >= 0) & (v < height) & (depth > 0)
    index = jnp.clip(v, 0, height - 1).astype(jnp.int32) * width + jnp.clip(u, 0, width - 1).astype(jnp.int32)
    values = jnp.take(jnp.reshape(maps, (height * width, -1)), index, axis=0, mode='clip').astype(jnp.float32)
    return values, seen

  def view_values(view):
    color_v, mapped_v, world2cam_v, intrinsics_v, feat_intrinsics_v = view
    rgb, rgb_seen = nearest(color_v, world2cam_v, intrinsics_v)
    feat, feat_seen = nearest(mapped_v, world2cam_v, feat_intrinsics_v)
    values = jnp.concatenate([jnp.where(rgb_seen[:, None], rgb, 0.0), jnp.where(feat_seen[:, None], feat, bias)],
                             axis=-1)
    return values, jnp.ones_like(points[:, 0]), feat_seen.astype(jnp.float32)

  views = (colors, mapped, world2cam, intrinsics, feat_intrinsics)
  n_channels = 3 + mapped.shape[-1]
  n_points = points.shape[0]
  mean, square_sum, count = _mean_and_spread(view_values, views, n_points, n_channels, remat)
  variance = jnp.where(count[:, None] > 0, square_sum / (count[:, None] + 1e-8), 1e6)
  stats = jnp.stack([mean, jnp.exp(-variance)], axis=-1).reshape((n_points, 2 * n_channels))
  return stats, count


def bilinear_sample_zeros(image: Array, xy: Array) -> Array:
  """Bilinear sample at continuous pixel coordinates with zero padding: each of the four taps that falls outside
  the map contributes 0 (grid_sample(align_corners=True, padding_mode='zeros') in pixel units).

  Args:
    image: [h, w, C]; xy: [N, 2] (column, row) pixel coordinates.

  Returns:
    [N, C] float32.
  """
  height, width, channels = image.shape
  flat = jnp.reshape(image, (height * width, channels))
  x, y = xy[:, 0], xy[:, 1]
  x0, y0 = jnp.floor(x), jnp.floor(y)
  fx, fy = (x - x0)[:, None], (y - y0)[:, None]

  def tap(column, row):
    inside = (column >= 0) & (column <= width - 1) & (row >= 0) & (row <= height - 1)
    index = jnp.clip(row, 0, height - 1).astype(jnp.int32) * width + jnp.clip(column, 0, width - 1).astype(jnp.int32)
    values = jnp.take(flat, index, axis=0, mode='clip').astype(jnp.float32)
    return jnp.where(inside[:, None], values, 0.0)

  return ((tap(x0, y0) * (1.0 - fx) + tap(x0 + 1, y0) * fx) * (1.0 - fy)
          + (tap(x0, y0 + 1) * (1.0 - fx) + tap(x0 + 1, y0 + 1) * fx) * fy)


def trilinear_sample_zeros(grid: Array, coords: Array) -> Array:
  """Trilinear sample of a lattice at continuous index coordinates with zero padding: each of the eight corners
  that falls outside the lattice contributes 0 (so the value fades to 0 over the last cell and is 0 beyond).

  Args:
    grid: [X, Y, Z, C] values at the lattice points (i, j, k).
    coords: [N, 3] continuous (i, j, k) coordinates, e.g. (point - lattice origin) / spacing.

  Returns:
    [N, C] float32; at integer coordinates inside the lattice, exactly the lattice values.
  """
  sizes = grid.shape[:3]
  channels = grid.shape[-1]
  flat = jnp.reshape(grid, (-1, channels))
  coords = coords.astype(jnp.float32)
  lower = jnp.floor(coords)
  frac = coords - lower
  out = jnp.zeros((coords.shape[0], channels), jnp.float32)
  for corner in range(8):
    offset = jnp.asarray([(corner >> 2) & 1, (corner >> 1) & 1, corner & 1], jnp.float32)
    index = lower + offset
    inside = jnp.all((index >= 0) & (index <= jnp.asarray(sizes, jnp.float32) - 1), axis=-1)
    clipped = jnp.clip(index, 0, jnp.asarray(sizes, jnp.float32) - 1).astype(jnp.int32)
    linear = (clipped[:, 0] * sizes[1] + clipped[:, 1]) * sizes[2] + clipped[:, 2]
    weight = jnp.prod(jnp.where(offset > 0, frac, 1.0 - frac), axis=-1)
    values = jnp.take(flat, linear, axis=0, mode='clip').astype(jnp.float32)
    out = out + jnp.where(inside, weight, 0.0)[:, None] * values
  return out


def _trilinear_scalar_zeros(grid: Array, coords: Array) -> Array:
  """`trilinear_sample_zeros` of a one-channel lattice [X, Y, Z] at [N, 3] index coordinates -> [N], the zero
  padding as one lattice plane of zeros around the grid and the coordinates clamped into it: one base index and
  eight fixed offsets instead of eight clipped, masked corners (4-5x faster on CPU at millions of samples)."""
  padded = jnp.pad(grid.astype(jnp.float32), 1)
  sizes = padded.shape
  flat = jnp.reshape(padded, (-1,))
  top = jnp.asarray(sizes, jnp.float32) - 1.0
  shifted = jnp.clip(coords.astype(jnp.float32) + 1.0, 0.0, top)
  lower = jnp.minimum(jnp.floor(shifted), top - 1.0)
  fx, fy, fz = [(shifted - lower)[:, axis] for axis in range(3)]
  index = lower.astype(jnp.int32)
  base = (index[:, 0] * sizes[1] + index[:, 1]) * sizes[2] + index[:, 2]
  step_y, step_x = sizes[2], sizes[1] * sizes[2]

  def along_z(offset):
    return (jnp.take(flat, base + offset, mode='clip') * (1.0 - fz)
            + jnp.take(flat, base + offset + 1, mode='clip') * fz)

  near_x = along_z(0) * (1.0 - fy) + along_z(step_y) * fy
  far_x = along_z(step_x) * (1.0 - fy) + along_z(step_x + step_y) * fy
  return near_x * (1.0 - fx) + far_x * fx


def original_ray_statistics(points: Array, colors: Array, mapped: Array, world2cam: Array, intrinsics: Array,
                            image_hw: tuple[int, int], *, remat: bool = True) -> tuple[Array, Array]:
  """The G-MLP input at ray samples exactly as the original computes it (`config.model.original.ray_statistics`).

  Each point is projected at image resolution, u = x / max(z, 1e-8) (clamped to +-1e6), and normalised by the
  UNPADDED image size (H, W) = `image_hw`, 2 u / (W - 1) - 1, 2 v / (H - 1) - 1, as the original's projector does;
  those coordinates then index the padded colour map and the (sliced) feature map alike, bilinearly with zero
  padding (so the colour is read at row v (H_map - 1) / (H - 1) and the features at (u (w - 1) / (W - 1),
  v (h - 1) / (H - 1)), not at (u, v) / stride). A view observes the point if 0 <= u <= W - 1, 0 <= v <= H - 1 and
  z > 0; with n such views,
    mean = sum over observing views / (n + 1e-8),  var = sum over ALL views of (x - mean)^2 / (n + 1e-8),
  where a view that does not observe the point contributes whatever it sampled (0 outside the maps). The
  statistics are [mean(3 + Cf), exp(-var)(3 + Cf)] (not interleaved: the original's ray path differs from its voxel
  path here).

  Args:
    points: [N, 3] world metres.
    colors: [V, H', W', 3] the source colours (padded; the original's BGR round trip).
    mapped: [V, h, w, Cf] the `mapping` of P2, sliced as the original slices it (image_hw // stride).
    world2cam: [V, 4, 4]; intrinsics: [V, 3, 3] at image resolution.
    image_hw: the unpadded image size the original normalises with.
    remat: checkpoint the per-view scan bodies.

  Returns:
    stats: [N, 2 * (3 + Cf)]; n_views: [N] float32.
  """
  _check_views('colors', colors, world2cam, intrinsics)
  height, width = (float(s) for s in image_hw)
  color_scale = jnp.asarray([(colors.shape[2] - 1) / (width - 1), (colors.shape[1] - 1) / (height - 1)])
  feature_scale = jnp.asarray([(mapped.shape[2] - 1) / (width - 1), (mapped.shape[1] - 1) / (height - 1)])
  points = points.astype(jnp.float32)
  homogeneous = jnp.concatenate([points, jnp.ones_like(points[:, :1])], axis=-1)

  def view_values(view):
    color_v, mapped_v, world2cam_v, intrinsics_v = view
    projection = intrinsics_v @ world2cam_v[:3]
    camera = homogeneous @ projection.T
    uv = jnp.clip(camera[:, :2] / jnp.maximum(camera[:, 2:3], 1e-8), -1e6, 1e6)
    observed = ((uv[:, 0] >= 0) & (uv[:, 0] <= width - 1) & (uv[:, 1] >= 0) & (uv[:, 1] <= height - 1)
                & (camera[:, 2] > 0))
    values = jnp.concatenate([bilinear_sample_zeros(color_v, uv * color_scale),
                              bilinear_sample_zeros(mapped_v, uv * feature_scale)], axis=-1)
    observed = observed.astype(jnp.float32)
    return values, observed, observed

  views = (colors, mapped, world2cam, intrinsics)
  n_channels = 3 + mapped.shape[-1]
  mean, square_sum, count = _mean_and_spread(view_values, views, points.shape[0], n_channels, remat)
  stats = jnp.concatenate([mean, jnp.exp(-square_sum / (count[:, None] + 1e-8))], axis=-1)
  return stats, count
