"""Detection (and, with held-out frames, novel views) on a custom capture folder with a trained model
(`run_capture`, behind `eval.py --scene`)."""

import os
from typing import Any

from absl import logging
import jax
import ml_collections
import numpy as np

from nerfdet_jax import capture
from nerfdet_jax import eval_lib
from nerfdet_jax import files
from nerfdet_jax import novel_views
from nerfdet_jax import pictures as pics
from nerfdet_jax import sharding


def run_capture(config: ml_collections.ConfigDict, model, variables: dict, folder: str, out_dir: str, *,
                nvs: bool = False, step: int | None = None) -> dict[str, Any]:
  """Detection on a custom capture folder (`capture.make_capture_batch`) on one local device; writes into out_dir:

    predictions.json   [one scene record as evaluate writes it, plus origin (the grid centre used)]
    capture.json       the frames used (sources / targets), the grid placement, the counts, NVS metrics
    visualize/         the pictures of `scene_pictures` (points from the depth of a few chosen frames)
    nvs/               with `nvs` and held-out targets, as `render_novel_views`

  Args:
    config: the run's config; model: train_lib.create_model(config); variables: {'params', 'batch_stats'}
      (host or device arrays).
    folder: the capture folder; out_dir: where to write.
    nvs: also render the held-out target views (config.data.eval_target_views of them).
    step: the checkpoint's step, recorded in capture.json.

  Returns:
    The capture.json record (with 'predictions': the scene's detections as numpy arrays).
  """
  batch, info = capture.make_capture_batch(config, folder)
  mesh = sharding.make_mesh(jax.local_devices()[:1])
  variables = jax.device_put(variables, sharding.replicated(mesh))
  predict = eval_lib.make_predict_fn(config, model, mesh)
  dets = jax.device_get(predict(variables, sharding.device_batch(batch, mesh)))
  keep = np.asarray(dets['valid'][0], bool)
  prediction = {'scene_id': info['scene_id'], **{k: np.asarray(dets[k][0])[keep]
                                                  for k in ('boxes', 'scores', 'labels')}}
  class_names = tuple(config.data.class_names)
  os.makedirs(out_dir, exist_ok=True)
  record = dict(eval_lib.prediction_record(prediction, class_names), origin=np.round(info['origin'], 5).tolist())
  files.write_json_atomic(os.path.join(out_dir, 'predictions.json'), [record])
  scene = {k: v[0] for k, v in batch.items()}
  pictures = pics.scene_pictures(config, scene, prediction, info['gt_boxes'], info['gt_labels'],
                                 os.path.join(out_dir, 'visualize'), info['points'], info['point_colors'])
  nvs_records = []
  if nvs:
    if batch['target_images'].shape[1] == 0:
      logging.warning('--nvs: config.data.eval_target_views is 0, so the capture has no held-out view to render.')
    else:
      nvs_records = novel_views.render_novel_views(config, model, variables, batch, out_dir)
  summary = {
      'scene_id': info['scene_id'], 'folder': info['folder'], 'step': step, 'num_frames': info['num_frames'],
      'image_size': list(info['image_size']), 'source_frames': info['source_frames'],
      'target_frames': info['target_frames'], 'center_grid': info['center_grid'],
      'origin': np.round(info['origin'], 5).tolist(), 'dataset_scene': info['dataset'],
      'num_detections': int(keep.sum()),
      'num_shown': int(np.sum(prediction['scores'] >= config.eval.visualize_score_thr)),
      'visualize_score_thr': float(config.eval.visualize_score_thr), 'num_ground_truth': len(info['gt_boxes']),
      'num_points': len(info['points']), 'pictures': [os.path.relpath(p, out_dir) for p in pictures],
      'nvs': [{k: (float(v) if k != 'scene_id' else v) for k, v in r.items()} for r in nvs_records]}
  files.write_json_atomic(os.path.join(out_dir, 'capture.json'), summary)
  return dict(summary, predictions=prediction)
