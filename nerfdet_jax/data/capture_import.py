"""Phone and NeRF-tool captures (`transforms.json` of nerfstudio / instant-ngp, as Polycam, Record3D, ARKit apps and
`ns-process-data` write them) converted into the capture layout that `eval.py --scene` reads.

  nerfdet-prepare capture --transforms=my_room/transforms.json --out=captures/my_room [--world_up=y]
      [--floor_height=...] [--depth_unit=0.001]

What it does, frame by frame:
- intrinsics from the file's global fields or the frame's own (`fl_x`, `fl_y`, `cx`, `cy`, `w`, `h`;
  `camera_angle_x` / `camera_angle_y` when a focal length is missing), scaled to the stored image's size when
  that differs from `w` x `h` (a downscaled `images_2/` folder);
- OpenCV lens distortion (`k1`, `k2`, `p1`, `p2`, optional `k3`) removed with OpenCV (`cv2.undistort`, the same
  pinhole matrix kept, so every frame keeps its intrinsics); fisheye models are refused;
- the pose from OpenGL camera axes (x right, y up, z backward) to OpenCV's (x right, y down, z forward), the world
  from y-up to z-up when `world_up='y'` (x, y, z) -> (x, -z, y), and the floor moved to z = 0 (`floor_height`, by
  default 1.4 m below the cameras' mean height: a phone held at chest height);
- PNG or JPEG frames (a JPEG without distortion is copied byte for byte, every other frame is encoded as JPEG);
- optional depth (`depth_file_path`): a 16-bit PNG or a float `.npy`, `depth_unit` metres per stored value (default
  0.001 for PNG, 1 for .npy), undistorted like its frame (nearest neighbour) and written as uint16 millimetres.

All frames must share one size after conversion (the capture layout has one intrinsic.txt): frames whose
intrinsics differ are refused, naming them. The folder is written under a temporary name, checked by the same
checks as `eval.py --scene` (intrinsics against the frames' size, poses in metres, camera-to-world, upright
cameras), then renamed: a failed conversion leaves nothing behind.
"""

import json
import math
import os
import shutil
from typing import Any

import cv2
import numpy as np

from nerfdet_jax import errors

OPENGL_TO_OPENCV = np.diag([1.0, -1.0, -1.0, 1.0])               # right-multiplied: flips the camera's y and z
Y_UP_TO_Z_UP = np.array([[1.0, 0, 0, 0], [0, 0, -1, 0], [0, 1, 0, 0], [0, 0, 0, 1]])   # (x, y, z) -> (x, -z, y)
CAMERA_HEIGHT = 1.4                                               # metres above the floor, the default guess
DISTORTION_KEYS = ('k1', 'k2', 'p1', 'p2', 'k3')
FISHEYE_MODELS = ('OPENCV_FISHEYE', 'FISHEYE', 'EQUIRECTANGULAR')
JPEG_QUALITY = 95


class TransformsError(errors.InputError):
  """A transforms.json that cannot be converted (the message names the file, the frame and what to change)."""


def _field(frame: dict, meta: dict, key: str):
  return frame[key] if key in frame else meta.get(key)


def frame_intrinsics(frame: dict, meta: dict, where: str) -> tuple[np.ndarray, tuple[int, int] | None]:
  """([3, 3] pinhole matrix, (w, h) it refers to or None) of one frame: its own fields over the file's."""
  w, h = _field(frame, meta, 'w'), _field(frame, meta, 'h')
  fx, fy = _field(frame, meta, 'fl_x'), _field(frame, meta, 'fl_y')
  if fx is None and _field(frame, meta, 'camera_angle_x') is not None and w is not None:
    fx = 0.5 * float(w) / math.tan(0.5 * float(_field(frame, meta, 'camera_angle_x')))
  if fy is None and _field(frame, meta, 'camera_angle_y') is not None and h is not None:
    fy = 0.5 * float(h) / math.tan(0.5 * float(_field(frame, meta, 'camera_angle_y')))
  fy = fx if fy is None else fy
  cx, cy = _field(frame, meta, 'cx'), _field(frame, meta, 'cy')
  cx = 0.5 * float(w) if cx is None and w is not None else cx
  cy = 0.5 * float(h) if cy is None and h is not None else cy
  if fx is None or cx is None or cy is None:
    raise TransformsError(f'{where}: no intrinsics (fl_x / camera_angle_x, cx, cy, w, h), neither in the frame nor '
                          'at the top of the file.')
  k = np.array([[float(fx), 0.0, float(cx)], [0.0, float(fy), float(cy)], [0.0, 0.0, 1.0]])
  return k, (None if w is None or h is None else (int(w), int(h)))


