"""Evaluation: the sharded detection program, the indoor mAP protocol, predictions on disk, and (with `nvs`)
novel-view synthesis and depth metrics of the NeRF branch on the held-out target views."""

import json
import os
from typing import Any

from absl import logging
import jax
import jax.numpy as jnp
import ml_collections
import numpy as np
from jax.experimental import multihost_utils
from jax.sharding import PartitionSpec as P

from nerfdet_jax import boxes as boxes_lib
from nerfdet_jax import metrics
from nerfdet_jax import rendering
from nerfdet_jax import sharding
from nerfdet_jax import targets
from nerfdet_jax.data import pipeline


def detect_scene(outputs: dict, origin: jax.Array, config: ml_collections.ConfigDict) -> dict:
  """Decoded, NMS-ed detections of ONE scene from its head outputs (leading scene axis already indexed)."""
  h = config.head
  n_levels = len(outputs['cls'])
  level_pts = targets.level_points(origin, config.model.n_voxels, config.model.voxel_size, n_levels)
  valid = targets.level_valid_masks(outputs['count'], n_levels)
  return boxes_lib.decode_detections(
      [c.reshape(-1, c.shape[-1]).astype(jnp.float32) for c in outputs['cls']],
      [c.reshape(-1).astype(jnp.float32) for c in outputs['ctr']],
      [r.reshape(-1, 6).astype(jnp.float32) for r in outputs['reg']],
      [p.reshape(-1, 3) for p in level_pts], [v.reshape(-1) for v in valid],
      nms_pre=h.nms_pre, score_thr=h.score_thr, iou_thr=h.iou_thr, max_outputs=h.max_outputs)


def make_predict_fn(config: ml_collections.ConfigDict, model, mesh):
  """Jitted `(variables, batch) -> detections` with leading scene axis, data-parallel over the mesh."""
  axis = sharding.DATA_AXIS

  def per_device(variables, batch):
    outputs = model.apply(variables, batch, train=False, render=False)
    per_scene = []
    for s in range(batch['images'].shape[0]):
      scene_out = {k: ([x[s] for x in v] if isinstance(v, list) else v[s]) for k, v in outputs.items()
                   if k in ('cls', 'ctr', 'reg', 'count')}
      per_scene.append(detect_scene(scene_out, batch['origin'][s], config))
    return jax.tree.map(lambda *xs: jnp.stack(xs), *per_scene)

  mapped = jax.shard_map(per_device, mesh=mesh, in_specs=(P(), P(axis)), out_specs=P(axis), check_vma=False)
  return jax.jit(mapped)


def _to_host(tree: Any) -> Any:
  if jax.process_count() > 1:
    return multihost_utils.process_allgather(tree, tiled=True)
  return jax.device_get(tree)


def _gather_host(array: np.ndarray) -> np.ndarray:
  if jax.process_count() > 1:
    return np.asarray(multihost_utils.process_allgather(array, tiled=True))
  return array


def evaluate(config: ml_collections.ConfigDict, model, variables: dict, mesh, *, split: str | None = None,
             max_scenes: int = -1, out_dir: str | None = None, nvs: bool = False, logger=None,
             step: int | None = None) -> tuple[dict[str, Any], list[dict]]:
  """Detection mAP (and NVS metrics when `nvs`) over the evaluation split.

  Returns (results, predictions): results holds the indoor_map keys (`mAP_0.25`, `<class>_AP_0.25`, ...);
  predictions is one dict per scene (scene_id, boxes [K, 6], scores [K], labels [K]) with only valid detections.
  When out_dir is given (process 0), writes results.json and predictions.json there.
  """
  split = split or config.data.val_split
  predict = make_predict_fn(config, model, mesh)
  loader = pipeline.make_loader(config, split, train=False)
  class_names = tuple(config.data.class_names)
  predictions, ground_truths, nvs_records = [], [], []
  for host_batch in loader:
    batch = sharding.device_batch(host_batch, mesh)
    dets = _to_host(predict(variables, batch))
    scene_ids = _gather_host(np.asarray([str(s) for s in host_batch['scene_id']]))
    scene_valid = _gather_host(host_batch['scene_valid'])
    gt_boxes, gt_labels = _gather_host(host_batch['boxes']), _gather_host(host_batch['labels'])
    gt_mask = _gather_host(host_batch['box_mask'])
    for s in range(len(scene_ids)):
      if not scene_valid[s]:
        continue
      keep = np.asarray(dets['valid'][s], bool)
      predictions.append({'scene_id': str(scene_ids[s]), 'boxes': np.asarray(dets['boxes'][s])[keep],
                          'scores': np.asarray(dets['scores'][s])[keep],
                          'labels': np.asarray(dets['labels'][s])[keep]})
      mask = np.asarray(gt_mask[s], bool)
      ground_truths.append({'boxes': np.asarray(gt_boxes[s])[mask], 'labels': np.asarray(gt_labels[s])[mask]})
    if nvs:
      nvs_records.extend(render_novel_views(config, model, variables, host_batch, out_dir))
    if 0 < max_scenes <= len(predictions):
      predictions, ground_truths = predictions[:max_scenes], ground_truths[:max_scenes]
      break
  results = metrics.indoor_map(predictions, ground_truths, iou_thresholds=tuple(config.eval.iou_thresholds),
                               class_names=class_names)
  results = {k: float(v) for k, v in results.items()}
  results['num_scenes'] = len(predictions)
  if nvs_records:
    for key in nvs_records[0]:
      if key != 'scene_id':
        results[f'nvs_{key}'] = float(np.mean([r[key] for r in nvs_records]))
  if step is not None:
    results['step'] = int(step)
  if out_dir and jax.process_index() == 0:
    write_results(out_dir, results, predictions, class_names)
  logging.info('\n%s', metrics.format_ap_table(results, class_names, tuple(config.eval.iou_thresholds)))
  return results, predictions


