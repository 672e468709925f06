"""Evaluation: the sharded detection program and the indoor mAP protocol over an evaluation split, kept compiled
across evaluations by `Evaluator`, and the predictions on disk. The novel views are in `novel_views`, the pictures
in `pictures`, detection on a capture folder in `capture_eval`."""

import os
from typing import Any

from absl import logging
import jax
import jax.numpy as jnp
import ml_collections
import numpy as np
from jax.experimental import multihost_utils
from jax.sharding import PartitionSpec as P

import nerfdet_jax
from nerfdet_jax import boxes as boxes_lib
from nerfdet_jax import checkpoint as ckpt_lib
from nerfdet_jax import errors
from nerfdet_jax import files
from nerfdet_jax import metrics
from nerfdet_jax import novel_views
from nerfdet_jax import objective
from nerfdet_jax import pictures as pics
from nerfdet_jax import sharding
from nerfdet_jax.data import pipeline


EVAL_DIR = 'eval'
HISTOGRAM_BINS = 20           # bins over [0, 1] of the opacity and score histograms logged at evaluations


def eval_dir(workdir: str, step: int, split: str | None = None, val_split: str | None = None) -> str:
  """Where an evaluation of checkpoint `step` of a run goes, whoever runs it (training or eval.py):
  <workdir>/eval/<step>/ for the validation split, <workdir>/eval/<step>_<split>/ for another one."""
  name = str(int(step)) if split is None or split == val_split else f'{int(step)}_{split}'
  return os.path.join(workdir, EVAL_DIR, name)


def provenance(config: ml_collections.ConfigDict, *, split: str, step: int | None, checkpoint: str | None,
               max_scenes: int, num_scenes: int) -> dict[str, Any]:
  """What produced an evaluation, as results.json records it: the checkpoint folder and step, the split, how many
  scenes (and the cap), the views of each scene's draw, the draw's seed, the config's hash (`checkpoint.config_hash`)
  and the project's version."""
  d = config.data
  return {'checkpoint': None if checkpoint is None else os.path.abspath(checkpoint),
          'step': None if step is None else int(step), 'split': split, 'num_scenes': int(num_scenes),
          'max_scenes': int(max_scenes), 'source_views': int(d.eval_n_images - d.eval_target_views),
          'target_views': int(d.eval_target_views), 'eval_seed': int(d.eval_seed),
          'config_sha256': ckpt_lib.config_hash(config), 'version': nerfdet_jax.__version__}


def detect_scene(outputs: dict, origin: jax.Array, config: ml_collections.ConfigDict) -> dict:
  """Decoded, NMS-ed detections of ONE scene from its head outputs (leading scene axis already indexed)."""
  h = config.head
  geometry = objective.scene_geometry(origin, outputs['count'], config, len(outputs['cls']))
  return boxes_lib.decode_detections(
      [c.reshape(-1, c.shape[-1]).astype(jnp.float32) for c in outputs['cls']],
      [c.reshape(-1).astype(jnp.float32) for c in outputs['ctr']],
      [r.reshape(-1, r.shape[-1]).astype(jnp.float32) for r in outputs['reg']],
      [p.reshape(-1, 3) for p in geometry.level_points], geometry.level_valid,
      nms_pre=h.nms_pre, score_thr=h.score_thr, iou_thr=h.iou_thr, max_outputs=h.max_outputs,
      oriented=bool(h.oriented), multilabel=bool(h.multilabel_nms))


def make_predict_fn(config: ml_collections.ConfigDict, model, mesh):
  """Jitted `(variables, batch) -> detections` with leading scene axis, data-parallel over the mesh."""
  axis = sharding.DATA_AXIS

  def per_device(variables, batch):
    outputs = model.apply(variables, batch, train=False, render=False)
    heads = {k: outputs[k] for k in ('cls', 'ctr', 'reg', 'count')}
    dets = jax.vmap(lambda scene_out, origin: detect_scene(scene_out, origin, config))(heads, batch['origin'])
    # Per scene, the voxel opacity of the observed voxels in HISTOGRAM_BINS bins over [0, 1] (for the logs).
    observed = outputs['count'] > 0
    bins = jnp.clip((outputs['alpha'] * HISTOGRAM_BINS).astype(jnp.int32), 0, HISTOGRAM_BINS - 1)
    dets['alpha_counts'] = jax.vmap(lambda b, o: jnp.zeros((HISTOGRAM_BINS,), jnp.int32).at[b.reshape(-1)].add(
        o.reshape(-1).astype(jnp.int32)))(bins, observed)
    return dets

  mapped = jax.shard_map(per_device, mesh=mesh, in_specs=(P(), P(axis)), out_specs=P(axis), check_vma=False)
  return jax.jit(mapped)


def _to_host(tree: Any) -> Any:
  if jax.process_count() > 1:
    return multihost_utils.process_allgather(tree, tiled=True)
  return jax.device_get(tree)


