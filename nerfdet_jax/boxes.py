"""Axis-aligned 3D boxes: encodings, IoU, class-aware NMS and the head's inference decoding.

Boxes are `(cx, cy, cz, dx, dy, dz)` centre + size in world metres (ScanNet axis-aligned frame, z up) unless a name
says corners, `(x0, y0, z0, x1, y1, z1)` min / max. Functions read the first 6 columns of `[..., 6+]` inputs and
carry any further columns (a later yaw) through unchanged where they return boxes, so a 7th column can join
without a rewrite; the IoU here ignores it (axis-aligned).

All functions are pure jnp and jittable; sizes such as `max_outputs` and `nms_pre` are static Python ints.
"""

from collections.abc import Sequence

import jax
import jax.numpy as jnp

Array = jax.Array

# Union floor of the original's axis-aligned IoU (mmdet3d `axis_aligned_bbox_overlaps_3d`, eps=1e-6).
IOU_EPS = 1e-6


def center_size_to_corners(boxes: Array) -> Array:
  """Centre + size -> min / max corners.

  Args:
    boxes: [..., 6+] (cx, cy, cz, dx, dy, dz, extra...) world metres.

  Returns:
    [..., 6+] (x0, y0, z0, x1, y1, z1, extra...); extra columns are passed through.
  """
  center, half = boxes[..., :3], boxes[..., 3:6] / 2
  return jnp.concatenate([center - half, center + half, boxes[..., 6:]], axis=-1)


def corners_to_center_size(corners: Array) -> Array:
  """Min / max corners -> centre + size. corners: [..., 6+] -> [..., 6+]; extra columns are passed through."""
  low, high = corners[..., :3], corners[..., 3:6]
  return jnp.concatenate([(low + high) / 2, high - low, corners[..., 6:]], axis=-1)


def _corner_iou(a_corners: Array, b_corners: Array) -> Array:
  """IoU of broadcastable min / max corner arrays [..., 6+] -> [...]; overlap extents are clamped at 0."""
  low = jnp.maximum(a_corners[..., :3], b_corners[..., :3])
  high = jnp.minimum(a_corners[..., 3:6], b_corners[..., 3:6])
  overlap = jnp.prod(jnp.maximum(high - low, 0.0), axis=-1)
  volume_a = jnp.prod(a_corners[..., 3:6] - a_corners[..., :3], axis=-1)
  volume_b = jnp.prod(b_corners[..., 3:6] - b_corners[..., :3], axis=-1)
  union = volume_a + volume_b - overlap
  return overlap / jnp.maximum(union, IOU_EPS)


def axis_aligned_iou(a: Array, b: Array) -> Array:
  """Pairwise axis-aligned 3D IoU.

  Args:
    a: [N, 6+] centre + size boxes, world metres.
    b: [M, 6+] centre + size boxes, world metres.

  Returns:
    [N, M] IoU = overlap volume / max(union volume, 1e-6); boxes that only touch have IoU 0.
  """
  return _corner_iou(center_size_to_corners(a)[:, None, :6], center_size_to_corners(b)[None, :, :6])


def axis_aligned_iou_corners(a: Array, b: Array) -> Array:
  """Element-wise IoU of min / max corner boxes. a, b: broadcastable [..., 6+] -> [...] (same formula as above)."""
  return _corner_iou(a, b)


def nms(boxes: Array, scores: Array, labels: Array, iou_threshold: float | Array, max_outputs: int,
        candidates: Array | None = None) -> tuple[Array, Array]:
  """Greedy class-aware non-maximum suppression (the original's `aligned_3d_nms`), fixed-size output.

  Repeatedly takes the best remaining box (highest score; equal scores: the lower index first, so the result is
  deterministic) and removes the remaining boxes of the same label whose IoU with it is strictly greater than
  `iou_threshold`. Boxes of different labels never suppress each other.

  Cost: one O(N log N) sort, then at most `max_outputs` steps of O(N) each (a `lax.while_loop` that stops early
  when no box remains): O(N log N + max_outputs * N) time and O(N) memory; no N x N matrix is built.

  Args:
    boxes: [N, 6+] centre + size, world metres.
    scores: [N] float.
    labels: [N] int class indices.
    iou_threshold: scalar; IoU exactly equal to it does not suppress.
    max_outputs: static int, the number of output slots.
    candidates: optional [N] bool; boxes marked False are never kept and never suppress (e.g. under a score
      threshold). None: every box is a candidate.

  Returns:
    indices: [max_outputs] int32 into the N boxes, in the order kept (descending score); 0 in unused slots.
    valid: [max_outputs] bool, True for the kept boxes (a prefix of the slots).
  """
  corners = center_size_to_corners(boxes)[:, :6]
  return _greedy_nms(corners, scores, labels, iou_threshold, max_outputs, candidates)


