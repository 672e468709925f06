"""Reader for the ARKitScenes 3DOD download (the `threedod` layout of apple/ARKitScenes), no extra dependency.

The layout, as the dataset's `download_data.py` unpacks it (`<download_dir>/3dod/<fold>/<video_id>/`):

  <root>/Training/<video_id>/<video_id>_3dod_annotation.json       oriented boxes (segments.obbAligned)
  <root>/Training/<video_id>/<video_id>_frames/lowres_wide/<video_id>_<t>.png                256 x 192 RGB
  <root>/Training/<video_id>/<video_id>_frames/lowres_depth/<video_id>_<t>.png               uint16 depth, mm
  <root>/Training/<video_id>/<video_id>_frames/lowres_wide_intrinsics/<video_id>_<t>.pincam  "w h fx fy cx cy"
  <root>/Training/<video_id>/<video_id>_frames/lowres_wide.traj     "t rx ry rz tx ty tz" per pose (10 fps)
  <root>/Validation/<video_id>/...
  <root>/3dod_train_val_splits.csv                                  optional: video_id,visit_id,fold

What the dataset's own scripts (`threedod/benchmark_scripts/utils/tenFpsDataLoader.py`, `box_utils.py`) establish
and this reader follows:
- A `.traj` line holds a timestamp, an axis-angle rotation (radians) and a translation (metres) of the
  WORLD-TO-CAMERA transform; the camera-to-world pose is its inverse. Camera axes are OpenCV's (x right, y down,
  z forward); the world is gravity-aligned with z up, in metres.
- A frame takes the pose whose timestamp is within 5 ms of its own (the scripts' tolerance; here the nearest such
  pose, the scripts take the last one in file order); frames with none are skipped and counted.
- A frame's intrinsics are in the `.pincam` of the same name (or of the timestamp +- 1 ms).
- A box is `segments.obbAligned`: centroid, full axesLengths and normalizedAxes, the 3 x 3 matrix (row-major)
  whose row k is the box's axis k in world coordinates, of length axesLengths[k]. Labels are compared after
  replacing ' ', '-' and '/' with '_' (and, here, lower-casing); boxes of other classes are skipped.

What this reader adds, so that a video meets the project's conventions (docs/conventions.md):
- Boxes become (cx, cy, cz, dx, dy, dz, yaw) with this project's yaw (counter-clockwise about +z; the dataset's
  `heading` is minus it): the vertical axis is the one of the three box axes nearest to world z, the other two
  are dx (the first in the file's order) and dy; a box whose vertical axis is more than 10 degrees off z is skipped.
- The scene is moved (a translation, `axis_align`, as ScanNet's) so that its floor is at z = 0 and its extent is
  centred on x = y = 0: floor = the 2nd percentile of the height of the depth points of up to 12 frames, centre =
  the middle of their 2nd-98th percentile range in x and y (without depth: the cameras' mean position and 1.4 m
  below their mean height).
- One intrinsic matrix per video (the TFDS example's): the median of the frames'; frames whose own differ by more
  than 1 pixel are skipped and counted.
- Class ids are 1 + the index in `CLASSES` (the ARKitScenes taxonomy order), stored where ScanNet's NYU40 ids go,
  so `configs/arkitscenes.py` maps them with `data.nyu40_ids = (1, ..., 17)`.
"""

import collections
import csv
import glob
import json
import logging
import os
from collections.abc import Sequence

import cv2
import numpy as np

from nerfdet_jax import capture
from nerfdet_jax import errors
from nerfdet_jax.data import scannet
from nerfdet_jax.data import transforms

log = logging.getLogger(__name__)

# threedod/benchmark_scripts/utils/taxonomy.py, in its order.
CLASSES = ('cabinet', 'refrigerator', 'shelf', 'stove', 'bed', 'sink', 'washer', 'toilet', 'bathtub', 'oven',
           'dishwasher', 'fireplace', 'stool', 'chair', 'table', 'tv_monitor', 'sofa')