def _gather_strings(values) -> list[str]:
  """Host strings of every process, in process order (collectives carry numbers: utf-8 bytes, zero padded)."""
  values = [str(v) for v in values]
  if jax.process_count() == 1:
    return values
  width = 256
  encoded = np.zeros((len(values), width), np.uint8)
  for i, value in enumerate(values):
    raw = value.encode()[:width]
    encoded[i, :len(raw)] = np.frombuffer(raw, np.uint8)
  gathered = np.asarray(multihost_utils.process_allgather(encoded, tiled=True))
  return [bytes(row).rstrip(b'\0').decode() for row in gathered]


def _gather_host(array: np.ndarray) -> np.ndarray:
  if jax.process_count() > 1:
    return np.asarray(multihost_utils.process_allgather(array, tiled=True))
  return array


class Evaluator:
  """The compiled evaluation programs of one run: built once (by the training loop or eval.py), called at every
  evaluation. `predict` (detections, data-parallel over `mesh`) and `render` (one held-out view of one scene) are
  jitted functions whose compiled programs jax keeps with them, so a second evaluation with parameters of the same
  shapes compiles nothing (tests/test_nerf_eval.py counts the backend compilations)."""

  def __init__(self, config: ml_collections.ConfigDict, model, mesh):
    if config.eval.nvs_protocol not in novel_views.NVS_PROTOCOLS:
      raise errors.ConfigError(f'config.eval.nvs_protocol must be one of {novel_views.NVS_PROTOCOLS}, '
                               f'got {config.eval.nvs_protocol!r}.')
    self.config, self.model, self.mesh = config, model, mesh
    self.detector = bool(config.model.detector)
    if not self.detector and not config.nerf.enabled:
      raise errors.ConfigError('The model has neither a detector nor a NeRF branch: nothing to evaluate.')
    self.predict = make_predict_fn(config, model, mesh) if self.detector else None
    self.render = novel_views.make_render_fn(config, model) if config.nerf.enabled else None

  def __call__(self, variables: dict, *, split: str | None = None, max_scenes: int = -1, out_dir: str | None = None,
               nvs: bool = False, logger=None, step: int | None = None, visualize: int = 0,
               log_table: bool = True, checkpoint: str | None = None) -> tuple[dict[str, Any], list[dict]]:
    """Detection mAP (and NVS metrics when `nvs`) over the evaluation split.

    Returns (results, predictions): results holds the indoor_map keys (`mAP_0.25`, `<class>_AP_0.25`, ...);
    predictions is one dict per scene (scene_id, boxes [K, 6], scores [K], labels [K]) with only valid
    detections. When out_dir is given (process 0), writes results.json and predictions.json there, the pictures of
    the first `visualize` scenes of process 0 into out_dir/visualize (`scene_pictures`) and, with `nvs`, the
    rendered views into out_dir/nvs. With a `logger` (train_lib.MetricLogger) and a `step`, the box overlay of the
    first scene is logged as the image 'val/boxes' at that step, and the histograms of the observed voxels'
    opacity ('val/opacity') and of the detections' scores ('val/scores'). A NeRF-only model is evaluated by its
    novel views.
    The per-class AP table is logged unless `log_table` is False (eval.py prints it instead). results.json also
    holds `provenance` (checkpoint folder and step, split, views, seed, config hash, version: `provenance`).
    """
    config, detector = self.config, self.detector
    split = split or config.data.val_split
    nvs = nvs or not detector
    if nvs and not config.nerf.enabled:
      logging.info('No NeRF branch (config.nerf.enabled=False): novel views are not rendered.')
      nvs = False
    predict, render = self.predict, self.render
    loader = pipeline.make_loader(config, split, train=False)
    class_names = tuple(config.data.class_names)
    predictions, ground_truths, nvs_records = [], [], []
    alpha_counts = np.zeros((HISTOGRAM_BINS,), np.int64)
    num_evaluated = 0
    pictured, overlay_logged = 0, logger is None or step is None or not detector
    with loader:                     # the workers stop and their shared memory is freed, break or not
      for host_batch in loader:
        batch = sharding.device_batch(host_batch, self.mesh)
        dets = _to_host(predict(variables, batch)) if detector else None
        if detector and jax.process_index() == 0 and (pictured < visualize or not overlay_logged):
          # Pictures of process 0's own scenes, which come first in the detections gathered in process order.
          for s in range(host_batch['images'].shape[0]):
            if not host_batch['scene_valid'][s] or (pictured >= visualize and overlay_logged):
              continue
            scene = {k: v[s] for k, v in host_batch.items()}
            keep = np.asarray(dets['valid'][s], bool)
            prediction = {k: np.asarray(dets[k][s])[keep] for k in ('boxes', 'scores', 'labels')}
            mask = np.asarray(scene['box_mask'], bool)
            gt_boxes, gt_labels = scene['boxes'][mask], scene['labels'][mask]
            if not overlay_logged:
              pictures = pics.view_pictures(config, scene, prediction, gt_boxes)
              if pictures:
                logger.image('val/boxes', np.concatenate(pics.with_gaps(pictures), axis=1), step)
              overlay_logged = True
            if pictured < visualize and out_dir:
              pics.scene_pictures(config, scene, prediction, gt_boxes, gt_labels, os.path.join(out_dir, 'visualize'))
              pictured += 1
        scene_ids = _gather_strings(host_batch['scene_id'])
        scene_valid = _gather_host(host_batch['scene_valid'])
        gt_boxes, gt_labels = _gather_host(host_batch['boxes']), _gather_host(host_batch['labels'])
        gt_mask = _gather_host(host_batch['box_mask'])
        for s in range(len(scene_ids)):
          if not scene_valid[s]:
            continue
          num_evaluated += 1
          if not detector:
            continue
          keep = np.asarray(dets['valid'][s], bool)
          predictions.append({'scene_id': str(scene_ids[s]), 'boxes': np.asarray(dets['boxes'][s])[keep],
                              'scores': np.asarray(dets['scores'][s])[keep],
                              'labels': np.asarray(dets['labels'][s])[keep]})
          mask = np.asarray(gt_mask[s], bool)
          ground_truths.append({'boxes': np.asarray(gt_boxes[s])[mask], 'labels': np.asarray(gt_labels[s])[mask]})
          if len(predictions) <= max_scenes or max_scenes <= 0:
            alpha_counts = alpha_counts + np.asarray(dets['alpha_counts'][s], np.int64)
        if nvs:
          nvs_records.extend(novel_views.render_novel_views(config, self.model, variables, host_batch, out_dir,
                                                            render=render))
        if 0 < max_scenes <= num_evaluated:
          predictions, ground_truths = predictions[:max_scenes], ground_truths[:max_scenes]
          num_evaluated = max_scenes
          break
    if detector and logger is not None and step is not None:
      edges = np.linspace(0.0, 1.0, HISTOGRAM_BINS + 1)
      if config.model.use_opacity:
        logger.histogram('val/opacity', alpha_counts, edges, step)
      scores = np.concatenate([p['scores'] for p in predictions]) if predictions else np.zeros((0,))
      logger.histogram('val/scores', np.histogram(scores, edges)[0], edges, step)
    results: dict[str, Any] = {}
    if detector:
      results = metrics.indoor_map(predictions, ground_truths, iou_thresholds=tuple(config.eval.iou_thresholds),
                                   class_names=class_names)
      results = {k: float(v) for k, v in results.items()}
    results['num_scenes'] = num_evaluated
    if nvs_records:
      results.update({f'nvs_{key}': value for key, value in metrics.mean_records(nvs_records).items()})
    if nvs and config.eval.nvs_protocol == 'nearest':
      results.update(novel_views.evaluate_novel_views(config, self.model, variables, split=split,
                                                      max_scenes=max_scenes, out_dir=out_dir, render=render))
    if step is not None:
      results['step'] = int(step)
    if out_dir and jax.process_index() == 0:
      record = provenance(config, split=split, step=step, checkpoint=checkpoint, max_scenes=max_scenes,
                          num_scenes=num_evaluated)
      write_results(out_dir, dict(results, provenance=record), predictions, class_names)
    if detector and log_table:
      logging.info('\n%s', metrics.format_ap_table(results, class_names, tuple(config.eval.iou_thresholds)))
    return results, predictions


