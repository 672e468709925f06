"""Loss terms against hand formulas, normalisers on hand-made scenes, gradients, n_pos averaged over devices."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax.sharding import PartitionSpec as P
from jax.test_util import check_grads

from nerfdet_jax import losses


def _sigmoid(x):
  return 1.0 / (1.0 + np.exp(-np.asarray(x, np.float64)))


def _focal_formula(logits, labels, alpha=0.25, gamma=2.0):
  p = _sigmoid(logits)
  onehot = labels[:, None] == np.arange(logits.shape[1])[None]
  positive = -alpha * (1 - p) ** gamma * np.log(p)
  negative = -(1 - alpha) * p ** gamma * np.log(1 - p)
  return np.where(onehot, positive, negative)


def _bce_formula(x, t):
  p = _sigmoid(x)
  return -(t * np.log(p) + (1 - t) * np.log(1 - p))


def test_focal_loss_hand_formula_and_background():
  rng = np.random.default_rng(0)
  logits = rng.normal(0, 3, (7, 4)).astype(np.float32)
  labels = np.array([0, 3, -1, 2, -1, 1, 0])
  out = np.asarray(losses.sigmoid_focal_loss(logits, labels))
  np.testing.assert_allclose(out, _focal_formula(logits, labels), rtol=1e-5, atol=1e-7)
  # Label -1 is all-negative: the same as a label that matches no class.
  np.testing.assert_allclose(out[2], _focal_formula(logits[2:3], np.array([99]))[0], rtol=1e-5)
  # Other alpha / gamma and per-location weights.
  weights = rng.uniform(0, 2, 7).astype(np.float32)
  out = np.asarray(losses.focal_loss(logits, labels, alpha=0.4, gamma=1.5, weights=weights))
  np.testing.assert_allclose(out, _focal_formula(logits, labels, 0.4, 1.5) * weights[:, None], rtol=1e-5,
                             atol=1e-7)
  # Confident mistakes stay finite (log_sigmoid, no log(0)); the gradient too.
  extreme = np.array([[60.0, -60.0]], np.float32)
  value = losses.sigmoid_focal_loss(extreme, np.array([1]))
  np.testing.assert_allclose(value, [[0.75 * 60.0, 0.25 * 60.0]], rtol=1e-5)
  grad = jax.grad(lambda x: losses.sigmoid_focal_loss(x, jnp.array([1])).sum())(jnp.asarray(extreme))
  assert np.isfinite(grad).all()


def test_centerness_bce_hand_formula():
  x = np.array([-30.0, -2.0, 0.0, 0.5, 3.0, 40.0], np.float32)
  t = np.array([0.1, 0.0, 0.5, 1.0, 0.7, 0.9], np.float32)
  expected = np.array([_bce_formula(xi, ti) if abs(xi) < 20 else max(xi, 0) - xi * ti for xi, ti in zip(x, t)])
  np.testing.assert_allclose(losses.centerness_loss(x, t), expected, rtol=1e-5)


def _corners(low, high):
  return np.array(list(low) + list(high), np.float32)


def test_iou_loss_closed_forms():
  unit = _corners((0, 0, 0), (1, 1, 1))
  pairs = [
      (unit, unit, 0.0),
      (unit, _corners((2, 0, 0), (3, 1, 1)), 1.0),           # disjoint
      (unit, _corners((1, 0, 0), (2, 1, 1)), 1.0),           # touching
      (unit, _corners((0.5, 0, 0), (1.5, 1, 1)), 1 - 0.5 / 1.5),
      (_corners((0, 0, 0), (2, 2, 2)), unit, 1 - 1 / 8),     # nested
      (_corners((0, 0, 0), (0, 0, 0)), unit, 1.0),           # degenerate prediction
  ]
  pred = np.stack([p[0] for p in pairs])
  target = np.stack([p[1] for p in pairs])
  np.testing.assert_allclose(losses.axis_aligned_iou_loss(pred, target), [p[2] for p in pairs], atol=1e-6)


def test_iou_loss_gradients():
  target = jnp.asarray(_corners((0, 0, 0), (1, 1, 1)))[None]

  def loss_of_x1(x1):
    pred = jnp.stack([0.0, 0.0, 0.0, x1, 1.0, 1.0])[None]
    return losses.axis_aligned_iou_loss(pred, target)[0]

  # Inside the target IoU = x1 (slope -1); beyond it IoU = 1 / x1 (slope 1 / x1^2).
  np.testing.assert_allclose(jax.grad(loss_of_x1)(0.5), -1.0, rtol=1e-5)
  np.testing.assert_allclose(jax.grad(loss_of_x1)(2.0), 0.25, rtol=1e-5)
  # Finite differences on a generic partial overlap (away from the kinks of min / max).
  pred = jnp.asarray(_corners((0.2, -0.3, 0.1), (1.4, 0.8, 0.7)))[None]
  check_grads(lambda p, t: losses.axis_aligned_iou_loss(p, t).sum(), (pred, target + 0.05), order=1,
              modes=('rev',), eps=1e-3, atol=5e-3, rtol=5e-3)
  # Finite (zero or not) for disjoint, touching and degenerate boxes, in both arguments.
  cases = np.stack([_corners((2, 2, 2), (3, 3, 3)), _corners((1, 0, 0), (2, 1, 1)),
                    _corners((0.5,) * 3, (0.5,) * 3),
                    _corners((0, 0, 0), (1, 1, 1))])
  grads = jax.grad(lambda p, t: losses.axis_aligned_iou_loss(p, t).sum(), argnums=(0, 1))(
      jnp.asarray(cases), jnp.broadcast_to(target, cases.shape))
  assert all(np.isfinite(g).all() for g in grads)
  degenerate = jnp.zeros((1, 6))
  grads = jax.grad(lambda p, t: losses.axis_aligned_iou_loss(p, t).sum(), argnums=(0, 1))(degenerate, degenerate)
  assert all(np.isfinite(g).all() for g in grads)


def _hand_scene():
  """Six locations, two classes: positives 0 and 2; location 3 is labelled but invalid."""
  rng = np.random.default_rng(1)
  cls_logits = rng.normal(0, 2, (6, 2)).astype(np.float32)
  ctr_logits = rng.normal(0, 1, 6).astype(np.float32)
  points = rng.normal(0, 1, (6, 3)).astype(np.float32)
  distances = rng.uniform(0.2, 1.0, (6, 6)).astype(np.float32)
  box_targets = np.concatenate([points - rng.uniform(0.2, 1.0, (6, 3)), points + rng.uniform(0.2, 1.0, (6, 3))],
                               1).astype(np.float32)
  targets = {'labels': np.array([0, -1, 1, 0, -1, -1], np.int32),
             'centerness': np.array([0.8, 0, 0.3, 0.6, 0, 0], np.float32),
             'box_targets': box_targets}
  valid = np.array([True, True, True, False, True, False])
  return cls_logits, ctr_logits, distances, points, targets, valid


def _numpy_iou_corners(a, b):
  low, high = np.maximum(a[:3], b[:3]), np.minimum(a[3:], b[3:])
  overlap = np.prod(np.clip(high - low, 0, None))
  return overlap / max(np.prod(a[3:] - a[:3]) + np.prod(b[3:] - b[:3]) - overlap, 1e-6)


def test_detection_losses_normalisers():
  cls_logits, ctr_logits, distances, points, targets, valid = _hand_scene()
  out = jax.jit(losses.detection_losses)(cls_logits, ctr_logits, distances, points, targets, valid)
  focal = _focal_formula(cls_logits, targets['labels'])
  positives = [0, 2]
  np.testing.assert_allclose(out['n_pos'], 2.0)
  np.testing.assert_allclose(out['cls'], focal[[0, 1, 2, 4]].sum() / 2, rtol=1e-5)
  ctr_t = targets['centerness']
  np.testing.assert_allclose(out['centerness'], sum(_bce_formula(ctr_logits[i], ctr_t[i]) for i in positives) / 2,
                             rtol=1e-5)
  pred = np.concatenate([points - distances[:, 0::2], points + distances[:, 1::2]], 1)
  iou = [_numpy_iou_corners(pred[i].astype(np.float64), targets['box_targets'][i]) for i in positives]
  expected_bbox = sum(ctr_t[i] * (1 - u) for i, u in zip(positives, iou)) / (ctr_t[0] + ctr_t[2])
  np.testing.assert_allclose(out['bbox'], expected_bbox, rtol=1e-5)
  assert 0 < iou[0] < 1 or 0 < iou[1] < 1
  # Gradients reach the logits and distances of the positives only (cls: every valid location).
  grads = jax.grad(lambda c, t, d: sum(losses.detection_losses(c, t, d, points, targets, valid)[k]
                                       for k in ('cls', 'centerness', 'bbox')), argnums=(0, 1, 2))(
                                           cls_logits, ctr_logits, distances)
  np.testing.assert_array_equal(np.abs(grads[0]).sum(1) > 0, valid)
  np.testing.assert_array_equal(np.abs(grads[1]) > 0, [True, False, True, False, False, False])
  np.testing.assert_array_equal(np.abs(grads[2]).sum(1) > 0, [True, False, True, False, False, False])


def test_detection_losses_without_positives_are_finite():
  cls_logits, ctr_logits, distances, points, targets, valid = _hand_scene()
  targets = dict(targets, labels=np.full(6, -1, np.int32), centerness=np.zeros(6, np.float32),
                 box_targets=np.zeros((6, 6), np.float32))
  fn = lambda c, t, d: losses.detection_losses(c, t, d, points, targets, valid)
  out = fn(cls_logits, ctr_logits, distances)
  np.testing.assert_allclose(out['n_pos'], 1.0)
  np.testing.assert_allclose(out['cls'], _focal_formula(cls_logits, targets['labels'])[valid].sum(), rtol=1e-5)
  assert float(out['centerness']) == 0.0 and float(out['bbox']) == 0.0
  grads = jax.grad(lambda *a: sum(fn(*a)[k] for k in ('cls', 'centerness', 'bbox')), argnums=(0, 1, 2))(
      cls_logits, ctr_logits, distances)
  assert all(np.isfinite(g).all() for g in grads)
  assert np.abs(grads[1]).sum() == 0 and np.abs(grads[2]).sum() == 0


def test_n_pos_is_averaged_over_devices():
  devices = jax.devices()
  assert len(devices) == 2, 'tests/conftest.py sets 2 host CPU devices'
  mesh = jax.sharding.Mesh(np.array(devices), ('data',))
  scene = _hand_scene()
  cls_logits, ctr_logits, distances, points, targets, valid = scene
  # Scene 0: 2 positives (as above); scene 1: 1 positive -> n_pos = 1.5 on both devices.
  labels1 = np.array([-1, -1, 1, -1, -1, -1], np.int32)
  stacked = jax.tree.map(lambda a, b: np.stack([a, b]), scene, (cls_logits, ctr_logits, distances, points,
                                                                dict(targets, labels=labels1), valid))

  def per_device(*args):
    args = jax.tree.map(lambda x: x[0], args)
    out = losses.detection_losses(*args, axis_name='data')
    return jax.tree.map(lambda x: x[None], out)

  sharded = jax.jit(jax.shard_map(per_device, mesh=mesh, in_specs=P('data'), out_specs=P('data')))
  out = jax.tree.map(np.asarray, sharded(*stacked))
  np.testing.assert_allclose(out['n_pos'], [1.5, 1.5])
  local = [losses.detection_losses(*jax.tree.map(lambda x: x[i], stacked)) for i in range(2)]
  for i, expected in enumerate(local):
    scale = float(expected['n_pos']) / 1.5
    np.testing.assert_allclose(out['cls'][i], float(expected['cls']) * scale, rtol=1e-5)
    np.testing.assert_allclose(out['centerness'][i], float(expected['centerness']) * scale, rtol=1e-5)
    np.testing.assert_allclose(out['bbox'][i], float(expected['bbox']), rtol=1e-5)  # its own normaliser
  # Fewer than one positive per device on average: the floor of 1 applies.
  no_pos = dict(targets, labels=np.full(6, -1, np.int32))
  stacked = jax.tree.map(lambda a, b: np.stack([a, b]), scene, (cls_logits, ctr_logits, distances, points, no_pos,
                                                                valid))
  stacked[4]['labels'][0] = np.array([-1, -1, 1, -1, -1, -1])
  out = jax.tree.map(np.asarray, sharded(*stacked))
  np.testing.assert_allclose(out['n_pos'], [1.0, 1.0])


def test_photometric_and_depth_losses():
  pred = np.array([[0.1, 0.2, 0.3], [0.5, 0.5, 0.5], [1.0, 0.0, 0.0]], np.float32)
  target = np.array([[0.1, 0.4, 0.0], [0.0, 0.0, 0.0], [np.nan, 0.0, 0.0]], np.float32)
  mask = np.array([True, True, False])
  expected = (0.04 + 0.09 + 3 * 0.25) / (2 + 1e-6)
  np.testing.assert_allclose(losses.photometric_loss(pred, target, mask), expected, rtol=1e-5)
  np.testing.assert_allclose(losses.depth_loss(np.array([1.0, 2.0, 3.0]), np.array([1.5, 0.0, 2.0]),
                                               np.array([1.0, 0.0, 1.0])), (0.5 + 1.0) / (2 + 1e-6), rtol=1e-5)
  # Every ray masked: 0, with zero (finite) gradients.
  none = np.zeros(3, bool)
  for fn, args in [(losses.photometric_loss, (pred, np.zeros_like(pred))),
                   (losses.depth_loss, (pred[:, 0], pred[:, 1]))]:
    value, grad = jax.value_and_grad(fn)(*args, none)
    assert float(value) == 0.0 and np.isfinite(grad).all() and not np.asarray(grad).any()
  # Gradient of the photometric loss: 2 m (pred - gt) / sum m.
  grad = jax.grad(losses.photometric_loss)(pred, np.nan_to_num(target), mask)
  np.testing.assert_allclose(grad[:2], 2 * (pred[:2] - target[:2]) / 2, rtol=1e-5)
  np.testing.assert_array_equal(grad[2], 0)
  # The L1 kind: |errors| summed over the channels, gradient sign(pred - gt) m / sum m; the masked ray's NaN target
  # reaches neither.
  target = target + np.array([0.05, 0.0, 0.0], np.float32)          # no error exactly 0 (|x|' is 1 there)
  l1 = losses.photometric_loss(pred, target, mask, kind='l1')
  np.testing.assert_allclose(l1, (0.05 + 0.2 + 0.3 + 0.45 + 2 * 0.5) / (2 + 1e-6), rtol=1e-5)
  grad = jax.grad(losses.photometric_loss)(pred, target, mask, 'l1')
  np.testing.assert_allclose(grad[:2], [[-0.5, -0.5, 0.5], [0.5, 0.5, 0.5]], rtol=1e-5)
  np.testing.assert_array_equal(grad[2], 0)
  with pytest.raises(ValueError, match="Unknown photometric loss 'l3'"):
    losses.photometric_loss(pred, target, mask, kind='l3')


def test_training_objective_takes_the_configured_photometric_loss():
  """compute_losses with config.nerf.photometric_loss: each scene's masked loss of that kind, averaged over the
  scenes, is the photometric term and (no detector, no other weighted term) the total; an unknown kind is refused."""
  from nerfdet_jax import config_utils  # pylint: disable=import-outside-toplevel
  from nerfdet_jax import errors  # pylint: disable=import-outside-toplevel
  from nerfdet_jax import objective  # pylint: disable=import-outside-toplevel
  rng = np.random.default_rng(0)
  rays = {'rgb': rng.uniform(size=(2, 5, 3)), 'target_rgb': rng.uniform(size=(2, 5, 3)),
          'valid': np.array([[1, 1, 0, 1, 1], [0, 1, 1, 1, 0]], bool), 'depth': rng.uniform(1, 3, size=(2, 5)),
          'target_depth': rng.uniform(1, 3, size=(2, 5)), 'distortion': rng.uniform(size=(2, 5))}
  rays = {k: np.asarray(v, np.float32) if v.dtype != bool else v for k, v in rays.items()}
  errors_by_kind = {'l2': np.square, 'l1': np.abs}
  for kind, error in errors_by_kind.items():
    config = config_utils.load_config('configs/synthetic.py:tiny', {'nerf.photometric_loss': kind,
                                                                    'model.use_opacity': False})
    terms = objective.compute_losses({'nerf': rays}, {}, config)
    per_scene = [error(rays['rgb'][s] - rays['target_rgb'][s]).sum(-1)[rays['valid'][s]].mean() for s in range(2)]
    np.testing.assert_allclose(terms['photometric'], np.mean(per_scene), rtol=1e-5, err_msg=kind)
    np.testing.assert_allclose(terms['total'], np.mean(per_scene), rtol=1e-5, err_msg=kind)
  config = config_utils.load_config('configs/synthetic.py:tiny', {'nerf.photometric_loss': 'huber'})
  with pytest.raises(errors.ConfigError, match="config.nerf.photometric_loss must be one of .* got 'huber'"):
    objective.compute_losses({'nerf': rays}, {}, config)


def test_squared_depth_errors_closed_forms_and_gradients():
  """kind='l2': the squared distance, its gradient 2 m (pred - gt) / sum m, a masked NaN target reaching neither
  the value nor the gradient; the weights' squared distance by hand; an unknown kind refused."""
  pred = np.array([1.0, 2.0, 3.0, 0.5], np.float32)
  target = np.array([1.5, 0.0, 2.0, np.nan], np.float32)
  mask = np.array([1.0, 0.0, 1.0, 0.0], np.float32)
  value, grad = jax.value_and_grad(losses.depth_loss)(pred, target, mask, 'l2')
  np.testing.assert_allclose(value, (0.25 + 1.0) / (2 + 1e-6), rtol=1e-5)
  np.testing.assert_allclose(grad, [2 * -0.5 / 2, 0, 2 * 1.0 / 2, 0], rtol=1e-5)
  # The L1 of the same rays is the original's default, and unchanged by the masked NaN.
  np.testing.assert_allclose(losses.depth_loss(pred, target, mask), (0.5 + 1.0) / (2 + 1e-6), rtol=1e-5)
  assert np.isfinite(jax.grad(losses.depth_loss)(pred, target, mask)).all()
  # The weights at 2 and 4 m, evenly, truth 3 m: each 1 m away -> 1 in either error; all at 2 m, truth 2.5 m:
  # 0.5 m -> 0.25 squared.
  t = np.array([1.0, 2.0, 3.0, 4.0], np.float32)
  weights = np.array([[0.0, 0.4, 0.0, 0.4], [0.0, 0.9, 0.0, 0.0]], np.float32)
  both = np.ones(2, bool)
  np.testing.assert_allclose(losses.weights_depth_loss(weights, t, np.array([3.0, 2.5], np.float32), both, 'l2'),
                             (0.8 / (0.8 + 1e-3) + 0.9 * 0.25 / (0.9 + 1e-3)) / (2 + 1e-6), rtol=1e-5)
  for fn, args in [(losses.depth_loss, (pred, target, mask)), (losses.weights_depth_loss, (weights, t, t[:2], both))]:
    with pytest.raises(ValueError, match="Unknown depth error 'huber'"):
      fn(*args, kind='huber')


