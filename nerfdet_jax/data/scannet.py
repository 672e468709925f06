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
import hashlib
import logging
import os
from collections.abc import Sequence

import numpy as np

from nerfdet_jax import errors

log = logging.getLogger(__name__)

SPLIT_FILES = {'train': 'scannetv2_train.txt', 'validation': 'scannetv2_val.txt'}

LAYOUT_HELP = """the ScanNet posed-images layout (see the README section "Preparing ScanNet"):
  <root>/posed_images/<scene>/NNNNN.jpg, NNNNN.txt (4x4 cam2world), optional NNNNN.png (uint16 depth, mm),
  <root>/posed_images/<scene>/intrinsic.txt (4x4 colour intrinsic),
  <root>/scannet_instance_data/<scene>_aligned_bbox.npy (K x 7), <scene>_axis_align_matrix.npy,
  <root>/meta_data/scannetv2_train.txt and scannetv2_val.txt (scene ids)"""

_JPEG_START, _JPEG_END = b'\xff\xd8', b'\xff\xd9'
_PNG_SIGNATURE = b'\x89PNG\r\n\x1a\n'

# Camera centres spread over more than this (metres) are not one room: millimetres or centimetres.
MAX_CAMERA_SPREAD_M = 100.0
# Median over cameras of camera-up . world-z below this: the cameras are not upright in a z-up world.
MIN_UPRIGHT = 0.3


class SceneDataError(errors.InputError):
  """A scene (or capture) whose files cannot be used as they are; the message names the file and the fix."""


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
    box_yaws: [K] float32 yaw of each box (radians about +z, `nerfdet_jax.boxes`), from the optional
      <scene>_bbox_yaw.npy beside the boxes (this project's extension for oriented boxes); zeros without it (also
      when a record is made without them).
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
  box_yaws: np.ndarray | None = None

  def __post_init__(self):
    if self.box_yaws is None:      # records of axis-aligned sources
      self.box_yaws = np.zeros(len(self.boxes), np.float32)


def check_root(root: str) -> str:
  """Returns the absolute root; raises FileNotFoundError naming the expected layout if it is not one."""
  path = os.path.abspath(os.path.expanduser(str(root)))
  missing = [sub for sub in ('posed_images', 'meta_data') if not os.path.isdir(os.path.join(path, sub))]
  if not str(root) or not os.path.isdir(path) or missing:
    what = 'does not exist' if not os.path.isdir(path) else f'has no {" or ".join(missing)} folder'
    raise errors.MissingInputError(f'ScanNet data folder {path!r} {what}. Expected {LAYOUT_HELP}')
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
    raise errors.MissingInputError(
        f'{os.path.join(root, "meta_data")} has neither {" nor ".join(SPLIT_FILES.values())}. '
        f'Expected {LAYOUT_HELP}')
  return splits


def check_splits(root: str) -> None:
  """Refuses a split list none of whose scenes has a posed_images folder (a list of another export, or scene ids
  with a typo), naming the list and its first ids."""
  for split, scenes in available_splits(root).items():
    if not list_scenes(root, split):
      raise SceneDataError(
          f'None of the {len(scenes)} scenes that {os.path.join(root, "meta_data", SPLIT_FILES[split])} lists '
          f'(first: {", ".join(scenes[:3]) or "none: the file is empty"}) has a folder in '
          f'{os.path.join(root, "posed_images")}: fix the list or export those scenes.')


def list_scenes(root: str, split: str) -> list[str]:
  """Scene ids of a split whose posed_images folder exists (listed but absent scenes are warned about)."""
  splits = available_splits(root)
  if split not in splits:
    raise errors.InputError(
        f'{os.path.join(check_root(root), "meta_data", SPLIT_FILES.get(split, split))} is missing, so '
        f'there is no {split!r} split (available: {sorted(splits)}).')
  root = check_root(root)
  present = [s for s in splits[split] if os.path.isdir(os.path.join(root, 'posed_images', s))]
  if len(present) < len(splits[split]):
    absent = [s for s in splits[split] if s not in present]
    log.warning('%d of %d scenes of the %r split have no posed_images folder and are left out (first: %s).',
                len(absent), len(splits[split]), split, ', '.join(absent[:5]))
  return present