def evaluate(config: ml_collections.ConfigDict, model, variables: dict, mesh, **kwargs
             ) -> tuple[dict[str, Any], list[dict]]:
  """One evaluation with programs compiled for it alone (`Evaluator(config, model, mesh)(variables, **kwargs)`);
  code that evaluates more than once keeps an `Evaluator`."""
  return Evaluator(config, model, mesh)(variables, **kwargs)


def prediction_record(prediction: dict, class_names: tuple[str, ...]) -> dict:
  """The JSON form of one scene's detections: scene_id, boxes [[cx, cy, cz, dx, dy, dz]] (world metres), scores,
  labels and class names, sorted by score as decoded."""
  return {'scene_id': prediction['scene_id'], 'boxes': np.round(prediction['boxes'], 5).tolist(),
          'scores': np.round(prediction['scores'], 5).tolist(), 'labels': prediction['labels'].astype(int).tolist(),
          'classes': [class_names[int(l)] for l in prediction['labels']]}


def write_results(out_dir: str, results: dict, predictions: list[dict], class_names: tuple[str, ...]) -> None:
  os.makedirs(out_dir, exist_ok=True)
  files.write_json_atomic(os.path.join(out_dir, 'results.json'), results)
  files.write_json_atomic(os.path.join(out_dir, 'predictions.json'),
                          [prediction_record(p, class_names) for p in predictions])
