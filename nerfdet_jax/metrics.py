"""Evaluation metrics, host side, plain numpy: indoor 3D detection mAP, PSNR, SSIM, depth errors, and the share of
the lifted views an opacity hides.

Detection follows the original's protocol (mmdetection3d `indoor_eval`, docs/conventions.md): per class, VOC
all-point ("area") AP at IoU thresholds 0.25 and 0.5 with a strict `IoU > threshold`, greedy matching without
fallback, and the result keys mmdetection3d users already parse (`chair_AP_0.25`, `mAP_0.50`, ...).

Boxes are `(cx, cy, cz, dx, dy, dz)` centre + size in world metres, axis-aligned, or `(..., yaw)` oriented (the
yaw convention of `nerfdet_jax.boxes`). Labels are 0-based indices into `class_names`. Everything here is computed
in float64 and returns Python floats, except the IoU of oriented boxes: `boxes.oriented_iou` in float32, as
mmdetection3d's.
"""

from collections.abc import Mapping, Sequence
import warnings

import jax
import jax.numpy as jnp
import numpy as np

from nerfdet_jax import boxes as boxes_lib
from nerfdet_jax.config_defaults import SCANNET_CLASSES

# mmdetection3d clamps the IoU union to this, so boxes of zero volume get IoU 0 instead of 0 / 0.
_UNION_EPS = 1e-8
SSIM_FILTER_SIZE = 11
SSIM_FILTER_SIGMA = 1.5
SSIM_K1 = 0.01
SSIM_K2 = 0.03
# Metres in front of its image row's median depth for a pixel to count as foreground (`foreground_pixels`).
FOREGROUND_GAP = 0.5


# ------------------------------------------------------------------ detection


def _box_iou_3d(boxes_a: np.ndarray, boxes_b: np.ndarray) -> np.ndarray:
  """3D IoU. boxes_a: [N, 6 or 7], boxes_b: [M, 6 or 7] centre + size (+ yaw) -> [N, M] float64; axis-aligned in
  float64 when every yaw is 0 (or absent), else the oriented IoU (bird's-eye polygon intersection x z overlap)."""
  if np.any(boxes_a[:, 6:7] != 0) or np.any(boxes_b[:, 6:7] != 0):
    return _oriented_iou_host(boxes_a, boxes_b)
  lo_a = boxes_a[:, None, :3] - boxes_a[:, None, 3:6] / 2
  hi_a = boxes_a[:, None, :3] + boxes_a[:, None, 3:6] / 2
  lo_b = boxes_b[None, :, :3] - boxes_b[None, :, 3:6] / 2
  hi_b = boxes_b[None, :, :3] + boxes_b[None, :, 3:6] / 2
  overlap = np.clip(np.minimum(hi_a, hi_b) - np.maximum(lo_a, lo_b), 0.0, None)
  intersection = np.prod(overlap, axis=-1)
  volume_a = np.prod(boxes_a[:, 3:6], axis=-1)[:, None]
  volume_b = np.prod(boxes_b[:, 3:6], axis=-1)[None, :]
  return intersection / np.maximum(volume_a + volume_b - intersection, _UNION_EPS)


@jax.jit
def _oriented_iou_jit(a, b):
  return boxes_lib.oriented_iou(a, b)


def _bucket(n: int) -> int:
  return max(8, 1 << (max(n, 1) - 1).bit_length())


def _oriented_iou_host(boxes_a: np.ndarray, boxes_b: np.ndarray) -> np.ndarray:
  """`boxes.oriented_iou` of [N, 7] and [M, 7] host arrays -> [N, M] float64. Both are padded to a power of two (at
  least 8) with unit boxes far away, so the compiled program is reused across scenes and classes instead of being
  built for every (N, M) (op-by-op dispatch compiles each operation per shape: minutes over an evaluation)."""
  pad = lambda x: np.concatenate([x, np.tile([[1e6, 1e6, 0, 1, 1, 1, 0]], (_bucket(len(x)) - len(x), 1))])
  iou = _oriented_iou_jit(jnp.asarray(pad(boxes_a[:, :7]), jnp.float32), jnp.asarray(pad(boxes_b[:, :7]), jnp.float32))
  return np.asarray(iou, np.float64)[:len(boxes_a), :len(boxes_b)]


