"""transforms.json captures converted into capture folders, on a generated room whose true pinhole views, depth and
poses are known: the file is written as a phone app writes it (OpenGL camera axes, a y-up world with its floor
elsewhere, intrinsics of a larger sensor, lens distortion applied to PNG frames, depth in tenths of a millimetre),
and the conversion must give back the room's own frames, depth and poses."""

import json
import os
import subprocess
import sys

import cv2
import numpy as np
import pytest

from nerfdet_jax import capture
from nerfdet_jax import config_utils
from nerfdet_jax import errors
from nerfdet_jax.data import capture_import
from nerfdet_jax.data import synthetic

SIZE = (240, 320)                                       # H, W of the frames written
DISTORTION = np.array([-0.3, 0.08, 0.002, -0.0015, 0.0])
FLOOR = 0.7                                             # the file's floor height (world y)
REPO = config_utils.REPO_ROOT


def _psnr(a, b):
  return 10 * np.log10(255.0 ** 2 / np.mean((a.astype(np.float64) - b.astype(np.float64)) ** 2))


def _distort(image, k, interpolation):
  """The view a lens with DISTORTION shows of the pinhole `image`: each distorted pixel reads the pinhole pixel
  it comes from (cv2.undistortPoints gives that point)."""
  h, w = image.shape[:2]
  grid = np.stack(np.meshgrid(np.arange(w, dtype=np.float64), np.arange(h, dtype=np.float64)), -1).reshape(-1, 1, 2)
  ideal = cv2.undistortPoints(grid, k, DISTORTION, P=k).reshape(h, w, 2).astype(np.float32)
  return cv2.remap(image, ideal[..., 0], ideal[..., 1], interpolation, borderMode=cv2.BORDER_REPLICATE)


@pytest.fixture(scope='module')
def room_capture(tmp_path_factory):
  base = tmp_path_factory.mktemp('transforms')
  settings = synthetic.generator_settings(config_utils.load_config('configs/synthetic.py').data)
  room = synthetic.generate_room(settings, 'val', 0)
  k = synthetic.camera_intrinsics(SIZE)
  indices = [0, 10, 20, 30]
  views = [synthetic.render_view(room, room.cam2world[i], k, SIZE) for i in indices]
  (base / 'images').mkdir()
  (base / 'depth').mkdir()
  frames = []
  raised = np.eye(4)
  raised[2, 3] = FLOOR
  to_file_world = np.linalg.inv(capture_import.Y_UP_TO_Z_UP) @ raised
  for slot, (i, (rgb, depth, _)) in enumerate(zip(indices, views)):
    bgr = np.ascontiguousarray(rgb[..., ::-1])
    cv2.imwrite(str(base / 'images' / f'frame_{slot:03d}.png'), _distort(bgr, k, cv2.INTER_LINEAR))
    tenths = np.round(_distort(depth.astype(np.float32), k, cv2.INTER_NEAREST) * 1e4).astype(np.uint16)
    cv2.imwrite(str(base / 'depth' / f'frame_{slot:03d}.png'), tenths)
    pose = to_file_world @ room.cam2world[i] @ np.linalg.inv(capture_import.OPENGL_TO_OPENCV)
    frames.append({'file_path': f'images/frame_{slot:03d}.png', 'depth_file_path': f'depth/frame_{slot:03d}.png',
                   'transform_matrix': pose.tolist(), 'fl_x': 2 * k[0, 0], 'fl_y': 2 * k[1, 1]})
  # The intrinsics of a sensor twice the frames' size (frames stored downscaled), the focal per frame.
  meta = {'camera_model': 'OPENCV', 'w': 2 * SIZE[1], 'h': 2 * SIZE[0], 'cx': 2 * k[0, 2] + 0.5,
          'cy': 2 * k[1, 2] + 0.5, **dict(zip(capture_import.DISTORTION_KEYS, DISTORTION.tolist())),
          'frames': frames}
  path = base / 'transforms.json'
  path.write_text(json.dumps(meta))
  return dict(base=base, path=path, meta=meta, room=room, k=k, indices=indices, views=views)


