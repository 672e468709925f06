"""NeRF-Det: posed RGB views -> voxel volume (weighted by the shared G-MLP's opacity) -> 3D boxes, plus the NeRF
branch that trains the same G-MLP by rendering held-out views.

One call handles the scenes of one device, stacked on a leading axis S (usually 1, as the original's one scene per
GPU). Shapes follow the batch contract of docs/conventions.md, "The batch".
"""

import functools
from typing import Any

import flax.linen as nn
import jax
import jax.numpy as jnp
import ml_collections
import numpy as np

from nerfdet_jax import errors
from nerfdet_jax import geometry
from nerfdet_jax import lifting
from nerfdet_jax import rendering
from nerfdet_jax.models import fpn as fpn_lib
from nerfdet_jax.models import gmlp as gmlp_lib
from nerfdet_jax.models import head as head_lib
from nerfdet_jax.models import neck3d
from nerfdet_jax.models import resnet

# ImageNet statistics in RGB order (the original normalises BGR frames with to_rgb=True: the same numbers).
IMAGENET_MEAN = (123.675, 116.28, 103.53)
IMAGENET_STD = (58.395, 57.12, 57.375)


def compute_dtype(config: ml_collections.ConfigDict) -> Any:
  name = config.model.dtype
  if name not in ('float32', 'bfloat16'):
    raise errors.ConfigError(f'config.model.dtype must be "float32" or "bfloat16", got {name!r}.')
  return jnp.bfloat16 if name == 'bfloat16' else jnp.float32


def normalize_images(images: jax.Array) -> jax.Array:
  """uint8 RGB [..., 3] -> ImageNet-normalised float32."""
  mean = jnp.asarray(IMAGENET_MEAN, jnp.float32)
  std = jnp.asarray(IMAGENET_STD, jnp.float32)
  return (images.astype(jnp.float32) - mean) / std


