"""The NeRF-Det training objective for one device's scenes: head targets + every loss term, as the original sums
them (all weights 1 by default): focal classification, centerness BCE, axis-aligned IoU, photometric, and the
optional depth L1. Each term is averaged over the scenes of the batch. Beside the terms, a few diagnostics of the
NeRF branch computed in the step (not in the total): the PSNR of the training rays, the rendered depth's error
where the targets have depth, and the opacity of the observed voxels.
"""

import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp
import ml_collections

from nerfdet_jax import errors
from nerfdet_jax import losses
from nerfdet_jax import targets


def flatten_levels(outputs: dict) -> tuple[jax.Array, jax.Array, jax.Array]:
  """Head outputs (lists over levels of [S, X, Y, Z, ...]) -> (cls [S, N, K], ctr [S, N], reg [S, N, 6 or 7]),
  levels concatenated finest first, each flattened x-major with z fastest (the targets' order)."""
  def cat(items, trailing):
    return jnp.concatenate([x.reshape(x.shape[:1] + (-1,) + trailing) for x in items], axis=1)
  num_classes = outputs['cls'][0].shape[-1]
  n_reg = outputs['reg'][0].shape[-1]
  return (cat(outputs['cls'], (num_classes,)), cat(outputs['ctr'], ()), cat(outputs['reg'], (n_reg,)))


class SceneGeometry(NamedTuple):
  """Where the head's outputs of one scene are, and which of them count (`scene_geometry`)."""
  level_points: list[jax.Array]       # per level [X_l, Y_l, Z_l, 3] world metres (`targets.level_points`)
  level_valid: list[jax.Array]        # per level [X_l * Y_l * Z_l] bool, flattened like the head's outputs
  points: jax.Array                   # [N, 3]: every level flattened, finest first
  valid: jax.Array                    # [N] bool


def scene_geometry(origin: jax.Array, count: jax.Array, config: ml_collections.ConfigDict,
                   n_levels: int) -> SceneGeometry:
  """The per-level location points and valid masks of one scene, for the losses and for decoding detections.

  origin [3] is the grid centre, count [X, Y, Z] the level-0 view counts (`targets.level_valid_masks`)."""
  m = config.model
  level_points = targets.level_points(origin, m.n_voxels, m.voxel_size, n_levels)
  level_valid = [v.reshape(-1) for v in targets.level_valid_masks(count, n_levels)]
  return SceneGeometry(level_points, level_valid, jnp.concatenate([p.reshape(-1, 3) for p in level_points]),
                       jnp.concatenate(level_valid))


def compute_losses(outputs: dict, batch: dict, config: ml_collections.ConfigDict,
                   axis_name: str | None = None) -> dict[str, jax.Array]:
  """All loss terms for a device batch.

  Args:
    outputs: `NeRFDet.__call__` outputs for S scenes (train mode).
    batch: the device batch (boxes [S, B, 6], labels [S, B], box_mask [S, B], origin [S, 3]).
    config: the experiment config.
    axis_name: the data-parallel axis ('data' inside shard_map) over which the positive count is averaged, as
      the original's all-reduced n_pos; None outside a mapped context.

  Returns:
    dict of scalars: 'total', 'cls', 'centerness', 'bbox', 'n_pos' (with the detector), 'photometric' / 'depth' /
    'distortion' / 'ray_valid' (the fraction of rays in the photometric loss) when the NeRF branch ran ('photometric_coarse'
    too with coarse-to-fine samples), and the diagnostics of
    `nerf_diagnostics` (not part of the total).
  """
  terms: dict[str, jax.Array] = {}
  total = jnp.zeros((), jnp.float32)
  if 'cls' in outputs:
    terms, total = _detection_terms(outputs, batch, config, axis_name)

  if 'nerf' in outputs:
    n = config.nerf
    rays = outputs['nerf']
    if n.photometric_loss not in losses.PHOTOMETRIC_KINDS:
      raise errors.ConfigError(f'config.nerf.photometric_loss must be one of {losses.PHOTOMETRIC_KINDS}, got '
                               f'{n.photometric_loss!r}.')
    photometric_loss = functools.partial(losses.photometric_loss, kind=n.photometric_loss)
    photometric = jax.vmap(photometric_loss)(rays['rgb'], rays['target_rgb'], rays['valid'])
    terms['photometric'] = jnp.mean(photometric)
    terms['ray_valid'] = jnp.mean(rays['valid'].astype(jnp.float32))
    total = total + n.photometric_weight * terms['photometric']
    if 'coarse_rgb' in rays:
      coarse = jax.vmap(photometric_loss)(rays['coarse_rgb'], rays['target_rgb'], rays['valid'])
      terms['photometric_coarse'] = jnp.mean(coarse)
      total = total + n.photometric_weight * n.coarse_weight * terms['photometric_coarse']
    if n.depth_supervision:
      if n.depth_loss not in losses.DEPTH_KINDS:
        raise errors.ConfigError(f'config.nerf.depth_loss must be one of {losses.DEPTH_KINDS}, got '
                                 f'{n.depth_loss!r}.')
      if n.depth_error not in losses.DEPTH_ERRORS:
        raise errors.ConfigError(f'config.nerf.depth_error must be one of {losses.DEPTH_ERRORS}, got '
                                 f'{n.depth_error!r}.')
      if n.depth_loss == 'weights':
        weights_loss = functools.partial(losses.weights_depth_loss, kind=n.depth_error)
        depth = jax.vmap(weights_loss)(rays['weights'], rays['t'], rays['target_depth'], rays['valid'])
      else:
        expected_loss = functools.partial(losses.depth_loss, kind=n.depth_error)
        depth = jax.vmap(expected_loss)(rays['depth'], rays['target_depth'], rays['valid'])
      terms['depth'] = jnp.mean(depth)
      total = total + n.depth_weight * terms['depth']
    if 'view_depth_error' in rays:
      # The sources' depth maps (config.nerf.view_depth_scale) at the rays' true surface points: logged, a loss
      # when weighted.
      terms['view_depth'] = jnp.mean(jax.vmap(losses.masked_mean)(rays['view_depth_error'],
                                                                  rays['view_depth_seen']))
      if n.view_depth_weight > 0:
        if not config.data.use_depth:
          raise errors.ConfigError(f'config.nerf.view_depth_weight={n.view_depth_weight} needs the target views\' '
                                   'depth: set config.data.use_depth=True (and give the scenes depth frames).')
        total = total + n.view_depth_weight * terms['view_depth']
    elif n.view_depth_weight > 0:
      raise errors.ConfigError(f'config.nerf.view_depth_weight={n.view_depth_weight} weighs the view depth maps '
                               'of config.nerf.view_depth_scale > 0: set it too, or the weight to 0.')
    # The weights' spread along the rays (metres, `rendering.distortion`), logged always, a loss when weighted.
    terms['distortion'] = jnp.mean(jax.vmap(losses.masked_mean)(rays['distortion'], rays['valid']))
    if n.distortion_weight > 0:
      total = total + n.distortion_weight * terms['distortion']
  terms.update(nerf_diagnostics(outputs, with_alpha=bool(config.model.use_opacity)))
  terms['total'] = total
  return terms


