"""Oriented boxes: rotated IoU against an independent polygon clip, its gradient, rotated NMS, decoding."""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax.test_util import check_grads

from nerfdet_jax import boxes as boxes_lib
from tests import helpers


# ------------------------------------------------------------------ an independent computation, plain python


def _rectangle(box):
  cx, cy, _, dx, dy, _, yaw = [float(v) for v in box]
  c, s = math.cos(yaw), math.sin(yaw)
  local = [(-dx / 2, -dy / 2), (dx / 2, -dy / 2), (dx / 2, dy / 2), (-dx / 2, dy / 2)]
  return [(cx + c * x - s * y, cy + s * x + c * y) for x, y in local]


def _clip(subject, clipper):
  """Sutherland-Hodgman: the part of polygon `subject` inside the convex counter-clockwise `clipper`."""
  output = list(subject)
  for i in range(len(clipper)):
    (x1, y1), (x2, y2) = clipper[i], clipper[(i + 1) % len(clipper)]
    side = lambda p: (x2 - x1) * (p[1] - y1) - (y2 - y1) * (p[0] - x1)
    current, output = output, []
    for j in range(len(current)):
      p, q = current[j], current[(j + 1) % len(current)]
      sp, sq = side(p), side(q)
      if sp >= 0:
        output.append(p)
      if (sp >= 0) != (sq >= 0):
        f = sp / (sp - sq)
        output.append((p[0] + f * (q[0] - p[0]), p[1] + f * (q[1] - p[1])))
    if not output:
      return []
  return output


def _area(polygon):
  return 0.5 * abs(sum(polygon[i][0] * polygon[(i + 1) % len(polygon)][1]
                       - polygon[(i + 1) % len(polygon)][0] * polygon[i][1] for i in range(len(polygon))))


def _iou_reference(a, b, bev=False):
  clipped = _clip(_rectangle(a), _rectangle(b))
  inter = _area(clipped) if len(clipped) >= 3 else 0.0
  if bev:
    return inter / max(a[3] * a[4] + b[3] * b[4] - inter, 1e-6)
  z = max(0.0, min(a[2] + a[5] / 2, b[2] + b[5] / 2) - max(a[2] - a[5] / 2, b[2] - b[5] / 2))
  overlap = inter * z
  return overlap / max(a[3] * a[4] * a[5] + b[3] * b[4] * b[5] - overlap, 1e-6)


def _random_boxes(rng, n, spread=1.0):
  centre = rng.uniform(-spread, spread, (n, 3))
  size = rng.uniform(0.3, 2.0, (n, 3))
  yaw = rng.uniform(-math.pi, math.pi, (n, 1))
  return np.concatenate([centre, size, yaw], axis=1).astype(np.float32)


# ------------------------------------------------------------------ IoU


def test_bev_corners_counter_clockwise_and_yaw_convention():
  box = np.array([1.0, 2.0, 0.5, 4.0, 2.0, 1.0, math.pi / 2], np.float32)
  corners = np.asarray(boxes_lib.bev_corners(box))
  # Turned by +90 degrees the dx (4 m) axis points along +y.
  np.testing.assert_allclose(corners, [[2, 0], [2, 4], [0, 4], [0, 0]], atol=1e-6)
  signed = 0.5 * sum(corners[i, 0] * corners[(i + 1) % 4, 1] - corners[(i + 1) % 4, 0] * corners[i, 1]
                     for i in range(4))
  assert signed > 0


# Jitted as the losses and the evaluation run them: op by op, one call dispatches (and compiles) hundreds of small
# ops, and the finite-difference check calls it many times.
_oriented_iou = jax.jit(boxes_lib.oriented_iou, static_argnames='bev')
_oriented_iou_aligned = jax.jit(boxes_lib.oriented_iou_aligned, static_argnames='bev')


def test_oriented_iou_with_zero_yaw_is_the_axis_aligned_iou():
  rng = np.random.default_rng(0)
  a, b = _random_boxes(rng, 40), _random_boxes(rng, 30)
  a[:, 6] = 0
  b[:, 6] = 0
  np.testing.assert_allclose(_oriented_iou(a, b), boxes_lib.axis_aligned_iou(a[:, :6], b[:, :6]),
                             atol=2e-6)


def test_oriented_iou_against_polygon_clipping():
  rng = np.random.default_rng(1)
  a, b = _random_boxes(rng, 25), _random_boxes(rng, 20)
  got3d = np.asarray(_oriented_iou(a, b))
  gotbev = np.asarray(_oriented_iou(a, b, bev=True))
  want3d = np.array([[_iou_reference(x, y) for y in b] for x in a])
  wantbev = np.array([[_iou_reference(x, y, bev=True) for y in b] for x in a])
  assert np.sum(want3d > 0.05) > 40          # many overlapping pairs, not only zeros
  np.testing.assert_allclose(got3d, want3d, atol=2e-5)
  np.testing.assert_allclose(gotbev, wantbev, atol=2e-5)


