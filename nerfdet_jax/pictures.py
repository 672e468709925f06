"""The pictures of one evaluated scene: source views with the predicted and true boxes, the top view, and a PLY
of the boxes and depth points (`scene_pictures`)."""

import os

import ml_collections
import numpy as np

from nerfdet_jax import capture
from nerfdet_jax import visualize as vis


def shown_predictions(prediction: dict, score_thr: float) -> dict:
  """The detections drawn in pictures and PLY files: those with score >= score_thr (order kept)."""
  keep = np.asarray(prediction['scores']) >= score_thr
  return {k: np.asarray(prediction[k])[keep] for k in ('boxes', 'scores', 'labels')}


def with_gaps(images: list[np.ndarray], gap: int = 4) -> list[np.ndarray]:
  """The images (same height) with black columns of `gap` pixels between them, for np.concatenate(axis=1)."""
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