def test_conversion_gives_back_the_rooms_pinhole_views_depth_and_poses(room_capture):
  rc = room_capture
  out = rc['base'] / 'converted'
  summary = capture_import.convert_transforms(str(rc['path']), str(out), depth_unit=1e-4, floor_height=FLOOR)
  assert (summary['frames'], summary['image_size'], summary['undistorted'], summary['depth_frames']) == (
      4, (SIZE[1], SIZE[0]), 4, 4)
  k_out = np.loadtxt(out / 'intrinsic.txt')
  # (2 cx + 0.5) / 2 at the frames' size: half-pixel conventions are the file's business, the scale is ours.
  np.testing.assert_allclose(k_out, rc['k'] + np.array([[0, 0, 0.25], [0, 0, 0.25], [0, 0, 0]]), atol=1e-9)
  record = capture.read_capture(str(out))
  assert len(record.frames) == 4 and not os.path.exists(f'{out}.tmp-{os.getpid()}')
  for slot, i in enumerate(rc['indices']):
    np.testing.assert_allclose(record.cam2world[slot], rc['room'].cam2world[i], atol=1e-9)
  inner = (slice(30, SIZE[0] - 30), slice(40, SIZE[1] - 40))  # away from the border the lens pulls in
  for slot, (rgb, depth, _) in enumerate(rc['views']):
    converted = cv2.imread(str(out / f'{slot:05d}.jpg'), cv2.IMREAD_COLOR)[..., ::-1]
    distorted = cv2.imread(str(rc['base'] / 'images' / f'frame_{slot:03d}.png'), cv2.IMREAD_COLOR)[..., ::-1]
    undone, kept = _psnr(converted[inner], rgb[inner]), _psnr(distorted[inner], rgb[inner])
    # measured: 34-39 dB undistorted against 26-31 dB as the lens left them
    assert undone > 30.0 and undone > kept + 5.0, (undone, kept)
    depth_mm = cv2.imread(str(out / f'{slot:05d}.png'), cv2.IMREAD_UNCHANGED)
    error = np.abs(depth_mm[inner].astype(np.float64) - depth[inner] * 1000.0)
    assert np.median(error) < 1.0 and np.mean(error < 20.0) > 0.9
  # The default floor: 1.4 m below the cameras' mean height, in the file's world.
  again = capture_import.convert_transforms(str(rc['path']), str(out), depth_unit=1e-4, overwrite=True)
  heights = rc['room'].cam2world[rc['indices'], 2, 3] + FLOOR
  assert again['floor_height'] == pytest.approx(heights.mean() - capture_import.CAMERA_HEIGHT)


def test_jpeg_frames_without_distortion_are_copied(room_capture, tmp_path):
  rc = room_capture
  meta = {key: value for key, value in rc['meta'].items() if key not in capture_import.DISTORTION_KEYS}
  frames = []
  for slot, frame in enumerate(meta['frames']):
    rgb = rc['views'][slot][0]
    cv2.imwrite(str(tmp_path / f'{slot}.jpg'), np.ascontiguousarray(rgb[..., ::-1]))
    frames.append({**frame, 'file_path': f'{slot}.jpg'})
    frames[-1].pop('depth_file_path')
  (tmp_path / 'transforms.json').write_text(json.dumps(dict(meta, frames=frames)))
  summary = capture_import.convert_transforms(str(tmp_path / 'transforms.json'), str(tmp_path / 'out'),
                                              floor_height=FLOOR)
  assert summary['undistorted'] == 0 and summary['depth_frames'] == 0
  for slot in range(4):
    assert (tmp_path / 'out' / f'{slot:05d}.jpg').read_bytes() == (tmp_path / f'{slot}.jpg').read_bytes()


def test_refusals_name_the_frame_and_leave_nothing(room_capture, tmp_path):
  rc = room_capture
  base_meta = json.loads(rc['path'].read_text())

  def convert(meta, **kwargs):
    path = rc['base'] / 'case.json'
    path.write_text(json.dumps(meta))
    return capture_import.convert_transforms(str(path), str(tmp_path / 'out'), depth_unit=1e-4, **kwargs)

  with pytest.raises(capture_import.TransformsError, match='OPENCV_FISHEYE is not a pinhole camera'):
    convert(dict(base_meta, camera_model='OPENCV_FISHEYE'))
  other = json.loads(json.dumps(base_meta))
  other['frames'][2]['fl_x'] *= 1.1
  with pytest.raises(capture_import.TransformsError, match=r'frame 2 \(images/frame_002.png\): intrinsics'):
    convert(other)
  # A y-up file read as z-up: the cameras are not upright.
  with pytest.raises(capture.CaptureError, match='upright'):
    convert(base_meta, world_up='z')
  with pytest.raises(capture_import.TransformsError, match='no "frames" list'):
    convert({'fl_x': 1.0})
  assert not os.listdir(tmp_path)                          # no output, no temporary folder
  (tmp_path / 'out').mkdir()
  with pytest.raises(errors.OutputExistsError, match='--overwrite'):
    convert(base_meta)


def test_prepare_capture_command(room_capture, tmp_path):
  env = dict(os.environ, JAX_PLATFORMS='cpu')
  out = tmp_path / 'my_room'
  result = subprocess.run([sys.executable, '-m', 'nerfdet_jax.data.prepare', 'capture',
                           f'--transforms={room_capture["path"]}', f'--out={out}', '--depth_unit=0.0001'],
                          cwd=REPO, env=env, capture_output=True, text=True, timeout=300)
  assert result.returncode == 0, result.stderr[-3000:]
  assert f'Wrote {out}: 4 frames of 320x240 (4 undistorted, 4 with depth)' in result.stdout
  assert sorted(os.listdir(out))[:3] == ['00000.jpg', '00000.png', '00000.txt']
