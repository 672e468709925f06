"""Loss terms: the head's focal / centerness / IoU losses and the NeRF branch's photometric / depth losses.

Element-wise losses return per-element values; the reductions follow the original (mmdet's `avg_factor`
semantics: a masked sum divided by a normaliser). All functions are pure jnp, jittable and differentiable.
"""

import jax
import jax.numpy as jnp

from nerfdet_jax import boxes as boxes_lib

Array = jax.Array


def sigmoid_focal_loss(logits: Array, labels: Array, alpha: float = 0.25, gamma: float = 2.0,
                       weights: Array | None = None) -> Array:
  """Element-wise sigmoid focal loss with mmcv's `sigmoid_focal_loss` semantics.

  For class c of location n with p = sigmoid(logit): -alpha (1 - p)^gamma log(p) when labels[n] == c, else
  -(1 - alpha) p^gamma log(1 - p). A label of -1 (or any value outside [0, K)) makes every class negative.
  Logs come from log_sigmoid, so large logits stay finite (mmcv instead floors p at FLT_MIN inside the log).

  Args:
    logits: [N, K] class logits.
    labels: [N] int, -1 = background.
    alpha, gamma: focal parameters.
    weights: optional [N] per-location weights (multiplied into every class of the location).

  Returns:
    [N, K] float32 loss values.
  """
  logits = logits.astype(jnp.float32)
  num_classes = logits.shape[-1]
  positive = labels[:, None] == jnp.arange(num_classes)[None, :]
  prob = jax.nn.sigmoid(logits)
  positive_loss = -alpha * jnp.power(jax.nn.sigmoid(-logits), gamma) * jax.nn.log_sigmoid(logits)
  negative_loss = -(1.0 - alpha) * jnp.power(prob, gamma) * jax.nn.log_sigmoid(-logits)
  loss = jnp.where(positive, positive_loss, negative_loss)
  if weights is not None:
    loss = loss * jnp.asarray(weights, jnp.float32)[:, None]
  return loss


focal_loss = sigmoid_focal_loss


def centerness_loss(logits: Array, targets: Array) -> Array:
  """Element-wise binary cross-entropy with logits (the original's `CrossEntropyLoss(use_sigmoid=True)`).

  Args:
    logits: [N] centerness logits.
    targets: [N] centerness targets in [0, 1].

  Returns:
    [N] float32: max(x, 0) - x t + log(1 + exp(-|x|)).
  """
  logits = logits.astype(jnp.float32)
  targets = targets.astype(jnp.float32)
  return jnp.maximum(logits, 0.0) - logits * targets + jnp.log1p(jnp.exp(-jnp.abs(logits)))


def axis_aligned_iou_loss(pred: Array, target: Array) -> Array:
  """1 - IoU of paired axis-aligned boxes given as MIN / MAX CORNERS (the original's `AxisAlignedIoULoss`).

  Args:
    pred: [N, 6] (x0, y0, z0, x1, y1, z1) world metres.
    target: [N, 6] same layout.

  Returns:
    [N] 1 - overlap / max(union, 1e-6). Gradients are finite for disjoint, touching and zero-volume boxes.
  """
  return 1.0 - boxes_lib.axis_aligned_iou_corners(pred.astype(jnp.float32), target.astype(jnp.float32))


def oriented_iou_loss(pred: Array, target: Array) -> Array:
  """1 - IoU of paired oriented boxes [N, 7] (centre, size, yaw): the original's rotated `IoU3DLoss`, with the
  3D IoU of `boxes.oriented_iou_aligned` (differentiable in the predicted box, yaw included). Returns [N]."""
  return 1.0 - boxes_lib.oriented_iou_aligned(pred.astype(jnp.float32), target.astype(jnp.float32))