CLASS_IDS = tuple(range(1, len(CLASSES) + 1))
FOLDS = {'Training': 'train', 'Validation': 'validation'}
SPLITS_CSV = '3dod_train_val_splits.csv'
POSE_TOLERANCE_S = 0.005              # tenFpsDataLoader: abs(frame - pose timestamp) < 0.005
MAX_TILT_DEG = 10.0                   # a box's vertical axis may lean this much from world z
INTRINSICS_TOLERANCE_PX = 1.0
ALIGNMENT_FRAMES = 12

LAYOUT_HELP = ('the ARKitScenes 3DOD layout: <root>/{Training,Validation}/<video_id>/<video_id>_3dod_annotation.json '
               'and <video_id>_frames/{lowres_wide/*.png, lowres_depth/*.png, lowres_wide_intrinsics/*.pincam, '
               'lowres_wide.traj}, optionally <root>/3dod_train_val_splits.csv (what the dataset\'s '
               'download_data.py writes under <download_dir>/3dod).')


class ArkitDataError(errors.InputError):
  """An ARKitScenes file that cannot be read as the dataset defines it."""


def normalize_label(label: str) -> str:
  return str(label).strip().lower().replace(' ', '_').replace('-', '_').replace('/', '_')


# ----------------------------------------------------------------------------------------------------------------
# Files


def read_traj(path: str) -> tuple[np.ndarray, np.ndarray]:
  """A `.traj` file -> (timestamps [T] float64 seconds, cam2world [T, 4, 4] float64)."""
  stamps, poses = [], []
  with open(path) as f:
    for number, line in enumerate(f, 1):
      if not line.strip():
        continue
      values = line.split()
      try:
        numbers = [float(v) for v in values]
      except ValueError:
        numbers = []
      if len(numbers) != 7 or not np.all(np.isfinite(numbers)):
        raise ArkitDataError(f'{path}, line {number}: expected 7 numbers "timestamp rx ry rz tx ty tz" (axis-angle '
                             f'radians, metres), got {line.strip()[:80]!r}.')
      rotation, _ = cv2.Rodrigues(np.asarray(numbers[1:4], np.float64))
      world2cam = np.eye(4)
      world2cam[:3, :3], world2cam[:3, 3] = rotation, numbers[4:7]
      stamps.append(numbers[0])
      poses.append(np.linalg.inv(world2cam))
  if not stamps:
    raise ArkitDataError(f'{path} holds no poses.')
  return np.asarray(stamps), np.stack(poses)


def read_pincam(path: str) -> tuple[tuple[int, int], np.ndarray]:
  """A `.pincam` file -> ((height, width), intrinsics [3, 3])."""
  with open(path) as f:
    text = f.read().split()
  try:
    w, h, fx, fy, cx, cy = (float(v) for v in text)
  except ValueError:
    raise ArkitDataError(f'{path}: expected 6 numbers "width height fx fy cx cy", got {" ".join(text)[:80]!r}.'
                         ) from None
  return (int(round(h)), int(round(w))), np.array([[fx, 0, cx], [0, fy, cy], [0, 0, 1]], np.float64)


def frame_timestamp(path: str, video_id: str) -> float:
  """`<video_id>_<t>.png` -> t (seconds)."""
  stem = os.path.splitext(os.path.basename(path))[0]
  prefix = f'{video_id}_'
  try:
    if not stem.startswith(prefix):
      raise ValueError
    return float(stem[len(prefix):])
  except ValueError:
    raise ArkitDataError(f'{path}: frame names must be <video_id>_<timestamp>.png ({prefix}<seconds>.png).') from None


