"""Hand-made and independent checks of the evaluation metrics (detection AP, PSNR, SSIM, depth)."""

import math

import numpy as np
import pytest
import scipy.ndimage

from nerfdet_jax import metrics
from nerfdet_jax.config_defaults import SCANNET_CLASSES

CLASSES = ('a', 'b', 'c')


def _box(cx, cy=0.0, cz=0.0, dx=1.0, dy=1.0, dz=1.0):
  return [cx, cy, cz, dx, dy, dz]


def _pred(boxes, scores, labels):
  boxes = np.asarray(boxes, np.float64)
  return dict(boxes=boxes.reshape(-1, boxes.shape[-1] if boxes.size else 6), scores=np.asarray(scores, np.float64),
              labels=np.asarray(labels, np.int64))


def _gt(boxes, labels):
  boxes = np.asarray(boxes, np.float64)
  return dict(boxes=boxes.reshape(-1, boxes.shape[-1] if boxes.size else 6), labels=np.asarray(labels, np.int64))


def _eval(preds, gts, **kwargs):
  return metrics.indoor_map(preds, gts, class_names=CLASSES, **kwargs)


# ------------------------------------------------------------------ detection: hand-made cases


def test_perfect_predictions():
  gts = [_gt([_box(0), _box(3)], [0, 1]), _gt([_box(0, 5)], [0])]
  preds = [_pred([_box(0), _box(3)], [0.9, 0.4], [0, 1]), _pred([_box(0, 5)], [0.7], [0])]
  res = _eval(preds, gts)
  for thr in ('0.25', '0.50'):
    assert res[f'a_AP_{thr}'] == 1.0 and res[f'b_AP_{thr}'] == 1.0
    assert res[f'a_rec_{thr}'] == 1.0 and res[f'b_rec_{thr}'] == 1.0
    # Class c has no ground truth: NaN, and left out of the means.
    assert math.isnan(res[f'c_AP_{thr}']) and math.isnan(res[f'c_rec_{thr}'])
    assert res[f'mAP_{thr}'] == 1.0 and res[f'mAR_{thr}'] == 1.0


def test_no_predictions():
  gts = [_gt([_box(0), _box(3)], [0, 1])]
  preds = [_pred(np.zeros((0, 6)), [], [])]
  res = _eval(preds, gts)
  assert res['a_AP_0.25'] == 0.0 and res['a_rec_0.25'] == 0.0
  assert res['b_AP_0.50'] == 0.0 and res['b_rec_0.50'] == 0.0
  assert res['mAP_0.25'] == 0.0 and res['mAR_0.50'] == 0.0


def test_duplicate_is_false_positive():
  # GTs g1 (x=0), g2 (x=3). d1 0.9 on g1 (TP), d2 0.8 on g1 again (FP: g1 taken), d3 0.7 on g2 (TP).
  # cum tp 1,1,2; rec .5,.5,1; prec 1,.5,2/3; monotone 1,2/3,2/3 -> AP = .5 * 1 + .5 * 2/3 = 5/6.
  gts = [_gt([_box(0), _box(3)], [0, 0])]
  preds = [_pred([_box(0), _box(0), _box(3)], [0.9, 0.8, 0.7], [0, 0, 0])]
  res = _eval(preds, gts)
  assert res['a_AP_0.25'] == pytest.approx(5 / 6, abs=1e-12)
  assert res['a_AP_0.50'] == pytest.approx(5 / 6, abs=1e-12)
  assert res['a_rec_0.50'] == 1.0


def test_class_without_predictions_and_class_without_ground_truth():
  # a: perfect (AP 1). b: GT but no detection (AP 0, rec 0). c: detections but no GT (NaN, ignored in the mean).
  gts = [_gt([_box(0), _box(3)], [0, 1])]
  preds = [_pred([_box(0), _box(3), _box(6)], [0.9, 0.8, 0.7], [0, 2, 2])]
  res = _eval(preds, gts)
  assert res['a_AP_0.25'] == 1.0 and res['b_AP_0.25'] == 0.0 and res['b_rec_0.25'] == 0.0
  assert math.isnan(res['c_AP_0.25']) and math.isnan(res['c_rec_0.25'])
  assert res['mAP_0.25'] == 0.5 and res['mAR_0.25'] == 0.5


