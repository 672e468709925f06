"""The ARKitScenes 3DOD reader on tests/data/arkitscenes_mini (generated rooms in the dataset's layout, see its
SOURCE.md): file formats, timestamp matching, the recovered geometry against the rooms it was made from, boxes that
hold their objects, preparation into TFDS and the batch, and the refusals."""

import json
import os
import shutil
import subprocess
import sys

import cv2
import numpy as np
import pytest

from nerfdet_jax import config_utils
from nerfdet_jax.data import arkitscenes
from nerfdet_jax.data import builders
from nerfdet_jax.data import pipeline
from nerfdet_jax.data import synthetic
from tests import arkit_fixture

FIXTURE = os.path.join(os.path.dirname(__file__), 'data', 'arkitscenes_mini')
REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def test_match_poses_nearest_within_the_tolerance():
  poses = np.array([10.0, 10.1, 10.2, 10.3])
  frames = np.array([10.0, 10.104, 10.15, 10.2049, 10.2051, 9.996, 10.3])
  np.testing.assert_array_equal(arkitscenes.match_poses(frames, poses), [0, 1, -1, 2, -1, 0, 3])
  # Unsorted pose files: indices into the file's order; the nearest wins.
  np.testing.assert_array_equal(arkitscenes.match_poses(np.array([10.1006, 10.0]), np.array([10.1, 10.0, 10.102])),
                                [0, 1])


def test_traj_is_world_to_camera_and_pincam_order(tmp_path):
  rng = np.random.default_rng(0)
  rvec = rng.normal(size=3) * 0.8
  rotation, _ = cv2.Rodrigues(rvec)
  translation = np.array([0.3, -1.2, 2.5])
  path = tmp_path / 'x.traj'
  path.write_text(f'12.34567891 {rvec[0]} {rvec[1]} {rvec[2]} {translation[0]} {translation[1]} {translation[2]}\n\n')
  stamps, cam2world = arkitscenes.read_traj(str(path))
  world2cam = np.eye(4)
  world2cam[:3, :3], world2cam[:3, 3] = rotation, translation
  np.testing.assert_allclose(stamps, [12.34567891])
  np.testing.assert_allclose(cam2world[0], np.linalg.inv(world2cam), atol=1e-12)
  (tmp_path / 'x.pincam').write_text('256 192 211.5 212.25 127.5 95.75\n')
  hw, k = arkitscenes.read_pincam(str(tmp_path / 'x.pincam'))
  assert hw == (192, 256)
  np.testing.assert_allclose(k, [[211.5, 0, 127.5], [0, 212.25, 95.75], [0, 0, 1]])


def _room_and_transform(video_index):
  video_id, _, room_index = arkit_fixture.VIDEOS[video_index]
  room = synthetic.generate_room(arkit_fixture.SETTINGS, 'train', room_index)
  picks = np.linspace(0, len(room.cam2world) - 1, arkit_fixture.FRAMES + 1).astype(int)
  return video_id, room, picks, arkit_fixture.arkit_from_room(room.cam2world[picks[0]])


def _read(video_index):
  video_id, fold, _ = arkit_fixture.VIDEOS[video_index]
  return arkitscenes.read_video(os.path.join(FIXTURE, fold, video_id), video_id)