def match_poses(frame_stamps: np.ndarray, pose_stamps: np.ndarray,
                tolerance: float = POSE_TOLERANCE_S) -> np.ndarray:
  """Index of the nearest pose within `tolerance` seconds of each frame, -1 where none is (ties: the earlier)."""
  frame_stamps, pose_stamps = np.asarray(frame_stamps, np.float64), np.asarray(pose_stamps, np.float64)
  order = np.argsort(pose_stamps, kind='stable')
  sorted_stamps = pose_stamps[order]
  right = np.clip(np.searchsorted(sorted_stamps, frame_stamps), 0, len(sorted_stamps) - 1)
  left = np.clip(right - 1, 0, len(sorted_stamps) - 1)
  take_left = np.abs(frame_stamps - sorted_stamps[left]) <= np.abs(sorted_stamps[right] - frame_stamps)
  nearest = np.where(take_left, left, right)
  found = np.abs(sorted_stamps[nearest] - frame_stamps) < tolerance
  return np.where(found, order[nearest], -1)


def read_annotation(path: str) -> tuple[np.ndarray, np.ndarray, np.ndarray, dict[str, int]]:
  """`<video_id>_3dod_annotation.json` -> boxes [K, 6] (centre, size along the box's own axes), yaws [K],
  class ids [K] (1 + index in CLASSES), and the skipped boxes counted by reason."""
  try:
    with open(path) as f:
      data = json.load(f)
    items = data['data']
  except (OSError, ValueError, KeyError, TypeError) as error:
    raise ArkitDataError(f'{path}: not a 3DOD annotation (a JSON object whose "data" lists the boxes): '
                         f'{error}') from None
  boxes, yaws, ids = [], [], []
  skipped = collections.Counter()
  for index, item in enumerate(items):
    name = normalize_label(item.get('label', ''))
    if name not in CLASSES:
      skipped[f'class {name or "?"}'] += 1
      continue
    try:
      obb = item['segments']['obbAligned']
      centre = np.asarray(obb['centroid'], np.float64).reshape(3)
      lengths = np.asarray(obb['axesLengths'], np.float64).reshape(3)
      axes = np.asarray(obb['normalizedAxes'], np.float64).reshape(3, 3)
    except (KeyError, TypeError, ValueError):
      raise ArkitDataError(f'{path}: box {index} ({item.get("label")!r}) has no segments.obbAligned with centroid '
                           '(3), axesLengths (3) and normalizedAxes (9).') from None
    if not (np.all(np.isfinite(centre)) and np.all(np.isfinite(axes)) and np.all(lengths > 0)):
      skipped['degenerate'] += 1
      continue
    vertical = int(np.argmax(np.abs(axes[:, 2])))
    if np.abs(axes[vertical, 2]) / np.linalg.norm(axes[vertical]) < np.cos(np.deg2rad(MAX_TILT_DEG)):
      skipped['tilted'] += 1
      continue
    first, second = [k for k in range(3) if k != vertical]
    yaws.append(float(np.arctan2(axes[first, 1], axes[first, 0])))
    boxes.append([*centre, lengths[first], lengths[second], lengths[vertical]])
    ids.append(CLASS_IDS[CLASSES.index(name)])
  return (np.asarray(boxes, np.float64).reshape(-1, 6), np.asarray(yaws, np.float64), np.asarray(ids, np.int32),
          dict(skipped))


def scene_alignment(cam2world: np.ndarray, depth_pngs: Sequence[bytes], intrinsics: np.ndarray,
                    image_hw: Sequence[int]) -> np.ndarray:
  """The translation [4, 4] that puts the floor at z = 0 and the scene's extent around x = y = 0 (module doc).

  cam2world [F, 4, 4]; depth_pngs: per frame the stored depth PNG (b'' where none), decoded here for the
  ALIGNMENT_FRAMES frames the alignment reads only; intrinsics [3, 3] at image_hw, the colour frames' size."""
  points = []
  picks = np.unique(np.linspace(0, len(cam2world) - 1, min(ALIGNMENT_FRAMES, len(cam2world))).astype(int))
  for f in picks:
    depth_mm = transforms.decode_depth_png(depth_pngs[f])
    if depth_mm is not None:
      depth = transforms.resize_depth(depth_mm, image_hw, image_hw)
      points.append(capture.backproject_depth(depth, intrinsics, cam2world[f], stride=4)[0])
  align = np.eye(4)
  if points and sum(len(p) for p in points) >= 100:
    cloud = np.concatenate(points)
    low, high = np.percentile(cloud[:, :2], 2, axis=0), np.percentile(cloud[:, :2], 98, axis=0)
    align[:3, 3] = [-(low[0] + high[0]) / 2, -(low[1] + high[1]) / 2, -np.percentile(cloud[:, 2], 2)]
  else:
    centres = cam2world[:, :3, 3]
    align[:3, 3] = [-centres[:, 0].mean(), -centres[:, 1].mean(), -(centres[:, 2].mean() - 1.4)]
  return align