def test_iou_exactly_at_threshold_is_not_a_match():
  # A GT unit cube and a prediction of height 1/4 (resp. 1/2) inside it: IoU = 0.25 / 1 (resp. 0.5 / 1), exactly
  # representable. Strict IoU > thr: no match at the equal threshold, a match at the lower one.
  gt_box = _box(0)
  quarter = _box(0, dz=0.25)
  half = _box(0, dz=0.5)
  iou = metrics._box_iou_3d(np.array([quarter, half]), np.array([gt_box]))  # pylint: disable=protected-access
  assert iou[0, 0] == 0.25 and iou[1, 0] == 0.5
  res = _eval([_pred([quarter], [0.9], [0])], [_gt([gt_box], [0])])
  assert res['a_AP_0.25'] == 0.0 and res['a_rec_0.25'] == 0.0
  res = _eval([_pred([half], [0.9], [0])], [_gt([gt_box], [0])])
  assert res['a_AP_0.25'] == 1.0 and res['a_AP_0.50'] == 0.0 and res['a_rec_0.50'] == 0.0


def test_two_scenes_interleave_in_score_and_match_only_their_own_scene():
  # Scene 0: GT g0 at x=0; dets 0.9 on g0 (TP) and 0.4 far away (FP).
  # Scene 1: GT g1 at x=0, y=10; dets 0.8 exactly where g0 is in scene 0 (FP: other scene's GT does not count)
  # and 0.5 on g1 (TP).
  # Global order .9 TP, .8 FP, .5 TP, .4 FP: rec .5,.5,1,1; prec 1,.5,2/3,.5; monotone 1,2/3,2/3,.5
  # -> AP = .5 + .5 * 2/3 = 5/6. (Scene-major order .9,.4,.8,.5 would give .5 + .5 * .5 = .75.)
  gts = [_gt([_box(0)], [0]), _gt([_box(0, 10)], [0])]
  preds = [_pred([_box(0), _box(20)], [0.9, 0.4], [0, 0]), _pred([_box(0), _box(0, 10)], [0.8, 0.5], [0, 0])]
  res = _eval(preds, gts)
  assert res['a_AP_0.25'] == pytest.approx(5 / 6, abs=1e-12)
  assert res['a_rec_0.25'] == 1.0


def test_no_fallback_to_the_next_best_ground_truth():
  # GT A at x=0, B at x=0.5 (unit cubes). d1 0.9 on A: TP. d2 0.8 at x=0.2: IoU(A) = .8 / 1.2 = 2/3,
  # IoU(B) = .7 / 1.3 = 0.538 > 0.5. Its best GT is A, already taken -> FP, B stays unmatched.
  # rec .5,.5; prec 1,.5 -> AP = .5; recall .5. (With fallback it would be AP 1.)
  gts = [_gt([_box(0), _box(0.5)], [0, 0])]
  preds = [_pred([_box(0), _box(0.2)], [0.9, 0.8], [0, 0])]
  res = _eval(preds, gts)
  for thr in ('0.25', '0.50'):
    assert res[f'a_AP_{thr}'] == pytest.approx(0.5, abs=1e-12)
    assert res[f'a_rec_{thr}'] == 0.5


