"""Box encodings, IoU, class-aware NMS and decoding against closed forms and a plain-python greedy NMS."""

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from nerfdet_jax import boxes


def _box(center, size):
  return np.array(list(center) + list(size), np.float32)


def test_corners_round_trip_and_extra_columns():
  rng = np.random.default_rng(0)
  centre_size = np.concatenate([rng.normal(size=(20, 3)), rng.uniform(0.1, 3, size=(20, 3)),
                                rng.uniform(-3, 3, size=(20, 1))], axis=1).astype(np.float32)
  corners = np.asarray(boxes.center_size_to_corners(centre_size))
  np.testing.assert_allclose(corners[:, :3], centre_size[:, :3] - centre_size[:, 3:6] / 2, atol=1e-6)
  np.testing.assert_allclose(corners[:, 3:6], centre_size[:, :3] + centre_size[:, 3:6] / 2, atol=1e-6)
  np.testing.assert_array_equal(corners[:, 6], centre_size[:, 6])  # a yaw column passes through
  np.testing.assert_allclose(boxes.corners_to_center_size(corners), centre_size, atol=1e-6)


def test_iou_closed_forms():
  unit = _box((0, 0, 0), (2, 2, 2))
  cases = [
      (unit, unit, 1.0),                                   # identical
      (unit, _box((5, 0, 0), (2, 2, 2)), 0.0),             # disjoint
      (unit, _box((2, 0, 0), (2, 2, 2)), 0.0),             # touching faces
      (unit, _box((0, 0, 0), (4, 4, 4)), 8.0 / 64.0),      # nested
      (unit, _box((1, 0, 0), (2, 2, 2)), 4.0 / 12.0),      # half overlap in x: 4 / (8 + 8 - 4)
      (unit, _box((1, 1, 0.5), (2, 2, 1)), 1.0 / 11.0),    # overlap 1 x 1 x 1, union 8 + 4 - 1
      (_box((0, 0, 0), (0, 0, 0)), _box((0, 0, 0), (0, 0, 0)), 0.0),  # degenerate: 0 / max(0, 1e-6)
  ]
  a = np.stack([c[0] for c in cases])
  b = np.stack([c[1] for c in cases])
  iou = np.asarray(boxes.axis_aligned_iou(a, b))
  np.testing.assert_allclose(np.diag(iou), [c[2] for c in cases], rtol=1e-6, atol=1e-7)


def _numpy_iou(a, b):
  out = np.zeros((len(a), len(b)))
  for i, box_a in enumerate(a.astype(np.float64)):
    for j, box_b in enumerate(b.astype(np.float64)):
      low = np.maximum(box_a[:3] - box_a[3:6] / 2, box_b[:3] - box_b[3:6] / 2)
      high = np.minimum(box_a[:3] + box_a[3:6] / 2, box_b[:3] + box_b[3:6] / 2)
      overlap = np.prod(np.clip(high - low, 0, None))
      out[i, j] = overlap / max(np.prod(box_a[3:6]) + np.prod(box_b[3:6]) - overlap, 1e-6)
  return out


def test_iou_matches_loop_and_is_symmetric():
  rng = np.random.default_rng(1)
  a = np.concatenate([rng.uniform(-1, 1, (15, 3)), rng.uniform(0.2, 2, (15, 3))], 1).astype(np.float32)
  b = np.concatenate([rng.uniform(-1, 1, (11, 3)), rng.uniform(0.2, 2, (11, 3))], 1).astype(np.float32)
  iou = np.asarray(jax.jit(boxes.axis_aligned_iou)(a, b))
  np.testing.assert_allclose(iou, _numpy_iou(a, b), atol=2e-6)
  np.testing.assert_allclose(iou, np.asarray(boxes.axis_aligned_iou(b, a)).T, atol=1e-7)
  assert 0 < (iou > 0).mean() < 1


def _reference_nms(box_array, scores, labels, threshold, max_outputs, candidates=None):
  """Plain-python greedy class-aware NMS: best score first (lower index on ties), suppress IoU > threshold."""
  iou = np.asarray(boxes.axis_aligned_iou(box_array, box_array))
  candidates = np.ones(len(scores), bool) if candidates is None else candidates
  alive = candidates.copy()
  kept = []
  for i in sorted(range(len(scores)), key=lambda i: (-scores[i], i)):
    if not alive[i]:
      continue
    kept.append(i)
    alive[i] = False
    if len(kept) == max_outputs:
      break
    for j in range(len(scores)):
      if alive[j] and labels[j] == labels[i] and iou[i, j] > threshold:
        alive[j] = False
  return kept


