"""The ScanNet-layout reader and the scannet_multiview builder, on the real 3-frame sample (see its SOURCE.md) and
on broken copies of it."""

import logging
import os
import pathlib
import shutil
import sys

import cv2
import numpy as np
import pytest

from nerfdet_jax import config_defaults
from nerfdet_jax import config_utils
from nerfdet_jax.data import builders
from nerfdet_jax.data import pipeline
from nerfdet_jax.data import transforms
from nerfdet_jax.data import scannet

SCENE = 'scene0000_00'
NAMES = config_defaults.SCANNET_CLASSES
IDS = config_defaults.SCANNET_NYU40_IDS


def _centre_pixels(record, frame, boxes):
  world2cam = np.linalg.inv(record.cam2world[frame])
  cam = boxes[:, :3] @ world2cam[:3, :3].T + world2cam[:3, 3]
  k = record.intrinsics
  uv = cam[:, :2] / cam[:, 2:] @ k[:2, :2].T + k[:2, 2]
  inside = (cam[:, 2] > 0) & (uv[:, 0] >= 0) & (uv[:, 0] < 1296) & (uv[:, 1] >= 0) & (uv[:, 1] < 968)
  return uv, inside


def test_reads_the_real_sample(scannet_mini_root):
  record = scannet.read_scene(scannet_mini_root, SCENE, IDS)
  assert record.frame_names == ['00000', '00011', '00102'] and not record.skipped
  scene_dir = scannet_mini_root / 'posed_images' / SCENE
  for i, name in enumerate(record.frame_names):
    assert record.frames[i] == (scene_dir / f'{name}.jpg').read_bytes()     # bytes as stored
    align = np.load(scannet_mini_root / 'scannet_instance_data' / f'{SCENE}_axis_align_matrix.npy')
    np.testing.assert_array_equal(record.cam2world[i], align @ np.loadtxt(scene_dir / f'{name}.txt'))
  assert record.depth == [b'', b'', b'']
  np.testing.assert_allclose(record.intrinsics, [[1169.621094, 0, 646.295044], [0, 1167.105103, 489.927032],
                                                 [0, 0, 1]])
  # Camera centres in the aligned frame, as SOURCE.md lists them.
  np.testing.assert_allclose(record.cam2world[:, :3, 3], [[-1.92, -0.91, 1.29], [-1.33, -1.20, 1.30],
                                                          [1.41, -0.82, 1.37]], atol=0.006)
  assert record.boxes.shape == (27, 6) and record.boxes.dtype == np.float32
  counts = {NAMES[label]: int((record.labels == label).sum()) for label in np.unique(record.labels)}
  assert counts == {'cabinet': 7, 'bed': 1, 'sofa': 1, 'table': 3, 'door': 3, 'window': 2, 'counter': 1, 'desk': 1,
                    'curtain': 2, 'refrigerator': 1, 'toilet': 1, 'sink': 1, 'garbagebin': 3}
  np.testing.assert_array_equal(np.asarray(IDS)[record.labels], record.box_nyu40_ids)
  raw = np.load(scannet_mini_root / 'scannet_instance_data' / f'{SCENE}_aligned_bbox.npy')
  np.testing.assert_allclose(record.boxes, raw[:, :6], rtol=1e-6)


def test_boxes_project_onto_their_objects(scannet_mini_root):
  # SOURCE.md: 00000 shows the table and the white wardrobe (cabinet); 00011 the wooden desk, the white bin and
  # the wardrobe; 00102 the sofa, the ottoman (table) and the dark TV cabinet.
  record = scannet.read_scene(scannet_mini_root, SCENE, IDS)
  uv, inside = np.stack([_centre_pixels(record, f, record.boxes)[0] for f in range(3)]), np.stack(
      [_centre_pixels(record, f, record.boxes)[1] for f in range(3)])
  visible = [{NAMES[record.labels[k]] for k in np.nonzero(inside[f])[0]} for f in range(3)]
  assert {'table', 'cabinet'} <= visible[0]
  assert {'desk', 'garbagebin', 'cabinet'} <= visible[1]
  assert {'sofa', 'table', 'cabinet'} <= visible[2]
  images = [transforms.decode_jpeg(jpg).astype(float) for jpg in record.frames]

  def patch(frame, name):
    boxes = [k for k in np.nonzero(inside[frame])[0] if NAMES[record.labels[k]] == name]
    u, v = np.round(uv[frame, boxes[0]]).astype(int)
    return images[frame][v - 10:v + 11, u - 10:u + 11].reshape(-1, 3).mean(0)

  desk = patch(1, 'desk')
  assert desk[0] - desk[2] > 50          # wood: red well above blue
  assert patch(1, 'garbagebin').mean() > 170 and patch(0, 'cabinet').mean() > 170   # white bin, white wardrobe
  assert patch(2, 'cabinet').mean() < 60                                             # the dark TV cabinet
  # Control (SOURCE.md): without the axis alignment no box is in view of 00102.
  pose = np.loadtxt(scannet_mini_root / 'posed_images' / SCENE / '00102.txt')
  record.cam2world[2] = pose
  assert not _centre_pixels(record, 2, record.boxes)[1].any()


