"""Custom captures: reading a bare folder like the dataset reader, the one-scene batch against the pipeline's own
functions, grid placement by closed forms, depth back-projection against a naive loop, the errors for the mistakes
users make (and none on real ScanNet poses), on the tiny synthetic rooms and the real ScanNet sample."""

import logging
import os
import shutil

import cv2
import numpy as np
import pytest

from nerfdet_jax import capture
from nerfdet_jax import config_defaults
from nerfdet_jax import config_utils
from nerfdet_jax import geometry
from nerfdet_jax.data import scannet
from nerfdet_jax.data import synthetic
from nerfdet_jax.data import transforms

REAL_SCENE = 'scene0000_00'


def _config(root, **fields):
  return config_utils.load_config('configs/synthetic.py:tiny', {
      'data.root': str(root), **{key.replace('__', '.'): value for key, value in fields.items()}})


@pytest.fixture(scope='module')
def rooms(tmp_path_factory):
  root = tmp_path_factory.mktemp('capture') / 'rooms'
  config = _config(root)
  synthetic.ensure_dataset(config.data, progress=False)
  return config, str(root)


def _copy_scene(src, dest, frames=None, pose_fn=None, keep_depth=True):
  """A bare capture folder from a scene folder: the chosen frames (stems), poses through pose_fn."""
  os.makedirs(dest)
  stems = sorted(os.path.splitext(f)[0] for f in os.listdir(src) if f.endswith('.jpg'))
  for stem in stems if frames is None else frames:
    shutil.copy(os.path.join(src, f'{stem}.jpg'), dest)
    if keep_depth and os.path.exists(os.path.join(src, f'{stem}.png')):
      shutil.copy(os.path.join(src, f'{stem}.png'), dest)
    pose = np.loadtxt(os.path.join(src, f'{stem}.txt'))
    np.savetxt(os.path.join(dest, f'{stem}.txt'), pose if pose_fn is None else pose_fn(pose))
  shutil.copy(os.path.join(src, 'intrinsic.txt'), dest)
  return str(dest)


def _scene_dir(root, scene='val_0000'):
  return os.path.join(root, 'posed_images', scene)


def _poses(folder):
  stems = sorted(os.path.splitext(f)[0] for f in os.listdir(folder) if f.endswith('.jpg'))
  return stems, np.stack([np.loadtxt(os.path.join(folder, f'{s}.txt')) for s in stems])


def test_bare_folder_reads_like_the_dataset_reader(rooms, tmp_path):
  config, root = rooms
  ids = tuple(config.data.nyu40_ids)
  dataset = scannet.read_scene(root, 'val_0000', ids)
  in_layout = capture.read_capture(_scene_dir(root), ids)
  assert len(in_layout.boxes) == len(dataset.boxes) > 0           # a dataset scene keeps its ground truth
  bare = capture.read_capture(_copy_scene(_scene_dir(root), tmp_path / 'my room'), ids)
  assert bare.scene_id == 'my room' and len(bare.boxes) == 0
  assert bare.frame_names == dataset.frame_names and bare.frames == dataset.frames and bare.depth == dataset.depth
  np.testing.assert_array_equal(bare.cam2world, dataset.cam2world)   # identity alignment in the synthetic rooms
  np.testing.assert_array_equal(bare.intrinsics, dataset.intrinsics)

  # Natural name order (f3 before f12), poses following their frames; a 3x3 intrinsic.txt is accepted.
  renamed = tmp_path / 'renamed'
  os.makedirs(renamed)
  for i, stem in enumerate(dataset.frame_names):
    for ext in ('.jpg', '.txt'):
      shutil.copy(os.path.join(_scene_dir(root), stem + ext), renamed / f'f{3 * i}{ext}')
  np.savetxt(renamed / 'intrinsic.txt', dataset.intrinsics)
  record = capture.read_capture(str(renamed))
  assert record.frame_names == [f'f{3 * i}' for i in range(len(dataset.frame_names))]
  np.testing.assert_array_equal(record.cam2world, dataset.cam2world)
  np.testing.assert_array_equal(record.intrinsics, dataset.intrinsics)
  assert record.depth == [b''] * len(record.frames)


