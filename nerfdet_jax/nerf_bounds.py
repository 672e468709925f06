"""Ceilings and floors for what the NeRF branch can render, from the same view statistics it is given.

For one held-out target view and its source views, without any learning:

  true_depth      each target pixel takes the mean colour of the sources at its TRUE surface point (the pixel
                  lifted with the target's depth map): what a perfect density field would render from the mean
                  colour (occlusion in the sources aside). Pixels seen by fewer than `min_views` sources keep the
                  image mean. With a colour sharpness k > 0 (the one views are rendered with) also
                  true_depth_weighted: the sources' colours there weighted by how close they look along the
                  target's ray (`lifting.direction_weighted_colors`), the image-based colour the rays then get;
                  and, to show what the weighting gives without a geometry, the same weighted colours at the
                  lowest-variance sample (min_variance_weighted) and on a plane: every pixel at the median of
                  the target's true depths (plane_weighted).
  min_variance    along each ray (the rendering's deterministic samples), the sample whose colour varies least
                  across the sources that see it, and its mean colour: a hand-made "density" from the
                  consistency cue alone. Its depth is scored too. With a patch radius r > 0 the variance is
                  that of the sources' (2 r + 1)^2-pixel patches around the projections (`lifting.
                  patch_colors`, what `nerf.patch_radius` gives the field), per pixel of the patch.
  constant        every pixel the target's own mean colour: the floor a blur reaches.

Each gives PSNR / SSIM (`metrics.psnr`, `metrics.ssim`) on the margin-cropped view; depth where it has one. Used by
`tools/nerf_bounds.py` and beside every novel-view result in the README.
"""

import jax
import jax.numpy as jnp
import numpy as np

from nerfdet_jax import geometry
from nerfdet_jax import lifting
from nerfdet_jax import metrics
from nerfdet_jax import rendering


def _pixel_grid(height: int, width: int, margin: int) -> jax.Array:
  rows, columns = jnp.meshgrid(jnp.arange(margin, height - margin, dtype=jnp.float32),
                               jnp.arange(margin, width - margin, dtype=jnp.float32), indexing='ij')
  return jnp.stack([columns, rows], axis=-1).reshape(-1, 2)


def colour_statistics(points: jax.Array, images: jax.Array, world2cam: jax.Array, intrinsics: jax.Array,
                      chunk: int = 8192) -> tuple[jax.Array, jax.Array, jax.Array]:
  """Mean colour, summed per-channel variance and number of observing sources at world points.

  Args:
    points: [N, 3] world metres.
    images: [V, H, W, 3] float RGB in [0, 1], or their `lifting.patch_colors` [V, H, W, 3 P]; world2cam [V, 4, 4];
      intrinsics [V, 3, 3] at image resolution.
    chunk: points per `lax.map` batch.

  Returns:
    mean [N, 3] (of the pixel's own colour), variance [N] (the sum over the channels of the population variance,
    divided by P: per pixel of a patch), n_views [N].
  """
  features = jnp.zeros(images.shape[:1] + (1, 1, 1), jnp.float32)
  n_colors = images.shape[-1]
  half = n_colors + 1

  def one(point):
    stats, n_views = lifting.view_statistics(point[None], images, features, world2cam, intrinsics, 1.0,
                                             remat=False)
    # exp(-var) of the colour channels, undone: var = -log(exp(-var)).
    variance = -jnp.log(jnp.maximum(stats[0, half:half + n_colors], 1e-30))
    return stats[0, :3], jnp.sum(variance) * (3.0 / n_colors), n_views[0]

  return jax.lax.map(one, points, batch_size=chunk)


@jax.jit
def _true_depth_colours(pixels, depth, target_intrinsics, target_world2cam, images, world2cam, intrinsics):
  cam2world = geometry.invert_rigid(target_world2cam)
  origins, directions = geometry.pixel_rays(pixels, target_intrinsics, cam2world)
  points = origins + depth[:, None] * directions
  mean, _, n_views = colour_statistics(points, images, world2cam, intrinsics)
  return mean, n_views