def source_fingerprint(root: str) -> dict:
  """What a preparation read from `root`: `files_fingerprint` of posed_images/, scannet_instance_data/ and
  meta_data/ (no file is read: a few seconds for the whole of ScanNet)."""
  return files_fingerprint(root, ('posed_images', 'scannet_instance_data', 'meta_data'))


def files_fingerprint(root: str, tops: Sequence[str] = ('',)) -> dict:
  """The number of files under root/<top> for each top, their total size and a SHA-256 of every file's path
  relative to root, size and modification time."""
  digest = hashlib.sha256()
  files = total = 0
  for top in tops:
    for folder, dirs, names in os.walk(os.path.join(root, top)):
      dirs.sort()
      for name in sorted(names):
        path = os.path.join(folder, name)
        stat = os.stat(path)
        digest.update(f'{os.path.relpath(path, root)}\0{stat.st_size}\0{stat.st_mtime_ns}\n'.encode())
        files, total = files + 1, total + stat.st_size
  return {'files': files, 'bytes': total, 'sha256': digest.hexdigest()}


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


def jpeg_size(data: bytes) -> tuple[int, int] | None:
  """(height, width) from a JPEG's start-of-frame header, without decoding; None if none is found.

  Markers may be preceded by any number of 0xFF fill bytes (ITU T.81, B.1.1.2)."""
  position = 2
  while position + 9 <= len(data):
    if data[position] != 0xFF:
      return None
    marker = data[position + 1]
    if marker == 0xFF:                     # a fill byte
      position += 1
      continue
    if marker in (0xD8, 0x01) or 0xD0 <= marker <= 0xD7:
      position += 2
      continue
    length = int.from_bytes(data[position + 2:position + 4], 'big')
    # SOF0..SOF15 except DHT (C4), JPG (C8) and DAC (CC) carry the frame size.
    if 0xC0 <= marker <= 0xCF and marker not in (0xC4, 0xC8, 0xCC):
      return (int.from_bytes(data[position + 5:position + 7], 'big'),
              int.from_bytes(data[position + 7:position + 9], 'big'))
    position += 2 + length
  return None


def png_size(data: bytes) -> tuple[int, int] | None:
  """(height, width) from a PNG's IHDR chunk, without decoding; None if unreadable."""
  if len(data) < 29 or not data.startswith(_PNG_SIGNATURE) or data[12:16] != b'IHDR':
    return None
  return int.from_bytes(data[20:24], 'big'), int.from_bytes(data[16:20], 'big')


def image_size(data: bytes) -> tuple[int, int] | None:
  """(height, width) of stored JPEG or PNG frame bytes (ScanNet's jpgs, ARKitScenes' pngs), without decoding."""
  return png_size(data) if data.startswith(_PNG_SIGNATURE) else jpeg_size(data)


def png_bit_depth(data: bytes) -> int | None:
  """Bits per sample from a PNG's IHDR chunk (8 or 16 for depth maps), without decoding; None if unreadable."""
  if len(data) < 29 or not data.startswith(_PNG_SIGNATURE) or data[12:16] != b'IHDR':
    return None
  return data[24]


def upright_score(cam2world: np.ndarray) -> float:
  """Median over cameras of camera-up . world +z: about 1 for level cameras in a z-up world, < 0 when upside
  down. cam2world: [F, 4, 4] with OpenCV axes (camera up is -y)."""
  return float(np.median(-np.asarray(cam2world)[:, 2, 1]))