def write_results(out_dir: str, results: dict, predictions: list[dict], class_names: tuple[str, ...]) -> None:
  os.makedirs(out_dir, exist_ok=True)
  _write_json(os.path.join(out_dir, 'results.json'), results)
  _write_json(os.path.join(out_dir, 'predictions.json'), [
      {'scene_id': p['scene_id'], 'boxes': np.round(p['boxes'], 5).tolist(),
       'scores': np.round(p['scores'], 5).tolist(), 'labels': p['labels'].astype(int).tolist(),
       'classes': [class_names[int(l)] for l in p['labels']]} for p in predictions])


def _write_json(path: str, payload: Any) -> None:
  tmp = f'{path}.tmp-{os.getpid()}'
  with open(tmp, 'w') as f:
    json.dump(payload, f, indent=1)
  os.replace(tmp, path)


# ----------------------------------------------------------------------------------------------- NVS

def make_render_fn(config: ml_collections.ConfigDict, model):
  """Jitted `(variables, scene_batch, target_index) -> dict(rgb [H, W, 3], depth [H, W], opacity, valid)` that
  renders one held-out target view of ONE scene (batch with a leading axis of 1) with deterministic samples,
  in chunks of config.nerf.render_chunk rays."""
  n = config.nerf

  def render(variables, batch, target_index):
    outputs = model.apply(variables, batch, train=False, render=False, return_fields=True)
    fields = outputs['fields']
    intr = batch['target_intrinsics'][0, target_index].astype(jnp.float32)
    w2c = batch['target_world2cam'][0, target_index].astype(jnp.float32)
    return rendering.render_image(
        fields['field_fn'], intr, w2c, batch['target_images'].shape[2:4], n.near, n.far, n.n_samples,
        fields['images'][0], fields['features'][0], fields['world2cam'][0], fields['intrinsics'][0],
        config.model.feature_stride, chunk=n.render_chunk, margin=n.margin)

  return jax.jit(render, static_argnums=())


def render_novel_views(config, model, variables, host_batch, out_dir) -> list[dict]:
  """Renders the first config.eval.nvs_views target views of each valid scene of a host batch; returns per-view
  metric records and writes colour / depth PNGs beside the ground truth into out_dir/nvs."""
  import cv2  # pylint: disable=g-import-not-at-top
  render = make_render_fn(config, model)
  margin = config.nerf.margin
  records = []
  arrays = {k: v for k, v in host_batch.items() if isinstance(v, np.ndarray) and v.dtype.kind in 'biuf'}
  for s in range(host_batch['images'].shape[0]):
    if not host_batch['scene_valid'][s]:
      continue
    scene = jax.tree.map(lambda x: jnp.asarray(x[s:s + 1]), arrays)
    for v in range(min(config.eval.nvs_views, host_batch['target_images'].shape[1])):
      out = jax.device_get(render(variables, scene, v))
      gt = host_batch['target_images'][s, v].astype(np.float32) / 255.0
      gt = gt[margin:gt.shape[0] - margin, margin:gt.shape[1] - margin] if margin else gt
      pred = np.clip(np.asarray(out['rgb']), 0.0, 1.0)
      record = {'scene_id': str(host_batch['scene_id'][s]), 'psnr': metrics.psnr(pred, gt),
                'ssim': metrics.ssim(pred, gt)}
      gt_depth = host_batch['target_depth'][s, v]
      gt_depth = gt_depth[margin:gt_depth.shape[0] - margin, margin:gt_depth.shape[1] - margin] if margin else gt_depth
      if np.any(gt_depth > 0):
        record.update({f'depth_{k}': val for k, val in metrics.depth_metrics(np.asarray(out['depth']),
                                                                            gt_depth).items()})
      records.append(record)
      if out_dir and jax.process_index() == 0:
        folder = os.path.join(out_dir, 'nvs')
        os.makedirs(folder, exist_ok=True)
        name = f'{record["scene_id"]}_view{v}'
        cv2.imwrite(os.path.join(folder, f'{name}_rgb.png'),
                    cv2.cvtColor((np.concatenate([pred, gt], axis=1) * 255).astype(np.uint8), cv2.COLOR_RGB2BGR))
        depth_mm = np.concatenate([np.asarray(out['depth']), gt_depth], axis=1) * 1000.0
        cv2.imwrite(os.path.join(folder, f'{name}_depth.png'), np.clip(depth_mm, 0, 65535).astype(np.uint16))
  return records