def detection_losses(cls_logits: Array, ctr_logits: Array, distances: Array, points: Array,
                     targets: dict[str, Array], valid: Array, *, alpha: float = 0.25, gamma: float = 2.0,
                     axis_name: str | None = None, oriented: bool = False) -> dict[str, Array]:
  """The head's three losses for ONE scene (the original's `_loss_single`), all levels concatenated.

  positives = (label >= 0) & valid; n_pos = max(mean over devices of the positive count, 1).
    cls = sum over valid locations of the focal loss / n_pos;
    centerness = sum over positives of BCE(ctr_logit, centerness target) / n_pos;
    bbox = sum over positives of centerness target * (1 - IoU(point -/+ distances, box target))
           / max(sum over positives of centerness targets, 1e-6).
  With no positives centerness and bbox are 0 (the original returns `pos_preds.sum()`, a zero), and cls still
  counts every valid location as negative, divided by n_pos = 1 (or the devices' mean).

  Args:
    cls_logits: [N, K] class logits.
    ctr_logits: [N] centerness logits.
    distances: [N, 6] positive face distances (dx_min, dx_max, dy_min, dy_max, dz_min, dz_max), metres.
    points: [N, 3] location coordinates, world metres.
    targets: `targets.assign_targets` output (labels [N], centerness [N], box_targets [N, 6] min / max corners).
    valid: [N] bool, locations seen by the cameras.
    alpha, gamma: focal parameters.
    axis_name: mesh axis to average the positive count over (call inside shard_map); None = this scene only.
    oriented: distances [N, 7] in the box's frame + yaw (`boxes.decode_oriented`), box targets [N, 7], and the
      oriented IoU in the bbox term.

  Returns:
    dict of scalars: cls, centerness, bbox, n_pos (the normaliser used, float32, no gradient).
  """
  labels = targets['labels']
  valid = jnp.asarray(valid, bool)
  positive = (labels >= 0) & valid
  n_pos = jnp.sum(positive).astype(jnp.float32)
  if axis_name is not None:
    n_pos = jax.lax.pmean(n_pos, axis_name)
  n_pos = jax.lax.stop_gradient(jnp.maximum(n_pos, 1.0))

  focal = sigmoid_focal_loss(cls_logits, labels, alpha, gamma)
  cls = jnp.sum(jnp.where(valid[:, None], focal, 0.0)) / n_pos

  ctr_target = jnp.where(positive, targets['centerness'].astype(jnp.float32), 0.0)
  ctr = jnp.sum(jnp.where(positive, centerness_loss(ctr_logits, ctr_target), 0.0)) / n_pos

  if oriented:
    pred_boxes = boxes_lib.decode_oriented(points.astype(jnp.float32), distances.astype(jnp.float32)[:, :7])
    # Background rows hold zero boxes: their IoU is never used, but keep it finite.
    iou_loss = oriented_iou_loss(pred_boxes, targets['box_targets'])
  else:
    pred_corners = boxes_lib.decode_distances(points.astype(jnp.float32), distances.astype(jnp.float32)[:, :6])
    iou_loss = axis_aligned_iou_loss(pred_corners, targets['box_targets'])
  bbox = jnp.sum(jnp.where(positive, ctr_target * iou_loss, 0.0)) / jnp.maximum(jnp.sum(ctr_target), 1e-6)
  return {'cls': cls, 'centerness': ctr, 'bbox': bbox, 'n_pos': n_pos}


# The elementwise error of each kind: the photometric loss sums it over R, G, B per ray, the depth losses take it
# of a distance in metres.
_ERRORS = {'l2': jnp.square, 'l1': jnp.abs}
PHOTOMETRIC_KINDS = tuple(_ERRORS)


def _error(kind: str, what: str):
  """The elementwise error function of `kind`; an unknown kind is a ValueError naming `what` and the known ones."""
  if kind not in _ERRORS:
    raise ValueError(f'Unknown {what} {kind!r}; known: {", ".join(_ERRORS)}.')
  return _ERRORS[kind]


def _masked_targets(target: Array, mask: Array) -> Array:
  """float32 targets with the masked entries at 0: a masked target (e.g. NaN where a sensor has none) then reaches
  neither a loss's value nor its gradient (masked_mean alone keeps it out of the value only)."""
  return jnp.where(jnp.asarray(mask, jnp.float32) > 0, target.astype(jnp.float32), 0.0)