def check_poses(cam2world: np.ndarray, where: str, error: type[Exception] = SceneDataError) -> None:
  """Refuses poses in millimetres / centimetres, world-to-camera poses, and poses not upright in a z-up world.

  cam2world: [F, 4, 4] as read. The unit check is the spread of the camera centres (> MAX_CAMERA_SPREAD_M). The
  orientation check is `upright_score` (>= MIN_UPRIGHT: hand-held and robot cameras are roughly level): when the
  poses fail it but their inverses pass, they are world-to-camera matrices (as given, the cameras point sideways
  or upside down); when both fail, the world is not z-up or the camera axes are not OpenCV. (Whether cameras look
  toward the centre of the capture is no test: real ScanNet cameras often look away from their mean position.)
  Raises `error` with a message that starts with `where`.
  """
  if not len(cam2world):
    return
  centres = cam2world[:, :3, 3]
  spread = float(np.max(np.ptp(centres, axis=0)))
  if spread > MAX_CAMERA_SPREAD_M:
    raise error(
        f'{where}: the camera positions spread over {spread:.0f} units, more than {MAX_CAMERA_SPREAD_M:.0f} m for '
        'one room: the poses look like millimetres (or centimetres). Divide the translation (the last column of '
        'the first three rows) of every NNNNN.txt by 1000 (or 100), so that it is in metres.')
  given = upright_score(cam2world)
  if given >= MIN_UPRIGHT:
    return
  inverted = upright_score(np.linalg.inv(cam2world))
  if inverted >= MIN_UPRIGHT:
    raise error(
        f'{where}: the poses look like world-to-camera matrices: as given, the cameras point sideways or upside '
        f'down (median camera-up . world-z = {given:.2f}), while their inverses are upright (= {inverted:.2f}; '
        'level cameras give about 1). Write the camera-to-world pose into every NNNNN.txt, e.g. '
        'np.savetxt(path, np.linalg.inv(world2cam)).')
  raise error(
      f'{where}: the cameras are not upright in a z-up world (median camera-up . world-z = {given:.2f}; level '
      'cameras give about 1, and their inverses do not fit either). The world frame must have z up, and the camera '
      'axes must be OpenCV (x right, y down, z forward). Exports with OpenGL camera axes (NeRFstudio / instant-ngp '
      'transforms.json, ARKit, Polycam) need their camera y and z axes flipped and a y-up world turned to z-up; '
      'frames stored rotated (portrait pictures with an EXIF orientation) need poses that match the stored pixels. '
      'See the README, "Your own capture".')


def share_of_frames_seeing(cam2world: np.ndarray, intrinsics: np.ndarray, image_hw: Sequence[int],
                           points: np.ndarray) -> float:
  """The share of the F cameras (cam2world [F, 4, 4], OpenCV axes; intrinsics [3, 3] at image_hw) in whose image
  at least one of `points` [K, 3] lies, at least 0.1 m in front of the camera."""
  if not len(cam2world) or not len(points):
    return 0.0
  world2cam = np.linalg.inv(cam2world)
  cam = np.einsum('fij,kj->fki', world2cam[:, :3, :3], points) + world2cam[:, None, :3, 3]
  depth = cam[..., 2]
  pixels = np.einsum('ij,fkj->fki', intrinsics, cam)
  u, v = (pixels[..., i] / np.maximum(depth, 1e-6) for i in range(2))
  inside = (depth > 0.1) & (u >= 0) & (u < image_hw[1]) & (v >= 0) & (v < image_hw[0])
  return float(np.mean(inside.any(axis=1)))