def test_all_point_interpolation_by_hand():
  # 4 GTs (x = 0, 3, 6, 9), detections in score order: TP, FP, TP, TP, FP; the GT at x=9 is missed.
  # cum tp 1,1,2,3,3; rec .25,.25,.5,.75,.75; prec 1,.5,2/3,.75,.6; monotone from the right 1,.75,.75,.75,.6.
  # AP = .25 * 1 + .25 * .75 + .25 * .75 = 0.625 (raw precision would give .6042, 11-point .6136); recall .75.
  gts = [_gt([_box(0), _box(3), _box(6), _box(9)], [1, 1, 1, 1])]
  preds = [_pred([_box(0), _box(20), _box(3), _box(6), _box(30)], [0.9, 0.8, 0.7, 0.6, 0.5], [1] * 5)]
  res = _eval(preds, gts)
  assert res['b_AP_0.25'] == pytest.approx(0.625, abs=1e-12)
  assert res['b_rec_0.25'] == 0.75
  assert metrics.average_precision_area(np.array([0.25, 0.25, 0.5, 0.75, 0.75]),
                                        np.array([1, 0.5, 2 / 3, 0.75, 0.6])) == pytest.approx(0.625, abs=1e-12)
  assert metrics.average_precision_area(np.array([]), np.array([])) == 0.0


def test_tied_scores_keep_scene_then_input_order():
  # One GT; two identical detections with the same score in scenes 0 and 1 (GT only in scene 1). Stable order:
  # scene 0's FP first, then scene 1's TP: rec 0,1; prec 0,.5 -> AP = 1 * .5 = .5. (The reverse order: AP 1.)
  gts = [_gt(np.zeros((0, 6)), []), _gt([_box(0)], [0])]
  preds = [_pred([_box(0)], [0.5], [0]), _pred([_box(0)], [0.5], [0])]
  assert _eval(preds, gts)['a_AP_0.25'] == pytest.approx(0.5, abs=1e-12)


def test_default_classes_keys_and_yaw_column():
  gts = [_gt([_box(0)], [2])]
  preds = [_pred([_box(0.1)], [0.5], [2])]
  res = metrics.indoor_map(preds, gts)
  assert len(res) == 2 * (2 * len(SCANNET_CLASSES) + 2)
  assert res['chair_AP_0.25'] == 1.0 and res['mAP_0.50'] == 1.0 and math.isnan(res['cabinet_AP_0.25'])
  assert list(res)[:len(SCANNET_CLASSES) + 1] == [f'{n}_AP_0.25' for n in SCANNET_CLASSES] + ['mAP_0.25']
  # A zero yaw column is accepted and changes nothing.
  with_yaw = [dict(preds[0], boxes=np.concatenate([preds[0]['boxes'], np.zeros((1, 1))], axis=1))]
  yaw_res = metrics.indoor_map(with_yaw, gts)
  assert list(yaw_res) == list(res)
  np.testing.assert_array_equal(list(yaw_res.values()), list(res.values()))


def test_oriented_boxes_hand_made():
  names = ('a', 'b', 'c')
  # GT 0: 3 x 1 m at yaw 0.4. The same box turned by 90 degrees with its sizes swapped is the same box: a match
  # at both thresholds. GT 1 (class b): 3 x 1 m at yaw 0; a detection of the same centre and sizes turned by 90
  # degrees overlaps it by 1 x 1 m: IoU 1 / 5 = 0.2, a false positive (an axis-aligned evaluator ignoring the yaw
  # would call it a hit). GT 2 (class c): a 2 m cube; the same cube turned 45 degrees: IoU (8 (sqrt 2 - 1)) /
  # (8 - 8 (sqrt 2 - 1)) = 0.707: a hit at 0.25 and 0.5.
  gt_boxes = np.array([[0, 0, 0.5, 3, 1, 1, 0.4], [5, 5, 0.5, 3, 1, 1, 0.0], [-5, 5, 1, 2, 2, 2, 0.0]])
  gts = [_gt(gt_boxes, [0, 1, 2])]
  pred_boxes = np.array([[0, 0, 0.5, 1, 3, 1, 0.4 + np.pi / 2], [5, 5, 0.5, 3, 1, 1, np.pi / 2],
                         [-5, 5, 1, 2, 2, 2, np.pi / 4]])
  res = metrics.indoor_map([_pred(pred_boxes, [0.9, 0.8, 0.7], [0, 1, 2])], gts, class_names=names)
  assert res['a_AP_0.25'] == pytest.approx(1.0) and res['a_AP_0.50'] == pytest.approx(1.0)
  assert res['b_AP_0.25'] == 0.0 and res['b_rec_0.25'] == 0.0
  assert res['c_AP_0.50'] == pytest.approx(1.0)
  # The oriented IoU the metric used for the class-b pair.
  assert metrics._box_iou_3d(pred_boxes[1:2], gt_boxes[1:2])[0, 0] == pytest.approx(0.2, abs=1e-6)