def frame_distortion(frame: dict, meta: dict, where: str) -> np.ndarray | None:
  """OpenCV distortion coefficients (k1, k2, p1, p2, k3) of a frame, or None when all are zero or absent."""
  model = str(_field(frame, meta, 'camera_model') or 'OPENCV').upper()
  if model in FISHEYE_MODELS:
    raise TransformsError(f'{where}: camera_model {model} is not a pinhole camera with OpenCV distortion; '
                          'undistort the frames to a pinhole model first (e.g. ns-process-data with a pinhole '
                          'camera) or export them from the capture app without the fisheye model.')
  coefficients = np.array([float(_field(frame, meta, key) or 0.0) for key in DISTORTION_KEYS])
  return coefficients if np.any(coefficients) else None


def _read_image(path: str, where: str) -> np.ndarray:
  image = cv2.imread(path, cv2.IMREAD_COLOR)
  if image is None:
    raise TransformsError(f'{where}: {path} does not exist or is not a readable image.')
  return image                                                    # BGR, as OpenCV writes it back


def _read_depth(path: str, unit: float | None, where: str) -> np.ndarray:
  """Depth in metres (0 = missing) from a 16-bit PNG or a float .npy."""
  if path.endswith('.npy'):
    depth = np.load(path).astype(np.float64)
    scale = 1.0 if unit is None else unit
  elif path.lower().endswith('.png'):
    depth = cv2.imread(path, cv2.IMREAD_UNCHANGED)
    if depth is None or depth.ndim != 2 or depth.dtype != np.uint16:
      raise TransformsError(f'{where}: {path} is not a single-channel 16-bit PNG; store depth as uint16 with '
                            '--depth_unit metres per value, or as a float .npy.')
    depth = depth.astype(np.float64)
    scale = 0.001 if unit is None else unit
  else:
    raise TransformsError(f'{where}: depth file {path}: use a 16-bit PNG or a float .npy.')
  if depth.ndim != 2:
    raise TransformsError(f'{where}: depth {path} has shape {depth.shape}; expected [H, W].')
  depth = np.where(np.isfinite(depth), depth * scale, 0.0)
  return np.clip(depth, 0.0, None)


def convert_pose(transform_matrix, world_up: str, where: str) -> np.ndarray:
  """A transforms.json camera-to-world (OpenGL camera axes) as an OpenCV-axes camera-to-world in a z-up world."""
  c2w = np.asarray(transform_matrix, np.float64)
  if c2w.shape == (3, 4):
    c2w = np.concatenate([c2w, [[0.0, 0.0, 0.0, 1.0]]])
  if c2w.shape != (4, 4) or not np.all(np.isfinite(c2w)):
    raise TransformsError(f'{where}: transform_matrix must be a finite 4x4 (or 3x4) matrix.')
  c2w = c2w @ OPENGL_TO_OPENCV
  if world_up == 'y':
    return Y_UP_TO_Z_UP @ c2w
  if world_up == 'z':
    return c2w
  raise TransformsError(f'--world_up={world_up!r}: use "y" (ARKit-style exports) or "z".')


def convert_transforms(transforms_path: str, out_dir: str, *, world_up: str = 'y', floor_height: float | None = None,
                       depth_unit: float | None = None, overwrite: bool = False) -> dict[str, Any]:
  """Converts a transforms.json capture into a capture folder (module docstring). Returns a summary: out, frames,
  image size (w, h), undistorted (frames), depth frames, floor_height used."""
  from nerfdet_jax import capture  # pylint: disable=import-outside-toplevel
  transforms_path = os.path.abspath(os.path.expanduser(transforms_path))
  out_dir = os.path.abspath(os.path.expanduser(out_dir))
  try:
    with open(transforms_path) as f:
      meta = json.load(f)
  except OSError as error:
    raise errors.MissingInputError(f'--transforms={transforms_path}: {error.strerror or error}.') from None
  except json.JSONDecodeError as error:
    raise TransformsError(f'{transforms_path} is not valid JSON ({error}).') from None
  frames = meta.get('frames') if isinstance(meta, dict) else None
  if not frames:
    raise TransformsError(f'{transforms_path} has no "frames" list: expected a nerfstudio / instant-ngp '
                          'transforms.json.')
  if os.path.exists(out_dir) and not overwrite:
    raise errors.OutputExistsError(f'{out_dir} exists: pass --overwrite to replace it, or another --out.')
  base = os.path.dirname(transforms_path)
  temporary = f'{out_dir}.tmp-{os.getpid()}'
  shutil.rmtree(temporary, ignore_errors=True)
  os.makedirs(temporary)
  try:
    summary = _write_frames(meta, frames, base, transforms_path, temporary, world_up, floor_height, depth_unit)
    record = capture.read_capture(temporary)
    size = summary['image_size']
    capture.check_intrinsics(record.intrinsics, (size[1], size[0]), os.path.join(out_dir, 'intrinsic.txt'))
    capture.check_poses(record.cam2world, f'{out_dir} (from {transforms_path}, --world_up={world_up})')
    if os.path.exists(out_dir):
      shutil.rmtree(out_dir)
    os.rename(temporary, out_dir)
  finally:
    shutil.rmtree(temporary, ignore_errors=True)
  return dict(summary, out=out_dir)