def test_jpeg_size_reads_baseline_and_progressive_headers(rooms, scannet_mini_root):
  _, root = rooms
  for folder in (_scene_dir(root), scannet_mini_root / 'posed_images' / REAL_SCENE):
    for name in sorted(os.listdir(folder)):
      if name.endswith('.jpg'):
        data = open(os.path.join(folder, name), 'rb').read()
        assert scannet.jpeg_size(data) == transforms.decode_jpeg(data).shape[:2], name
  assert scannet.jpeg_size(b'\xff\xd8garbage') is None
  # Fill bytes (0xFF repeated) before a marker are legal (ITU T.81 B.1.1.2): OpenCV reads such a file, and so
  # does the header parser. Three of them before every header segment's marker up to the frame header:
  parts, position = [data[:2]], 2
  while True:
    marker = data[position + 1]
    length = int.from_bytes(data[position + 2:position + 4], 'big')
    parts.append(b'\xff\xff\xff' + data[position:position + 2 + length])
    position += 2 + length
    if marker in (0xC0, 0xC2):
      break
  filled = b''.join(parts) + data[position:]
  assert len(filled) > len(data) and transforms.decode_jpeg(filled) is not None
  assert scannet.jpeg_size(filled) == transforms.decode_jpeg(filled).shape[:2] == transforms.decode_jpeg(data).shape[:2]


def test_capture_batch_is_the_pipeline_scene_of_the_chosen_frames(rooms, tmp_path):
  config, root = rooms
  folder = _copy_scene(_scene_dir(root), tmp_path / 'room')
  batch, info = capture.make_capture_batch(config, folder)
  stems, poses = _poses(folder)
  assert len(stems) == 8 and config.data.eval_n_images == 5 and config.data.eval_target_views == 1
  # floor(linspace(0, 7, 5) + 0.5) = 0, 2, 4, 5, 7
  assert info['frames'] == [stems[i] for i in (0, 2, 4, 5, 7)]
  assert sorted(info['source_frames'] + info['target_frames']) == info['frames']
  assert len(info['source_frames']) == 4 and info['source_frames'] == sorted(info['source_frames'])
  # The target split is the pipeline's evaluation draw for this scene name.
  sources, targets = transforms.sample_views(5, 5, 1, transforms.eval_rng(config.data.eval_seed, 'room'))
  assert info['target_frames'] == [info['frames'][i] for i in targets]
  assert info['source_frames'] == [info['frames'][i] for i in sources]

  height, width = config.data.image_size
  intrinsics = np.loadtxt(os.path.join(folder, 'intrinsic.txt'))[:3, :3]
  for key, names in (('', info['source_frames']), ('target_', info['target_frames'])):
    for v, stem in enumerate(names):
      frame = transforms.decode_jpeg(open(os.path.join(folder, f'{stem}.jpg'), 'rb').read())
      image, scaled = transforms.resize_and_pad(frame, intrinsics, (height, width))
      np.testing.assert_array_equal(batch[f'{key}images'][0, v], image)
      np.testing.assert_allclose(batch[f'{key}intrinsics'][0, v], scaled, rtol=1e-6)
      np.testing.assert_allclose(batch[f'{key}world2cam'][0, v], np.linalg.inv(poses[stems.index(stem)]),
                                 atol=1e-5)
  depth = cv2.imread(os.path.join(folder, f'{info["target_frames"][0]}.png'), cv2.IMREAD_UNCHANGED)
  np.testing.assert_array_equal(batch['target_depth'][0, 0], transforms.resize_depth(depth, depth.shape, (height, width)))
  np.testing.assert_array_equal(batch['origin'][0], np.float32(config.data.origin))
  assert batch['images'].shape == (1, 4, height, width, 3) and batch['target_images'].shape == (1, 1, height, width, 3)
  assert not batch['box_mask'].any() and batch['scene_valid'].tolist() == [True]
  assert batch['scene_id'].tolist() == ['room'] and info['dataset'] is False and len(info['gt_boxes']) == 0
  # Points of a few chosen frames for the pictures, coloured.
  assert len(info['points']) > 1000 and info['point_colors'].shape == (len(info['points']), 3)
  again, _ = capture.make_capture_batch(config, folder)
  for key in batch:
    np.testing.assert_array_equal(again[key], batch[key])