def test_user_errors_are_clear():
  gts = [_gt([_box(0)], [0])]
  with pytest.raises(ValueError, match='1 prediction scenes but 2'):
    _eval([_pred([_box(0)], [0.5], [0])], gts * 2)
  with pytest.raises(ValueError, match=r'labels must lie in \[0, 3\)'):
    _eval([_pred([_box(0)], [0.5], [3])], gts)
  with pytest.raises(ValueError, match='lacks the key'):
    _eval([dict(boxes=np.zeros((0, 6)), labels=[])], gts)
  with pytest.raises(ValueError, match='2 scores for 1 boxes'):
    _eval([_pred([_box(0)], [0.5, 0.4], [0])], gts)


def test_format_ap_table():
  gts = [_gt([_box(0), _box(3)], [0, 0])]
  preds = [_pred([_box(0), _box(0), _box(3)], [0.9, 0.8, 0.7], [0, 0, 0])]
  res = metrics.indoor_map(preds, gts, class_names=('chair', 'sofa'), iou_thresholds=(0.25,))
  table = metrics.format_ap_table(res, ('chair', 'sofa'), (0.25,))
  expected = '\n'.join([
      '+---------+---------+---------+',
      '| classes | AP_0.25 | AR_0.25 |',
      '+---------+---------+---------+',
      '| chair   | 0.8333  | 1.0000  |',
      '| sofa    | nan     | nan     |',
      '+---------+---------+---------+',
      '| Overall | 0.8333  | 1.0000  |',
      '+---------+---------+---------+',
  ])
  assert table == expected
  with pytest.raises(KeyError, match='chair_AP_0.50'):
    metrics.format_ap_table(res, ('chair', 'sofa'), (0.5,))


# ------------------------------------------------------------------ detection: against a slow second implementation


def _slow_iou(box_a, box_b):
  inter = 1.0
  for axis in range(3):
    lo = max(box_a[axis] - box_a[axis + 3] / 2, box_b[axis] - box_b[axis + 3] / 2)
    hi = min(box_a[axis] + box_a[axis + 3] / 2, box_b[axis] + box_b[axis + 3] / 2)
    inter *= max(hi - lo, 0.0)
  union = box_a[3] * box_a[4] * box_a[5] + box_b[3] * box_b[4] * box_b[5] - inter
  return inter / max(union, 1e-8)