def _run_nms(box_array, scores, labels, threshold, max_outputs, candidates=None):
  fn = jax.jit(boxes.nms, static_argnums=4)
  indices, valid = fn(jnp.asarray(box_array), jnp.asarray(scores), jnp.asarray(labels), threshold, max_outputs,
                      None if candidates is None else jnp.asarray(candidates))
  indices, valid = np.asarray(indices), np.asarray(valid)
  assert indices.dtype == np.int32 and indices.shape == valid.shape == (max_outputs,)
  num_valid = int(valid.sum())
  assert valid[:num_valid].all() and not valid[num_valid:].any()  # kept boxes fill a prefix
  assert (indices[num_valid:] == 0).all()
  return list(indices[:num_valid])


def test_nms_hand_made_clusters_classes_and_ties():
  box_array = np.stack([
      _box((0, 0, 0), (1, 1, 1)),        # 0: cluster A, label 0
      _box((0.1, 0, 0), (1, 1, 1)),      # 1: cluster A, label 0, IoU 0.82 with 0
      _box((0.05, 0, 0), (1, 1, 1)),     # 2: cluster A, label 1 (another class: survives)
      _box((5, 5, 5), (1, 1, 1)),        # 3: cluster B, label 0
      _box((5, 5, 5), (1, 1, 1)),        # 4: identical to 3, equal score: the lower index (3) wins
      _box((5.0, 5.0, 6.5), (1, 1, 4)),  # 5: contains 3 and is 4x its volume: IoU exactly 0.25, kept at 0.25
  ])
  scores = np.array([0.9, 0.95, 0.5, 0.7, 0.7, 0.6], np.float32)
  labels = np.array([0, 0, 1, 0, 0, 0], np.int32)
  assert float(boxes.axis_aligned_iou(box_array[3:4], box_array[5:6])[0, 0]) == 0.25
  assert _run_nms(box_array, scores, labels, 0.25, 6) == [1, 3, 5, 2]
  assert _run_nms(box_array, scores, labels, 0.2, 6) == [1, 3, 2]  # now 5 goes
  # Max outputs smaller than the survivors: the best ones, in score order.
  assert _run_nms(box_array, scores, labels, 0.25, 2) == [1, 3]
  # Candidates: excluded boxes neither survive nor suppress (0 survives once 1 is excluded).
  candidates = np.array([True, False, True, True, True, True])
  assert _run_nms(box_array, scores, labels, 0.25, 6, candidates) == [0, 3, 5, 2]


def test_nms_iou_exactly_at_threshold_is_kept():
  # A unit cube and a 1 x 1 x 4 box sharing it: IoU = 1 / 4 exactly.
  box_array = np.stack([_box((0.5, 0.5, 0.5), (1, 1, 1)), _box((0.5, 0.5, 2.0), (1, 1, 4))])
  scores = np.array([0.3, 0.9], np.float32)
  labels = np.zeros(2, np.int32)
  assert float(boxes.axis_aligned_iou(box_array[:1], box_array[1:])[0, 0]) == 0.25
  assert _run_nms(box_array, scores, labels, 0.25, 4) == [1, 0]
  assert _run_nms(box_array, scores, labels, np.float32(0.2499), 4) == [1]


def test_nms_matches_python_greedy_on_random_clusters():
  rng = np.random.default_rng(2)
  num = 400
  centres = rng.uniform(-3, 3, (12, 3))[rng.integers(0, 12, num)] + rng.normal(0, 0.15, (num, 3))
  box_array = np.concatenate([centres, rng.uniform(0.3, 1.2, (num, 3))], 1).astype(np.float32)
  scores = np.round(rng.uniform(0, 1, num), 2).astype(np.float32)  # many exact ties
  labels = rng.integers(0, 4, num).astype(np.int32)
  for threshold, max_outputs in [(0.25, 400), (0.5, 400), (0.25, 7), (0.0, 50)]:
    expected = _reference_nms(box_array, scores, labels, threshold, max_outputs)
    assert _run_nms(box_array, scores, labels, threshold, max_outputs) == expected
  candidates = rng.uniform(size=num) > 0.3
  expected = _reference_nms(box_array, scores, labels, 0.25, 400, candidates)
  assert _run_nms(box_array, scores, labels, 0.25, 400, candidates) == expected
  assert 20 < len(expected) < 250


def test_nms_no_candidates():
  box_array = np.stack([_box((0, 0, 0), (1, 1, 1))] * 3)
  indices, valid = boxes.nms(box_array, np.ones(3, np.float32), np.zeros(3, np.int32), 0.25, 5,
                             np.zeros(3, bool))
  assert not np.asarray(valid).any() and (np.asarray(indices) == 0).all()


def test_decode_distances():
  points = np.array([[1.0, 2.0, 3.0]], np.float32)
  distances = np.array([[0.1, 0.2, 0.3, 0.4, 0.5, 0.6]], np.float32)
  np.testing.assert_allclose(boxes.decode_distances(points, distances), [[0.9, 1.7, 2.5, 1.2, 2.4, 3.6]],
                             atol=1e-6)