def test_grid_origin_closed_forms():
  cam2world = np.tile(np.eye(4), (3, 1, 1))
  cam2world[:, :3, 3] = [[1.0, 2.0, 1.5], [3.0, -2.0, 1.2], [5.0, 3.0, 1.0]]
  origin = (0.0, 0.0, 0.5)
  np.testing.assert_array_equal(capture.grid_origin('none', origin, cam2world), origin)
  np.testing.assert_allclose(capture.grid_origin('cameras', origin, cam2world), [3.0, 1.0, 0.5])
  points = np.array([[0.0, 10.0, 2.0], [1.0, -1.0, 0.0], [7.0, 2.0, 1.0], [2.0, 3.0, 9.0], [100.0, 4.0, 0.0]])
  np.testing.assert_allclose(capture.grid_origin('depth', origin, cam2world, points), [2.0, 3.0, 0.5])
  with pytest.raises(capture.CaptureError, match='center_grid=cameras'):
    capture.grid_origin('depth', origin, cam2world, np.zeros((0, 3)))
  with pytest.raises(capture.CaptureError, match="'middle' is not one of none, cameras, depth"):
    capture.grid_origin('middle', origin, cam2world)


def test_grid_placement_on_a_capture(rooms, tmp_path):
  config, root = rooms
  folder = _copy_scene(_scene_dir(root), tmp_path / 'room')
  stems, poses = _poses(folder)
  _, info = capture.make_capture_batch(_config(root, eval__center_grid='cameras'), folder)
  np.testing.assert_allclose(info['origin'], [*poses[:, :2, 3].mean(0), config.data.origin[2]], atol=1e-9)
  batch, info = capture.make_capture_batch(_config(root, eval__center_grid='depth'), folder)
  # Independently: the median (x, y) of every pixel's back-projection over the chosen frames (the code uses a
  # regular subsample of the pixels, so the medians agree to a few centimetres).
  intrinsics = np.loadtxt(os.path.join(folder, 'intrinsic.txt'))[:3, :3]
  points = []
  for stem in info['frames']:
    depth = cv2.imread(os.path.join(folder, f'{stem}.png'), cv2.IMREAD_UNCHANGED) / 1000.0
    v, u = np.nonzero(depth > 0)
    cam = np.linalg.solve(intrinsics, np.stack([u, v, np.ones_like(u)]).astype(float)) * depth[v, u]
    pose = poses[stems.index(stem)]
    points.append((pose[:3, :3] @ cam).T + pose[:3, 3])
  want = np.median(np.concatenate(points)[:, :2], axis=0)
  np.testing.assert_allclose(info['origin'][:2], want, atol=0.05)
  assert info['origin'][2] == config.data.origin[2]
  np.testing.assert_allclose(batch['origin'][0], info['origin'], atol=1e-6)
  no_depth = _copy_scene(_scene_dir(root), tmp_path / 'no_depth', keep_depth=False)
  with pytest.raises(capture.CaptureError, match='needs depth frames'):
    capture.make_capture_batch(_config(root, eval__center_grid='depth'), no_depth)


def test_backproject_depth_matches_a_naive_loop():
  rng = np.random.default_rng(0)
  depth = rng.uniform(0.5, 4.0, (6, 7))
  depth[2, 3] = depth[0, 0] = 0.0
  intrinsics = np.array([[5.0, 0.2, 3.1], [0.0, 6.0, 2.4], [0.0, 0.0, 1.0]])
  angle = 0.7
  cam2world = np.eye(4)
  cam2world[:3, :3] = [[np.cos(angle), 0, np.sin(angle)], [0, 1, 0], [-np.sin(angle), 0, np.cos(angle)]]
  cam2world[:3, 3] = [1.0, -2.0, 0.5]
  points, pixels = capture.backproject_depth(depth, intrinsics, cam2world)
  expected = []
  for v in range(6):
    for u in range(7):
      if depth[v, u] > 0:
        cam = depth[v, u] * np.linalg.inv(intrinsics) @ np.array([u, v, 1.0])
        expected.append(cam2world[:3, :3] @ cam + cam2world[:3, 3])
  assert len(points) == 40
  np.testing.assert_allclose(points, np.array(expected), atol=1e-5)   # geometry.pixel_rays runs in float32
  uv, z = geometry.project_points(points, np.linalg.inv(cam2world), intrinsics)
  np.testing.assert_allclose(uv, pixels, atol=1e-4)
  np.testing.assert_allclose(z, depth[pixels[:, 1], pixels[:, 0]], atol=1e-5)
  strided, strided_pixels = capture.backproject_depth(depth, intrinsics, cam2world, stride=2)
  assert np.all(strided_pixels % 2 == 0) and len(strided) == 11   # 12 even pixels, one of them without depth