def _slow_indoor_map(preds, gts, thresholds, class_names):
  """Per-detection loop with explicit 'taken' flags and the VOC right-to-left precision envelope."""
  out = {}
  for thr in thresholds:
    aps, recs = {}, {}
    for c in range(len(class_names)):
      gt_of_scene = [[list(b) for b, l in zip(g['boxes'], g['labels']) if l == c] for g in gts]
      n_gt = sum(len(x) for x in gt_of_scene)
      dets = [(float(s), scene, k) for scene, p in enumerate(preds)
              for k, (s, l) in enumerate(zip(p['scores'], p['labels'])) if l == c]
      dets = sorted(dets, key=lambda d: -d[0])  # Python's sort is stable.
      if n_gt == 0:
        continue
      taken = [[False] * len(x) for x in gt_of_scene]
      flags = []
      for _, scene, k in dets:
        box = list(preds[scene]['boxes'][k])
        best, best_j = -1.0, -1
        for j, g in enumerate(gt_of_scene[scene]):
          iou = _slow_iou(box, g)
          if iou > best:
            best, best_j = iou, j
        if best_j >= 0 and best > thr and not taken[scene][best_j]:
          taken[scene][best_j] = True
          flags.append(1)
        else:
          flags.append(0)
      tp = fp = 0
      rec, prec = [], []
      for f in flags:
        tp += f
        fp += 1 - f
        rec.append(tp / n_gt)
        prec.append(tp / (tp + fp))
      mrec = [0.0] + rec + [1.0]
      mpre = [0.0] + prec + [0.0]
      for i in range(len(mpre) - 1, 0, -1):
        mpre[i - 1] = max(mpre[i - 1], mpre[i])
      ap = sum((mrec[i + 1] - mrec[i]) * mpre[i + 1] for i in range(len(mrec) - 1) if mrec[i + 1] != mrec[i])
      aps[c] = ap
      recs[c] = rec[-1] if rec else 0.0
    for c, name in enumerate(class_names):
      out[f'{name}_AP_{thr:.2f}'] = aps.get(c, float('nan'))
    out[f'mAP_{thr:.2f}'] = sum(aps.values()) / len(aps) if aps else float('nan')
    for c, name in enumerate(class_names):
      out[f'{name}_rec_{thr:.2f}'] = recs.get(c, float('nan'))
    out[f'mAR_{thr:.2f}'] = sum(recs.values()) / len(recs) if recs else float('nan')
  return out


def test_matches_slow_implementation_on_random_scenes():
  rng = np.random.default_rng(0)
  class_names = ('a', 'b', 'c', 'd')
  for trial in range(6):
    preds, gts = [], []
    for _ in range(5):
      n_gt = rng.integers(0, 6)
      gt_boxes = np.concatenate([rng.uniform(-2, 2, (n_gt, 3)), rng.uniform(0.3, 1.2, (n_gt, 3))], axis=1)
      gt_labels = rng.integers(0, 3, n_gt)  # class 'd' never has ground truth
      # Predictions: jittered copies of GTs (some duplicated, some mislabelled) plus random clutter.
      source = rng.integers(0, max(n_gt, 1), rng.integers(0, 8)) if n_gt else np.zeros(0, np.int64)
      near = gt_boxes[source] + np.concatenate(
          [rng.normal(0, 0.25, (len(source), 3)), rng.normal(0, 0.15, (len(source), 3))], axis=1)
      near[:, 3:] = np.abs(near[:, 3:]) + 0.05
      near_labels = np.where(rng.uniform(size=len(source)) < 0.8, gt_labels[source], rng.integers(0, 4, len(source)))
      n_far = rng.integers(0, 4)
      far = np.concatenate([rng.uniform(-3, 3, (n_far, 3)), rng.uniform(0.3, 1.2, (n_far, 3))], axis=1)
      boxes = np.concatenate([near, far])
      labels = np.concatenate([near_labels, rng.integers(0, 4, n_far)])
      # Scores on a coarse grid so that ties happen.
      scores = np.round(rng.uniform(0, 1, len(boxes)), 1)
      preds.append(_pred(boxes, scores, labels))
      gts.append(_gt(gt_boxes, gt_labels))
    thresholds = (0.25, 0.5, 0.1 * (trial + 1))
    fast = metrics.indoor_map(preds, gts, thresholds, class_names)
    slow = _slow_indoor_map(preds, gts, thresholds, class_names)
    assert list(fast) == list(slow)
    np.testing.assert_allclose(list(fast.values()), list(slow.values()), rtol=0, atol=1e-12, equal_nan=True)


# ------------------------------------------------------------------ PSNR