def _greedy_nms(corners: Array, scores: Array, labels: Array, iou_threshold: float | Array, max_outputs: int,
                candidates: Array | None) -> tuple[Array, Array]:
  """`nms` on min / max corner boxes [N, 6]; decoding calls it directly to skip a corner round trip."""
  num_boxes = corners.shape[0]
  corners, scores, labels = jnp.asarray(corners), jnp.asarray(scores), jnp.asarray(labels)
  # Rank 0 = best; the stable sort of -score gives lower indices first among equal scores.
  order = jnp.argsort(-scores, stable=True)
  rank = jnp.zeros((num_boxes,), jnp.int32).at[order].set(jnp.arange(num_boxes, dtype=jnp.int32))
  remaining = jnp.ones((num_boxes,), bool) if candidates is None else jnp.asarray(candidates, bool)
  indices = jnp.zeros((max_outputs,), jnp.int32)

  def cond(state):
    slot, remaining, _ = state
    return (slot < max_outputs) & jnp.any(remaining)

  def body(state):
    slot, remaining, indices = state
    best = jnp.argmin(jnp.where(remaining, rank, num_boxes)).astype(jnp.int32)
    iou = _corner_iou(corners[best], corners)
    suppressed = (iou > iou_threshold) & (labels == labels[best])
    # The kept box leaves explicitly: a zero-volume box has IoU 0 with itself.
    remaining = remaining & ~suppressed & (jnp.arange(num_boxes) != best)
    return slot + 1, remaining, indices.at[slot].set(best)

  if num_boxes == 0:
    return indices, jnp.zeros((max_outputs,), bool)
  num_kept, _, indices = jax.lax.while_loop(cond, body, (jnp.int32(0), remaining, indices))
  valid = jnp.arange(max_outputs) < num_kept
  return indices, valid


def decode_distances(points: Array, distances: Array) -> Array:
  """Face distances at locations -> min / max corner boxes.

  Args:
    points: [N, 3] world metres.
    distances: [N, 6+] (dx_min, dx_max, dy_min, dy_max, dz_min, dz_max, extra...) metres from the point to the box
      faces, as the original's regression output; extra columns are passed through.

  Returns:
    [N, 6+] (x0, y0, z0, x1, y1, z1, extra...) = (point - d_min, point + d_max) per axis.
  """
  low = points - distances[..., 0:6:2]
  high = points + distances[..., 1:6:2]
  return jnp.concatenate([low, high, distances[..., 6:]], axis=-1)


def decode_detections(cls_logits: Sequence[Array], ctr_logits: Sequence[Array], distances: Sequence[Array],
                      points: Sequence[Array], valid: Sequence[Array], *, nms_pre: int, score_thr: float,
                      iou_thr: float, max_outputs: int) -> dict[str, Array]:
  """Head outputs of ONE scene -> final detections (the original's `_get_bboxes_single` + `_nms`).

  Per level: scores = sigmoid(cls) * sigmoid(ctr) * valid; the `nms_pre` locations with the highest max class score
  are kept (all of them when a level has no more than `nms_pre`). Levels are concatenated; each location gets its
  argmax class and that class's score; locations with score > `score_thr` go through class-aware NMS at `iou_thr`.

  Args:
    cls_logits: per level [N_l, K] class logits.
    ctr_logits: per level [N_l] centerness logits.
    distances: per level [N_l, 6] positive face distances, metres.
    points: per level [N_l, 3] location coordinates, world metres.
    valid: per level [N_l] bool (locations seen by the cameras).
    nms_pre: static int, locations kept per level before NMS (<= 0: all).
    score_thr: detections need score > score_thr.
    iou_thr: NMS IoU threshold (suppress when IoU > iou_thr).
    max_outputs: static int, output slots.

  Returns:
    dict with boxes [M, 6] centre + size world metres, scores [M], labels [M] int32 and valid [M] bool, M =
    max_outputs, sorted by descending score; invalid slots have score 0, label 0 and a zero box.
  """
  level_boxes, level_scores = [], []
  for cls, ctr, dist, pts, mask in zip(cls_logits, ctr_logits, distances, points, valid, strict=True):
    scores = jax.nn.sigmoid(cls.astype(jnp.float32)) * jax.nn.sigmoid(ctr.astype(jnp.float32))[:, None]
    scores = scores * mask[:, None].astype(jnp.float32)
    if 0 < nms_pre < scores.shape[0]:
      _, keep = jax.lax.top_k(jnp.max(scores, axis=1), nms_pre)
      scores, dist, pts = scores[keep], dist[keep], pts[keep]
    level_boxes.append(decode_distances(pts.astype(jnp.float32), dist.astype(jnp.float32)))
    level_scores.append(scores)
  corners = jnp.concatenate(level_boxes, axis=0)
  class_scores = jnp.concatenate(level_scores, axis=0)
  labels = jnp.argmax(class_scores, axis=1).astype(jnp.int32)
  scores = jnp.max(class_scores, axis=1)
  keep, keep_valid = _greedy_nms(corners, scores, labels, iou_thr, max_outputs, scores > score_thr)
  boxes = corners_to_center_size(corners)
  return {
      'boxes': jnp.where(keep_valid[:, None], boxes[keep], 0.0),
      'scores': jnp.where(keep_valid, scores[keep], 0.0),
      'labels': jnp.where(keep_valid, labels[keep], 0),
      'valid': keep_valid,
  }