def _parse_boxes(boxes, what: str) -> np.ndarray:
  """[K, 6] or [K, 7] (+ yaw) array-like -> [K, 7] float64 (yaw 0 added), with a clear error for anything else."""
  boxes = np.asarray(boxes, dtype=np.float64)
  if boxes.size == 0:
    return np.zeros((0, 7))
  if boxes.ndim != 2 or boxes.shape[1] not in (6, 7):
    raise ValueError(f'{what}: expected boxes of shape [K, 6] (centre, size) or [K, 7] (+ yaw), got {boxes.shape}.')
  if not np.all(np.isfinite(boxes)):
    raise ValueError(f'{what}: boxes contain NaN or inf; drop or fix those boxes before evaluation.')
  if np.any(boxes[:, 3:6] < 0):
    raise ValueError(f'{what}: box sizes (columns 3-5) must be >= 0.')
  if boxes.shape[1] == 6:
    boxes = np.concatenate([boxes, np.zeros((boxes.shape[0], 1))], axis=1)
  return boxes


def _parse_labels(labels, count: int, num_classes: int, what: str) -> np.ndarray:
  labels = np.asarray(labels).reshape(-1)
  if labels.shape[0] != count:
    raise ValueError(f'{what}: {labels.shape[0]} labels for {count} boxes.')
  if count and not np.issubdtype(labels.dtype, np.integer):
    if not np.all(labels == np.round(labels)):
      raise ValueError(f'{what}: labels must be integer class indices, got {labels.dtype} values.')
  labels = labels.astype(np.int64)
  if count and (labels.min() < 0 or labels.max() >= num_classes):
    raise ValueError(f'{what}: labels must lie in [0, {num_classes}) (the class_names order), got '
                     f'{labels.min()}..{labels.max()}; drop padding (box_mask False) before evaluation.')
  return labels


def _parse_scene(prediction: Mapping, ground_truth: Mapping, scene: int, num_classes: int):
  for name, record, keys in (('predictions', prediction, ('boxes', 'scores', 'labels')),
                             ('ground_truths', ground_truth, ('boxes', 'labels'))):
    missing = [key for key in keys if key not in record]
    if missing:
      raise ValueError(f'{name}[{scene}] lacks the key(s) {missing}; it needs {list(keys)}.')
  pred_boxes = _parse_boxes(prediction['boxes'], f'predictions[{scene}]')
  scores = np.asarray(prediction['scores'], dtype=np.float64).reshape(-1)
  if scores.shape[0] != pred_boxes.shape[0]:
    raise ValueError(f'predictions[{scene}]: {scores.shape[0]} scores for {pred_boxes.shape[0]} boxes.')
  if not np.all(np.isfinite(scores)):
    raise ValueError(f'predictions[{scene}]: scores contain NaN or inf.')
  pred_labels = _parse_labels(prediction['labels'], pred_boxes.shape[0], num_classes, f'predictions[{scene}]')
  gt_boxes = _parse_boxes(ground_truth['boxes'], f'ground_truths[{scene}]')
  gt_labels = _parse_labels(ground_truth['labels'], gt_boxes.shape[0], num_classes, f'ground_truths[{scene}]')
  return pred_boxes, scores, pred_labels, gt_boxes, gt_labels


def average_precision_area(recall: np.ndarray, precision: np.ndarray) -> float:
  """VOC all-point ("area") AP of one precision / recall curve, as mmdetection3d's `average_precision`.

  The curve is framed by (recall 0, precision 0) and (recall 1, precision 0), precision is made monotone
  (non-increasing) from the right, and AP = sum over recall steps of (r_i - r_{i-1}) * p_interp_i.

  Args:
    recall: [D] cumulative recall after each detection (non-decreasing), in score order.
    precision: [D] cumulative precision after each detection.

  Returns:
    AP in [0, 1]; 0 for an empty curve.
  """
  framed_recall = np.concatenate([[0.0], recall, [1.0]])
  framed_precision = np.concatenate([[0.0], precision, [0.0]])
  monotone = np.maximum.accumulate(framed_precision[::-1])[::-1]
  # Steps where recall does not move add 0, so summing every step equals summing the changes only.
  return float(np.sum(np.diff(framed_recall) * monotone[1:]))


