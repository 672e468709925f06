"""Reader of the ScanNet posed-images layout (docs/conventions.md), for ScanNet and the synthetic rooms alike.

  <root>/posed_images/<scene>/NNNNN.jpg   colour frame
  <root>/posed_images/<scene>/NNNNN.txt   4x4 camera -> world pose (raw scan frame, OpenCV camera axes)
  <root>/posed_images/<scene>/NNNNN.png   optional uint16 depth in millimetres
  <root>/posed_images/<scene>/intrinsic.txt   4x4 colour intrinsic at the jpg resolution
  <root>/scannet_instance_data/<scene>_aligned_bbox.npy       K x 7: centre, size (axis-aligned frame), NYU40 id
  <root>/scannet_instance_data/<scene>_axis_align_matrix.npy  4x4 raw -> axis-aligned
  <root>/meta_data/scannetv2_train.txt, scannetv2_val.txt     scene ids, one a line

Poses are aligned as the original does (`c2w = axis_align @ pose`); frames whose pose is not finite are dropped
(as the original's converter does), and so are frames with a missing, empty or truncated jpg, with one warning per
scene that counts them. Nothing here decodes an image: frames stay encoded bytes until the pipeline draws them.
"""

import dataclasses
import logging
import os
from collections.abc import Sequence

import numpy as np

log = logging.getLogger(__name__)

SPLIT_FILES = {'train': 'scannetv2_train.txt', 'validation': 'scannetv2_val.txt'}

LAYOUT_HELP = """the ScanNet posed-images layout (see the README section "Preparing ScanNet"):
  <root>/posed_images/<scene>/NNNNN.jpg, NNNNN.txt (4x4 cam2world), optional NNNNN.png (uint16 depth, mm),
  <root>/posed_images/<scene>/intrinsic.txt (4x4 colour intrinsic),
  <root>/scannet_instance_data/<scene>_aligned_bbox.npy (K x 7), <scene>_axis_align_matrix.npy,
  <root>/meta_data/scannetv2_train.txt and scannetv2_val.txt (scene ids)"""

_JPEG_START, _JPEG_END = b'\xff\xd8', b'\xff\xd9'
_PNG_SIGNATURE = b'\x89PNG\r\n\x1a\n'


@dataclasses.dataclass
class SceneRecord:
  """One scene as read from disk. F usable frames, K boxes.

  Attributes:
    scene_id: e.g. 'scene0000_00'.
    frame_names: F frame stems ('00000', ...), ascending.
    frames: F encoded jpg files, bytes as stored.
    depth: F encoded uint16 png files (mm), b'' where missing or not asked for.
    cam2world: [F, 4, 4] float64, camera -> axis-aligned world (axis_align @ pose).
    intrinsics: [3, 3] float64 colour intrinsic at the jpg resolution.
    boxes: [K, 6] float32 centre + size, axis-aligned world metres.
    labels: [K] int32 class index in the order of `nyu40_ids`, or -1 when read without a class mapping.
    box_nyu40_ids: [K] int32 NYU40 id of each box.
    skipped: reason -> number of frames dropped.
  """
  scene_id: str
  frame_names: list[str]
  frames: list[bytes]
  depth: list[bytes]
  cam2world: np.ndarray
  intrinsics: np.ndarray
  boxes: np.ndarray
  labels: np.ndarray
  box_nyu40_ids: np.ndarray
  skipped: dict[str, int]


def check_root(root: str) -> str:
  """Returns the absolute root; raises FileNotFoundError naming the expected layout if it is not one."""
  path = os.path.abspath(os.path.expanduser(str(root)))
  missing = [sub for sub in ('posed_images', 'meta_data') if not os.path.isdir(os.path.join(path, sub))]
  if not str(root) or not os.path.isdir(path) or missing:
    what = 'does not exist' if not os.path.isdir(path) else f'has no {" or ".join(missing)} folder'
    raise FileNotFoundError(f'ScanNet data folder {path!r} {what}. Expected {LAYOUT_HELP}')
  return path


def available_splits(root: str) -> dict[str, list[str]]:
  """Split name ('train', 'validation') -> scene ids, for every split list present under meta_data/."""
  root = check_root(root)
  splits = {}
  for split, filename in SPLIT_FILES.items():
    path = os.path.join(root, 'meta_data', filename)
    if os.path.exists(path):
      with open(path) as f:
        splits[split] = [line.strip() for line in f if line.strip()]
  if not splits:
    raise FileNotFoundError(f'{os.path.join(root, "meta_data")} has neither {" nor ".join(SPLIT_FILES.values())}. '
                            f'Expected {LAYOUT_HELP}')
  return splits