def _write_frames(meta, frames, base, transforms_path, folder, world_up, floor_height, depth_unit) -> dict:
  poses, shared_k, shared_size = [], None, None
  undistorted = depth_frames = 0
  for index, frame in enumerate(frames):
    where = f'{transforms_path}, frame {index} ({frame.get("file_path", "?")})'
    if 'file_path' not in frame or 'transform_matrix' not in frame:
      raise TransformsError(f'{where}: a frame needs "file_path" and "transform_matrix".')
    image_path = os.path.join(base, frame['file_path'])
    image = _read_image(image_path, where)
    height, width = image.shape[:2]
    k, size = frame_intrinsics(frame, meta, where)
    if size is not None and size != (width, height):
      # A downscaled copy of the frames (images_2/ ...): the intrinsics follow the stored pixels.
      k = k * np.array([[width / size[0]], [height / size[1]], [1.0]])
    if shared_k is None:
      shared_k, shared_size = k, (width, height)
    elif (width, height) != shared_size or not np.allclose(k, shared_k, rtol=1e-6, atol=1e-6):
      raise TransformsError(f'{where}: intrinsics {np.round(k, 3).tolist()} at {width}x{height} differ from the '
                            f'first frame\'s {np.round(shared_k, 3).tolist()} at {shared_size[0]}x{shared_size[1]}; '
                            'the capture layout has one intrinsic.txt: resize or crop the frames to one camera.')
    distortion = frame_distortion(frame, meta, where)
    name = f'{index:05d}'
    jpg = os.path.join(folder, f'{name}.jpg')
    if distortion is None and image_path.lower().endswith(('.jpg', '.jpeg')):
      shutil.copyfile(image_path, jpg)
    else:
      if distortion is not None:
        image = cv2.undistort(image, k, distortion)
        undistorted += 1
      cv2.imwrite(jpg, image, [cv2.IMWRITE_JPEG_QUALITY, JPEG_QUALITY])
    if frame.get('depth_file_path'):
      depth = _read_depth(os.path.join(base, frame['depth_file_path']), depth_unit, where)
      if distortion is not None:
        dh, dw = depth.shape
        k_depth = k * np.array([[dw / width], [dh / height], [1.0]])
        maps = cv2.initUndistortRectifyMap(k_depth, distortion, None, k_depth, (dw, dh), cv2.CV_32FC1)
        depth = cv2.remap(depth.astype(np.float32), maps[0], maps[1], cv2.INTER_NEAREST)
      millimetres = np.clip(np.round(depth * 1000.0), 0, 65535).astype(np.uint16)
      cv2.imwrite(os.path.join(folder, f'{name}.png'), millimetres)
      depth_frames += 1
    poses.append(convert_pose(frame['transform_matrix'], world_up, where))
  poses = np.stack(poses)
  if floor_height is None:
    floor_height = float(poses[:, 2, 3].mean() - CAMERA_HEIGHT)
  poses[:, 2, 3] -= floor_height
  for index, pose in enumerate(poses):
    np.savetxt(os.path.join(folder, f'{index:05d}.txt'), pose)
  np.savetxt(os.path.join(folder, 'intrinsic.txt'), shared_k)
  return {'frames': len(frames), 'image_size': shared_size, 'undistorted': undistorted,
          'depth_frames': depth_frames, 'floor_height': float(floor_height)}