def _sigmoid(x):
  return 1.0 / (1.0 + np.exp(-np.asarray(x, np.float64)))


def _two_level_case():
  # Level 0: four locations, two classes. Unit boxes unless stated.
  points0 = np.array([[0, 0, 0], [3, 0, 0], [5, 5, 5], [10, 0, 0]], np.float32)
  dist0 = np.full((4, 6), 0.5, np.float32)
  dist0[2] = [0.1, 0.2, 0.3, 0.4, 0.5, 0.6]
  cls0 = np.array([[2, -1], [1, -2], [-1, 3], [4, 0]], np.float32)
  ctr0 = np.zeros(4, np.float32)
  valid0 = np.array([True, True, True, False])        # location 3 would be the best one
  # Level 1: a class-0 duplicate of level-0 location 0 (suppressed) and a class-1 box on top of it (kept).
  points1 = np.array([[0.05, 0, 0], [0, 0, 0]], np.float32)
  dist1 = np.full((2, 6), 0.5, np.float32)
  cls1 = np.array([[1.5, -3], [-3, 1]], np.float32)
  ctr1 = np.array([0.0, 1.0], np.float32)
  valid1 = np.array([True, True])
  return ([cls0, cls1], [ctr0, ctr1], [dist0, dist1], [points0, points1], [valid0, valid1])


def _decode(case, **kwargs):
  fn = jax.jit(functools.partial(boxes.decode_detections, **kwargs))
  out = jax.tree.map(np.asarray, fn(*case))
  assert out['boxes'].shape == (kwargs['max_outputs'], 6) and out['labels'].dtype == np.int32
  return out


def test_decode_detections_two_levels():
  case = _two_level_case()
  s = _sigmoid
  score_q1 = s(1) * s(1)           # level 1 location 1, class 1
  score_p2 = s(3) * 0.5            # level 0 location 2, class 1
  score_p0 = s(2) * 0.5            # level 0 location 0, class 0
  score_p1 = s(1) * 0.5            # level 0 location 1, class 0: dropped by nms_pre=2
  out = _decode(case, nms_pre=2, score_thr=0.01, iou_thr=0.25, max_outputs=5)
  np.testing.assert_array_equal(out['valid'], [True, True, True, False, False])
  np.testing.assert_allclose(out['scores'], [score_q1, score_p2, score_p0, 0, 0], rtol=1e-6)
  np.testing.assert_array_equal(out['labels'], [1, 1, 0, 0, 0])
  np.testing.assert_allclose(out['boxes'][:3], [[0, 0, 0, 1, 1, 1], [5.05, 5.05, 5.05, 0.3, 0.7, 1.1],
                                                [0, 0, 0, 1, 1, 1]], atol=1e-6)
  np.testing.assert_array_equal(out['boxes'][3:], 0)
  # No pre-NMS cap: the class-0 location at x = 3 appears after the others.
  out = _decode(case, nms_pre=0, score_thr=0.01, iou_thr=0.25, max_outputs=5)
  np.testing.assert_allclose(out['scores'], [score_q1, score_p2, score_p0, score_p1, 0], rtol=1e-6)
  # Score threshold: only the two best remain.
  out = _decode(case, nms_pre=2, score_thr=0.45, iou_thr=0.25, max_outputs=5)
  np.testing.assert_array_equal(out['valid'], [True, True, False, False, False])
  # The valid mask zeroes scores: with location 3 valid it wins (sigmoid(4) / 2 = 0.49).
  cls, ctr, dist, pts, valid = case
  out = _decode((cls, ctr, dist, pts, [np.ones(4, bool), valid[1]]), nms_pre=2, score_thr=0.01, iou_thr=0.25,
                max_outputs=5)
  np.testing.assert_allclose(out['scores'][:2], [score_q1, s(4) * 0.5], rtol=1e-6)
  np.testing.assert_allclose(out['boxes'][1], [10, 0, 0, 1, 1, 1], atol=1e-6)
  # Without the top-k the IoU 0.9 same-class duplicate is still suppressed at a looser threshold.
  out = _decode(case, nms_pre=0, score_thr=0.01, iou_thr=0.95, max_outputs=6)
  assert int(out['valid'].sum()) == 5


@pytest.mark.parametrize('max_outputs', [1, 3])
def test_decode_detections_cap(max_outputs):
  out = _decode(_two_level_case(), nms_pre=2, score_thr=0.01, iou_thr=0.25, max_outputs=max_outputs)
  assert out['valid'].all()
  np.testing.assert_array_equal(out['labels'], [1, 1, 0][:max_outputs])