def list_scenes(root: str, split: str) -> list[str]:
  """Scene ids of a split whose posed_images folder exists (listed but absent scenes are warned about)."""
  splits = available_splits(root)
  if split not in splits:
    raise ValueError(f'{os.path.join(check_root(root), "meta_data", SPLIT_FILES.get(split, split))} is missing, so '
                     f'there is no {split!r} split (available: {sorted(splits)}).')
  root = check_root(root)
  present = [s for s in splits[split] if os.path.isdir(os.path.join(root, 'posed_images', s))]
  if len(present) < len(splits[split]):
    absent = [s for s in splits[split] if s not in present]
    log.warning('%d of %d scenes of the %r split have no posed_images folder and are left out (first: %s).',
                len(absent), len(splits[split]), split, ', '.join(absent[:5]))
  return present


def map_labels(box_nyu40_ids: np.ndarray, nyu40_ids: Sequence[int]) -> tuple[np.ndarray, np.ndarray]:
  """Class labels from NYU40 ids: label i <- nyu40_ids[i]; other ids are dropped.

  Returns keep [K] bool and labels [K] int32 (-1 where dropped).
  """
  lookup = {int(n): i for i, n in enumerate(nyu40_ids)}
  labels = np.array([lookup.get(int(n), -1) for n in np.asarray(box_nyu40_ids).reshape(-1)], np.int32)
  return labels >= 0, labels


def jpeg_looks_complete(data: bytes) -> bool:
  """Cheap structural check: starts with the JPEG SOI marker and has the EOI marker near the end (truncation)."""
  return len(data) > 4 and data[:2] == _JPEG_START and _JPEG_END in data[-1024:]


def _read_matrix(path: str) -> np.ndarray | None:
  try:
    matrix = np.loadtxt(path, dtype=np.float64)
  except (OSError, ValueError):
    return None
  return matrix if matrix.shape == (4, 4) else None


def read_scene(root: str, scene_id: str, nyu40_ids: Sequence[int] | None = None, *,
               load_depth: bool = True) -> SceneRecord:
  """Reads one scene: frame bytes, aligned poses, intrinsics and boxes.

  Args:
    root: the dataset root (see the module docstring).
    scene_id: a folder of posed_images/.
    nyu40_ids: class order; boxes of other NYU40 ids are dropped. None keeps every box (labels -1).
    load_depth: read NNNNN.png where present.

  Returns:
    A SceneRecord. Frames with a missing / empty / truncated jpg, a missing or unreadable pose, or a non-finite
    pose are dropped, with one warning counting them.
  """
  root = check_root(root)
  scene_dir = os.path.join(root, 'posed_images', scene_id)
  if not os.path.isdir(scene_dir):
    raise FileNotFoundError(f'Scene folder {scene_dir} does not exist. Expected {LAYOUT_HELP}')
  intrinsic_path = os.path.join(scene_dir, 'intrinsic.txt')
  intrinsic = _read_matrix(intrinsic_path)
  if intrinsic is None:
    raise FileNotFoundError(f'{intrinsic_path} is missing or is not a 4x4 matrix (the colour intrinsic). '
                            f'Expected {LAYOUT_HELP}')
  instance_dir = os.path.join(root, 'scannet_instance_data')
  align_path = os.path.join(instance_dir, f'{scene_id}_axis_align_matrix.npy')
  if os.path.exists(align_path):
    axis_align = np.load(align_path).astype(np.float64)
    if axis_align.shape != (4, 4) or not np.all(np.isfinite(axis_align)):
      raise ValueError(f'{align_path} must hold a finite 4x4 matrix; it has shape {axis_align.shape}.')
  else:
    log.warning('%s: no %s; using the identity (poses taken as already axis-aligned).', scene_id, align_path)
    axis_align = np.eye(4)

  frame_names, frames, depth, poses, skipped = read_frames(scene_dir, load_depth=load_depth, label=scene_id)
  poses = [axis_align @ pose for pose in poses]

  boxes, box_ids = _read_boxes(instance_dir, scene_id)
  if nyu40_ids is None:
    labels = np.full(len(boxes), -1, np.int32)
  else:
    keep, labels = map_labels(box_ids, nyu40_ids)
    boxes, box_ids, labels = boxes[keep], box_ids[keep], labels[keep]
  return SceneRecord(
      scene_id=scene_id, frame_names=frame_names, frames=frames, depth=depth,
      cam2world=np.stack(poses) if poses else np.zeros((0, 4, 4)), intrinsics=intrinsic[:3, :3].copy(),
      boxes=boxes, labels=labels, box_nyu40_ids=box_ids, skipped=skipped)