def _class_tp(scene_dets, iou_thresholds: Sequence[float]) -> np.ndarray:
  """True / false positives of one class, in descending score order, per threshold.

  scene_dets: list of (scores [k], best_iou [k], best_gt [k] class-wide GT index) per scene, in scene order.
  Returns tp [T, D] bool over the D detections sorted by descending score, stable (ties: scene, then input order).
  """
  scores = np.concatenate([s for s, _, _ in scene_dets])
  best_iou = np.concatenate([i for _, i, _ in scene_dets])
  best_gt = np.concatenate([g for _, _, g in scene_dets])
  order = np.argsort(-scores, kind='stable')
  best_iou, best_gt = best_iou[order], best_gt[order]
  tp = np.zeros((len(iou_thresholds), scores.shape[0]), dtype=bool)
  for t, threshold in enumerate(iou_thresholds):
    hit = np.flatnonzero(best_iou > threshold)
    # Greedy matching without fallback: among detections whose best GT is g and clears the threshold, only the
    # first in score order takes g; the later ones are false positives even if another GT would have fitted.
    _, first = np.unique(best_gt[hit], return_index=True)
    tp[t, hit[first]] = True
  return tp


def indoor_map(predictions: Sequence[Mapping], ground_truths: Sequence[Mapping],
               iou_thresholds: Sequence[float] = (0.25, 0.5),
               class_names: Sequence[str] = SCANNET_CLASSES) -> dict[str, float]:
  """Indoor 3D detection AP / recall per class and their means, mmdetection3d's `indoor_eval` protocol.

  Per class, the detections of all scenes are sorted by descending score with a STABLE sort (ties keep scene order,
  then the order inside the scene's arrays; mmdetection3d's quicksort leaves tie order unspecified). Each detection
  is compared with the same-class ground truths of its own scene only and takes the one of highest IoU (the first
  such box on equal IoU). It is a true positive if that IoU > threshold (strict) and that box is not matched yet;
  otherwise it is a false positive, with no fallback to the next-best box. recall = cumsum(tp) / n_gt,
  precision = cumsum(tp) / max(cumsum(tp + fp), eps), AP is the VOC all-point area (`average_precision_area`),
  and the class recall is the recall after the last detection (0 for a class with ground truth but no detection).

  Classes without any ground truth in `ground_truths` get NaN for their AP and recall (every class keeps its keys,
  so logs line up from one evaluation to the next) and are left out of mAP / mAR, which are unweighted means over
  the classes that have ground truth (NaN if none has). mmdetection3d leaves out classes with neither ground truth
  nor detections and gives NaN (which poisons its mAP) for classes with detections but no ground truth; wherever its
  mAP is finite, ours equals it. IoU is axis-aligned 3D IoU in float64 (mmdetection3d: float32) when every yaw is 0,
  else the oriented 3D IoU (`boxes.oriented_iou`, float32), as mmdetection3d's depth boxes.

  Args:
    predictions: one dict per scene: boxes [K, 6] (centre, size; world metres) or [K, 7] (+ yaw), scores [K],
      labels [K] int in [0, len(class_names)).
    ground_truths: one dict per scene, in the same order: boxes [G, 6] or [G, 7], labels [G]. No padding:
      drop rows whose box_mask is False first.
    iou_thresholds: IoU thresholds, e.g. (0.25, 0.5).
    class_names: names in label order (default: the 18 ScanNet classes).

  Returns:
    {f'{name}_AP_{thr:.2f}', f'{name}_rec_{thr:.2f}' for every class, f'mAP_{thr:.2f}', f'mAR_{thr:.2f}'} -> float,
    per threshold in the order: class APs, mAP, class recalls, mAR (as mmdetection3d).
  """
  if len(predictions) != len(ground_truths):
    raise ValueError(f'indoor_map: {len(predictions)} prediction scenes but {len(ground_truths)} ground-truth '
                     'scenes; pass one entry per scene, in the same order, in both lists.')
  iou_thresholds = tuple(float(t) for t in iou_thresholds)
  num_classes = len(class_names)
  scenes = [_parse_scene(p, g, s, num_classes) for s, (p, g) in enumerate(zip(predictions, ground_truths))]

  ap = np.full((len(iou_thresholds), num_classes), np.nan)
  recall = np.full((len(iou_thresholds), num_classes), np.nan)
  for c in range(num_classes):
    scene_dets = []
    n_gt = 0
    for pred_boxes, scores, pred_labels, gt_boxes, gt_labels in scenes:
      gts = gt_boxes[gt_labels == c]
      is_c = pred_labels == c
      dets = pred_boxes[is_c]
      if len(dets):
        if len(gts):
          iou = _box_iou_3d(dets, gts)
          best = np.argmax(iou, axis=1)
          best_iou = iou[np.arange(len(dets)), best]
        else:
          best = np.zeros(len(dets), dtype=np.int64)
          best_iou = np.full(len(dets), -np.inf)
        scene_dets.append((scores[is_c], best_iou, best + n_gt))
      n_gt += len(gts)
    if n_gt == 0:
      continue
    if not scene_dets:
      ap[:, c] = 0.0
      recall[:, c] = 0.0
      continue
    tp = _class_tp(scene_dets, iou_thresholds)
    tp_cum = np.cumsum(tp, axis=1)
    # cumsum(tp + fp) is the detection count so far, >= 1: mmdetection3d's eps clamp never acts.
    n_dets = np.arange(1, tp.shape[1] + 1)
    for t in range(len(iou_thresholds)):
      class_recall = tp_cum[t] / n_gt
      class_precision = tp_cum[t] / n_dets
      ap[t, c] = average_precision_area(class_recall, class_precision)
      recall[t, c] = class_recall[-1]

  has_gt = ~np.isnan(ap[0])
  results = {}
  for t, threshold in enumerate(iou_thresholds):
    suffix = f'{threshold:.2f}'
    for c, name in enumerate(class_names):
      results[f'{name}_AP_{suffix}'] = float(ap[t, c])
    results[f'mAP_{suffix}'] = float(np.mean(ap[t, has_gt])) if has_gt.any() else float('nan')
    for c, name in enumerate(class_names):
      results[f'{name}_rec_{suffix}'] = float(recall[t, c])
    results[f'mAR_{suffix}'] = float(np.mean(recall[t, has_gt])) if has_gt.any() else float('nan')
  return results


