"""Custom captures: one folder of posed frames that belongs to no dataset, read, checked for the mistakes users
make, and turned into one scene of the batch contract (docs/conventions.md, "The batch") for `eval.py --scene=DIR`.

The folder holds one scene in the ScanNet posed-images layout:

  DIR/NNNNN.jpg       colour frames, any resolution (one resolution for the whole capture)
  DIR/NNNNN.txt       4x4 camera -> world pose: metres, OpenCV camera axes (x right, y down, z forward), a world
                      frame with z up and the floor near z = 0 (as ScanNet's axis-aligned frame)
  DIR/NNNNN.png       optional uint16 depth in millimetres (any resolution, the colour frame's field of view)
  DIR/intrinsic.txt   3x3 (or 4x4) pinhole matrix at the jpg resolution

A scene folder inside a dataset in that layout (<root>/posed_images/<scene>) is read with the dataset reader, so
its axis alignment and its ground-truth boxes are used too.

Frames: eval_n_images frames evenly spaced over the capture (natural name order); of those, eval_target_views
are held out as NeRF targets (for --nvs), drawn with the scene's evaluation seed as in dataset evaluation.

Grid placement (config.eval.center_grid), the voxel grid's centre:
  'none'     config.data.origin, the training convention (rooms whose coordinates start near (0, 0))
  'cameras'  x, y: the mean of all camera centres; z: config.data.origin's z
  'depth'    x, y: the median of the points back-projected from the depth of the chosen frames; z: origin's z
The height stays at the configured z in every rule: the model was trained with the floor at z = 0.
"""

import dataclasses
import logging
import os
import re
from collections.abc import Sequence

import numpy as np

from nerfdet_jax import geometry
from nerfdet_jax.data import scannet
from nerfdet_jax.data import transforms

log = logging.getLogger(__name__)

CAPTURE_HELP = """one scene in the ScanNet posed-images layout (README, "Your own capture"):
  DIR/NNNNN.jpg (colour, any resolution), DIR/NNNNN.txt (4x4 camera-to-world, metres, OpenCV camera axes, z up),
  optional DIR/NNNNN.png (uint16 depth in mm), DIR/intrinsic.txt (3x3 or 4x4, at the jpg resolution)"""

CENTER_GRID_RULES = ('none', 'cameras', 'depth')
# The principal point must lie in this central band of each image side (fraction of width / height); a
# principal point outside it (or outside the image) means intrinsics of another resolution.
PRINCIPAL_POINT_BAND = (0.3, 0.7)


class CaptureError(scannet.SceneDataError):
  """A custom capture that cannot be used as it is; the message says what to change."""


# ----------------------------------------------------------------------------------------------- reading

def _natural_key(name: str):
  return [int(part) if part.isdigit() else part for part in re.split(r'(\d+)', name)]


def _read_intrinsics(path: str) -> np.ndarray:
  try:
    matrix = np.loadtxt(path, dtype=np.float64)
  except (OSError, ValueError) as error:
    raise CaptureError(f'{path} is missing or unreadable ({error}). Expected {CAPTURE_HELP}') from None
  if matrix.shape not in ((3, 3), (4, 4)) or not np.all(np.isfinite(matrix)):
    raise CaptureError(f'{path} must hold a finite 3x3 or 4x4 pinhole matrix; it has shape {matrix.shape}.')
  return matrix[:3, :3].copy()


def _read_folder(folder: str, load_depth: bool) -> scannet.SceneRecord:
  """A bare capture folder (no dataset around it): frames, poses as given, no boxes."""
  intrinsics = _read_intrinsics(os.path.join(folder, 'intrinsic.txt'))
  frame_names, frames, depth, poses, skipped = scannet.read_frames(folder, load_depth=load_depth,
                                                                 sort_key=_natural_key)
  return scannet.SceneRecord(
      scene_id=os.path.basename(folder), frame_names=frame_names, frames=frames, depth=depth,
      cam2world=np.stack(poses) if poses else np.zeros((0, 4, 4)), intrinsics=intrinsics,
      boxes=np.zeros((0, 6), np.float32), labels=np.zeros((0,), np.int32), box_nyu40_ids=np.zeros((0,), np.int32),
      skipped=skipped)


def dataset_root(folder: str) -> str | None:
  """The dataset root when `folder` is <root>/posed_images/<scene> of a ScanNet-layout dataset, else None."""
  parent = os.path.dirname(folder)
  if os.path.basename(parent) != 'posed_images':
    return None
  root = os.path.dirname(parent)
  return root if os.path.isdir(os.path.join(root, 'meta_data')) else None


