"""Evaluation: the sharded detection program, the indoor mAP protocol, predictions on disk, (with `nvs`)
novel-view synthesis and depth metrics of the NeRF branch on the held-out target views, the pictures of a scene
(views with boxes, top view, PLY; `scene_pictures`), and detection on a custom capture folder (`run_capture`)."""

import functools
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
from nerfdet_jax import capture
from nerfdet_jax import config_defaults
from nerfdet_jax import metrics
from nerfdet_jax import rendering
from nerfdet_jax import sharding
from nerfdet_jax import targets
from nerfdet_jax import visualize as vis
from nerfdet_jax.data import pipeline
from nerfdet_jax.models import gmlp as gmlp_lib


NVS_PROTOCOLS = ('heldout', 'nearest')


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
    heads = {k: outputs[k] for k in ('cls', 'ctr', 'reg', 'count')}
    return jax.vmap(lambda scene_out, origin: detect_scene(scene_out, origin, config))(heads, batch['origin'])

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
    if config.eval.nvs_protocol not in NVS_PROTOCOLS:
      raise ValueError(f'config.eval.nvs_protocol must be one of {NVS_PROTOCOLS}, got {config.eval.nvs_protocol!r}.')
    self.config, self.model, self.mesh = config, model, mesh
    self.detector = bool(config.model.detector)
    if not self.detector and not config.nerf.enabled:
      raise ValueError('The model has neither a detector nor a NeRF branch: nothing to evaluate.')
    self.predict = make_predict_fn(config, model, mesh) if self.detector else None
    self.render = make_render_fn(config, model) if config.nerf.enabled else None

  def __call__(self, variables: dict, *, split: str | None = None, max_scenes: int = -1, out_dir: str | None = None,
               nvs: bool = False, logger=None, step: int | None = None,
               visualize: int = 0) -> tuple[dict[str, Any], list[dict]]:
    """Detection mAP (and NVS metrics when `nvs`) over the evaluation split.

    Returns (results, predictions): results holds the indoor_map keys (`mAP_0.25`, `<class>_AP_0.25`, ...);
    predictions is one dict per scene (scene_id, boxes [K, 6], scores [K], labels [K]) with only valid
    detections. When out_dir is given (process 0), writes results.json and predictions.json there, the pictures of
    the first `visualize` scenes of process 0 into out_dir/visualize (`scene_pictures`) and, with `nvs`, the
    rendered views into out_dir/nvs. With a `logger` (train_lib.MetricLogger) and a `step`, the box overlay of the
    first scene is logged as the image 'val/boxes' at that step. A NeRF-only model is evaluated by its novel views.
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
    num_evaluated = 0
    pictured, overlay_logged = 0, logger is None or step is None or not detector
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
            pictures = view_pictures(config, scene, prediction, gt_boxes)
            if pictures:
              logger.image('val/boxes', np.concatenate(_with_gaps(pictures), axis=1), step)
            overlay_logged = True
          if pictured < visualize and out_dir:
            scene_pictures(config, scene, prediction, gt_boxes, gt_labels, os.path.join(out_dir, 'visualize'))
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
      if nvs:
        nvs_records.extend(render_novel_views(config, self.model, variables, host_batch, out_dir, render=render))
      if 0 < max_scenes <= num_evaluated:
        predictions, ground_truths = predictions[:max_scenes], ground_truths[:max_scenes]
        num_evaluated = max_scenes
        break
    results: dict[str, Any] = {}
    if detector:
      results = metrics.indoor_map(predictions, ground_truths, iou_thresholds=tuple(config.eval.iou_thresholds),
                                   class_names=class_names)
      results = {k: float(v) for k, v in results.items()}
    results['num_scenes'] = num_evaluated
    if nvs_records:
      for key in nvs_records[0]:
        if key != 'scene_id':
          results[f'nvs_{key}'] = float(np.nanmean([r.get(key, np.nan) for r in nvs_records]))
    if nvs and config.eval.nvs_protocol == 'nearest':
      results.update(evaluate_novel_views(config, self.model, variables, split=split, max_scenes=max_scenes,
                                          out_dir=out_dir, render=render))
    if step is not None:
      results['step'] = int(step)
    if out_dir and jax.process_index() == 0:
      write_results(out_dir, results, predictions, class_names)
    if detector:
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
  _write_json(os.path.join(out_dir, 'results.json'), results)
  _write_json(os.path.join(out_dir, 'predictions.json'), [prediction_record(p, class_names) for p in predictions])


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
  gmlp = gmlp_lib.from_config(n)

  def render(variables, batch, target_index):
    outputs = model.apply(variables, batch, train=False, render=False, return_fields=True)
    fields = outputs['fields']
    field_fn = functools.partial(gmlp_lib.field_fn, gmlp, fields['gmlp'])
    intr = batch['target_intrinsics'][0, target_index].astype(jnp.float32)
    w2c = batch['target_world2cam'][0, target_index].astype(jnp.float32)
    return rendering.render_image(
        field_fn, intr, w2c, batch['target_images'].shape[2:4], n.near, n.far, n.n_samples,
        fields['images'][0], fields['features'][0], fields['world2cam'][0], fields['intrinsics'][0],
        config.model.feature_stride, chunk=n.render_chunk, margin=n.margin, min_views=n.min_views,
        min_observed_samples=n.min_observed_samples, variance_scale=n.variance_scale, spacing=n.alpha_spacing,
        n_importance=n.n_importance)

  return jax.jit(render, static_argnums=())


def render_novel_views(config, model, variables, host_batch, out_dir, render=None) -> list[dict]:
  """Renders the first config.eval.nvs_views target views of each valid scene of a host batch; returns per-view
  metric records and writes into out_dir/nvs, per view, `<scene>_view<v>.png` (rendered colour | ground truth |
  rendered depth [| ground-truth depth] | depth scale in metres, `visualize.nvs_comparison`) and
  `<scene>_view<v>_depth.png` (uint16 millimetres, rendered | ground truth). `render`: a `make_render_fn` to
  reuse (built here if None)."""
  import cv2  # pylint: disable=g-import-not-at-top
  render = make_render_fn(config, model) if render is None else render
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
        title = f'{name}  PSNR {record["psnr"]:.2f} dB  SSIM {record["ssim"]:.3f}'
        picture = vis.nvs_comparison(pred, gt, np.asarray(out['depth']), gt_depth, title=title)
        cv2.imwrite(os.path.join(folder, f'{name}.png'), picture[..., ::-1])
        depth_mm = np.concatenate([np.asarray(out['depth']), gt_depth], axis=1) * 1000.0
        cv2.imwrite(os.path.join(folder, f'{name}_depth.png'), np.clip(depth_mm, 0, 65535).astype(np.uint16))
  return records


def evaluate_novel_views(config: ml_collections.ConfigDict, model, variables: dict, *, split: str | None = None,
                         max_scenes: int = -1, out_dir: str | None = None, render=None) -> dict[str, Any]:
  """The paper's novel-view protocol (IBRNet's), `config.eval.nvs_protocol = 'nearest'`: per scene,
  config.eval.nvs_novel_views novel views evenly spread over its frames, each rendered from the
  config.eval.nvs_nearest_sources frames nearest to it (`pipeline.nearest_sources`); the metrics are averaged per
  scene, then over scenes. Runs on this process's first device; the model must have been built for that many
  source views (it is: the view count is only a shape). Returns {'nvs_nearest_<metric>': mean, 'nvs_nearest_scenes'}
  and writes the pictures into out_dir/nvs as `<scene>_novel<k>_view0.png` (`render_novel_views`).
  """
  e = config.eval
  render = make_render_fn(config, model) if render is None else render
  folder = out_dir if jax.process_index() == 0 else None
  per_scene = []
  examples = pipeline.novel_view_examples(config, split or config.data.val_split, int(e.nvs_novel_views),
                                          int(e.nvs_nearest_sources), max_scenes)
  for scene_examples in examples:
    records = []
    for k, example in enumerate(scene_examples):
      host_batch = {key: np.asarray(value)[None] for key, value in example.items()}
      host_batch['scene_id'] = np.asarray([f'{example["scene_id"]}_novel{k}'])
      records.extend(render_novel_views(config, model, variables, host_batch, folder, render=render))
    keys = [key for key in records[0] if key != 'scene_id']
    per_scene.append({key: float(np.nanmean([r.get(key, np.nan) for r in records])) for key in keys})
  results = {f'nvs_nearest_{key}': float(np.nanmean([r.get(key, np.nan) for r in per_scene]))
             for key in per_scene[0]}
  results['nvs_nearest_scenes'] = len(per_scene)
  return results


# ----------------------------------------------------------------------------------------------- pictures

# Sections whose fields a run saved before they existed gets from `base_config` (the original's values, which is
# what those runs computed: every later model / NeRF field defaults to the original's behaviour).
_BACKFILLED_SECTIONS = ('eval', 'model', 'nerf')


def with_eval_defaults(config: ml_collections.ConfigDict) -> ml_collections.ConfigDict:
  """`config` with any config.eval / model / nerf field it lacks (a run saved before the field existed) set to
  its `base_config` value."""
  defaults = config_defaults.base_config()
  missing = [(section, key) for section in _BACKFILLED_SECTIONS for key in defaults[section]
             if key not in config[section]]
  if not missing:
    return config
  config = ml_collections.ConfigDict(config.to_dict())
  for section, key in missing:
    config[section][key] = defaults[section][key]
  config.lock()
  return config


def shown_predictions(prediction: dict, score_thr: float) -> dict:
  """The detections drawn in pictures and PLY files: those with score >= score_thr (order kept)."""
  keep = np.asarray(prediction['scores']) >= score_thr
  return {k: np.asarray(prediction[k])[keep] for k in ('boxes', 'scores', 'labels')}


def _with_gaps(images: list[np.ndarray], gap: int = 4) -> list[np.ndarray]:
  spacer = np.zeros((images[0].shape[0], gap, 3), np.uint8)
  return [part for image in images for part in (image, spacer)][:-1]


def picture_views(config: ml_collections.ConfigDict, num_views: int) -> np.ndarray:
  """Indices of the source views drawn per scene: config.eval.visualize_views of them, evenly spread."""
  count = min(num_views, int(config.eval.visualize_views))
  return capture.even_indices(num_views, count) if count > 0 else np.zeros((0,), np.int64)


def view_pictures(config: ml_collections.ConfigDict, scene: dict, prediction: dict, gt_boxes: np.ndarray
                  ) -> list[np.ndarray]:
  """The source views `picture_views` of one scene with the shown predictions and the ground truth
  (`visualize.draw_detections`), each upscaled to at least 320 pixels wide (`visualize.upscale_view`).

  scene: one scene of a host batch (no leading axis: images [V, H, W, 3], intrinsics [V, 3, 3], world2cam
  [V, 4, 4]); prediction: boxes [K, 6], scores [K], labels [K]; gt_boxes: [G, 6]. Returns [H', W', 3] uint8 RGB.
  """
  shown = shown_predictions(prediction, config.eval.visualize_score_thr)
  pictures = []
  for k in picture_views(config, scene['images'].shape[0]):
    image, intrinsics = vis.upscale_view(scene['images'][k], scene['intrinsics'][k])
    pictures.append(vis.draw_detections(image, scene['world2cam'][k], intrinsics, shown['boxes'], shown['labels'],
                                        shown['scores'], gt_boxes, tuple(config.data.class_names)))
  return pictures


def target_depth_points(scene: dict, max_points_per_view: int = 20000) -> tuple[np.ndarray, np.ndarray]:
  """Back-projected, coloured points of the target views of one scene that have depth. Returns [N, 3] world
  metres and [N, 3] uint8 RGB."""
  points, colors = [np.zeros((0, 3))], [np.zeros((0, 3), np.uint8)]
  for v in range(scene['target_images'].shape[0]):
    depth = scene['target_depth'][v]
    if not np.any(depth > 0):
      continue
    stride = max(1, int(np.ceil(np.sqrt(depth.size / max_points_per_view))))
    cam2world = np.linalg.inv(np.asarray(scene['target_world2cam'][v], np.float64))
    view_points, pixels = capture.backproject_depth(depth, scene['target_intrinsics'][v], cam2world, stride)
    points.append(view_points)
    colors.append(scene['target_images'][v][pixels[:, 1], pixels[:, 0]])
  return np.concatenate(points), np.concatenate(colors)


def scene_pictures(config: ml_collections.ConfigDict, scene: dict, prediction: dict, gt_boxes: np.ndarray,
                   gt_labels: np.ndarray, out_dir: str, points: np.ndarray | None = None,
                   point_colors: np.ndarray | None = None) -> list[str]:
  """Writes the pictures of one scene into out_dir; returns their paths.

    <scene>_view<k>.png   source view k (`picture_views`) with boxes: predictions with score >=
                          config.eval.visualize_score_thr in their class colour with name and score, ground truth
                          thin and white, clipped at the image border and the near plane
    <scene>_bev.png       top view: grid extent, cameras, depth points, ground truth, predictions
    <scene>_boxes.ply     the same predictions, then the ground truth, as coloured wireframes, then the points

  Args:
    scene: one scene of a host batch (no leading axis), with scene_id.
    prediction: boxes [K, 6], scores [K], labels [K] (valid detections).
    gt_boxes, gt_labels: [G, 6], [G].
    points, point_colors: [N, 3] world metres and uint8 RGB; None: back-projected from the target views' depth.
  """
  import cv2  # pylint: disable=g-import-not-at-top
  os.makedirs(out_dir, exist_ok=True)
  scene_id = str(scene['scene_id'])
  class_names = tuple(config.data.class_names)
  shown = shown_predictions(prediction, config.eval.visualize_score_thr)
  if points is None:
    points, point_colors = target_depth_points(scene)
  paths = []
  for k, picture in zip(picture_views(config, scene['images'].shape[0]),
                        view_pictures(config, scene, prediction, gt_boxes)):
    paths.append(os.path.join(out_dir, f'{scene_id}_view{k}.png'))
    cv2.imwrite(paths[-1], picture[..., ::-1])
  m = config.model
  half = np.asarray(m.n_voxels, np.float64) / 2 * np.asarray(m.voxel_size, np.float64)
  origin = np.asarray(scene['origin'], np.float64)
  cam2world = np.linalg.inv(np.asarray(scene['world2cam'], np.float64))
  targets = np.linalg.inv(np.asarray(scene['target_world2cam'], np.float64)) if len(scene['target_world2cam']) else None
  top, _ = vis.bird_eye_view(cam2world, origin - half, origin + half, shown['boxes'], shown['labels'],
                             shown['scores'], gt_boxes, class_names, targets, points, point_colors,
                             title=f'{scene_id}: top view (x right, y up)')
  paths.append(os.path.join(out_dir, f'{scene_id}_bev.png'))
  cv2.imwrite(paths[-1], top[..., ::-1])
  paths.append(os.path.join(out_dir, f'{scene_id}_boxes.ply'))
  vis.write_boxes_ply(paths[-1], shown['boxes'], shown['labels'], shown['scores'], gt_boxes, class_names,
                      points, point_colors)
  return paths


# ----------------------------------------------------------------------------------------------- captures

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
  dets = jax.device_get(make_predict_fn(config, model, mesh)(variables, sharding.device_batch(batch, mesh)))
  keep = np.asarray(dets['valid'][0], bool)
  prediction = {'scene_id': info['scene_id'], **{k: np.asarray(dets[k][0])[keep]
                                                  for k in ('boxes', 'scores', 'labels')}}
  class_names = tuple(config.data.class_names)
  os.makedirs(out_dir, exist_ok=True)
  _write_json(os.path.join(out_dir, 'predictions.json'),
              [dict(prediction_record(prediction, class_names), origin=np.round(info['origin'], 5).tolist())])
  scene = {k: v[0] for k, v in batch.items()}
  pictures = scene_pictures(config, scene, prediction, info['gt_boxes'], info['gt_labels'],
                            os.path.join(out_dir, 'visualize'), info['points'], info['point_colors'])
  nvs_records = []
  if nvs:
    if batch['target_images'].shape[1] == 0:
      logging.warning('--nvs: config.data.eval_target_views is 0, so the capture has no held-out view to render.')
    else:
      nvs_records = render_novel_views(config, model, variables, batch, out_dir)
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
  _write_json(os.path.join(out_dir, 'capture.json'), summary)
  return dict(summary, predictions=prediction)