def format_ap_table(results: Mapping[str, float], class_names: Sequence[str] = SCANNET_CLASSES,
                    iou_thresholds: Sequence[float] = (0.25, 0.5)) -> str:
  """The per-class table mmdetection3d prints after `indoor_eval` (terminaltables AsciiTable layout).

  Columns: classes, then AP_<thr> and AR_<thr> per threshold; one row per class in label order, then a footing row
  'Overall' with mAP / mAR, values with 4 decimals ('nan' for classes without ground truth).

  Args:
    results: the dict `indoor_map` returns.
    class_names: the names passed to `indoor_map`.
    iou_thresholds: the thresholds passed to `indoor_map`.

  Returns:
    The table as one multi-line string (no trailing newline).
  """
  suffixes = [f'{float(t):.2f}' for t in iou_thresholds]
  header = ['classes'] + [f'{kind}_{s}' for s in suffixes for kind in ('AP', 'AR')]

  def cells(ap_key, rec_key):
    row = []
    for s in suffixes:
      for key in (ap_key(s), rec_key(s)):
        if key not in results:
          raise KeyError(f'format_ap_table: {key!r} is not in results; pass the class_names and iou_thresholds '
                         'that indoor_map was called with.')
        row.append(f'{results[key]:.4f}')
    return row

  body = [[name] + cells(lambda s, n=name: f'{n}_AP_{s}', lambda s, n=name: f'{n}_rec_{s}') for name in class_names]
  footing = ['Overall'] + cells(lambda s: f'mAP_{s}', lambda s: f'mAR_{s}')
  widths = [max(len(row[i]) for row in [header, *body, footing]) for i in range(len(header))]
  border = '+' + '+'.join('-' * (w + 2) for w in widths) + '+'

  def line(row):
    return '|' + '|'.join(f' {cell.ljust(w)} ' for cell, w in zip(row, widths)) + '|'

  lines = [border, line(header), border, *(line(row) for row in body), border, line(footing), border]
  return '\n'.join(lines)


# ------------------------------------------------------------------ images and depth


def _float_images(pred, gt, what: str, ndim: int) -> tuple[np.ndarray, np.ndarray]:
  pred = np.asarray(pred)
  gt = np.asarray(gt)
  for name, image in (('pred', pred), ('gt', gt)):
    if not np.issubdtype(image.dtype, np.floating):
      raise ValueError(f'{what}: {name} has dtype {image.dtype}; pass float arrays (images in [0, 1]: divide '
                       'uint8 images by 255).')
  if pred.shape != gt.shape or pred.ndim != ndim:
    raise ValueError(f'{what}: pred {pred.shape} and gt {gt.shape} must have the same shape with {ndim} axes.')
  return pred.astype(np.float64), gt.astype(np.float64)