@pytest.mark.parametrize('video_index', [0, 1])
def test_read_video_recovers_the_rooms_geometry(video_index):
  video_id, room, picks, to_arkit = _room_and_transform(video_index)
  record = _read(video_index)
  # The frame 50 ms from any pose is skipped; the others keep their order and bytes.
  assert record.skipped == {'no pose within 5 ms': 1} and len(record.frames) == arkit_fixture.FRAMES
  first = os.path.join(FIXTURE, arkit_fixture.VIDEOS[video_index][1], video_id, f'{video_id}_frames', 'lowres_wide',
                       f'{video_id}_{record.frame_names[0]}.png')
  assert open(first, 'rb').read() == record.frames[0]
  # Poses: the reader's frame is the ARKit world moved by a translation only.
  arkit_poses = np.stack([to_arkit @ room.cam2world[i] for i in picks[:arkit_fixture.FRAMES]])
  align = record.cam2world[0] @ np.linalg.inv(arkit_poses[0])
  np.testing.assert_allclose(align[:3, :3], np.eye(3), atol=1e-7)
  np.testing.assert_allclose(record.cam2world, align @ arkit_poses, atol=1e-6)
  # The floor is put at z = 0: the room's floor was at -(first camera height) in the ARKit world.
  assert abs(align[2, 3] - room.cam2world[picks[0]][2, 3]) < 0.03
  # Boxes: the room's, turned into the ARKit world (yaw + PHI) and moved by the same translation; the
  # out-of-taxonomy box is skipped; class ids follow the taxonomy.
  centres = room.boxes[:, :3] @ to_arkit[:3, :3].T + to_arkit[:3, 3] + align[:3, 3]
  np.testing.assert_allclose(record.boxes[:, :3], centres, atol=1e-5)
  np.testing.assert_allclose(record.boxes[:, 3:6], room.boxes[:, 3:6], atol=1e-6)
  turn = np.angle(np.exp(1j * (record.box_yaws - room.object_yaws() - arkit_fixture.PHI)))
  np.testing.assert_allclose(turn, 0.0, atol=1e-5)
  want_ids = [arkitscenes.CLASS_IDS[arkitscenes.CLASSES.index(arkit_fixture.LABELS[c])] for c in room.object_classes]
  np.testing.assert_array_equal(record.box_nyu40_ids, want_ids)
  np.testing.assert_allclose(record.intrinsics, synthetic.camera_intrinsics(arkit_fixture.HW), atol=1e-9)


def test_boxes_hold_their_objects_in_the_readers_frame():
  """Every depth pixel of an object (instance masks rendered from the room), back-projected with the reader's pose
  and intrinsics, lies inside the reader's oriented box of that object."""
  for video_index in (0, 1):
    _, room, picks, _ = _room_and_transform(video_index)
    record = _read(video_index)
    k = record.intrinsics
    checked = 0
    for f, index in enumerate(picks[:arkit_fixture.FRAMES]):
      depth = cv2.imdecode(np.frombuffer(record.depth[f], np.uint8), cv2.IMREAD_UNCHANGED) / 1000.0
      _, _, instance = synthetic.render_view(room, room.cam2world[index], k, arkit_fixture.HW)
      rows, cols = np.mgrid[0:arkit_fixture.HW[0], 0:arkit_fixture.HW[1]]
      for obj, (box, yaw) in enumerate(zip(record.boxes, record.box_yaws)):
        mask = instance == obj
        if mask.sum() < 30:
          continue
        z = depth[mask]
        cam = np.stack([(cols[mask] - k[0, 2]) / k[0, 0] * z, (rows[mask] - k[1, 2]) / k[1, 1] * z, z], -1)
        world = cam @ record.cam2world[f][:3, :3].T + record.cam2world[f][:3, 3]
        offset = world - box[:3]
        local = np.stack([np.cos(yaw) * offset[:, 0] + np.sin(yaw) * offset[:, 1],
                          np.cos(yaw) * offset[:, 1] - np.sin(yaw) * offset[:, 0], offset[:, 2]], -1)
        # 1 mm depth quantisation and the pixel footprint at edges: a 2 cm slack.
        assert np.all(np.abs(local) <= box[3:6] / 2 + 0.02), (video_index, f, obj)
        checked += 1
    assert checked >= 8


def test_prepare_into_tfds_and_the_batch(tmp_path):
  path = builders.prepare_arkitscenes(FIXTURE, str(tmp_path / 'tfds'))
  metadata = builders.load_metadata(path)
  assert [s['scene_id'] for s in metadata['scenes']['train']] == ['41000001']
  assert [s['scene_id'] for s in metadata['scenes']['validation']] == ['41000002']
  # Prepared again from the unchanged source: reused.
  assert builders.prepare_arkitscenes(FIXTURE, str(tmp_path / 'tfds')) == path
  config = config_utils.load_config('configs/arkitscenes.py', {
      'data.data_dir': str(tmp_path / 'tfds'), 'data.eval_n_images': 5, 'data.train_n_images': 5,
      'data.train_target_views': 1, 'runtime.worker_count': 0})
  loader = pipeline.make_loader(config, 'validation', train=False, batch_size=1, process_index=0, process_count=1)
  batch = next(iter(loader))
  loader.close()
  record = _read(1)
  assert batch['images'].shape[2:] == (192, 256, 3) and batch['boxes'].shape[-1] == 7
  got = batch['boxes'][0][batch['box_mask'][0]]
  np.testing.assert_allclose(got[:, :6], record.boxes, atol=1e-5)
  np.testing.assert_allclose(got[:, 6], record.box_yaws, atol=1e-6)
  np.testing.assert_array_equal(batch['labels'][0][batch['box_mask'][0]], record.box_nyu40_ids - 1)