def read_frames(folder: str, *, load_depth: bool = True, label: str | None = None, sort_key=None
                ) -> tuple[list[str], list[bytes], list[bytes], list[np.ndarray], dict[str, int]]:
  """The usable frames of one folder of NNNNN.jpg / NNNNN.txt (cam2world) / optional NNNNN.png files.

  A frame without a pose file, with an unreadable or non-finite pose, or with a missing, empty or truncated jpg is
  skipped; a corrupt depth png keeps the frame without depth. Skips are counted in one warning.

  Returns:
    (frame names, jpg bytes, png bytes (b'' where missing), cam2world [4, 4] float64 as stored, skipped reason ->
    count), in `sort_key` order of the names (default: plain string order).
  """
  names = sorted({os.path.splitext(f)[0] for f in os.listdir(folder)
                  if f.endswith(('.jpg', '.txt')) and f != 'intrinsic.txt'}, key=sort_key)
  skipped: dict[str, int] = {}
  frame_names, frames, depth, poses = [], [], [], []
  for name in names:
    stem = os.path.join(folder, name)
    reason = None
    pose = _read_matrix(stem + '.txt') if os.path.exists(stem + '.txt') else None
    if not os.path.exists(stem + '.txt'):
      reason = 'no pose file'
    elif pose is None:
      reason = 'unreadable pose'
    elif not np.all(np.isfinite(pose)):
      reason = 'non-finite pose'
    elif not os.path.exists(stem + '.jpg'):
      reason = 'missing jpg'
    if reason is None:
      with open(stem + '.jpg', 'rb') as f:
        jpg = f.read()
      if not jpeg_looks_complete(jpg):
        reason = 'empty or truncated jpg'
    if reason is not None:
      skipped[reason] = skipped.get(reason, 0) + 1
      continue
    png = b''
    if load_depth and os.path.exists(stem + '.png'):
      with open(stem + '.png', 'rb') as f:
        png = f.read()
      if not png.startswith(_PNG_SIGNATURE):
        skipped['corrupt depth png (frame kept without depth)'] = skipped.get(
            'corrupt depth png (frame kept without depth)', 0) + 1
        png = b''
    frame_names.append(name)
    frames.append(jpg)
    depth.append(png)
    poses.append(pose)
  if skipped:
    dropped = sum(v for k, v in skipped.items() if not k.startswith('corrupt depth'))
    log.warning('%s: skipped %d of %d frames (%s).', label or folder, dropped, len(names),
                ', '.join(f'{k}: {v}' for k, v in sorted(skipped.items())))
  return frame_names, frames, depth, poses, skipped


def _read_boxes(instance_dir: str, scene_id: str) -> tuple[np.ndarray, np.ndarray]:
  """boxes [K, 6] float32 and NYU40 ids [K] int32 from <scene>_aligned_bbox.npy (missing file: no boxes)."""
  path = os.path.join(instance_dir, f'{scene_id}_aligned_bbox.npy')
  if not os.path.exists(path):
    log.warning('%s: no %s; the scene has no boxes (left out of training, kept in evaluation).', scene_id, path)
    return np.zeros((0, 6), np.float32), np.zeros((0,), np.int32)
  bbox = np.load(path)
  if bbox.size == 0:
    return np.zeros((0, 6), np.float32), np.zeros((0,), np.int32)
  if bbox.ndim != 2 or bbox.shape[1] < 7:
    raise ValueError(f'{path} must be K x 7 (centre, size, NYU40 id); it has shape {bbox.shape}.')
  if not np.all(np.isfinite(bbox[:, :7])):
    raise ValueError(f'{path} holds non-finite values.')
  return bbox[:, :6].astype(np.float32), np.round(bbox[:, 6]).astype(np.int32)