def _mask(mask, shape: tuple[int, ...], what: str) -> np.ndarray:
  if mask is None:
    return np.ones(shape, dtype=bool)
  mask = np.asarray(mask)
  if mask.shape != shape:
    raise ValueError(f'{what}: mask has shape {mask.shape}, expected {shape}.')
  return mask.astype(bool)


def psnr(pred, gt, mask=None) -> float:
  """Peak signal-to-noise ratio with peak 1: -10 log10(MSE).

  Args:
    pred, gt: [H, W, 3] float RGB in [0, 1].
    mask: optional [H, W] bool; the MSE is taken over the True pixels (all channels).

  Returns:
    PSNR in dB; inf for identical images, NaN for an empty mask.
  """
  pred, gt = _float_images(pred, gt, 'psnr', 3)
  valid = _mask(mask, pred.shape[:2], 'psnr')
  if not valid.any():
    return float('nan')
  mse = np.mean((pred[valid] - gt[valid]) ** 2)
  with np.errstate(divide='ignore'):
    return float(-10.0 * np.log10(mse))


def _gaussian_window() -> np.ndarray:
  """[SSIM_FILTER_SIZE] normalised Gaussian taps with sigma SSIM_FILTER_SIGMA, centred."""
  offsets = np.arange(SSIM_FILTER_SIZE) - (SSIM_FILTER_SIZE - 1) / 2
  taps = np.exp(-0.5 * (offsets / SSIM_FILTER_SIGMA) ** 2)
  return taps / taps.sum()


def _filter_valid(images: np.ndarray, taps: np.ndarray) -> np.ndarray:
  """Separable 'valid' correlation over axes 0 and 1. images: [H, W, ...] -> [H - n + 1, W - n + 1, ...]."""
  n = taps.shape[0]
  rows = images.shape[0] - n + 1
  out = sum(taps[i] * images[i:i + rows] for i in range(n))
  cols = images.shape[1] - n + 1
  return sum(taps[j] * out[:, j:j + cols] for j in range(n))


def ssim(pred, gt) -> float:
  """Structural similarity, Gaussian-window form (Wang et al. 2004), as `dm_pix.ssim` with its defaults.

  Data range 1, an 11-tap Gaussian window with sigma 1.5 (normalised to sum 1), K1 = 0.01, K2 = 0.03, population
  (not sample) local variances, 'valid' filtering (only windows wholly inside the image), the SSIM map of each
  channel averaged over its pixels and then over the channels. This equals dm_pix.ssim(pred, gt) and
  skimage.metrics.structural_similarity(pred, gt, channel_axis=-1, data_range=1, gaussian_weights=True, sigma=1.5,
  use_sample_covariance=False), whose reflected borders are cropped away before the mean. The original called
  skimage with its defaults instead (uniform 7x7 window, sample covariance, no data_range: docs/conventions.md);
  numbers from the two forms are not interchangeable.

  Args:
    pred, gt: [H, W, C] float in [0, 1] (C = 3 for RGB), H and W >= 11.

  Returns:
    Mean SSIM in [-1, 1]; 1 for identical images.
  """
  pred, gt = _float_images(pred, gt, 'ssim', 3)
  if min(pred.shape[:2]) < SSIM_FILTER_SIZE:
    raise ValueError(f'ssim: images must be at least {SSIM_FILTER_SIZE}x{SSIM_FILTER_SIZE} pixels for the '
                     f'{SSIM_FILTER_SIZE}-tap window, got {pred.shape[:2]}.')
  taps = _gaussian_window()
  mu_pred = _filter_valid(pred, taps)
  mu_gt = _filter_valid(gt, taps)
  var_pred = _filter_valid(pred * pred, taps) - mu_pred ** 2
  var_gt = _filter_valid(gt * gt, taps) - mu_gt ** 2
  covariance = _filter_valid(pred * gt, taps) - mu_pred * mu_gt
  c1 = SSIM_K1 ** 2
  c2 = SSIM_K2 ** 2
  ssim_map = ((2 * mu_pred * mu_gt + c1) * (2 * covariance + c2)
              / ((mu_pred ** 2 + mu_gt ** 2 + c1) * (var_pred + var_gt + c2)))
  return float(np.mean(ssim_map))