def test_psnr_closed_forms():
  gt = np.zeros((4, 6, 3))
  assert metrics.psnr(gt + 0.1, gt) == pytest.approx(20.0, abs=1e-9)  # MSE .01
  pred = gt.copy()
  pred[:, :3] = 0.05  # error .05 in the left half (MSE .0025), 0.5 in the right half
  pred[:, 3:] = 0.5
  mask = np.zeros((4, 6), bool)
  mask[:, :3] = True
  assert metrics.psnr(pred, gt, mask) == pytest.approx(-10 * math.log10(0.0025), abs=1e-9)
  # Unmasked: MSE = (.0025 + .25) / 2.
  assert metrics.psnr(pred, gt) == pytest.approx(-10 * math.log10(0.12625), abs=1e-9)
  assert metrics.psnr(gt, gt) == math.inf
  assert math.isnan(metrics.psnr(pred, gt, np.zeros((4, 6), bool)))
  with pytest.raises(ValueError, match='divide uint8 images by 255'):
    metrics.psnr(gt.astype(np.uint8), gt)
  with pytest.raises(ValueError, match='same shape'):
    metrics.psnr(gt[:3], gt)


# ------------------------------------------------------------------ SSIM

C1 = 0.01 ** 2
C2 = 0.03 ** 2


def _ssim_scipy(pred, gt):
  """Full-size Gaussian filtering (reflect borders, radius 5 -> 11 taps), borders cropped: the valid region."""

  def blur(image):
    return np.stack([scipy.ndimage.gaussian_filter(image[..., ch], 1.5, mode='reflect', radius=5)
                     for ch in range(image.shape[-1])], axis=-1)[5:-5, 5:-5]

  mu_x, mu_y = blur(pred), blur(gt)
  var_x = blur(pred * pred) - mu_x ** 2
  var_y = blur(gt * gt) - mu_y ** 2
  cov = blur(pred * gt) - mu_x * mu_y
  ssim_map = (2 * mu_x * mu_y + C1) * (2 * cov + C2) / ((mu_x ** 2 + mu_y ** 2 + C1) * (var_x + var_y + C2))
  return ssim_map.mean(axis=(0, 1)).mean()


def _ssim_loop(pred, gt):
  """Explicit loop over window positions with centred (two-pass) moments."""
  offsets = np.arange(-5, 6)
  weights = np.exp(-(offsets[:, None] ** 2 + offsets[None, :] ** 2) / (2 * 1.5 ** 2))
  weights /= weights.sum()
  height, width, channels = pred.shape
  per_channel = []
  for ch in range(channels):
    values = []
    for i in range(5, height - 5):
      for j in range(5, width - 5):
        x = pred[i - 5:i + 6, j - 5:j + 6, ch]
        y = gt[i - 5:i + 6, j - 5:j + 6, ch]
        mx, my = np.sum(weights * x), np.sum(weights * y)
        vx, vy = np.sum(weights * (x - mx) ** 2), np.sum(weights * (y - my) ** 2)
        cxy = np.sum(weights * (x - mx) * (y - my))
        values.append((2 * mx * my + C1) * (2 * cxy + C2) / ((mx ** 2 + my ** 2 + C1) * (vx + vy + C2)))
    per_channel.append(np.mean(values))
  return np.mean(per_channel)


def test_ssim_against_independent_implementations():
  rng = np.random.default_rng(1)
  pred = rng.uniform(size=(40, 37, 3))
  gt = np.clip(pred + rng.normal(0, 0.2, pred.shape), 0, 1)
  assert metrics.ssim(pred, gt) == pytest.approx(_ssim_scipy(pred, gt), abs=1e-12)
  small_pred, small_gt = pred[:14, :13], gt[:14, :13]
  assert metrics.ssim(small_pred, small_gt) == pytest.approx(_ssim_loop(small_pred, small_gt), abs=1e-12)
  # Channels are averaged with equal weight: the mean of single-channel results.
  per_channel = [metrics.ssim(pred[..., ch:ch + 1], gt[..., ch:ch + 1]) for ch in range(3)]
  assert metrics.ssim(pred, gt) == pytest.approx(np.mean(per_channel), abs=1e-12)