@pytest.mark.parametrize('name, a, b, want', [
    ('identical', [0, 0, 0, 2, 1, 1, 0.3], [0, 0, 0, 2, 1, 1, 0.3], 1.0),
    ('turned 90 degrees, sizes swapped', [1, 1, 0, 3, 1, 2, 0.2], [1, 1, 0, 1, 3, 2, 0.2 + math.pi / 2], 1.0),
    ('turned 180 degrees', [0, 0, 0, 3, 1, 2, 0.7], [0, 0, 0, 3, 1, 2, 0.7 + math.pi], 1.0),
    ('nested', [0, 0, 0, 4, 4, 2, 0.4], [0.3, -0.2, 0, 1, 2, 1, 1.1], (1 * 2 * 1) / (4 * 4 * 2)),
    ('touching corners', [0, 0, 0, 2, 2, 2, 0], [2, 2, 0, 2, 2, 2, 0], 0.0),
    ('touching a turned face', [0, 0, 0, 2, 2, 1, math.pi / 4], [math.sqrt(2) + 1, 0, 0, 2, 2, 1, 0], 0.0),
    ('disjoint', [0, 0, 0, 1, 1, 1, 0.5], [5, 0, 0, 1, 1, 1, -0.5], 0.0),
    # A 2 m square and the same square turned 45 degrees: a regular octagon of area 8 (sqrt(2) - 1).
    ('square turned 45 degrees', [0, 0, 0, 2, 2, 1, 0], [0, 0, 0, 2, 2, 1, math.pi / 4],
     8 * (math.sqrt(2) - 1) / (8 - 8 * (math.sqrt(2) - 1))),
    ('stacked, no z overlap', [0, 0, 0, 1, 1, 1, 0.3], [0, 0, 1, 1, 1, 1, 0.3], 0.0),
])
def test_oriented_iou_hand_made_cases(name, a, b, want):
  a, b = np.asarray(a, np.float32), np.asarray(b, np.float32)
  got = float(_oriented_iou_aligned(a, b))
  assert got == pytest.approx(want, abs=2e-5), name
  assert float(_oriented_iou_aligned(b, a)) == pytest.approx(want, abs=2e-5), name
  assert _iou_reference(a, b) == pytest.approx(want, abs=1e-6), name


def test_oriented_iou_gradient_by_finite_differences():
  rng = np.random.default_rng(2)
  checked = 0
  f = _oriented_iou_aligned
  for a, b in zip(_random_boxes(rng, 40, 0.4), _random_boxes(rng, 40, 0.4)):
    iou = _iou_reference(a, b)
    if not 0.1 < iou < 0.9:
      continue
    check_grads(f, (jnp.asarray(a, jnp.float32), jnp.asarray(b, jnp.float32)), order=1, modes=('rev',),
                eps=1e-3, atol=2e-2, rtol=2e-2)
    grad = jax.grad(f, argnums=(0, 1))(a, b)
    assert all(np.all(np.isfinite(g)) for g in grad)
    checked += 1
  assert checked >= 5
  # Finite and zero where the boxes do not meet; finite for identical boxes.
  far = jax.grad(lambda x: _oriented_iou_aligned(x, jnp.asarray([5.0, 0, 0, 1, 1, 1, 0.2])))(
      jnp.asarray([0.0, 0, 0, 1, 1, 1, 0.4]))
  np.testing.assert_array_equal(far, 0.0)
  same = jnp.asarray([0.0, 0, 0, 2, 1, 1, 0.3])
  assert np.all(np.isfinite(jax.grad(lambda x: _oriented_iou_aligned(x, same))(same)))


# ------------------------------------------------------------------ NMS


def _greedy_reference(boxes, scores, labels, threshold, bev):
  order = sorted(range(len(scores)), key=lambda i: (-scores[i], i))
  kept, removed = [], set()
  for i in order:
    if i in removed:
      continue
    kept.append(i)
    for j in order:
      if j != i and j not in removed and labels[j] == labels[i] and _iou_reference(boxes[i], boxes[j], bev) > threshold:
        removed.add(j)
  return kept


@pytest.mark.parametrize('bev', [True, False])
def test_oriented_nms_against_plain_python_greedy(bev):
  rng = np.random.default_rng(3)
  boxes = _random_boxes(rng, 60, 1.5)
  scores = rng.uniform(size=60).astype(np.float32)
  labels = rng.integers(0, 3, 60).astype(np.int32)
  indices, valid = jax.jit(lambda b, s, l: boxes_lib.oriented_nms(b, s, l, 0.25, 60, bev=bev))(boxes, scores, labels)
  got = [int(i) for i, v in zip(indices, valid) if v]
  want = _greedy_reference(boxes, scores, labels, 0.25, bev)
  assert 5 < len(want) < 60
  assert got == want
  # A fixed output size: the first slots, then padding.
  indices, valid = boxes_lib.oriented_nms(boxes, scores, labels, 0.25, 4, bev=bev)
  assert [int(i) for i in indices] == want[:4] and bool(np.all(valid))