def test_weights_depth_loss_closed_forms_and_gradient():
  t = np.array([1.0, 2.0, 3.0, 4.0], np.float32)
  # Ray 0: all its weight at 2 m, truth 2.5 m -> 0.5 (the expected depth's L1 is 0.5 too).
  # Ray 1: the weight split evenly between 2 and 4 m, truth 3 m: the expected depth (3 m) is exact, the weights
  #   are 1 m from the truth each -> 1.0 (here the two losses differ: 0 against 1).
  # Ray 2: masked, with a NaN target that must reach neither the value nor the gradient.
  weights = np.array([[0.0, 0.9, 0.0, 0.0], [0.0, 0.4, 0.0, 0.4], [0.2, 0.2, 0.2, 0.2]], np.float32)
  target = np.array([2.5, 3.0, np.nan], np.float32)
  mask = np.array([True, True, False])
  value = losses.weights_depth_loss(weights, t, target, mask)
  np.testing.assert_allclose(value, (0.9 * 0.5 / (0.9 + 1e-3) + 0.8 * 1.0 / (0.8 + 1e-3)) / (2 + 1e-6), rtol=1e-5)
  expected_depth = (weights * t).sum(-1) / weights.sum(-1)
  np.testing.assert_allclose(losses.depth_loss(expected_depth, np.nan_to_num(target), mask), 0.5 / 2, rtol=1e-5)
  # Per-ray t ([R, S]) gives the same as the shared [S].
  np.testing.assert_allclose(losses.weights_depth_loss(weights, np.broadcast_to(t, weights.shape), target, mask),
                             value, rtol=1e-6)
  # Gradient w.r.t. the weights: m_r (|t_i - gt| - L_r) / (W_r + eps) / sum m, L_r the ray's loss, W_r its weight sum.
  grad = np.asarray(jax.grad(losses.weights_depth_loss)(weights, t, target, mask))
  for r in range(2):
    total = weights[r].sum() + 1e-3
    per_ray = (weights[r] * np.abs(t - target[r])).sum() / total
    np.testing.assert_allclose(grad[r], (np.abs(t - target[r]) - per_ray) / total / (2 + 1e-6), rtol=1e-4, atol=1e-7)
  np.testing.assert_array_equal(grad[2], 0)
  # Never below the expected depth's L1 (Jensen), over random weights and truths.
  rng = np.random.default_rng(0)
  many = rng.uniform(0, 1, (64, 4)).astype(np.float32)
  truth = rng.uniform(0.5, 4.5, 64).astype(np.float32)
  each = np.ones(64, bool)
  for r in range(64):
    one = np.zeros(64, bool)
    one[r] = True
    expected_one = (many[r] * t).sum() / many[r].sum()
    assert (float(losses.weights_depth_loss(many, t, truth, one))
            >= abs(expected_one - truth[r]) * many[r].sum() / (many[r].sum() + 1e-3) - 1e-5)
  # Every ray masked: 0 with a zero gradient.
  none_value, none_grad = jax.value_and_grad(losses.weights_depth_loss)(many, t, truth, ~each)
  assert float(none_value) == 0.0 and not np.asarray(none_grad).any()