def check_boxes_seen(raw_poses: np.ndarray, axis_align: np.ndarray, intrinsics: np.ndarray,
                     image_hw: Sequence[int], box_centres: np.ndarray, where: str) -> None:
  """Refuses world-to-camera pose files that the upright test cannot tell (level cameras look upright either way):
  with the poses as given almost no frame sees any box centre, with each pose inverted most frames do.

  raw_poses: [F, 4, 4] as stored; the aligned camera-to-world pose is axis_align @ pose."""
  if not len(raw_poses) or not len(box_centres):
    return
  given = share_of_frames_seeing(axis_align @ raw_poses, intrinsics, image_hw, box_centres)
  inverted = share_of_frames_seeing(axis_align @ np.linalg.inv(raw_poses), intrinsics, image_hw, box_centres)
  if given < 0.2 and inverted >= 0.5:
    raise SceneDataError(
        f'{where}: the poses look like world-to-camera matrices: as given, {given:.0%} of the frames see any box '
        f'centre, with every pose inverted {inverted:.0%} do. Write the camera-to-world pose into every NNNNN.txt, '
        'e.g. np.savetxt(path, np.linalg.inv(world2cam)).')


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
    A SceneRecord. Frames with a missing / empty / truncated jpg, a missing or unreadable pose, a non-finite
    pose, or a jpg of another size than the scene's others are dropped, with one warning counting them.

  Raises:
    SceneDataError: the poses are in millimetres, world-to-camera, or not upright in a z-up world
      (`check_poses`, after the axis alignment); a box file of the wrong shape; an 8-bit depth png.
  """
  root = check_root(root)
  scene_dir = os.path.join(root, 'posed_images', scene_id)
  if not os.path.isdir(scene_dir):
    raise errors.MissingInputError(f'Scene folder {scene_dir} does not exist. Expected {LAYOUT_HELP}')
  intrinsic_path = os.path.join(scene_dir, 'intrinsic.txt')
  intrinsic = _read_matrix(intrinsic_path)
  if intrinsic is None:
    raise errors.MissingInputError(f'{intrinsic_path} is missing or is not a 4x4 matrix (the colour intrinsic). '
                                   f'Expected {LAYOUT_HELP}')
  instance_dir = os.path.join(root, 'scannet_instance_data')
  align_path = os.path.join(instance_dir, f'{scene_id}_axis_align_matrix.npy')
  if os.path.exists(align_path):
    axis_align = np.load(align_path).astype(np.float64)
    if axis_align.shape != (4, 4) or not np.all(np.isfinite(axis_align)):
      raise errors.InputError(f'{align_path} must hold a finite 4x4 matrix; it has shape {axis_align.shape}.')
  else:
    log.warning('%s: no %s; using the identity (poses taken as already axis-aligned).', scene_id, align_path)
    axis_align = np.eye(4)

  frame_names, frames, depth, raw_poses, skipped = read_frames(scene_dir, load_depth=load_depth, label=scene_id)
  poses = [axis_align @ pose for pose in raw_poses]
  check_poses(np.stack(poses) if poses else np.zeros((0, 4, 4)), f'Scene {scene_id} ({scene_dir})')

  boxes, box_ids = _read_boxes(instance_dir, scene_id)
  yaws = _read_yaws(instance_dir, scene_id, len(boxes))
  image_hw = jpeg_size(frames[0]) if frames else None
  if image_hw is not None:
    check_boxes_seen(np.stack(raw_poses), axis_align, intrinsic[:3, :3], image_hw, boxes[:, :3].astype(np.float64),
                     f'Scene {scene_id} ({scene_dir})')
  if nyu40_ids is None:
    labels = np.full(len(boxes), -1, np.int32)
  else:
    keep, labels = map_labels(box_ids, nyu40_ids)
    boxes, box_ids, labels, yaws = boxes[keep], box_ids[keep], labels[keep], yaws[keep]
  return SceneRecord(
      scene_id=scene_id, frame_names=frame_names, frames=frames, depth=depth,
      cam2world=np.stack(poses) if poses else np.zeros((0, 4, 4)), intrinsics=intrinsic[:3, :3].copy(),
      boxes=boxes, labels=labels, box_nyu40_ids=box_ids, skipped=skipped, box_yaws=yaws)


def read_frames(folder: str, *, load_depth: bool = True, label: str | None = None, sort_key=None
                ) -> tuple[list[str], list[bytes], list[bytes], list[np.ndarray], dict[str, int]]:
  """The usable frames of one folder of NNNNN.jpg / NNNNN.txt (cam2world) / optional NNNNN.png files.

  A frame without a pose file, with an unreadable or non-finite pose, or with a missing, empty or truncated jpg is
  skipped; so is a frame whose jpg has another size than the folder's most common one (its intrinsics would be
  wrong: one intrinsic.txt serves the folder), named in the warning. A corrupt depth png keeps the frame without
  depth; an 8-bit depth png is an error (depth must be uint16 millimetres). Skips are counted in one warning.

  Returns:
    (frame names, jpg bytes, png bytes (b'' where missing), cam2world [4, 4] float64 as stored, skipped reason ->
    count), in `sort_key` order of the names (default: plain string order).
  """
  names = sorted({os.path.splitext(f)[0] for f in os.listdir(folder)
                  if f.endswith(('.jpg', '.txt')) and f != 'intrinsic.txt'}, key=sort_key)
  skipped: dict[str, int] = {}
  named: dict[str, list[str]] = {}        # reason -> the frames it skipped (for the warning)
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
      named.setdefault(reason, []).append(name)
      continue
    png = b''
    if load_depth and os.path.exists(stem + '.png'):
      with open(stem + '.png', 'rb') as f:
        png = f.read()
      if not png.startswith(_PNG_SIGNATURE):
        reason = 'corrupt depth png (frame kept without depth)'
        skipped[reason] = skipped.get(reason, 0) + 1
        named.setdefault(reason, []).append(name)
        png = b''
      elif png_bit_depth(png) == 8:
        raise SceneDataError(
            f'{stem}.png is an 8-bit png; depth must be 16-bit (uint16 millimetres, as ScanNet\'s sensor depth). '
            'Write it with cv2.imwrite(path, (metres * 1000).astype(np.uint16)), or remove the png files to '
            'use the frames without depth.')
    frame_names.append(name)
    frames.append(jpg)
    depth.append(png)
    poses.append(pose)
  sizes = [jpeg_size(jpg) for jpg in frames]
  known = [s for s in sizes if s is not None]
  if known:
    common = max(set(known), key=known.count)
    odd = [i for i, s in enumerate(sizes) if s is not None and s != common]
    if odd:
      reason = f'another size than the others\' {common[1]}x{common[0]}'
      skipped[reason] = len(odd)
      log.warning('%s: frames of another size than the others\' %dx%d, skipped: %s.', label or folder, common[1],
                  common[0], ', '.join(f'{frame_names[i]}.jpg ({sizes[i][1]}x{sizes[i][0]})' for i in odd[:10])
                  + (f' and {len(odd) - 10} more' if len(odd) > 10 else ''))
      keep = [i for i in range(len(frames)) if i not in set(odd)]
      frame_names, frames, depth, poses = ([seq[i] for i in keep] for seq in (frame_names, frames, depth, poses))
  if skipped:
    dropped = sum(v for k, v in skipped.items() if not k.startswith('corrupt depth'))

    def which(reason: str) -> str:
      shown = named.get(reason, [])
      return f' ({", ".join(shown[:5])}{" ..." if len(shown) > 5 else ""})' if shown else ''

    log.warning('%s: skipped %d of %d frames (%s).', label or folder, dropped, len(names),
                ', '.join(f'{k}: {v}{which(k)}' for k, v in sorted(skipped.items())))
  return frame_names, frames, depth, poses, skipped


def _read_yaws(instance_dir: str, scene_id: str, num_boxes: int) -> np.ndarray:
  """[K] float32 box yaws from the optional <scene>_bbox_yaw.npy (absent: zeros, the axis-aligned boxes)."""
  path = os.path.join(instance_dir, f'{scene_id}_bbox_yaw.npy')
  if not os.path.exists(path):
    return np.zeros((num_boxes,), np.float32)
  yaws = np.load(path)
  if yaws.shape != (num_boxes,) or not np.all(np.isfinite(yaws)):
    raise SceneDataError(f'{path} must hold {num_boxes} finite yaws (one per row of {scene_id}_aligned_bbox.npy, '
                         f'radians); it has shape {yaws.shape}.')
  return yaws.astype(np.float32)


def _read_boxes(instance_dir: str, scene_id: str) -> tuple[np.ndarray, np.ndarray]:
  """boxes [K, 6] float32 and NYU40 ids [K] int32 from <scene>_aligned_bbox.npy (missing file: no boxes)."""
  path = os.path.join(instance_dir, f'{scene_id}_aligned_bbox.npy')
  if not os.path.exists(path):
    log.warning('%s: no %s; the scene has no boxes (left out of training, kept in evaluation).', scene_id, path)
    return np.zeros((0, 6), np.float32), np.zeros((0,), np.int32)
  bbox = np.load(path)
  if bbox.size == 0:
    return np.zeros((0, 6), np.float32), np.zeros((0,), np.int32)
  if bbox.ndim != 2 or bbox.shape[1] not in (7, 8):
    hint = ' (stored transposed? save boxes.T)' if bbox.ndim == 2 and bbox.shape[0] in (7, 8) else ''
    raise SceneDataError(f'{path} must be K x 7 (centre, size, NYU40 id) or K x 8 (and an instance id); it has '
                         f'shape {bbox.shape}{hint}.')
  if not np.all(np.isfinite(bbox[:, :7])):
    raise SceneDataError(f'{path} holds non-finite values.')
  return bbox[:, :6].astype(np.float32), np.round(bbox[:, 6]).astype(np.int32)