# ----------------------------------------------------------------------------------------------------------------
# Videos and splits


def check_root(root: str) -> str:
  path = os.path.abspath(os.path.expanduser(str(root)))
  folds = [f for f in FOLDS if os.path.isdir(os.path.join(path, f))]
  if not str(root) or not os.path.isdir(path) or not folds:
    what = 'does not exist' if not os.path.isdir(path) else 'has neither a Training nor a Validation folder'
    raise errors.MissingInputError(f'ARKitScenes folder {path!r} {what}. Expected {LAYOUT_HELP}')
  return path


def list_videos(root: str) -> dict[str, list[tuple[str, str]]]:
  """Split ('train' / 'validation') -> [(video_id, folder)], sorted by video id. The split of a video is its fold
  in 3dod_train_val_splits.csv when the file is there (in root or its parent), else the folder it lies in."""
  root = check_root(root)
  folds = {}
  for where in (root, os.path.dirname(root)):
    path = os.path.join(where, SPLITS_CSV)
    if os.path.exists(path):
      with open(path, newline='') as f:
        rows = list(csv.DictReader(f))
      if not rows or not {'video_id', 'fold'} <= set(rows[0]):
        raise ArkitDataError(f'{path}: expected the columns video_id,visit_id,fold (the dataset\'s split file).')
      folds = {row['video_id'].strip(): row['fold'].strip() for row in rows}
      break
  splits = {split: [] for split in FOLDS.values()}
  for fold, split in FOLDS.items():
    for folder in sorted(glob.glob(os.path.join(root, fold, '*', ''))):
      video_id = os.path.basename(os.path.dirname(folder))
      chosen = FOLDS.get(folds.get(video_id, fold), split)
      splits[chosen].append((video_id, os.path.dirname(folder)))
  splits = {k: sorted(v) for k, v in splits.items() if v}
  if not splits:
    raise errors.MissingInputError(f'{root} has no video folders under Training/ or Validation/. Expected '
                                   f'{LAYOUT_HELP}')
  return splits


def source_fingerprint(root: str) -> dict:
  """The number of files under root, their total size and a SHA-256 of their relative paths, sizes and times."""
  return scannet.files_fingerprint(root)


def _pincam_for(folder: str, video_id: str, stamp: float) -> str | None:
  for candidate in (stamp, stamp - 0.001, stamp + 0.001):
    path = os.path.join(folder, f'{video_id}_{candidate:.3f}.pincam')
    if os.path.exists(path):
      return path
  return None