def test_frame_points_scale_the_intrinsics_to_the_depth_resolution(rooms, tmp_path):
  _, root = rooms
  folder = _copy_scene(_scene_dir(root), tmp_path / 'half', frames=['00000'])
  full = cv2.imread(os.path.join(folder, '00000.png'), cv2.IMREAD_UNCHANGED)
  cv2.imwrite(os.path.join(folder, '00000.png'), full[::2, ::2])
  record = capture.read_capture(folder)
  points, colors = capture.frame_points(record, [0], max_points_per_frame=10 ** 6)
  half_k = np.asarray(geometry.scale_intrinsics(record.intrinsics, 0.5, 0.5))
  want, pixels = capture.backproject_depth(full[::2, ::2] / 1000.0, half_k, record.cam2world[0])
  np.testing.assert_allclose(points, want, atol=1e-6)
  image = transforms.decode_jpeg(record.frames[0])
  # Depth pixel u is colour pixel 2u + 0.5, rounded half to even (OpenCV-style centres): 2u (even) here.
  np.testing.assert_array_equal(colors, image[2 * pixels[:, 1], 2 * pixels[:, 0]])


def _error(config, folder):
  with pytest.raises(capture.CaptureError) as error:
    capture.make_capture_batch(config, folder)
  return str(error.value)


def _rotate_world(pose, rotation):
  out = np.eye(4)
  out[:3, :3] = rotation
  return out @ pose


def test_errors_for_the_mistakes_users_make(rooms, tmp_path, caplog):
  config, root = rooms
  src = _scene_dir(root)
  # Intrinsics of a 3x, 2x or half as large image (2x puts the principal point just inside the image).
  for factor in (3.0, 2.0, 0.5):
    folder = _copy_scene(src, tmp_path / f'k{factor}')
    intrinsic = np.loadtxt(os.path.join(folder, 'intrinsic.txt'))
    intrinsic[:2] *= factor
    np.savetxt(os.path.join(folder, 'intrinsic.txt'), intrinsic)
    message = _error(config, folder)
    assert 'principal point' in message and 'another resolution' in message and 'intrinsic.txt' in message
  assert 'outside the 128x96 frames' in _error(config, str(tmp_path / 'k3.0'))
  assert '(127.0, 95.0) lies far from the centre of the 128x96 frames' in _error(config, str(tmp_path / 'k2.0'))

  def millimetres(pose):
    pose = pose.copy()
    pose[:3, 3] *= 1000.0
    return pose

  assert 'millimetres' in _error(config, _copy_scene(src, tmp_path / 'mm', pose_fn=millimetres))
  message = _error(config, _copy_scene(src, tmp_path / 'w2c', pose_fn=np.linalg.inv))
  assert 'world-to-camera' in message and 'np.linalg.inv' in message
  # OpenGL camera axes (y up, z backward), and a y-up world: neither is upright in a z-up world.
  opengl = lambda pose: pose @ np.diag([1.0, -1.0, -1.0, 1.0])
  assert 'not upright' in _error(config, _copy_scene(src, tmp_path / 'opengl', pose_fn=opengl))
  y_up = lambda pose: _rotate_world(pose, [[1, 0, 0], [0, 0, 1], [0, -1, 0]])
  assert 'not upright' in _error(config, _copy_scene(src, tmp_path / 'y_up', pose_fn=y_up))
  # Fewer frames than the views the config reads.
  few = _copy_scene(src, tmp_path / 'few', frames=['00000', '00003', '00006'])
  message = _error(config, few)
  assert 'has 3 usable frames, fewer than the 5 views' in message and 'eval_n_images=3' in message
  # A frame of another resolution than the others: skipped (one intrinsic.txt serves them all) and named.
  mixed = _copy_scene(src, tmp_path / 'mixed')
  frame = cv2.imread(os.path.join(mixed, '00004.jpg'))
  cv2.imwrite(os.path.join(mixed, '00004.jpg'), cv2.resize(frame, (64, 48)))
  caplog.set_level(logging.WARNING)
  _, info = capture.make_capture_batch(config, mixed)
  assert '00004' not in info['frames'] and len(info['frames']) == config.data.eval_n_images
  assert any('00004.jpg (64x48)' in r.getMessage() for r in caplog.records)
  os.remove(os.path.join(mixed, 'intrinsic.txt'))
  assert 'intrinsic.txt is missing' in _error(config, mixed)
  assert 'does not exist' in _error(config, str(tmp_path / 'nowhere'))


