"""The NeRF-Det training objective for one device's scenes: head targets + every loss term, as the original sums
them (all weights 1 by default): focal classification, centerness BCE, axis-aligned IoU, photometric, and the
optional depth L1. Each term is averaged over the scenes of the batch.
"""

import jax
import jax.numpy as jnp
import ml_collections

from nerfdet_jax import losses
from nerfdet_jax import targets


def flatten_levels(outputs: dict) -> tuple[jax.Array, jax.Array, jax.Array]:
  """Head outputs (lists over levels of [S, X, Y, Z, ...]) -> (cls [S, N, K], ctr [S, N], reg [S, N, 6]),
  levels concatenated finest first, each flattened x-major with z fastest (the targets' order)."""
  def cat(items, trailing):
    return jnp.concatenate([x.reshape(x.shape[:1] + (-1,) + trailing) for x in items], axis=1)
  num_classes = outputs['cls'][0].shape[-1]
  return (cat(outputs['cls'], (num_classes,)), cat(outputs['ctr'], ()), cat(outputs['reg'], (6,)))


def scene_geometry(origin: jax.Array, count: jax.Array, config: ml_collections.ConfigDict, n_levels: int):
  """Per-level location points and valid masks for one scene, flattened and concatenated: ([N, 3], [N])."""
  m = config.model
  points = targets.level_points(origin, m.n_voxels, m.voxel_size, n_levels)
  valid = targets.level_valid_masks(count, n_levels)
  return (jnp.concatenate([p.reshape(-1, 3) for p in points]), jnp.concatenate([v.reshape(-1) for v in valid]),
          points)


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
    dict of scalars: 'total', 'cls', 'centerness', 'bbox', 'n_pos', and 'photometric' / 'depth' / 'ray_valid'
    (the fraction of rays in the photometric loss) when the NeRF branch ran.
  """
  h = config.head
  n_levels = len(outputs['cls'])
  cls_logits, ctr_logits, distances = flatten_levels(outputs)

  def one_scene(cls_s, ctr_s, reg_s, origin, count, boxes, labels, box_mask):
    points, valid, level_pts = scene_geometry(origin, count, config, n_levels)
    assigned = targets.assign_targets(level_pts, boxes, labels, box_mask, limit=h.limit, topk=h.centerness_topk)
    return losses.detection_losses(cls_s.astype(jnp.float32), ctr_s.astype(jnp.float32),
                                   reg_s.astype(jnp.float32), points, assigned, valid, alpha=h.focal_alpha,
                                   gamma=h.focal_gamma, axis_name=axis_name)

  det = jax.vmap(one_scene)(cls_logits, ctr_logits, distances, batch['origin'], outputs['count'], batch['boxes'],
                            batch['labels'], batch['box_mask'])
  terms = {k: jnp.mean(v) for k, v in det.items()}
  total = h.cls_weight * terms['cls'] + h.centerness_weight * terms['centerness'] + h.bbox_weight * terms['bbox']

  if 'nerf' in outputs:
    n = config.nerf
    rays = outputs['nerf']
    photometric = jax.vmap(losses.photometric_loss)(rays['rgb'], rays['target_rgb'], rays['valid'])
    terms['photometric'] = jnp.mean(photometric)
    terms['ray_valid'] = jnp.mean(rays['valid'].astype(jnp.float32))
    total = total + n.photometric_weight * terms['photometric']
    if n.depth_supervision:
      depth = jax.vmap(losses.depth_loss)(rays['depth'], rays['target_depth'], rays['valid'])
      terms['depth'] = jnp.mean(depth)
      total = total + n.depth_weight * terms['depth']
  terms['total'] = total
  return terms