def test_oriented_nms_with_zero_yaw_is_the_axis_aligned_nms():
  rng = np.random.default_rng(4)
  boxes = _random_boxes(rng, 50, 1.0)
  boxes[:, 6] = 0
  scores = rng.uniform(size=50).astype(np.float32)
  labels = rng.integers(0, 2, 50).astype(np.int32)
  got = boxes_lib.oriented_nms(boxes, scores, labels, 0.25, 50, bev=False)
  want = boxes_lib.nms(boxes[:, :6], scores, labels, 0.25, 50)
  np.testing.assert_array_equal(got[1], want[1])
  np.testing.assert_array_equal(np.where(got[1], got[0], -1), np.where(want[1], want[0], -1))


# ------------------------------------------------------------------ decoding


def _bbox_pred_to_bbox_original(points, bbox_pred):
  """The original's oriented `_bbox_pred_to_bbox`, line by line, in its own (0.x) yaw."""
  shift = np.stack(((bbox_pred[:, 1] - bbox_pred[:, 0]) / 2, (bbox_pred[:, 3] - bbox_pred[:, 2]) / 2,
                    (bbox_pred[:, 5] - bbox_pred[:, 4]) / 2), axis=-1).reshape(-1, 1, 3)
  shift = helpers.rotation_3d_in_axis_z_old(shift, bbox_pred[:, 6])[:, 0, :]
  center = points + shift
  size = np.stack((bbox_pred[:, 0] + bbox_pred[:, 1], bbox_pred[:, 2] + bbox_pred[:, 3],
                   bbox_pred[:, 4] + bbox_pred[:, 5]), axis=-1)
  return np.concatenate((center, size, bbox_pred[:, 6:7]), axis=-1)


def test_decode_oriented_against_the_original_with_its_yaw_negated():
  rng = np.random.default_rng(5)
  points = rng.uniform(-2, 2, (30, 3))
  pred = np.concatenate([rng.uniform(0.1, 1.5, (30, 6)), rng.uniform(-3, 3, (30, 1))], axis=1)
  want = _bbox_pred_to_bbox_original(points, pred * np.array([1, 1, 1, 1, 1, 1, -1.0]))
  want[:, 6] *= -1
  got = boxes_lib.decode_oriented(jnp.asarray(points, jnp.float32), jnp.asarray(pred, jnp.float32))
  np.testing.assert_allclose(got, want, atol=1e-5)
  # Each point lies inside its decoded box, at the predicted distances from the faces in the box's frame.
  local = np.asarray(boxes_lib.rotate_z(jnp.asarray(points - np.asarray(got)[:, :3], jnp.float32), -got[:, 6]))
  np.testing.assert_allclose(local[:, :3] + np.asarray(got)[:, 3:6] / 2, pred[:, 0:6:2], atol=1e-5)


def test_convex_intersection_area_vmaps_and_jits():
  rng = np.random.default_rng(6)
  a, b = _random_boxes(rng, 8), _random_boxes(rng, 8)
  one_by_one = [float(boxes_lib.oriented_iou_aligned(x, y)) for x, y in zip(a, b)]
  batched = jax.jit(jax.vmap(boxes_lib.oriented_iou_aligned))(a, b)
  np.testing.assert_allclose(batched, one_by_one, atol=1e-6)
  assert batched.shape == (8,)


def test_multilabel_decoding_against_per_class_nms():
  """multilabel=True: every (location, class) score is a candidate, NMS is per class (mmdetection3d's
  box3d_multiclass_nms): a plain-python per-class greedy reference over the same decoded boxes."""
  rng = np.random.default_rng(8)
  n, k = 40, 3
  points = rng.uniform(-1.5, 1.5, (n, 3)).astype(np.float32)
  pred = np.concatenate([rng.uniform(0.2, 0.8, (n, 6)), rng.uniform(-3, 3, (n, 1))], 1).astype(np.float32)
  cls = rng.normal(0, 2, (n, k)).astype(np.float32)
  ctr = rng.normal(0, 1, (n,)).astype(np.float32)
  out = boxes_lib.decode_detections([cls], [ctr], [pred], [points], [np.ones(n, bool)], nms_pre=0, score_thr=0.05,
                                    iou_thr=0.25, max_outputs=n * k, oriented=True, multilabel=True)
  decoded = np.asarray(boxes_lib.decode_oriented(jnp.asarray(points), jnp.asarray(pred)))
  scores = 1 / (1 + np.exp(-cls)) * (1 / (1 + np.exp(-ctr)))[:, None]
  kept = []
  for c in range(k):
    idx = [i for i in range(n) if scores[i, c] > 0.05]
    for i in _greedy_reference(decoded[idx], scores[idx, c], [0] * len(idx), 0.25, True):
      kept.append((scores[idx[i], c], c, idx[i]))
  kept.sort(key=lambda x: -x[0])
  valid = np.asarray(out['valid'])
  assert valid.sum() == len(kept) > n // 2
  np.testing.assert_allclose(np.asarray(out['scores'])[valid], [x[0] for x in kept], rtol=1e-5)
  np.testing.assert_array_equal(np.asarray(out['labels'])[valid], [x[1] for x in kept])
  np.testing.assert_allclose(np.asarray(out['boxes'])[valid], decoded[[x[2] for x in kept]], atol=1e-5)
  # Some location is kept under two classes: what the best-class decoding cannot give.
  assert len({x[2] for x in kept}) < len(kept)