def read_capture(folder: str, nyu40_ids: Sequence[int] | None = None, *, load_depth: bool = True
                 ) -> scannet.SceneRecord:
  """Reads a capture folder (see the module docstring).

  Args:
    folder: the capture folder.
    nyu40_ids: class order for the ground-truth boxes of a dataset scene (None keeps every box, labels -1).
    load_depth: read NNNNN.png where present.

  Returns:
    A scannet.SceneRecord: frames in natural name order with their cam2world [F, 4, 4] and intrinsics [3, 3];
    boxes only for a scene folder of a dataset. Frames without a readable pose or a complete jpg are dropped
    with one warning.
  """
  folder = os.path.abspath(os.path.expanduser(str(folder)))
  if not os.path.isdir(folder):
    raise CaptureError(f'Capture folder {folder!r} does not exist. Expected {CAPTURE_HELP}')
  root = dataset_root(folder)
  if root is not None:
    return scannet.read_scene(root, os.path.basename(folder), nyu40_ids, load_depth=load_depth)
  return _read_folder(folder, load_depth)


# ----------------------------------------------------------------------------------------------- checks

def check_intrinsics(intrinsics: np.ndarray, image_hw: Sequence[int], where: str) -> None:
  """Refuses intrinsics that cannot belong to frames of size image_hw (H, W): a principal point outside the
  central band PRINCIPAL_POINT_BAND of the image (intrinsics of another resolution), or a non-positive focal."""
  height, width = image_hw
  fx, fy, cx, cy = intrinsics[0, 0], intrinsics[1, 1], intrinsics[0, 2], intrinsics[1, 2]
  if not (fx > 0 and fy > 0):
    raise CaptureError(f'{where}: the focal lengths (fx={fx:g}, fy={fy:g}) must be positive pixels.')
  low, high = PRINCIPAL_POINT_BAND
  if not (low * width <= cx <= high * width and low * height <= cy <= high * height):
    where_it_is = ('outside' if not (0 <= cx <= width and 0 <= cy <= height) else 'far from the centre of')
    raise CaptureError(
        f'{where}: the principal point (cx, cy) = ({cx:.1f}, {cy:.1f}) lies {where_it_is} the {width}x{height} '
        f'frames, so these intrinsics belong to another resolution (about {2 * cx:.0f}x{2 * cy:.0f}). For '
        f'intrinsics measured at W x H, scale fx and cx by {width}/W and fy and cy by {height}/H (row 0 and row 1 '
        'of the matrix), or resize the frames to the intrinsics\' resolution.')


def check_poses(cam2world: np.ndarray, where: str) -> None:
  """`scannet.check_poses` raising CaptureError: millimetres, world-to-camera poses, cameras not upright."""
  scannet.check_poses(cam2world, where, CaptureError)


def check_frame_count(num_frames: int, n_images: int, n_targets: int, where: str) -> None:
  """Refuses a capture with fewer usable frames than the views the config reads (sources + targets)."""
  if num_frames < n_images:
    raise CaptureError(
        f'{where} has {num_frames} usable frames, fewer than the {n_images} views the config reads '
        f'(config.data.eval_n_images = {n_images}: {n_images - n_targets} source views + {n_targets} held-out '
        f'targets). Capture more frames, or evaluate with --config=<the run\'s config file> '
        f'--config.data.eval_n_images={num_frames} (and --config.data.eval_target_views=0 without --nvs).')


# ----------------------------------------------------------------------------------------------- geometry

def even_indices(num_frames: int, count: int) -> np.ndarray:
  """`count` distinct indices spread evenly over range(num_frames), first and last included (count <= num)."""
  if not 0 < count <= num_frames:
    raise ValueError(f'even_indices: need 0 < count ({count}) <= num_frames ({num_frames}).')
  return np.floor(np.linspace(0.0, num_frames - 1, count) + 0.5).astype(np.int64)