ALPHA_QUANTILES = (0.05, 0.5, 0.95)


def nerf_diagnostics(outputs: dict, with_alpha: bool = True) -> dict[str, jax.Array]:
  """What the NeRF branch has learnt, from one step's outputs (gradients stopped; none of it is a loss).

    nerf_psnr        -10 log10 of the per-channel MSE of the valid training rays (colours in [0, 1])
    nerf_depth_mae   mean |rendered - true depth| (metres) over valid rays whose target pixel has depth
                     (NaN where none has: the target depth is only loaded with config.data.use_depth)
    alpha_mean, alpha_q05 / q50 / q95, alpha_above_0.5
                     opacity of the voxels that at least one view sees (when `with_alpha`: the model
                     computed the opacity)
  """
  out: dict[str, jax.Array] = {}
  outputs = jax.lax.stop_gradient({k: v for k, v in outputs.items() if k in ('nerf', 'alpha', 'count')})
  if 'nerf' in outputs:
    rays = outputs['nerf']
    valid = rays['valid'].astype(jnp.float32)
    squared = jnp.sum(jnp.square(rays['rgb'] - rays['target_rgb']), axis=-1)
    mse = jnp.sum(valid * squared) / (3.0 * jnp.maximum(jnp.sum(valid), 1.0))
    out['nerf_psnr'] = -10.0 * jnp.log10(jnp.maximum(mse, 1e-10))
    has_depth = valid * (rays['target_depth'] > 0)
    error = jnp.abs(rays['depth'] - rays['target_depth'])
    out['nerf_depth_mae'] = jnp.where(jnp.sum(has_depth) > 0,
                                      jnp.sum(has_depth * error) / jnp.maximum(jnp.sum(has_depth), 1.0), jnp.nan)
  if with_alpha and 'alpha' in outputs and 'count' in outputs:
    seen = outputs['count'] > 0
    alpha = jnp.where(seen, outputs['alpha'], jnp.nan)
    quantiles = jnp.nanquantile(alpha.reshape(-1), jnp.asarray(ALPHA_QUANTILES))
    for q, value in zip(ALPHA_QUANTILES, quantiles):
      out[f'alpha_q{int(round(q * 100)):02d}'] = value
    n_seen = jnp.maximum(jnp.sum(seen), 1)
    out['alpha_mean'] = jnp.sum(jnp.where(seen, outputs['alpha'], 0.0)) / n_seen
    out['alpha_above_0.5'] = jnp.sum(seen & (outputs['alpha'] > 0.5)) / n_seen
  return out


def _detection_terms(outputs: dict, batch: dict, config: ml_collections.ConfigDict, axis_name: str | None):
  """The head's loss terms (averaged over scenes) and their weighted sum."""
  h = config.head
  n_levels = len(outputs['cls'])
  cls_logits, ctr_logits, distances = flatten_levels(outputs)

  def one_scene(cls_s, ctr_s, reg_s, origin, count, boxes, labels, box_mask):
    geometry = scene_geometry(origin, count, config, n_levels)
    assigned = targets.assign_targets(geometry.level_points, boxes, labels, box_mask, limit=h.limit,
                                      topk=h.centerness_topk, oriented=bool(h.oriented))
    return losses.detection_losses(cls_s.astype(jnp.float32), ctr_s.astype(jnp.float32),
                                   reg_s.astype(jnp.float32), geometry.points, assigned, geometry.valid,
                                   alpha=h.focal_alpha, gamma=h.focal_gamma, axis_name=axis_name,
                                   oriented=bool(h.oriented))

  det = jax.vmap(one_scene)(cls_logits, ctr_logits, distances, batch['origin'], outputs['count'], batch['boxes'],
                            batch['labels'], batch['box_mask'])
  terms = {k: jnp.mean(v) for k, v in det.items()}
  total = h.cls_weight * terms['cls'] + h.centerness_weight * terms['centerness'] + h.bbox_weight * terms['bbox']
  return terms, total