def photometric_loss(pred_rgb: Array, target_rgb: Array, mask: Array, kind: str = 'l2') -> Array:
  """Masked photometric loss of the NeRF branch: sum_r m_r e_r / (sum_r m_r + 1e-6), with the per-ray error e_r
  summed over the 3 channels: ||pred_r - gt_r||^2 ('l2', the original's) or |pred_r - gt_r|_1 ('l1').

  The L2's minimiser under an uncertain colour is its mean (a ray whose geometry is unsure is rewarded for
  blending the candidates' colours), the L1's is its median (one of them).

  Args:
    pred_rgb: [R, 3] rendered colours in [0, 1].
    target_rgb: [R, 3] target colours in [0, 1].
    mask: [R] bool / float ray mask.
    kind: 'l2' or 'l1'.

  Returns:
    scalar float32; 0 when every ray is masked.
  """
  channel_error = _error(kind, 'photometric loss')
  error = pred_rgb.astype(jnp.float32) - target_rgb.astype(jnp.float32)
  return masked_mean(jnp.sum(channel_error(error), axis=-1), mask)


def masked_mean(values: Array, mask: Array) -> Array:
  """sum_r m_r v_r / (sum_r m_r + 1e-6) over [R] values; 0 when every entry is masked. A `where`, not a product:
  a non-finite value at a masked entry never reaches the sum."""
  weight = jnp.asarray(mask, jnp.float32)
  return jnp.sum(jnp.where(weight > 0, weight * values.astype(jnp.float32), 0.0)) / (jnp.sum(weight) + 1e-6)


def depth_loss(pred_depth: Array, target_depth: Array, mask: Array, kind: str = 'l1') -> Array:
  """Masked depth loss: sum_r m_r e(pred_r - gt_r) / (sum_r m_r + 1e-6), e = |.| ('l1', the original's) or
  (.)^2 ('l2', in square metres: it weighs a ray by its error, where the L1 weighs every ray alike).

  Args:
    pred_depth: [R] rendered depth, metres (camera z).
    target_depth: [R] sensor depth, metres.
    mask: [R] bool / float; should already exclude target_depth <= 0 (missing depth).
    kind: 'l1' or 'l2'.

  Returns:
    scalar float32; 0 when every ray is masked.
  """
  error = _error(kind, 'depth error')
  return masked_mean(error(pred_depth.astype(jnp.float32) - _masked_targets(target_depth, mask)), mask)


# How `config.nerf.depth_loss` measures a ray's rendered depth against its true depth (`depth_loss`,
# `weights_depth_loss`).
DEPTH_KINDS = ('expected', 'weights')
# How `config.nerf.depth_error` measures a distance in either: 'l1' (the original's) or 'l2'.
DEPTH_ERRORS = tuple(_ERRORS)


def weights_depth_loss(weights: Array, t: Array, target_depth: Array, mask: Array, kind: str = 'l1') -> Array:
  """Masked mean over rays of the weights' mean distance from the true depth:
  sum_i w_i e(t_i - gt) / (sum_i w_i + 1e-3), e = |.| ('l1', metres) or (.)^2 ('l2', square metres).

  The L1 of the expected depth (`depth_loss`) is met by weights spread on both sides of the surface, whose
  mean lands on it; this one is met only by weights on the surface (by Jensen's inequality it is never below
  |sum_i w_i t_i / sum_i w_i - gt|, with equality when every weight sits at one depth). Normalised by the
  ray's opacity as the rendered depth is, so it is not lowered by making the ray transparent.

  Args:
    weights: [R, S] volume-rendering weights (`rendering.volume_render`).
    t: [R, S] or [S] their sample depths, metres (camera z).
    target_depth: [R] true depth, metres.
    mask: [R] bool / float; should already exclude target_depth <= 0.
    kind: 'l1' or 'l2'.

  Returns:
    scalar float32; 0 when every ray is masked.
  """
  error = _error(kind, 'depth error')
  weights = weights.astype(jnp.float32)
  t = jnp.broadcast_to(jnp.asarray(t, jnp.float32), weights.shape)
  distance = error(t - _masked_targets(target_depth, mask)[:, None])
  per_ray = jnp.sum(weights * distance, axis=-1) / (jnp.sum(weights, axis=-1) + 1e-3)
  return masked_mean(per_ray, mask)