def backproject_depth(depth: np.ndarray, intrinsics: np.ndarray, cam2world: np.ndarray, stride: int = 1
                      ) -> tuple[np.ndarray, np.ndarray]:
  """World points of the pixels of a depth map with depth > 0, on every `stride`-th row and column.

  Args:
    depth: [H, W] metres of camera depth (z), 0 where missing.
    intrinsics: [3, 3] at (H, W); cam2world: [4, 4] OpenCV axes.
    stride: pixel step.

  Returns:
    points [N, 3] world metres and pixels [N, 2] integer (u, v) = (column, row) they come from.
  """
  rows, columns = np.meshgrid(np.arange(0, depth.shape[0], stride), np.arange(0, depth.shape[1], stride),
                              indexing='ij')
  pixels = np.stack([columns.reshape(-1), rows.reshape(-1)], axis=-1)
  values = np.asarray(depth, np.float64)[pixels[:, 1], pixels[:, 0]]
  keep = values > 0
  pixels, values = pixels[keep], values[keep]
  origins, directions = geometry.pixel_rays(pixels.astype(np.float64), np.asarray(intrinsics, np.float64),
                                            np.asarray(cam2world, np.float64))
  # Directions have camera-z component 1 (geometry.pixel_rays), so depth is the ray parameter.
  return np.asarray(origins) + values[:, None] * np.asarray(directions), pixels


def frame_points(record: scannet.SceneRecord, indices: Sequence[int], max_points_per_frame: int = 20000,
                 colors: bool = True) -> tuple[np.ndarray, np.ndarray]:
  """Back-projected depth points of some frames of a record, with the colour of the pixel they come from.

  The depth map of a frame may have another resolution than its jpg (same field of view, as the pipeline
  assumes); the colour intrinsics are scaled to it. Frames without (decodable) depth are left out.

  Returns:
    points [N, 3] world metres and colors [N, 3] uint8 RGB (zeros when colors=False).
  """
  all_points, all_colors = [], []
  for index in indices:
    depth_mm = transforms.decode_depth_png(record.depth[index]) if record.depth[index] else None
    if depth_mm is None:
      continue
    color_hw = scannet.image_size(record.frames[index])
    image = transforms.decode_jpeg(record.frames[index]) if colors or color_hw is None else None
    if color_hw is None:
      color_hw = image.shape[:2]
    depth_h, depth_w = depth_mm.shape
    intrinsics = np.asarray(geometry.scale_intrinsics(record.intrinsics, depth_w / color_hw[1],
                                                      depth_h / color_hw[0]))
    stride = max(1, int(np.ceil(np.sqrt(depth_h * depth_w / max_points_per_frame))))
    points, pixels = backproject_depth(depth_mm.astype(np.float64) / 1000.0, intrinsics, record.cam2world[index],
                                       stride)
    if colors:
      # Pixel centre u of the depth map lies at (u + 0.5) * W_colour / W_depth - 0.5 in the colour frame.
      cu = np.clip(np.round((pixels[:, 0] + 0.5) * color_hw[1] / depth_w - 0.5), 0, color_hw[1] - 1).astype(int)
      cv = np.clip(np.round((pixels[:, 1] + 0.5) * color_hw[0] / depth_h - 0.5), 0, color_hw[0] - 1).astype(int)
      all_colors.append(image[cv, cu])
    else:
      all_colors.append(np.zeros((len(points), 3), np.uint8))
    all_points.append(points)
  if not all_points:
    return np.zeros((0, 3)), np.zeros((0, 3), np.uint8)
  return np.concatenate(all_points), np.concatenate(all_colors).astype(np.uint8)


def grid_origin(rule: str, origin: Sequence[float], cam2world: np.ndarray, points: np.ndarray | None = None,
                where: str = 'the capture') -> np.ndarray:
  """The voxel-grid centre [3] (world metres) of a capture by config.eval.center_grid `rule`.

  Args:
    rule: 'none' (origin), 'cameras' (x, y = mean camera centre) or 'depth' (x, y = median of `points`); z is
      origin's z in every rule.
    origin: config.data.origin.
    cam2world: [F, 4, 4] every camera of the capture.
    points: [N, 3] back-projected depth points ('depth' only).
  """
  centre = np.asarray(origin, np.float64).copy()
  if rule == 'none':
    return centre
  if rule == 'cameras':
    centre[:2] = np.asarray(cam2world)[:, :2, 3].mean(0)
    return centre
  if rule == 'depth':
    if points is None or not len(points):
      raise CaptureError(f'config.eval.center_grid="depth" needs depth frames (NNNNN.png, uint16 mm) in {where}; '
                         'it has none that decode. Use center_grid=cameras instead (eval.py --center_grid=cameras).')
    centre[:2] = np.median(np.asarray(points)[:, :2], axis=0)
    return centre
  raise CaptureError(f'config.eval.center_grid={rule!r} is not one of {", ".join(CENTER_GRID_RULES)}.')


# ----------------------------------------------------------------------------------------------- the batch