def foreground_pixels(depth: np.ndarray, gap: float = FOREGROUND_GAP) -> np.ndarray:
  """[H, W] bool: pixels with depth whose surface lies more than `gap` metres in front of their image row's
  median depth (over the row's pixels with depth): furniture before the walls, where a ray crosses one surface
  and then another behind it. A row with no depth has none."""
  depth = np.asarray(depth, np.float64)
  known = np.where(depth > 0, depth, np.nan)
  with warnings.catch_warnings():
    warnings.simplefilter('ignore', RuntimeWarning)          # a row without depth: its median is nan
    median = np.nanmedian(known, axis=1, keepdims=True)
  return (depth > 0) & (depth < median - gap)


def depth_metrics_by_side(pred, gt, gap: float = FOREGROUND_GAP) -> dict[str, float]:
  """`depth_metrics`' RMSE and delta < 1.25 apart on the foreground (`foreground_pixels` of gt) and on the rest:
  {foreground, background}_{rmse, delta_1_25}; nan for a side without pixels."""
  front = foreground_pixels(gt, gap)
  out = {}
  for side, mask in (('foreground', front), ('background', ~front)):
    side_metrics = depth_metrics(pred, gt, mask)
    out.update({f'{side}_{key}': side_metrics[key] for key in ('rmse', 'delta_1_25')})
  return out


def mean_records(records: list[dict]) -> dict[str, float]:
  """The mean of each metric over the records where it is not nan (`scene_id` aside), in the order the keys first
  appear; a record without a key (a view without depth has no `depth_*`) counts as nan there."""
  keys = list(dict.fromkeys(key for record in records for key in record if key != 'scene_id'))
  with warnings.catch_warnings():
    warnings.simplefilter('ignore', RuntimeWarning)          # a metric that is nan in every record stays nan
    return {key: float(np.nanmean([r.get(key, np.nan) for r in records])) for key in keys}


def depth_metrics(pred, gt, mask=None) -> dict[str, float]:
  """Depth errors over the pixels with gt > 0 (and mask).

  Args:
    pred: [H, W] float rendered depth, metres.
    gt: [H, W] float sensor depth, metres; 0 (or negative / NaN) where missing.
    mask: optional [H, W] bool, further restricting the pixels.

  Returns:
    rmse: sqrt(mean((pred - gt)^2)), metres: a true root (the original's "RMSE" had no square root: an MSE).
    abs_rel: mean(|pred - gt| / gt).
    delta_1_25: fraction of pixels with max(pred / gt, gt / pred) < 1.25 (pred <= 0 never counts).
    mae: mean(|pred - gt|), metres.
    All NaN when no pixel is valid.
  """
  pred, gt = _float_images(pred, gt, 'depth_metrics', 2)
  valid = _mask(mask, gt.shape, 'depth_metrics') & (gt > 0)
  if not valid.any():
    return dict(rmse=float('nan'), abs_rel=float('nan'), delta_1_25=float('nan'), mae=float('nan'))
  p, g = pred[valid], gt[valid]
  error = p - g
  positive = p > 0
  ratio = np.maximum(p / g, g / np.where(positive, p, 1.0))
  return dict(
      rmse=float(np.sqrt(np.mean(error ** 2))),
      abs_rel=float(np.mean(np.abs(error) / g)),
      delta_1_25=float(np.mean(positive & (ratio < 1.25))),
      mae=float(np.mean(np.abs(error))),
  )


def hidden_view_shares(transmittance: np.ndarray, seen: np.ndarray, near: np.ndarray | None,
                       free: np.ndarray | None) -> dict[str, np.ndarray]:
  """Per (voxel, view) pair the lifting reads: is the view hidden (T < 0.5)? transmittance, seen: [V, P] (seen:
  the view reads the voxel); near / free: [P] voxel masks or None. Returns the hidden indicators of all pairs and
  of the near / free voxels' pairs, and per voxel seen by a view sum_v T_v / count."""
  hidden = transmittance < 0.5
  out = {'all': hidden[seen]}
  if near is not None:
    out['near'] = hidden[seen & near[None]]
    out['free'] = hidden[seen & free[None]]
  count = seen.sum(0)
  out['reach'] = (np.where(seen, transmittance, 0.0).sum(0) / np.maximum(count, 1))[count > 0]
  return out
