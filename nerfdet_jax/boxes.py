"""3D boxes: encodings, IoU (axis-aligned and oriented), class-aware NMS and the head's inference decoding.

Boxes are `(cx, cy, cz, dx, dy, dz)` centre + size in world metres (z up) unless a name says corners,
`(x0, y0, z0, x1, y1, z1)` min / max. Axis-aligned functions read the first 6 columns of `[..., 6+]` inputs and
carry any further columns through unchanged where they return boxes.

Oriented boxes are `(cx, cy, cz, dx, dy, dz, yaw)`: the gravity centre, the sizes along the box's own axes, and the
yaw in radians about +z, counter-clockwise seen from above, 0 when the box's dx axis is the world +x axis: the box's
own x axis is (cos yaw, sin yaw, 0). This is the convention of mmdetection3d's depth boxes from version 1.0 on
(`DepthInstance3DBoxes`; the 0.x versions, on which the original is built, turned the other way: their yaw is minus
this one). With yaw 0 every oriented function gives the axis-aligned one's value.

All functions are pure jnp and jittable; sizes such as `max_outputs` and `nms_pre` are static Python ints.
"""

from collections.abc import Callable, Sequence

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
  corners = jnp.asarray(corners)
  return _greedy_nms_with(lambda best: _corner_iou(corners[best], corners), scores, labels, iou_threshold,
                          max_outputs, candidates)