def test_ssim_closed_forms():
  rng = np.random.default_rng(2)
  image = rng.uniform(0, 0.6, size=(24, 20, 3))
  assert metrics.ssim(image, image) == pytest.approx(1.0, abs=1e-12)
  # Constant images a, b: zero variances, SSIM = (2ab + C1) / (a^2 + b^2 + C1) everywhere.
  a, b = 0.3, 0.7
  assert metrics.ssim(np.full((12, 11, 3), a), np.full((12, 11, 3), b)) == pytest.approx(
      (2 * a * b + C1) / (a * a + b * b + C1), abs=1e-12)
  # A brightness shift y = x + s leaves variances and covariance unchanged (contrast-structure term 1), so the
  # map is the luminance term of the local means mu and mu + s only.
  shift = 0.25
  mu = scipy.ndimage.gaussian_filter(image, (1.5, 1.5, 0), mode='reflect', radius=(5, 5, 0))[5:-5, 5:-5]
  luminance = (2 * mu * (mu + shift) + C1) / (mu ** 2 + (mu + shift) ** 2 + C1)
  assert metrics.ssim(image, image + shift) == pytest.approx(luminance.mean(), abs=1e-12)
  # Inverting the contrast (y = 0.6 - x) makes every local covariance negative, hence SSIM < 0.
  assert metrics.ssim(image, 0.6 - image) < 0


def test_ssim_errors():
  with pytest.raises(ValueError, match='at least 11x11'):
    metrics.ssim(np.zeros((10, 20, 3)), np.zeros((10, 20, 3)))
  with pytest.raises(ValueError, match='dtype uint8'):
    metrics.ssim(np.zeros((20, 20, 3), np.uint8), np.zeros((20, 20, 3)))


# ------------------------------------------------------------------ depth


def test_depth_metrics_closed_forms():
  gt = np.array([[2.0, 2.0, 0.0], [4.0, 4.0, 4.0]])
  pred = np.array([[2.2, 1.0, 5.0], [4.0, 5.2, -1.0]])
  # Valid (gt > 0): errors .2, -1, 0, 1.2, -5.
  res = metrics.depth_metrics(pred, gt)
  assert res['rmse'] == pytest.approx(math.sqrt((0.04 + 1 + 0 + 1.44 + 25) / 5), abs=1e-12)
  assert res['abs_rel'] == pytest.approx((0.1 + 0.5 + 0 + 0.3 + 1.25) / 5, abs=1e-12)
  # Ratios max(p/g, g/p): 1.1 yes, 2 no, 1 yes, 1.3 no, negative prediction never counts.
  assert res['delta_1_25'] == pytest.approx(2 / 5, abs=1e-12)
  assert res['mae'] == pytest.approx(7.4 / 5, abs=1e-12)
  mask = np.array([[True, True, True], [True, True, False]])
  res = metrics.depth_metrics(pred, gt, mask)
  assert res['rmse'] == pytest.approx(math.sqrt(2.48 / 4), abs=1e-12)
  assert res['delta_1_25'] == 0.5 and res['mae'] == pytest.approx(2.4 / 4, abs=1e-12)
  # A prediction under 0.8 x gt fails delta by the g / p side: 1 / 0.79 > 1.25.
  assert metrics.depth_metrics(np.array([[0.79]]), np.array([[1.0]]))['delta_1_25'] == 0.0
  assert metrics.depth_metrics(np.array([[0.81]]), np.array([[1.0]]))['delta_1_25'] == 1.0
  empty = metrics.depth_metrics(pred, np.zeros_like(gt))
  assert set(empty) == {'rmse', 'abs_rel', 'delta_1_25', 'mae'} and all(math.isnan(v) for v in empty.values())
  with pytest.raises(ValueError, match='mask has shape'):
    metrics.depth_metrics(pred, gt, mask[:1])