def test_pose_checks_pass_real_and_generated_cameras_and_catch_their_inverses(scannet_mini_root):
  settings = synthetic.generator_settings(config_utils.load_config('configs/synthetic.py').data)
  for index in range(8):
    cam2world = synthetic.generate_room(settings, 'train', index).cam2world
    capture.check_poses(cam2world, f'room {index}')
    with pytest.raises(capture.CaptureError, match='world-to-camera'):
      capture.check_poses(np.linalg.inv(cam2world), f'room {index}')
  real = scannet.read_scene(str(scannet_mini_root), REAL_SCENE)
  capture.check_poses(real.cam2world, 'aligned')
  _, raw = _poses(scannet_mini_root / 'posed_images' / REAL_SCENE)
  capture.check_poses(raw, 'raw')
  capture.check_intrinsics(real.intrinsics, (968, 1296), 'real')


def test_real_scannet_sample(scannet_mini_root):
  config = _config('', data__class_names=config_defaults.SCANNET_CLASSES,
                   data__nyu40_ids=config_defaults.SCANNET_NYU40_IDS, data__eval_n_images=3,
                   data__eval_target_views=0, data__image_size=(120, 160), data__use_depth=False,
                   eval__center_grid='cameras')
  folder = str(scannet_mini_root / 'posed_images' / REAL_SCENE)
  batch, info = capture.make_capture_batch(config, folder)
  assert info['dataset'] and info['source_frames'] == ['00000', '00011', '00102'] and info['target_frames'] == []
  instance = scannet_mini_root / 'scannet_instance_data'
  align = np.load(instance / f'{REAL_SCENE}_axis_align_matrix.npy')
  intrinsics = np.loadtxt(os.path.join(folder, 'intrinsic.txt'))[:3, :3]
  for v, stem in enumerate(info['source_frames']):
    pose = align @ np.loadtxt(os.path.join(folder, f'{stem}.txt'))
    np.testing.assert_allclose(batch['world2cam'][0, v], np.linalg.inv(pose), atol=1e-5)
  # 1296 x 968 -> 160 x 120 (scale 160 / 1296; 968 * 0.1235 = 119.5 rounds half up to 120).
  np.testing.assert_allclose(batch['intrinsics'][0, 0], intrinsics * np.array([[160 / 1296], [120 / 968], [1]]),
                             rtol=1e-6)
  # The 27 ground-truth boxes (more than max_boxes: they are not part of the batch, only of the pictures).
  bbox = np.load(instance / f'{REAL_SCENE}_aligned_bbox.npy')
  assert len(bbox) == 27 > config.data.max_boxes and not batch['box_mask'].any()
  np.testing.assert_allclose(info['gt_boxes'], bbox[:, :6], atol=1e-6)
  ids = config_defaults.SCANNET_NYU40_IDS
  np.testing.assert_array_equal(info['gt_labels'], [ids.index(int(n)) for n in bbox[:, 6]])
  # Grid over the mean aligned camera centre; SOURCE.md lists the centres to 1 cm.
  np.testing.assert_allclose(info['origin'], [(-1.92 - 1.33 + 1.41) / 3, (-0.91 - 1.20 - 0.82) / 3, 0.5], atol=0.01)
  assert len(info['points']) == 0 and batch['target_images'].shape[1] == 0