def _greedy_nms_with(iou_with: Callable[[Array], Array], scores: Array, labels: Array,
                     iou_threshold: float | Array, max_outputs: int, candidates: Array | None
                     ) -> tuple[Array, Array]:
  """The greedy loop of `nms`; iou_with(best index) -> [N] IoU of that box with every box."""
  num_boxes = scores.shape[0]
  scores, labels = jnp.asarray(scores), jnp.asarray(labels)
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
    iou = iou_with(best)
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
                      iou_thr: float, max_outputs: int, oriented: bool = False,
                      multilabel: bool = False) -> dict[str, Array]:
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
    oriented: distances [N_l, 7] in the box's frame + yaw (`decode_oriented`), suppression by the bird's-eye
      oriented IoU (`oriented_nms`), boxes [M, 7] out.
    multilabel: every (location, class) pair is a candidate with that class's score, as mmdetection3d's
      `box3d_multiclass_nms` (the original's oriented head) instead of each location's best class only (its
      axis-aligned head): N x K candidates (N the kept locations of all levels); a step's IoU row is computed
      once per location and shared by its K candidates, so NMS costs about what the best-class NMS does.

  Returns:
    dict with boxes [M, 6] (oriented: [M, 7]) centre + size world metres, scores [M], labels [M] int32 and valid [M] bool, M =
    max_outputs, sorted by descending score; invalid slots have score 0, label 0 and a zero box.
  """
  level_boxes, level_scores = [], []
  for cls, ctr, dist, pts, mask in zip(cls_logits, ctr_logits, distances, points, valid, strict=True):
    scores = jax.nn.sigmoid(cls.astype(jnp.float32)) * jax.nn.sigmoid(ctr.astype(jnp.float32))[:, None]
    scores = scores * mask[:, None].astype(jnp.float32)
    if 0 < nms_pre < scores.shape[0]:
      _, keep = jax.lax.top_k(jnp.max(scores, axis=1), nms_pre)
      scores, dist, pts = scores[keep], dist[keep], pts[keep]
    if oriented:
      level_boxes.append(decode_oriented(pts.astype(jnp.float32), dist.astype(jnp.float32)[:, :7]))
    else:
      level_boxes.append(decode_distances(pts.astype(jnp.float32), dist.astype(jnp.float32)[:, :6]))
    level_scores.append(scores)
  decoded = jnp.concatenate(level_boxes, axis=0)
  class_scores = jnp.concatenate(level_scores, axis=0)
  if oriented:
    iou_row = lambda i: oriented_iou_aligned(decoded[i], decoded, bev=True)
    boxes = decoded
  else:
    iou_row = lambda i: _corner_iou(decoded[i], decoded)
    boxes = corners_to_center_size(decoded)
  if multilabel:
    # Candidate p = (location p // K, class p % K). The boxes are the locations', so one step computes the IoU of
    # the kept location with the N locations once and repeats it over the classes (the labels keep it per class).
    num_classes = class_scores.shape[1]
    scores = class_scores.reshape(-1)
    labels = jnp.tile(jnp.arange(num_classes, dtype=jnp.int32), class_scores.shape[0])
    keep, keep_valid = _greedy_nms_with(lambda p: jnp.repeat(iou_row(p // num_classes), num_classes), scores,
                                        labels, iou_thr, max_outputs, scores > score_thr)
    location = keep // num_classes
  else:
    labels = jnp.argmax(class_scores, axis=1).astype(jnp.int32)
    scores = jnp.max(class_scores, axis=1)
    keep, keep_valid = _greedy_nms_with(iou_row, scores, labels, iou_thr, max_outputs, scores > score_thr)
    location = keep
  return {
      'boxes': jnp.where(keep_valid[:, None], boxes[location], 0.0),
      'scores': jnp.where(keep_valid, scores[keep], 0.0),
      'labels': jnp.where(keep_valid, labels[keep], 0),
      'valid': keep_valid,
  }


# ------------------------------------------------------------------ oriented boxes

# A corner lies inside a rectangle when it is at most this far (metres x metres, a cross product) outside an edge:
# corners on the boundary (identical or touching boxes) count as inside.
_INSIDE_EPS = 1e-9


def rotate_z(vectors: Array, yaw: Array) -> Array:
  """Rotates [..., 2+] vectors counter-clockwise by yaw [...] about +z (x, y only; further columns kept)."""
  c, s = jnp.cos(yaw), jnp.sin(yaw)
  x, y = vectors[..., 0], vectors[..., 1]
  return jnp.concatenate([jnp.stack([c * x - s * y, s * x + c * y], axis=-1), vectors[..., 2:]], axis=-1)


def bev_corners(boxes: Array) -> Array:
  """The bird's-eye rectangle of oriented boxes: [..., 7] -> [..., 4, 2] corners, counter-clockwise."""
  half = boxes[..., 3:5] / 2
  signs = jnp.asarray([[-1.0, -1.0], [1.0, -1.0], [1.0, 1.0], [-1.0, 1.0]], boxes.dtype)
  local = signs * half[..., None, :]
  return boxes[..., None, 0:2] + rotate_z(local, boxes[..., 6:7])


def _cross(a: Array, b: Array) -> Array:
  return a[..., 0] * b[..., 1] - a[..., 1] * b[..., 0]


def _inside(points: Array, polygon: Array) -> Array:
  """[..., P, 2] points inside the convex counter-clockwise [..., 4, 2] polygon (boundary included) -> [..., P]."""
  edges = jnp.roll(polygon, -1, axis=-2) - polygon                                  # [..., 4, 2]
  offsets = points[..., :, None, :] - polygon[..., None, :, :]                      # [..., P, 4, 2]
  return jnp.all(_cross(edges[..., None, :, :], offsets) >= -_INSIDE_EPS, axis=-1)


def convex_intersection_area(a: Array, b: Array) -> Array:
  """Area of the intersection of two convex quadrilaterals (counter-clockwise corners), differentiable.

  The intersection polygon's vertices are among the corners of each inside the other and the crossings of their
  edges (4 + 4 + 16 candidates, a fixed size, so the function is jittable and vmappable); the valid candidates are
  ordered by angle about their mean (the order carries no gradient) and the shoelace formula gives the area.
  Duplicated vertices (shared corners, touching edges) add zero-length edges and change nothing.

  Args:
    a, b: broadcastable [..., 4, 2] corners (e.g. `bev_corners`).

  Returns:
    [...] area >= 0 (0 for disjoint or touching rectangles).
  """
  a, b = jnp.broadcast_arrays(a, b)
  a_in_b = _inside(a, b)
  b_in_a = _inside(b, a)
  # Edge crossings: a_i + t (a_{i+1} - a_i) = b_j + u (b_{j+1} - b_j), t, u in [0, 1].
  da = (jnp.roll(a, -1, axis=-2) - a)[..., :, None, :]                              # [..., 4, 1, 2]
  db = (jnp.roll(b, -1, axis=-2) - b)[..., None, :, :]                              # [..., 1, 4, 2]
  gap = b[..., None, :, :] - a[..., :, None, :]                                    # [..., 4, 4, 2]
  den = _cross(da, db)
  parallel = jnp.abs(den) < 1e-12
  safe = jnp.where(parallel, 1.0, den)
  t = _cross(gap, db) / safe
  u = _cross(gap, da) / safe
  crossing = ~parallel & (t >= 0) & (t <= 1) & (u >= 0) & (u <= 1)
  crossings = a[..., :, None, :] + t[..., None] * da                                 # [..., 4, 4, 2]
  batch = a.shape[:-2]
  points = jnp.concatenate([a, b, jnp.reshape(crossings, batch + (16, 2))], axis=-2)  # [..., 24, 2]
  mask = jnp.concatenate([a_in_b, b_in_a, jnp.reshape(crossing, batch + (16,))], axis=-1)
  count = jnp.sum(mask, axis=-1, keepdims=True)
  centre = jnp.sum(jnp.where(mask[..., None], points, 0.0), axis=-2) / jnp.maximum(count, 1)
  rel = jax.lax.stop_gradient(points - centre[..., None, :])
  angle = jnp.where(mask, jnp.arctan2(rel[..., 1], rel[..., 0]), jnp.inf)
  order = jnp.argsort(angle, axis=-1)
  ordered = jnp.take_along_axis(points, order[..., None], axis=-2)
  ordered_mask = jnp.take_along_axis(mask, order, axis=-1)
  # Unused slots repeat the first vertex: their edges have zero length and the polygon stays closed.
  ordered = jnp.where(ordered_mask[..., None], ordered, ordered[..., :1, :])
  area = 0.5 * jnp.sum(_cross(ordered, jnp.roll(ordered, -1, axis=-2)), axis=-1)
  return jnp.where(count[..., 0] >= 3, jnp.maximum(area, 0.0), 0.0)


def _z_overlap(a: Array, b: Array) -> Array:
  low = jnp.maximum(a[..., 2] - a[..., 5] / 2, b[..., 2] - b[..., 5] / 2)
  high = jnp.minimum(a[..., 2] + a[..., 5] / 2, b[..., 2] + b[..., 5] / 2)
  return jnp.maximum(high - low, 0.0)


def oriented_iou_aligned(a: Array, b: Array, bev: bool = False) -> Array:
  """Element-wise IoU of oriented boxes: bird's-eye intersection area x z overlap / union volume.

  Args:
    a, b: broadcastable [..., 7] (cx, cy, cz, dx, dy, dz, yaw), gravity centres, metres and radians.
    bev: the bird's-eye IoU (areas only: what mmdetection3d's rotated NMS uses) instead of the 3D one.

  Returns:
    [...] IoU = overlap / max(union, 1e-6); differentiable in both boxes (touching boxes: 0).
  """
  area = convex_intersection_area(bev_corners(a), bev_corners(b))
  if bev:
    union = a[..., 3] * a[..., 4] + b[..., 3] * b[..., 4] - area
    return area / jnp.maximum(union, IOU_EPS)
  overlap = area * _z_overlap(a, b)
  union = jnp.prod(a[..., 3:6], axis=-1) + jnp.prod(b[..., 3:6], axis=-1) - overlap
  return overlap / jnp.maximum(union, IOU_EPS)


def oriented_iou(a: Array, b: Array, bev: bool = False) -> Array:
  """Pairwise oriented IoU: a [N, 7], b [M, 7] -> [N, M] (see `oriented_iou_aligned`)."""
  return oriented_iou_aligned(a[:, None, :], b[None, :, :], bev)


def oriented_nms(boxes: Array, scores: Array, labels: Array, iou_threshold: float | Array, max_outputs: int,
                 candidates: Array | None = None, bev: bool = True) -> tuple[Array, Array]:
  """`nms` for oriented boxes [N, 7]: greedy and class-aware, suppressing when the oriented IoU > threshold.

  `bev=True` (the default) suppresses by the bird's-eye IoU, as mmdetection3d's rotated NMS
  (`box3d_multiclass_nms` with `use_rotate_nms`); False by the 3D IoU. Same cost, order and outputs as `nms`
  (each step computes one box's IoU with all N).
  """
  boxes = jnp.asarray(boxes, jnp.float32)
  return _greedy_nms_with(lambda best: oriented_iou_aligned(boxes[best], boxes, bev), scores, labels,
                          iou_threshold, max_outputs, candidates)


def decode_oriented(points: Array, predictions: Array) -> Array:
  """Face distances in the box's own frame + yaw at locations -> oriented boxes (the original's oriented
  `_bbox_pred_to_bbox`, in this module's yaw convention).

  Args:
    points: [N, 3] world metres.
    predictions: [N, 7] (dx_min, dx_max, dy_min, dy_max, dz_min, dz_max, yaw): distances from the point to the
      faces of its box along the box's own axes, metres, and the box's yaw.

  Returns:
    [N, 7] (cx, cy, cz, dx, dy, dz, yaw): centre = point + R(yaw) ((d+ - d-) / 2), sizes d- + d+.
  """
  low, high = predictions[..., 0:6:2], predictions[..., 1:6:2]
  yaw = predictions[..., 6]
  centre = points + rotate_z((high - low) / 2, yaw)
  return jnp.concatenate([centre, low + high, yaw[..., None]], axis=-1)