def _weighted_colours_at(pixels, depth, target_intrinsics, target_world2cam, images, world2cam, intrinsics,
                         sharpness):
  """`lifting.direction_weighted_colors` of the target pixels lifted to the camera depths `depth` [N], seen along
  their rays, in chunks: colours [N, 3] and the sources that observe each point [N]."""
  cam2world = geometry.invert_rigid(target_world2cam)
  origins, directions = geometry.pixel_rays(pixels, target_intrinsics, cam2world)
  points = origins + depth[:, None] * directions
  colours, n_views = jax.lax.map(
      lambda chunk: lifting.direction_weighted_colors(chunk[0], chunk[1], images, world2cam, intrinsics,
                                                      sharpness, remat=False),
      (points.reshape(-1, 1, 3), directions.reshape(-1, 1, 3)), batch_size=8192)
  return colours.reshape(-1, 3), n_views.reshape(-1)


_weighted_colours_at = jax.jit(_weighted_colours_at, static_argnames=('sharpness',))


def _min_variance_colours(pixels, target_intrinsics, target_world2cam, images, world2cam, intrinsics, near, far,
                          n_samples, min_views):
  cam2world = geometry.invert_rigid(target_world2cam)
  origins, directions = geometry.pixel_rays(pixels, target_intrinsics, cam2world)
  t = rendering.stratified_samples(None, n_samples, near, far)
  points = (origins[:, None, :] + t[None, :, None] * directions[:, None, :]).reshape(-1, 3)
  mean, variance, n_views = colour_statistics(points, images, world2cam, intrinsics)
  mean = mean.reshape(-1, n_samples, 3)
  variance = jnp.where(n_views.reshape(-1, n_samples) >= min_views, variance.reshape(-1, n_samples), jnp.inf)
  best = jnp.argmin(variance, axis=1)
  found = jnp.isfinite(jnp.min(variance, axis=1))
  colour = jnp.take_along_axis(mean, best[:, None, None], axis=1)[:, 0]
  return colour, t[best], found


_min_variance_colours = jax.jit(_min_variance_colours, static_argnames=('near', 'far', 'n_samples', 'min_views'))