def test_class_mapping_keeps_only_the_configured_ids(scannet_mini_root):
  record = scannet.read_scene(scannet_mini_root, SCENE, nyu40_ids=(5, 7, 3))   # chair, table, cabinet
  assert sorted(record.labels.tolist()) == [1] * 3 + [2] * 7
  assert set(record.box_nyu40_ids.tolist()) == {7, 3}
  unmapped = scannet.read_scene(scannet_mini_root, SCENE)
  assert len(unmapped.boxes) == 27 and np.all(unmapped.labels == -1)
  keep, labels = scannet.map_labels(np.array([7, 99, 3, 5]), (5, 7, 3))
  np.testing.assert_array_equal(keep, [True, False, True, True])
  np.testing.assert_array_equal(labels, [1, -1, 2, 0])


@pytest.fixture
def broken_root(scannet_mini_root, tmp_path):
  root = tmp_path / 'scannet'
  shutil.copytree(scannet_mini_root, root)
  for path in root.rglob('*'):
    path.chmod(0o755 if path.is_dir() else 0o644)
  return root


def test_bad_frames_are_skipped_with_a_counting_warning(broken_root, caplog):
  scene_dir = broken_root / 'posed_images' / SCENE
  jpg = (scene_dir / '00011.jpg').read_bytes()
  (scene_dir / '00011.jpg').write_bytes(jpg[:len(jpg) // 2])                      # truncated
  shutil.copy(scene_dir / '00000.jpg', scene_dir / '00200.jpg')
  (scene_dir / '00200.txt').write_text('-inf -inf -inf -inf\n' * 4)               # ScanNet's invalid pose
  shutil.copy(scene_dir / '00000.txt', scene_dir / '00300.txt')                   # pose without a jpg
  shutil.copy(scene_dir / '00000.jpg', scene_dir / '00400.jpg')                   # jpg without a pose
  (scene_dir / '00102.png').write_bytes(b'not a png')
  caplog.set_level(logging.WARNING)
  record = scannet.read_scene(broken_root, SCENE, IDS)
  assert record.frame_names == ['00000', '00102']
  assert record.skipped == {'empty or truncated jpg': 1, 'non-finite pose': 1, 'missing jpg': 1,
                            'no pose file': 1, 'corrupt depth png (frame kept without depth)': 1}
  assert record.depth == [b'', b'']
  messages = [r.getMessage() for r in caplog.records]
  assert any('skipped 4 of 6 frames' in m and SCENE in m for m in messages), messages
  # Each reason names its frames.
  assert any('empty or truncated jpg: 1 (00011)' in m and 'non-finite pose: 1 (00200)' in m for m in messages)


def test_missing_pieces_name_the_layout(broken_root, tmp_path, caplog):
  with pytest.raises(FileNotFoundError, match='Preparing ScanNet') as error:
    scannet.check_root(tmp_path / 'nowhere')
  assert 'posed_images/<scene>/NNNNN.jpg' in str(error.value)
  (tmp_path / 'partial' / 'posed_images').mkdir(parents=True)
  with pytest.raises(FileNotFoundError, match='has no meta_data folder'):
    scannet.check_root(tmp_path / 'partial')
  # No validation list: no validation split, and asking for one says which file is missing.
  assert list(scannet.available_splits(broken_root)) == ['train']
  with pytest.raises(ValueError, match='scannetv2_val.txt is missing'):
    scannet.list_scenes(broken_root, 'validation')
  # A scene listed but not extracted is left out with a warning.
  (broken_root / 'meta_data' / 'scannetv2_train.txt').write_text(f'{SCENE}\nscene0999_00\n')
  caplog.set_level(logging.WARNING)
  assert scannet.list_scenes(broken_root, 'train') == [SCENE]
  assert any('scene0999_00' in r.getMessage() for r in caplog.records)
  # No box file: no boxes (with a warning); a malformed one is an error naming it.
  bbox = broken_root / 'scannet_instance_data' / f'{SCENE}_aligned_bbox.npy'
  bbox.unlink()
  assert scannet.read_scene(broken_root, SCENE, IDS).boxes.shape == (0, 6)
  np.save(bbox, np.zeros((3, 4)))
  with pytest.raises(ValueError, match='aligned_bbox.npy must be K x 7'):
    scannet.read_scene(broken_root, SCENE, IDS)
  (broken_root / 'posed_images' / SCENE / 'intrinsic.txt').unlink()
  with pytest.raises(FileNotFoundError, match='intrinsic.txt is missing'):
    scannet.read_scene(broken_root, SCENE, IDS)



def _rewrite_poses(scene_dir, change):
  for path in sorted(scene_dir.glob('*.txt')):
    if path.name != 'intrinsic.txt':
      np.savetxt(path, change(np.loadtxt(path)))


def test_poses_in_millimetres_or_world_to_camera_are_refused(broken_root):
  scene_dir = broken_root / 'posed_images' / SCENE
  originals = {p.name: p.read_text() for p in scene_dir.glob('*.txt')}

  def millimetres(pose):
    pose = pose.copy()
    pose[:3, 3] *= 1000
    return pose

  _rewrite_poses(scene_dir, millimetres)
  with pytest.raises(scannet.SceneDataError, match=rf'Scene {SCENE} .*millimetres.*by 1000'):
    scannet.read_scene(broken_root, SCENE, IDS)
  for name, text in originals.items():
    (scene_dir / name).write_text(text)
  _rewrite_poses(scene_dir, np.linalg.inv)
  with pytest.raises(scannet.SceneDataError, match=rf'Scene {SCENE} .*world-to-camera.*np.linalg.inv'):
    scannet.read_scene(broken_root, SCENE, IDS)
  for name, text in originals.items():
    (scene_dir / name).write_text(text)
  assert len(scannet.read_scene(broken_root, SCENE, IDS).frames) == 3


def test_a_frame_of_another_size_is_skipped_by_name(broken_root, caplog):
  scene_dir = broken_root / 'posed_images' / SCENE
  image = cv2.imread(str(scene_dir / '00011.jpg'))
  cv2.imwrite(str(scene_dir / '00011.jpg'), cv2.resize(image, (image.shape[1] // 2, image.shape[0] // 2)))
  caplog.set_level(logging.WARNING)
  record = scannet.read_scene(broken_root, SCENE, IDS)
  assert record.frame_names == ['00000', '00102'] and len(record.cam2world) == 2
  height, width = image.shape[:2]
  assert record.skipped == {f"another size than the others' {width}x{height}": 1}
  messages = ' '.join(r.getMessage() for r in caplog.records)
  assert f'00011.jpg ({width // 2}x{height // 2})' in messages and 'skipped 1 of 3 frames' in messages


def test_box_file_shape_is_checked_exactly(broken_root):
  bbox_path = broken_root / 'scannet_instance_data' / f'{SCENE}_aligned_bbox.npy'
  boxes = np.load(bbox_path)
  assert boxes.shape[1] == 7 and len(boxes) not in (7, 8)
  np.save(bbox_path, boxes.T)                     # stored transposed: 7 x K
  with pytest.raises(scannet.SceneDataError, match=r'aligned_bbox.npy must be K x 7 .*stored transposed'):
    scannet.read_scene(broken_root, SCENE, IDS)
  with_ids = np.concatenate([boxes, np.arange(len(boxes))[:, None]], axis=1)     # K x 8: an instance id column
  np.save(bbox_path, with_ids)
  record = scannet.read_scene(broken_root, SCENE, None)
  np.testing.assert_array_equal(record.boxes, boxes[:, :6].astype(np.float32))
  np.testing.assert_array_equal(record.box_nyu40_ids, np.round(boxes[:, 6]))
  np.save(bbox_path, np.concatenate([with_ids, with_ids[:, :1]], axis=1))      # K x 9
  with pytest.raises(scannet.SceneDataError, match=r'has shape \(\d+, 9\)'):
    scannet.read_scene(broken_root, SCENE, IDS)


def test_an_eight_bit_depth_png_is_refused_by_name(broken_root):
  scene_dir = broken_root / 'posed_images' / SCENE
  cv2.imwrite(str(scene_dir / '00102.png'), np.full((48, 64), 200, np.uint8))
  with pytest.raises(scannet.SceneDataError, match=r'00102.png is an 8-bit png; depth must be 16-bit'):
    scannet.read_scene(broken_root, SCENE, IDS)
  cv2.imwrite(str(scene_dir / '00102.png'), np.full((48, 64), 2000, np.uint16))
  record = scannet.read_scene(broken_root, SCENE, IDS)
  assert record.depth[record.frame_names.index('00102')] != b''
  assert scannet.png_bit_depth(record.depth[record.frame_names.index('00102')]) == 16


def _scannet_config(data_dir, **data):
  config = config_utils.load_config('configs/scannet.py')
  config.data.data_dir = str(data_dir)
  config.runtime.worker_count = 0
  for key, value in data.items():
    setattr(config.data, key, value)
  return config


def test_prepare_and_load_a_real_scene(scannet_mini_root, tmp_path, caplog):
  path = builders.prepare_scannet(str(scannet_mini_root), str(tmp_path / 'tfds'))
  assert path == builders.dataset_dir(_scannet_config(tmp_path / 'tfds').data)
  metadata = builders.load_metadata(path)
  assert list(metadata['scenes']) == ['train']
  assert metadata['scenes']['train'] == [{'scene_id': SCENE, 'num_frames': 3,
                                          'box_nyu40_ids': [int(n) for n in np.load(
                                              scannet_mini_root / 'scannet_instance_data' /
                                              f'{SCENE}_aligned_bbox.npy')[:, 6]]}]
  import tensorflow_datasets as tfds  # pylint: disable=import-outside-toplevel
  example = tfds.builder_from_directory(path).as_data_source('train')[0]
  assert example['frames'][1] == (scannet_mini_root / 'posed_images' / SCENE / '00011.jpg').read_bytes()
  record = scannet.read_scene(scannet_mini_root, SCENE)
  np.testing.assert_array_equal(example['cam2world'], record.cam2world)

  # 3 frames, 5 drawn: targets distinct, sources sampled with replacement, and a warning says so.
  config = _scannet_config(tmp_path / 'tfds', train_n_images=5, train_target_views=1)
  caplog.set_level(logging.WARNING)
  loader = pipeline.make_loader(config, 'train', train=True, batch_size=1, process_index=0, process_count=1)
  batch = next(loader)
  assert any('sampled with replacement' in r.getMessage() and SCENE in r.getMessage() for r in caplog.records)
  assert 'tensorflow' not in sys.modules
  assert batch['images'].shape == (1, 4, 240, 320, 3) and batch['target_images'].shape == (1, 1, 240, 320, 3)
  # 1296 x 968 -> 320 x 239, padded to 240 rows (as the original); intrinsics scaled per axis.
  assert np.all(batch['images'][0, :, 239] == 0) and batch['images'][0, :, 238].max() > 0
  expected_k = record.intrinsics * np.array([320 / 1296, 239 / 968, 1.0])[:, None]
  np.testing.assert_allclose(batch['intrinsics'][0, 0], expected_k, rtol=1e-6)
  sources = [int(np.argmin([np.abs(np.linalg.inv(c) - w).max() for c in record.cam2world]))
             for w in batch['world2cam'][0]]
  target = int(np.argmin([np.abs(np.linalg.inv(c) - batch['target_world2cam'][0, 0]).max()
                          for c in record.cam2world]))
  assert target not in sources and sources == sorted(sources)
  assert np.sum(batch['box_mask']) == 27

  # The desk box centre, projected with the batch's own camera, lands on the wooden desk of 00011.
  desk = [k for k in range(27) if batch['box_mask'][0, k] and NAMES[batch['labels'][0, k]] == 'desk'][0]
  eval_batch = next(pipeline.make_loader(_scannet_config(tmp_path / 'tfds', eval_n_images=3, eval_target_views=0),
                                         'train', train=False, batch_size=1, process_index=0, process_count=1))
  view = 1   # sources are in ascending frame order: 00000, 00011, 00102
  world2cam, k = eval_batch['world2cam'][0, view], eval_batch['intrinsics'][0, view]
  cam = world2cam[:3, :3] @ eval_batch['boxes'][0, desk, :3] + world2cam[:3, 3]
  u, v = np.round(cam[:2] / cam[2] * np.diag(k)[:2] + k[:2, 2]).astype(int)
  colour = eval_batch['images'][0, view, v - 2:v + 3, u - 2:u + 3].reshape(-1, 3).mean(0)
  assert colour[0] - colour[2] > 40

  # Asking for the split that was never prepared names the missing list.
  with pytest.raises(ValueError, match='scannetv2_val.txt'):
    pipeline.make_loader(config, 'validation', train=False, batch_size=1, process_index=0, process_count=1)
  # Too few frames for the targets: an error naming the scene.
  with pytest.raises(ValueError, match=f'{SCENE}.*fewer than 4 usable frames'):
    pipeline.make_loader(_scannet_config(tmp_path / 'tfds', train_n_images=6, train_target_views=3), 'train',
                         train=True, batch_size=1, process_index=0, process_count=1)


def test_unprepared_scannet_and_interrupted_preparation(broken_root, tmp_path, monkeypatch):
  with pytest.raises(FileNotFoundError, match='python -m nerfdet_jax.data.prepare scannet') as error:
    pipeline.make_loader(_scannet_config(tmp_path / 'empty'), 'train', train=True, batch_size=1, process_index=0,
                         process_count=1)
  assert 'Preparing ScanNet' in str(error.value)
  (broken_root / 'meta_data' / 'scannetv2_val.txt').write_text(f'{SCENE}\n')
  real_read = scannet.read_scene
  calls = []

  def read_then_fail(*args, **kwargs):
    calls.append(1)
    if len(calls) == 2:
      raise KeyboardInterrupt
    return real_read(*args, **kwargs)

  monkeypatch.setattr(scannet, 'read_scene', read_then_fail)
  with pytest.raises(KeyboardInterrupt):
    builders.prepare_scannet(str(broken_root), str(tmp_path / 'tfds'))
  target = builders.dataset_dir(_scannet_config(tmp_path / 'tfds').data)
  assert not builders.is_prepared(target) and not os.path.exists(target)
  monkeypatch.setattr(scannet, 'read_scene', real_read)
  builders.prepare_scannet(str(broken_root), str(tmp_path / 'tfds'))
  assert sorted(builders.load_metadata(target)['scenes']) == ['train', 'validation']


def test_preparing_again_reuses_only_an_unchanged_source(broken_root, scannet_mini_root, tmp_path):
  data_dir = str(tmp_path / 'tfds')
  target = builders.prepare_scannet(str(broken_root), data_dir)
  info = tmp_path / 'info.json'
  info.write_bytes((pathlib.Path(target) / 'dataset_info.json').read_bytes())
  assert builders.prepare_scannet(str(broken_root), data_dir) == target          # unchanged: reused as it is
  assert (pathlib.Path(target) / 'dataset_info.json').read_bytes() == info.read_bytes()
  # Another source into the same data_dir: refused, naming both, and the prepared data stays.
  with pytest.raises(builders.PreparedDatasetMismatch, match=r'from another source, .*--overwrite'):
    builders.prepare_scannet(str(scannet_mini_root), data_dir)
  # The same source after a change (one frame removed): refused, then rebuilt with overwrite.
  scene_dir = broken_root / 'posed_images' / SCENE
  (scene_dir / '00102.jpg').unlink()
  (scene_dir / '00102.txt').unlink()
  with pytest.raises(builders.PreparedDatasetMismatch, match=r'when it had \d+ files .* it now has'):
    builders.prepare_scannet(str(broken_root), data_dir)
  assert builders.load_metadata(target)['scenes']['train'][0]['num_frames'] == 3
  assert builders.prepare_scannet(str(broken_root), data_dir, overwrite=True) == target
  assert builders.load_metadata(target)['scenes']['train'][0]['num_frames'] == 2
  assert sorted(os.listdir(os.path.dirname(target))) == [os.path.basename(target)]     # nothing left aside