def lifted_map_hw(config: ml_collections.ConfigDict) -> tuple[int, int]:
  """The size of the P2 map the lifting reads: P2 of the padded frames (ceil(size / stride)), or with
  config.model.original.unpadded_lifting the original's slice to the unpadded frame."""
  stride = int(config.model.feature_stride)
  if config.model.original.unpadded_lifting:
    hw = unpadded_hw(config)
    return hw[0] // stride, hw[1] // stride
  return tuple(-(-int(s) // stride) for s in config.data.image_size)


def unpadded_hw(config: ml_collections.ConfigDict) -> tuple[int, int]:
  """The frames' size before padding that the original's computation refers to (config.model.original.image_hw,
  or data.image_size when that is (0, 0))."""
  hw = tuple(int(s) for s in config.model.original.image_hw)
  size = tuple(int(s) for s in config.data.image_size)
  if hw == (0, 0):
    return size
  if not (0 < hw[0] <= size[0] and 0 < hw[1] <= size[1]):
    raise errors.ConfigError(f'config.model.original.image_hw={hw} must fit inside data.image_size={size} (it is the '
                             'resized frame before padding), or be (0, 0).')
  return hw


def bgr_round_trip(images: jax.Array) -> jax.Array:
  """uint8 RGB [..., 3] -> the original's NeRF colours, `imdenormalize(imnormalize(x), to_bgr=True).astype(uint8)
  / 255`: (x - mean) * (1 / std) * std + mean in float32 as OpenCV computes it (separate roundings), truncated to
  an integer (a value a rounding error below an integer becomes the integer below: 32 of the 768 channel values),
  in BGR order, / 255. Computed in numpy for the 256 values of each channel and looked up, so that no compiler
  reassociates or fuses the arithmetic into other roundings."""
  values = np.arange(256, dtype=np.float32)[:, None]
  mean = np.asarray(IMAGENET_MEAN, np.float32)
  inverse = (1.0 / np.asarray(IMAGENET_STD, np.float64)).astype(np.float32)   # mmcv's stdinv, cast by OpenCV
  table = np.floor(np.clip((values - mean) * inverse * np.asarray(IMAGENET_STD, np.float32) + mean, 0, 255)) / 255
  table = jnp.asarray(table, jnp.float32)                                     # [256, 3], RGB columns
  rgb = jnp.stack([table[images[..., c].astype(jnp.int32), c] for c in range(3)], axis=-1)
  return rgb[..., ::-1]


def original_inputs(images: jax.Array, hw: tuple[int, int], zero_padding: bool, bgr_colors: bool
                    ) -> tuple[jax.Array, jax.Array]:
  """(backbone input, NeRF colours) from uint8 RGB images [..., H, W, 3].

  The backbone input is the ImageNet-normalised image, zero outside the top-left `hw` with `zero_padding` (the
  original normalises, then pads). The colours are RGB / 255, or with `bgr_colors` the original's
  (`bgr_round_trip`), whose padding (a normalised 0) denormalises to the mean colour.
  """
  normalized = normalize_images(images)
  colors = bgr_round_trip(images) if bgr_colors else images.astype(jnp.float32) / 255.0
  if zero_padding:
    inside = jnp.zeros(images.shape[-3:-1], bool).at[:hw[0], :hw[1]].set(True)[:, :, None]
    normalized = jnp.where(inside, normalized, 0.0)
    if bgr_colors:
      padding = jnp.floor(jnp.asarray(IMAGENET_MEAN[::-1], jnp.float32)) / 255.0
      colors = jnp.where(inside, colors, padding)
  return normalized, colors


def ray_options(config: ml_collections.ConfigDict) -> dict[str, Any]:
  """The keyword arguments of `rendering.render_rays` / `render_image` that config.model.original sets."""
  original = config.model.original
  return dict(original_hw=unpadded_hw(config) if original.ray_statistics else None,
              pixel_offset=0.5 if original.ray_pixel_offset else 0.0)


def scaled_gradient(x: jax.Array, scale: float) -> jax.Array:
  """x in the forward pass; its cotangent multiplied by `scale` in the backward pass (0: stop_gradient)."""
  scale = float(scale)
  if scale == 1.0:
    return x
  if scale == 0.0:
    return jax.lax.stop_gradient(x)
  return scale * x + (1.0 - scale) * jax.lax.stop_gradient(x)


# A fresh view depth map lies VIEW_DEPTH_START metres beyond the near plane (3 m from the camera at the default
# 0.2 m, about the rooms' typical depth): the bias is softplus^-1 of it.
VIEW_DEPTH_START = 2.8
VIEW_DEPTH_BIAS = float(np.log(np.expm1(VIEW_DEPTH_START)))


def view_depth_map(raw: jax.Array, near: float) -> jax.Array:
  """A view's depth map (metres) from the raw output of the `view_depth` layer: near + softplus(raw +
  VIEW_DEPTH_BIAS), so it never lies in front of the near plane."""
  return near + jax.nn.softplus(raw.astype(jnp.float32) + VIEW_DEPTH_BIAS)


class NeRFDet(nn.Module):
  """The whole detector. `config` is the full (frozen) experiment config."""
  config: ml_collections.FrozenConfigDict  # data / model / nerf / head sections are read

  def uses_gmlp(self) -> bool:
    return bool(self.config.model.use_opacity or self.config.nerf.enabled)

  @nn.compact
  def __call__(self, batch: dict[str, jax.Array], *, train: bool, render: bool | None = None,
               return_fields: bool = False) -> dict[str, Any]:
    """Runs the detector (and, in training, the NeRF branch).

    Args:
      batch: the device batch (docs/conventions.md) with a leading scene axis S. `scene_id` must be removed.
      train: training mode (3D-neck BatchNorm batch statistics; random rays and stratified samples).
      render: run the NeRF branch; defaults to `train and config.nerf.enabled`. Needs the 'nerf' rng when train.
      return_fields: also return 'fields': the G-MLP's parameter tree 'gmlp' (apply it with
        `models.gmlp.field_fn(models.gmlp.from_config(config.nerf), fields['gmlp'], ...)`, or
        `models.gmlp.scene_field_fn(config.nerf, fields, s)`, which adds scene s's context), the source views
        it reads (images in [0, 1], mapped features, world2cam, intrinsics; leading scene axis) and, with
        config.nerf.context_channels > 0, 'context' [S, X', Y', Z', C], 'context_lower' [S, 3] and
        'context_spacing' [3] (`models.gmlp.with_context`), for rendering whole images (novel_views, eval.py
        --nvs).

    Returns:
      dict with 'cls' / 'ctr' / 'reg': lists over the 3 levels of [S, X_l, Y_l, Z_l, K] / [...] / [..., 6]
      (reg = positive face distances in metres), 'count' [S, X, Y, Z] views that see each voxel, 'alpha'
      [S, X, Y, Z] opacity (ones when the opacity is off) and, when rendering, 'nerf': dict of per-ray arrays
      [S, R, ...]: rgb, depth, valid (the ray mask), target_rgb, target_depth (0 where unknown), opacity (sum of
      the weights), view and pixels (u, v) of the target pixel, distortion, weights [S, R, Ns] and t [S, R, Ns]
      (their sample depths; `losses.weights_depth_loss`), and coarse_rgb with config.nerf.n_importance.
      Without the detector (config.model.detector False) there are no 'cls' / 'ctr' / 'reg'.
    """
    cfg = self.config
    m, n = cfg.model, cfg.nerf
    dtype = compute_dtype(cfg)
    render = (train and n.enabled) if render is None else render
    images = batch['images']
    num_scenes, num_views, height, width = images.shape[:4]
    stride = m.feature_stride

    # ---- 2D: ResNet + FPN P2 on every source view.
    backbone = resnet.ResNet(depth=m.backbone.depth, frozen_stages=m.backbone.frozen_stages,
                             norm_eval=m.backbone.norm_eval, dtype=dtype, name='backbone')
    original = m.original
    hw = unpadded_hw(cfg)
    normalized, colors = original_inputs(images, hw, original.zero_padding, original.bgr_colors)
    stages = backbone(normalized.reshape((-1,) + images.shape[2:]), train=train)
    p2 = fpn_lib.FPN(out_channels=m.fpn_channels, dtype=dtype, name='fpn')(stages)
    feat_h, feat_w = p2.shape[1:3]
    if (feat_h, feat_w) != (-(-height // stride), -(-width // stride)):
      raise ValueError(f'P2 is {feat_h}x{feat_w} for {height}x{width} images; expected stride {stride}.')
    p2 = p2.astype(jnp.float32).reshape((num_scenes, num_views, feat_h, feat_w, -1))

    # ---- Lifting (after the opacity, which model.view_visibility weights its views by): per-voxel mean of P2
    # over the views that see the voxel, and the view count.
    world2cam = batch['world2cam'].astype(jnp.float32)
    intrinsics = batch['intrinsics'].astype(jnp.float32)
    feat_intrinsics = geometry.scale_intrinsics(intrinsics, 1.0 / stride)
    points = jax.vmap(lambda o: geometry.voxel_points(o, m.n_voxels, m.voxel_size))(batch['origin'])
    lift = lambda f, w, k, p, weights: lifting.lift_views(f, w, k, p, view_weights=weights, remat=m.lift_remat)
    # The original lifts from P2 sliced to the unpadded image (59 of the 60 rows of a 239-row frame).
    lifted_hw = lifted_map_hw(cfg)
    lifted_p2 = p2[:, :, :lifted_hw[0], :lifted_hw[1]]
    if m.view_visibility and not m.use_opacity:
      raise errors.ConfigError('config.model.view_visibility weights the views by the voxel opacity: set '
                               'config.model.use_opacity=True, or view_visibility=False.')
    if not 0.0 <= m.visibility_floor <= 1.0:
      raise errors.ConfigError(f'config.model.visibility_floor={m.visibility_floor}: use a value in [0, 1] '
                               '(1: every view that sees a voxel counts alike).')

    outputs: dict[str, Any] = {}
    field_fn = density_fn = None
    # Per-scene (context volume, its lattice's lower corner) with config.nerf.context_channels > 0, else ():
    # vmapped beside each scene's views; `in_context` (below) appends the context to the G-MLP's statistics.
    scene_context, context_spacing = (), None
    if self.uses_gmlp():
      # The switches that change what lifting.view_statistics computes, which the original's statistics replace.
      for name in ('contrast_radius', 'patch_radius', 'view_depth_scale'):
        if n[name] > 0 and (original.voxel_statistics or original.ray_statistics):
          raise errors.ConfigError(
              f'config.nerf.{name}={n[name]} reads the statistics of lifting.view_statistics; '
              'set it to 0 with config.model.original.voxel_statistics / ray_statistics.')
      if gmlp_lib.color_sharpness(n) > 0 and original.ray_statistics:
        raise errors.ConfigError(
            f'config.nerf.color_sharpness={n.color_sharpness} weights the sources of lifting.view_statistics; '
            'set it to 0 with config.model.original.ray_statistics.')
      # The G-MLP's paths (rays, opacity) train the 2D network through the mapped features, scaled.
      if n.feature_channels > 0:
        mapping = nn.Dense(n.feature_channels, name='mapping')
        mapped = mapping(scaled_gradient(p2, n.feature_grad_scale))
      else:
        # No learnt features: the G-MLP reads the colour statistics alone (and the 2D network gets no NeRF
        # gradient); `mapping` and the bias it would carry do not exist.
        mapped = jnp.zeros(p2.shape[:-1] + (0,), jnp.float32)
      if n.view_depth_scale > 0:
        # One more channel after the features: each source view's depth map (metres), from P2 by a 1 x 1 layer
        # that starts at zero, so every map starts at the same depth and learns from the losses that read it.
        raw_depth = nn.Dense(1, kernel_init=nn.initializers.zeros, name='view_depth')(
            scaled_gradient(p2, n.feature_grad_scale))
        mapped = jnp.concatenate([mapped, view_depth_map(raw_depth, n.near)], axis=-1)
      # The colours the statistics read: the sources' RGB, or with nerf.patch_radius > 0 each pixel's patch.
      rgb01 = gmlp_lib.statistics_images(n, colors)
      # The features the ray samples read: the original slices P2 to the unpadded image first.
      ray_mapped = (mapped[:, :, :hw[0] // stride, :hw[1] // stride] if original.ray_statistics else mapped)
      # One submodule, one parameter tree for both paths (the voxel opacity and the rays), which apply the tree
      # as a pure function (jax.vmap / lax.map accept it, a bound module they do not). The colour layers exist
      # only with the NeRF branch.
      gmlp_params = gmlp_lib.from_config(n, name='gmlp').parameters(
          gmlp_lib.input_width(n, gmlp_lib.mapped_channels(n)), n.enabled)
      gmlp = gmlp_lib.from_config(n)
      density_fn = functools.partial(gmlp_lib.density_fn, gmlp, gmlp_params)
      field_fn = functools.partial(gmlp_lib.field_fn, gmlp, gmlp_params)
      if n.context_channels > 0:
        # The density's spatial context: a 3D CNN over the statistics of a lattice over the detector's grid; both
        # paths (opacity, rays) sample it at their points, per scene (`scene_context`).
        context_module = gmlp_lib.context_from_config(n, m.conv3d_impl, name='context')
        lattice, lower, spacing = jax.vmap(lambda o: gmlp_lib.context_lattice(
            o, m.n_voxels, m.voxel_size, n.context_subdivision))(batch['origin'])
        grids = jax.vmap(lambda p, im, f, w, k: gmlp_lib.context_inputs(
            p, im, f, w, k, stride, gmlp_lib.variance_scales(n), remat=m.lift_remat))(
                lattice, rgb01, mapped, world2cam, intrinsics)
        context = context_module(grids)
        scene_context = (context, lower)
        context_spacing = spacing[0]
    in_context = lambda fn, ctx: gmlp_lib.with_context(fn, *ctx, context_spacing) if ctx else fn

    if m.use_opacity:
      voxel_spacing = float(sum(m.voxel_size) / len(m.voxel_size)) if n.alpha_spacing else None
      if original.voxel_statistics:
        if n.feature_channels == 0:
          raise errors.ConfigError('config.model.original.voxel_statistics needs the mapped features: set '
                                   'config.nerf.feature_channels > 0 (the original: 32).')
        bias = mapping.variables['params']['bias']
        unpadded = lambda x, s: x[:, :hw[0] // s, :hw[1] // s]

        def opacity(p, im, f, w, k, ctx):
          flat = jnp.reshape(p, (-1, 3))
          stats, _ = lifting.original_voxel_statistics(flat, unpadded(im, 1), unpadded(f, stride), bias, w, k,
                                                       stride, remat=m.lift_remat)
          sigma = in_context(density_fn, ctx)(flat, stats) * (1.0 if voxel_spacing is None else voxel_spacing)
          return jnp.reshape(-jnp.expm1(-sigma), p.shape[:-1])
      else:
        opacity = lambda p, im, f, w, k, ctx: lifting.voxel_opacity(in_context(density_fn, ctx), p, im, f, w, k,
                                                                    stride,
                                                                    variance_scale=gmlp_lib.variance_scales(n),
                                                                    spacing=voxel_spacing,
                                                                    contrast_radius=n.contrast_radius)[0]
      alpha = jax.vmap(opacity)(points, rgb01, mapped, world2cam, intrinsics, scene_context)
      outputs['alpha'] = alpha
      # The detection loss's gradient reaches the G-MLP through alpha scaled (0: not at all).
      alpha = scaled_gradient(alpha, n.opacity_grad_scale)
    # Each view's share of a voxel's features: alike (None), or f + (1 - f) T, T its transmittance to the voxel.
    view_weights = None
    if m.view_visibility:
      view_weights = jax.vmap(lambda a, p, w: lifting.visibility_weights(
          a, p, m.voxel_size, w, m.visibility_floor, n_steps=m.visibility_steps, remat=m.lift_remat))(
              alpha, points, world2cam)
    volume, count = jax.vmap(lift)(lifted_p2, world2cam, feat_intrinsics, points, view_weights)
    outputs['count'] = count

    if m.use_opacity:
      # volume * alpha[..., None], written as an einsum so that alpha's gradient is a batched dot: XLA:CPU ran
      # the multiply + channel reduction that the broadcast's transpose gives ~25x slower.
      if not 0.0 <= m.opacity_floor <= 1.0:
        raise errors.ConfigError(f'config.model.opacity_floor={m.opacity_floor}: use a value in [0, 1] (0: the '
                                 'original gate alpha * V, 1: no gating).')
      weight = alpha if m.opacity_floor == 0.0 else m.opacity_floor + (1.0 - m.opacity_floor) * alpha
      gated = jnp.einsum('...c,...->...c', volume, weight)
      if m.opacity_mode == 'gate':
        volume = gated
      elif m.opacity_mode == 'concat':
        volume = jnp.concatenate([volume, gated, alpha[..., None].astype(volume.dtype)], axis=-1)
      else:
        raise errors.ConfigError(
            f"config.model.opacity_mode={m.opacity_mode!r}: use 'gate' (the original) or 'concat'.")
    else:
      outputs['alpha'] = jnp.ones_like(count)
    volume = jnp.where(count[..., None] > 0, volume, 0.0)

    # ---- 3D neck + head (absent in a NeRF-only model).
    if m.detector:
      levels = neck3d.FastIndoorImVoxelNeck(out_channels=m.neck_channels, n_blocks=tuple(m.neck_blocks),
                                            conv_impl=m.conv3d_impl, dtype=dtype, name='neck')(
                                                volume.astype(dtype), train=train)
      head_out = head_lib.ImVoxelHead(n_classes=len(cfg.data.class_names), n_levels=len(levels),
                                      oriented=bool(cfg.head.oriented), conv_impl=m.conv3d_impl, dtype=dtype,
                                      name='head')(levels)
      outputs.update(head_out)

    if return_fields:
      if not n.enabled:
        raise errors.ConfigError('return_fields needs the NeRF branch (config.nerf.enabled=True).')
      outputs['fields'] = dict(gmlp=gmlp_params, images=rgb01, features=ray_mapped, world2cam=world2cam,
                               intrinsics=intrinsics)
      if scene_context:
        outputs['fields'].update(context=scene_context[0], context_lower=scene_context[1],
                                 context_spacing=context_spacing)

    # ---- NeRF branch: rays from the held-out target views, samples lifted from the sources, G-MLP, render.
    if render:
      if not n.enabled:
        raise errors.ConfigError('The NeRF branch is off (config.nerf.enabled=False): nothing to render.')
      rng = self.make_rng('nerf') if train else None
      outputs['nerf'] = self._render_targets(rng, batch, field_fn, rgb01, ray_mapped, world2cam, intrinsics,
                                             train, scene_context, in_context)
    return outputs

  def _render_targets(self, rng, batch, field_fn, rgb01, mapped, world2cam, intrinsics, train, scene_context,
                      in_context):
    n = self.config.nerf
    stride = self.config.model.feature_stride
    num_scenes = rgb01.shape[0]
    use_depth = bool(n.depth_supervision)
    if rng is None:
      # Evaluation: every scene gets the same fixed draw, so a scene renders alike whatever it is batched with.
      keys = jax.random.split(jax.random.key(0), 1)[jnp.zeros((num_scenes,), jnp.int32)]
    else:
      keys = jax.random.split(rng, num_scenes)

    def one_scene(key, t_images, t_intr, t_w2c, t_depth, images, feats, w2c, intr, ctx):
      ray_key, sample_key = jax.random.split(key)
      # With depth supervision only pixels with depth are drawn; otherwise the depth (0 where unknown) is read
      # at the drawn pixels for the logs.
      options = ray_options(self.config)
      rays = rendering.draw_rays(ray_key, t_images, t_intr, t_w2c, n.n_rays, n.margin,
                                 t_depth if use_depth else None, pixel_offset=options['pixel_offset'])
      row, column = rays['pixels'][:, 1].astype(jnp.int32), rays['pixels'][:, 0].astype(jnp.int32)
      rays['depth'] = t_depth[rays['view'], row, column]
      if self.config.model.original.bgr_colors:
        rays['rgb'] = bgr_round_trip(t_images[rays['view'], row, column])
      num_rays = rays['origins'].shape[0]
      fine_u = None
      if train:
        sample_key, fine_key = jax.random.split(sample_key)
        t = rendering.stratified_samples(sample_key, n.n_samples, n.near, n.far, batch_shape=(num_rays,))
        if n.n_importance > 0:
          fine_u = jnp.sort(jax.random.uniform(fine_key, (num_rays, n.n_importance)), axis=-1)
      else:
        t = rendering.stratified_samples(None, n.n_samples, n.near, n.far)
        if n.n_importance > 0:
          fine_u = rendering.importance_grid(n.n_importance)
      out = rendering.render_rays(in_context(field_fn, ctx), rays['origins'], rays['directions'], t, images, feats,
                                  w2c, intr, stride, min_views=n.min_views, min_observed_samples=n.min_observed_samples,
                                  variance_scale=gmlp_lib.variance_scales(n), spacing=n.alpha_spacing, fine_u=fine_u,
                                  original_hw=options['original_hw'],
                                  batch_depth_clamp=self.config.model.original.batch_depth_clamp,
                                  contrast_radius=n.contrast_radius,
                                  color_sharpness=gmlp_lib.color_sharpness(n))
      valid = out['valid']
      if use_depth:
        valid = valid & (rays['depth'] > 0)
      result = dict(rgb=out['rgb'], depth=out['depth'], valid=valid, target_rgb=rays['rgb'],
                    target_depth=rays['depth'], opacity=out['opacity'], view=rays['view'], pixels=rays['pixels'],
                    distortion=out['distortion'], weights=out['weights'], t=out['t'])
      if fine_u is not None:
        result['coarse_rgb'] = out['coarse_rgb']
      if n.view_depth_scale > 0:
        # The sources' depth maps against the true surface points of the rays (where the target has depth).
        surface = rays['origins'] + rays['depth'][:, None] * rays['directions']
        error, n_views = lifting.view_depth_error(surface, feats[..., -1], w2c, intr, images.shape[1:3], stride)
        result['view_depth_error'] = error
        result['view_depth_seen'] = (n_views > 0) & (rays['depth'] > 0)
      return result

    return jax.vmap(one_scene)(
        keys, batch['target_images'], batch['target_intrinsics'].astype(jnp.float32),
        batch['target_world2cam'].astype(jnp.float32), batch['target_depth'].astype(jnp.float32),
        rgb01, mapped, world2cam, intrinsics, scene_context)