def view_bounds(target_image: np.ndarray, target_depth: np.ndarray, target_intrinsics: np.ndarray,
                target_world2cam: np.ndarray, images: np.ndarray, world2cam: np.ndarray, intrinsics: np.ndarray, *,
                near: float, far: float, n_samples: int, margin: int, min_views: int = 2,
                color_sharpness: float = 0.0, patch_radius: int = 0, patch_step: int = 1) -> dict[str, float]:
  """The three references for one target view (module docstring).

  Args:
    target_image: [H, W, 3] uint8 RGB; target_depth: [H, W] metres, 0 where unknown (true_depth needs it).
    target_intrinsics: [3, 3]; target_world2cam: [4, 4].
    images: [V, H, W, 3] uint8 RGB sources; world2cam [V, 4, 4]; intrinsics [V, 3, 3].
    near, far, n_samples: the deterministic samples of the rendering; margin: the crop at each border.
    min_views: sources a point needs to count as observed.
    color_sharpness: > 0: also the weighted references (module docstring).
    patch_radius, patch_step: > 0: the lowest-variance sample compares the sources' patches (module docstring).

  Returns:
    dict with {true_depth, min_variance, constant}_{psnr, ssim} (and {true_depth, min_variance, plane}_weighted_{psnr,
    ssim} with color_sharpness > 0), true_depth_seen (share of pixels seen by
    >= min_views sources at their surface), min_variance_depth_rmse / _delta_1_25 / _within_0.3m (where the
    target has depth), foreground_share (`metrics.foreground_pixels` among those) and min_variance_{foreground,
    background}_{within_0.3m, rmse, delta_1_25} (the same on either side; nan for a side without pixels).
  """
  height, width = target_image.shape[:2]
  pixels = _pixel_grid(height, width, margin)
  crop = (slice(margin, height - margin), slice(margin, width - margin))
  gt = np.asarray(target_image, np.float32)[crop] / 255.0
  depth = np.asarray(target_depth, np.float32)[crop]
  sources = jnp.asarray(images, jnp.float32) / 255.0
  world2cam = jnp.asarray(world2cam, jnp.float32)
  intrinsics = jnp.asarray(intrinsics, jnp.float32)
  target_intrinsics = jnp.asarray(target_intrinsics, jnp.float32)
  target_world2cam = jnp.asarray(target_world2cam, jnp.float32)
  shape = gt.shape
  image_mean = gt.reshape(-1, 3).mean(0)
  out = {}

  constant = np.broadcast_to(image_mean, shape)
  out['constant_psnr'], out['constant_ssim'] = metrics.psnr(constant, gt), metrics.ssim(constant, gt)

  patches = lifting.patch_colors(sources, int(patch_radius), int(patch_step))
  colour, t_best, found = jax.device_get(_min_variance_colours(
      pixels, target_intrinsics, target_world2cam, patches, world2cam, intrinsics, near=float(near),
      far=float(far), n_samples=int(n_samples), min_views=int(min_views)))
  colour = np.where(found[:, None], colour, image_mean).reshape(shape)
  out['min_variance_psnr'], out['min_variance_ssim'] = metrics.psnr(colour, gt), metrics.ssim(colour, gt)
  if color_sharpness > 0:
    weighted, _ = jax.device_get(_weighted_colours_at(
        pixels, jnp.asarray(t_best, jnp.float32), target_intrinsics, target_world2cam, sources, world2cam,
        intrinsics, sharpness=float(color_sharpness)))
    weighted = np.where(found[:, None], weighted, image_mean).reshape(shape)
    out['min_variance_weighted_psnr'] = metrics.psnr(weighted, gt)
    out['min_variance_weighted_ssim'] = metrics.ssim(weighted, gt)

  if np.any(depth > 0):
    t_best = np.asarray(t_best).reshape(depth.shape)
    has = depth > 0
    depth_metrics = metrics.depth_metrics(t_best, depth)
    out['min_variance_depth_rmse'] = depth_metrics['rmse']
    out['min_variance_depth_delta_1_25'] = depth_metrics['delta_1_25']
    out['min_variance_depth_within_0.3m'] = float(np.mean(np.abs(t_best - depth)[has] < 0.3))
    front = metrics.foreground_pixels(depth)
    out['foreground_share'] = float(np.mean(front[has]))
    for side, mask in (('foreground', front), ('background', has & ~front)):
      out[f'min_variance_{side}_within_0.3m'] = (float(np.mean(np.abs(t_best - depth)[mask] < 0.3))
                                                 if np.any(mask) else float('nan'))
    out.update({f'min_variance_{key}': value for key, value in metrics.depth_metrics_by_side(t_best, depth).items()})
    mean, n_views = jax.device_get(_true_depth_colours(
        pixels, jnp.asarray(depth.reshape(-1)), target_intrinsics, target_world2cam, sources, world2cam,
        intrinsics))
    seen = (np.asarray(n_views) >= min_views) & has.reshape(-1)
    true_colour = np.where(seen[:, None], mean, image_mean).reshape(shape)
    out['true_depth_psnr'], out['true_depth_ssim'] = metrics.psnr(true_colour, gt), metrics.ssim(true_colour, gt)
    if color_sharpness > 0:
      weighted, _ = jax.device_get(_weighted_colours_at(
          pixels, jnp.asarray(depth.reshape(-1)), target_intrinsics, target_world2cam, sources, world2cam,
          intrinsics, sharpness=float(color_sharpness)))
      weighted = np.where(seen[:, None], weighted, image_mean).reshape(shape)
      out['true_depth_weighted_psnr'] = metrics.psnr(weighted, gt)
      out['true_depth_weighted_ssim'] = metrics.ssim(weighted, gt)
      plane = np.full(pixels.shape[0], np.median(depth[has]), np.float32)
      weighted, n_plane = jax.device_get(_weighted_colours_at(
          pixels, jnp.asarray(plane), target_intrinsics, target_world2cam, sources, world2cam, intrinsics,
          sharpness=float(color_sharpness)))
      weighted = np.where((np.asarray(n_plane) >= min_views)[:, None], weighted, image_mean).reshape(shape)
      out['plane_weighted_psnr'] = metrics.psnr(weighted, gt)
      out['plane_weighted_ssim'] = metrics.ssim(weighted, gt)
    out['true_depth_seen'] = float(np.mean(seen))
  return {k: float(v) for k, v in out.items()}