def make_capture_batch(config, folder: str) -> tuple[dict, dict]:
  """Reads and checks a capture folder and builds its one-scene host batch.

  Args:
    config: the run's config (data.eval_n_images / eval_target_views / image_size / origin / nyu40_ids /
      eval_seed / max_boxes / use_depth, eval.center_grid / visualize_point_frames).
    folder: the capture folder (module docstring).

  Returns:
    (batch, info). batch: the batch contract with a leading scene axis of 1 (scene_valid, scene_id included; no
    boxes: box_mask all False). info: scene_id, folder, num_frames, frames (the eval_n_images chosen names),
    source_frames / target_frames (names in batch order), origin [3], center_grid, dataset (whether the folder
    is a dataset scene), gt_boxes [G, 6] / gt_labels [G] (dataset scenes; else empty), points [N, 3] /
    point_colors [N, 3] (back-projected depth of a few chosen frames, for the pictures; empty without depth).

  Raises:
    CaptureError: for the layout and for every check of this module (the message says what to change).
  """
  folder = os.path.abspath(os.path.expanduser(str(folder)))
  record = read_capture(folder, tuple(config.data.nyu40_ids))
  num_frames = len(record.frames)
  if num_frames == 0:
    raise CaptureError(f'{folder} has no usable frames (skipped: {record.skipped or "none found"}). '
                       f'Expected {CAPTURE_HELP}')
  d = config.data
  n_images, n_targets = int(d.eval_n_images), int(d.eval_target_views)
  check_frame_count(num_frames, n_images, n_targets, folder)
  sizes = {scannet.jpeg_size(jpg) for jpg in record.frames}
  if None in sizes or len(sizes) != 1:
    shown = ', '.join(f'{w}x{h}' for h, w in sorted(s for s in sizes if s)) or 'none'
    raise CaptureError(f'{folder}: the frames must share one resolution (one intrinsic.txt serves them all); '
                       f'found {shown}{" and jpgs without a readable size" if None in sizes else ""}.')
  image_hw = sizes.pop()
  check_intrinsics(record.intrinsics, image_hw, os.path.join(folder, 'intrinsic.txt'))
  check_poses(record.cam2world, folder)

  chosen = even_indices(num_frames, n_images)
  rule = str(config.eval.center_grid)
  if rule not in CENTER_GRID_RULES:
    raise CaptureError(f'config.eval.center_grid={rule!r} is not one of {", ".join(CENTER_GRID_RULES)}.')
  centring_points = frame_points(record, chosen, 2000, colors=False)[0] if rule == 'depth' else None
  origin = grid_origin(rule, d.origin, record.cam2world, centring_points, folder)

  # A capture without depth gets zero target depth without the pipeline's warning about it.
  options = dataclasses.replace(transforms.scene_options(config, train=False),
                                origin=tuple(float(v) for v in origin),
                                use_depth=bool(d.use_depth) and any(record.depth[i] for i in chosen))
  example = transforms.make_scene_example({
      'scene_id': record.scene_id, 'frames': [record.frames[i] for i in chosen],
      'depth': [record.depth[i] for i in chosen], 'cam2world': record.cam2world[chosen],
      'intrinsics': record.intrinsics, 'boxes': np.zeros((0, 6), np.float32),
      'box_nyu40_ids': np.zeros((0,), np.int32)}, options, transforms.eval_rng(d.eval_seed, record.scene_id))

  # Which chosen frame each view is: the pipeline draws the target split itself; match the poses back.
  chosen_w2c = np.linalg.inv(record.cam2world[chosen])
  def names_of(world2cam):
    return [record.frame_names[chosen[int(np.argmin(np.abs(chosen_w2c - w[None]).max(axis=(1, 2))))]]
            for w in np.asarray(world2cam, np.float64)]

  num_point_frames = min(len(chosen), int(config.eval.visualize_point_frames))
  point_frames = chosen[even_indices(len(chosen), num_point_frames)] if num_point_frames > 0 else []
  points, point_colors = frame_points(record, point_frames)
  keep, labels = scannet.map_labels(record.box_nyu40_ids, tuple(d.nyu40_ids))
  info = {
      'scene_id': record.scene_id, 'folder': folder, 'num_frames': num_frames,
      'frames': [record.frame_names[i] for i in chosen], 'source_frames': names_of(example['world2cam']),
      'target_frames': names_of(example['target_world2cam']), 'origin': origin, 'center_grid': rule,
      'dataset': dataset_root(folder) is not None, 'gt_boxes': np.asarray(record.boxes, np.float32)[keep],
      'gt_labels': labels[keep], 'points': points, 'point_colors': point_colors,
      'image_size': tuple(image_hw)}
  batch = {key: np.asarray(value)[None] for key, value in example.items()}
  return batch, info