def _prepare_cli(src, data_dir):
  return subprocess.run([sys.executable, '-m', 'nerfdet_jax.data.prepare', 'arkitscenes', f'--src={src}',
                         f'--data_dir={data_dir}'], cwd=REPO, capture_output=True, text=True, timeout=300)


def test_prepare_command_and_its_refusals(tmp_path):
  done = _prepare_cli(FIXTURE, tmp_path / 'ok')
  assert done.returncode == 0, done.stderr
  assert 'Prepared:' in done.stdout
  # A broken .traj line: one message naming the file and the line, nothing left under data_dir.
  broken = tmp_path / 'broken'
  shutil.copytree(FIXTURE, broken)
  traj = broken / 'Training' / '41000001' / '41000001_frames' / 'lowres_wide.traj'
  lines = traj.read_text().splitlines()
  lines[2] = '3000.2 0.1 0.2'
  traj.write_text('\n'.join(lines) + '\n')
  failed = _prepare_cli(broken, tmp_path / 'out1')
  assert failed.returncode == 2 and 'Traceback' not in failed.stderr
  assert 'lowres_wide.traj, line 3' in failed.stderr
  assert not list((tmp_path / 'out1').glob('arkitscenes_3dod/default*'))
  # A missing annotation file and a foreign split file.
  missing = tmp_path / 'missing'
  shutil.copytree(FIXTURE, missing)
  os.remove(missing / 'Validation' / '41000002' / '41000002_3dod_annotation.json')
  failed = _prepare_cli(missing, tmp_path / 'out2')
  assert failed.returncode == 2 and '41000002_3dod_annotation.json is missing' in failed.stderr
  (missing / '3dod_train_val_splits.csv').write_text('scene,split\nx,y\n')
  failed = _prepare_cli(missing, tmp_path / 'out3')
  assert failed.returncode == 2 and 'video_id,visit_id,fold' in failed.stderr
  failed = _prepare_cli(tmp_path / 'nowhere', tmp_path / 'out4')
  assert failed.returncode == 2 and 'Training' in failed.stderr


def test_annotation_axes_and_labels(tmp_path):
  """normalizedAxes rows are the box axes; the vertical one is found in any row; tilted boxes and classes outside
  the taxonomy are skipped; labels are compared after replacing ' ', '-', '/' with '_'."""
  turn = 0.4
  axes = np.array([[0, 0, 1.0], [np.cos(turn), np.sin(turn), 0], [-np.sin(turn), np.cos(turn), 0]])
  tilt = np.deg2rad(20)
  tilted = np.array([[1.0, 0, 0], [0, np.cos(tilt), np.sin(tilt)], [0, -np.sin(tilt), np.cos(tilt)]])
  items = [
      {'label': 'TV monitor', 'segments': {'obbAligned': {'centroid': [1, 2, 3], 'axesLengths': [0.9, 1.2, 0.1],
                                                          'normalizedAxes': axes.ravel().tolist()}}},
      {'label': 'chair', 'segments': {'obbAligned': {'centroid': [0, 0, 0], 'axesLengths': [1, 1, 1],
                                                     'normalizedAxes': tilted.ravel().tolist()}}},
      {'label': 'lamp', 'segments': {'obbAligned': {'centroid': [0, 0, 0], 'axesLengths': [1, 1, 1],
                                                    'normalizedAxes': np.eye(3).ravel().tolist()}}}]
  path = tmp_path / 'a.json'
  path.write_text(json.dumps({'data': items}))
  boxes, yaws, ids, skipped = arkitscenes.read_annotation(str(path))
  np.testing.assert_allclose(boxes, [[1, 2, 3, 1.2, 0.1, 0.9]])
  np.testing.assert_allclose(yaws, [turn])
  assert list(ids) == [arkitscenes.CLASSES.index('tv_monitor') + 1]
  assert skipped == {'tilted': 1, 'class lamp': 1}
  path.write_text(json.dumps({'data': [{'label': 'bed', 'segments': {}}]}))
  with pytest.raises(arkitscenes.ArkitDataError, match='obbAligned'):
    arkitscenes.read_annotation(str(path))