def read_video(folder: str, video_id: str | None = None, *, load_depth: bool = True) -> scannet.SceneRecord:
  """One video folder -> a scene record in this project's frame (floor at z = 0, centred), boxes with yaws.

  Frames are the lowres_wide PNGs as stored (not re-encoded; their size read from the header); depth the
  lowres_depth PNG of the same name (b'' where missing, not 16-bit or not asked for; the alignment still decodes
  the few frames it reads)."""
  video_id = video_id or os.path.basename(os.path.normpath(folder))
  frames_dir = os.path.join(folder, f'{video_id}_frames')
  rgb_dir = os.path.join(frames_dir, 'lowres_wide')
  traj_path = os.path.join(frames_dir, 'lowres_wide.traj')
  annotation = os.path.join(folder, f'{video_id}_3dod_annotation.json')
  for needed in (rgb_dir, traj_path, annotation):
    if not os.path.exists(needed):
      raise ArkitDataError(f'Video {video_id} ({folder}): {needed} is missing. Expected {LAYOUT_HELP}')
  pose_stamps, pose_c2w = read_traj(traj_path)
  names = sorted(glob.glob(os.path.join(rgb_dir, f'{video_id}_*.png')), key=lambda p: frame_timestamp(p, video_id))
  if not names:
    raise ArkitDataError(f'Video {video_id}: {rgb_dir} holds no {video_id}_<timestamp>.png frames.')
  stamps = np.array([frame_timestamp(p, video_id) for p in names])
  matched = match_poses(stamps, pose_stamps)
  skipped = collections.Counter()
  skipped['no pose within 5 ms'] = int(np.sum(matched < 0))
  kept, intrinsics = [], []
  for path, stamp, pose_index in zip(names, stamps, matched):
    if pose_index < 0:
      continue
    pincam = _pincam_for(os.path.join(frames_dir, 'lowres_wide_intrinsics'), video_id, stamp)
    if pincam is None:
      skipped['no intrinsics'] += 1
      continue
    hw, k = read_pincam(pincam)
    kept.append((path, pose_index, hw))
    intrinsics.append(k)
  if not kept:
    raise ArkitDataError(f'Video {video_id}: none of its {len(names)} frames has both a pose in {traj_path} '
                         f'within {POSE_TOLERANCE_S * 1000:.0f} ms and a .pincam.')
  intrinsic = np.median(np.stack(intrinsics), axis=0)
  close = [np.max(np.abs(k - intrinsic)) <= INTRINSICS_TOLERANCE_PX for k in intrinsics]
  skipped['other intrinsics'] = int(len(close) - sum(close))
  kept = [item for item, ok in zip(kept, close) if ok]

  frame_names, frames, depth_bytes, poses = [], [], [], []
  for path, pose_index, hw in kept:
    with open(path, 'rb') as f:
      data = f.read()
    if scannet.image_size(data) != hw:
      skipped['unreadable or not the .pincam size'] += 1
      continue
    depth_path = os.path.join(frames_dir, 'lowres_depth', os.path.basename(path))
    stored = b''
    if os.path.exists(depth_path):
      with open(depth_path, 'rb') as f:
        stored = f.read()
      if scannet.png_bit_depth(stored) != 16:
        stored = b''
    frame_names.append(os.path.splitext(os.path.basename(path))[0][len(video_id) + 1:])
    frames.append(data)
    depth_bytes.append(stored)
    poses.append(pose_c2w[pose_index])
  if not frames:
    raise ArkitDataError(f'Video {video_id}: no frame of {rgb_dir} could be read.')
  poses = np.stack(poses)
  scannet.check_poses(poses, f'Video {video_id} ({traj_path})', error=ArkitDataError)
  align = scene_alignment(poses, depth_bytes, intrinsic, kept[0][2])
  poses = align @ poses
  boxes, yaws, ids, box_skipped = read_annotation(annotation)
  boxes[:, :3] += align[:3, 3]
  for reason, count in box_skipped.items():
    log.info('%s: skipped %d boxes (%s).', video_id, count, reason)
  dropped = {k: v for k, v in skipped.items() if v}
  if dropped:
    log.warning('%s: skipped %d of %d frames (%s).', video_id, sum(dropped.values()), len(names),
                ', '.join(f'{k}: {v}' for k, v in sorted(dropped.items())))
  return scannet.SceneRecord(
      scene_id=video_id, frame_names=frame_names, frames=frames,
      depth=depth_bytes if load_depth else [b''] * len(frames), cam2world=poses,
      intrinsics=intrinsic, boxes=boxes.astype(np.float32), labels=np.full(len(boxes), -1, np.int32),
      box_nyu40_ids=ids, skipped=dropped, box_yaws=yaws.astype(np.float32))
