"""The procedural rooms: room / furniture / camera properties, geometric consistency of what is written, textures,
determinism, and the cache folder (resume, mismatching settings)."""

import json
import os
import shutil

import cv2
import numpy as np
import pytest

from nerfdet_jax import config_utils
from nerfdet_jax.data import scannet
from nerfdet_jax.data import synthetic

DEFAULT = {'version': synthetic.GENERATOR_VERSION, 'num_train_scenes': 96, 'num_val_scenes': 24,
           'frames_per_scene': 40, 'render_size': [240, 320], 'min_objects': 3, 'max_objects': 10, 'seed': 0}


def _tiny_data_config(root):
  config = config_utils.load_config('configs/synthetic.py:tiny')
  config.unlock()
  config.data.root = str(root)
  config.lock()
  return config.data


@pytest.fixture(scope='module')
def tiny_root(tmp_path_factory):
  root = tmp_path_factory.mktemp('rooms') / 'tiny'
  return synthetic.ensure_dataset(_tiny_data_config(root), num_workers=1, progress=False)


def _overlap(box_a, box_b):
  lo = np.maximum(box_a[:3] - box_a[3:] / 2, box_b[:3] - box_b[3:] / 2)
  hi = np.minimum(box_a[:3] + box_a[3:] / 2, box_b[:3] + box_b[3:] / 2)
  return np.prod(np.clip(hi - lo, 0, None))


def test_rooms_furniture_and_cameras_follow_the_spec():
  rooms = [synthetic.generate_room(DEFAULT, 'train', i) for i in range(24)]
  parts_per_class = {}
  for room in rooms:
    size = room.room_hi - room.room_lo
    assert 4.0 <= size[0] <= 6.0 and 4.0 <= size[1] <= 6.0 and 2.6 <= size[2] <= 3.0
    np.testing.assert_allclose(room.room_lo[:2], -room.room_hi[:2])   # centred on x = y = 0
    assert room.room_lo[2] == 0.0
    # Inside the default 6.4 x 6.4 m grid around (0, 0, 0.5) in x, y.
    assert np.all(np.abs(room.room_hi[:2]) <= 3.2)
    assert 3 <= len(room.boxes) <= 10
    for k, box in enumerate(room.boxes):
      mine = room.part_object == k
      lo, hi = room.part_lo[mine].min(0), room.part_hi[mine].max(0)
      np.testing.assert_allclose(box, np.concatenate([(lo + hi) / 2, hi - lo]))  # box = AABB of the parts
      assert lo[2] == pytest.approx(0.0)                                        # on the floor
      assert np.all(lo >= room.room_lo - 1e-9) and np.all(hi <= room.room_hi + 1e-9)
      parts_per_class.setdefault(room.object_classes[k], set()).add(int(mine.sum()))
      for j in range(k):
        assert _overlap(box, room.boxes[j]) == 0.0, (room.scene_id, k, j)
    assert any(min(abs(box[0] - box[3] / 2 - room.room_lo[0]), abs(box[0] + box[3] / 2 - room.room_hi[0]),
                   abs(box[1] - box[4] / 2 - room.room_lo[1]), abs(box[1] + box[4] / 2 - room.room_hi[1])) < 0.06
               for box in room.boxes)                                           # something stands at a wall
    centres = room.cam2world[:, :3, 3]
    assert np.all((centres[:, 2] >= 1.2) & (centres[:, 2] <= 1.8))
    assert np.all(np.abs(centres[:, :2]) < room.room_hi[:2])
    for box in room.boxes:
      inside = np.all(np.abs(centres[:, :2] - box[:2]) < box[3:5] / 2, axis=1)
      assert not inside.any()
    rotations = room.cam2world[:, :3, :3]
    np.testing.assert_allclose(rotations @ np.swapaxes(rotations, 1, 2), np.broadcast_to(np.eye(3), (40, 3, 3)),
                               atol=1e-9)
    # Small roll (camera x axis nearly horizontal) and a moderate downward pitch (camera z axis).
    assert np.all(np.abs(rotations[:, 2, 0]) < np.sin(np.deg2rad(7)))
    pitch = np.rad2deg(np.arcsin(-rotations[:, 2, 2]))
    assert np.all((pitch > 0) & (pitch < 45)), pitch
  assert set(parts_per_class) == set(synthetic.CLASSES)
  assert parts_per_class['table'] == {5} and parts_per_class['chair'] == {6} and parts_per_class['sofa'] == {4}
  assert parts_per_class['bed'] == {4} and min(parts_per_class['bookshelf']) >= 9
  np.testing.assert_allclose(rooms[0].intrinsics, [[288.5, 0, 159.5], [0, 288.5, 119.5], [0, 0, 1]])


def test_settings_are_validated():
  data = _tiny_data_config('/nonexistent').to_dict()
  data['synthetic']['min_objects'] = 5
  data['synthetic']['max_objects'] = 2
  with pytest.raises(ValueError, match='min_objects'):
    synthetic.generator_settings(data)


def _frames(root, scene):
  record = scannet.read_scene(root, scene, nyu40_ids=list(synthetic.NYU40_IDS.values()))
  depth = [cv2.imdecode(np.frombuffer(d, np.uint8), cv2.IMREAD_UNCHANGED).astype(np.float64) / 1000
           for d in record.depth]
  return record, depth


def _bilinear_where_smooth(image, u, v, max_step=0.05):
  """Bilinear sample of a depth map at continuous pixel coordinates; NaN where the 4 neighbours straddle an edge."""
  u0, v0 = np.floor(u).astype(int), np.floor(v).astype(int)
  fu, fv = u - u0, v - v0
  quad = np.stack([image[v0, u0], image[v0, u0 + 1], image[v0 + 1, u0], image[v0 + 1, u0 + 1]])
  value = ((quad[0] * (1 - fu) + quad[1] * fu) * (1 - fv) + (quad[2] * (1 - fu) + quad[3] * fu) * fv)
  return np.where(np.ptp(quad, axis=0) < max_step, value, np.nan)


def test_written_depth_is_multi_view_consistent(tiny_root):
  # Unproject view A's written depth with its written pose, project into view B, compare with B's depth, for
  # every pair of views of a scene that overlap.
  errors, control, pairs = [], [], 0
  for scene in ('train_0000', 'train_0001', 'val_0000'):
    record, depth = _frames(tiny_root, scene)
    k = record.intrinsics
    height, width = depth[0].shape
    rows, cols = np.mgrid[0:height, 0:width]
    for a in range(len(depth)):
      z = depth[a].ravel()
      cam = np.stack([(cols.ravel() - k[0, 2]) / k[0, 0] * z, (rows.ravel() - k[1, 2]) / k[1, 1] * z, z], -1)
      world = cam @ record.cam2world[a][:3, :3].T + record.cam2world[a][:3, 3]
      for b in range(len(depth)):
        if b == a:
          continue
        world2cam_b = np.linalg.inv(record.cam2world[b])
        in_b = world @ world2cam_b[:3, :3].T + world2cam_b[:3, 3]
        u = in_b[:, 0] / in_b[:, 2] * k[0, 0] + k[0, 2]
        v = in_b[:, 1] / in_b[:, 2] * k[1, 1] + k[1, 2]
        seen = (in_b[:, 2] > 0.1) & (u >= 0) & (u < width - 1) & (v >= 0) & (v < height - 1)
        if seen.mean() > 0.3:
          pairs += 1
          errors.append(_bilinear_where_smooth(depth[b], u[seen], v[seen]) - in_b[seen, 2])
          # Control: the same comparison against the depth of another view.
          control.append(_bilinear_where_smooth(depth[(b + 1) % len(depth)], u[seen], v[seen]) - in_b[seen, 2])
  assert pairs >= 6
  errors = np.abs(np.concatenate(errors))
  errors = errors[np.isfinite(errors)]
  assert np.median(errors) < 0.003, np.median(errors)
  assert np.mean(errors < 0.01) > 0.75, np.mean(errors < 0.01)
  control = np.abs(np.concatenate(control))
  assert np.median(control[np.isfinite(control)]) > 0.1


def test_box_corners_land_on_the_object_pixels():
  settings = dict(DEFAULT, render_size=[120, 160])
  ious = []
  for index in range(3):
    room = synthetic.generate_room(settings, 'train', index)
    k = room.intrinsics
    for pose in room.cam2world[::8]:
      _, _, instance = synthetic.render_view(room, pose)
      world2cam = np.linalg.inv(pose)
      for obj, box in enumerate(room.boxes):
        pixels = np.argwhere(instance == obj)
        corners = box[:3] + (np.array(np.meshgrid([-1, 1], [-1, 1], [-1, 1])).reshape(3, -1).T / 2) * box[3:]
        cam = corners @ world2cam[:3, :3].T + world2cam[:3, 3]
        if len(pixels) == 0 or np.any(cam[:, 2] <= 0.05):
          continue
        u = cam[:, 0] / cam[:, 2] * k[0, 0] + k[0, 2]
        v = cam[:, 1] / cam[:, 2] * k[1, 1] + k[1, 2]
        # Every pixel of the object lies inside the projected box (its hull is inside the corners' 2D bbox).
        assert pixels[:, 1].min() >= u.min() - 1 and pixels[:, 1].max() <= u.max() + 1
        assert pixels[:, 0].min() >= v.min() - 1 and pixels[:, 0].max() <= v.max() + 1
        if u.min() >= 0 and v.min() >= 0 and u.max() <= 159 and v.max() <= 119:
          box_area = (u.max() - u.min()) * (v.max() - v.min())
          pixel_area = np.ptp(pixels[:, 1]) * np.ptp(pixels[:, 0])
          ious.append(pixel_area / box_area)
  assert len(ious) >= 5
  # Where an object is wholly in view, its pixels fill the projected box (occlusion lowers some).
  assert np.median(ious) > 0.7, ious


def test_written_layout_matches_the_render(tiny_root):
  for split, prefix in (('train', 'train_'), ('val', 'val_')):
    with open(os.path.join(tiny_root, 'meta_data', f'scannetv2_{split}.txt')) as f:
      names = f.read().split()
    assert names == [f'{prefix}{i:04d}' for i in range(4 if split == 'train' else 2)]
  room = synthetic.generate_room(json.load(open(os.path.join(tiny_root, 'generator.json'))), 'train', 1)
  record, depth = _frames(tiny_root, 'train_0001')
  assert record.frame_names == [f'{i:05d}' for i in range(8)] and not record.skipped
  np.testing.assert_allclose(record.intrinsics, synthetic.camera_intrinsics((96, 128)), atol=1e-8)
  np.testing.assert_allclose(record.intrinsics[0, 0], 577.0 * 128 / 640)
  np.testing.assert_allclose(record.cam2world, room.cam2world, atol=1e-8)
  bbox = np.load(os.path.join(tiny_root, 'scannet_instance_data', 'train_0001_aligned_bbox.npy'))
  np.testing.assert_allclose(bbox[:, :6], room.boxes)
  assert [int(n) for n in bbox[:, 6]] == [synthetic.NYU40_IDS[c] for c in room.object_classes]
  np.testing.assert_array_equal(
      np.load(os.path.join(tiny_root, 'scannet_instance_data', 'train_0001_axis_align_matrix.npy')), np.eye(4))
  rgb, exact_depth, _ = synthetic.render_view(room, room.cam2world[3])
  jpg = cv2.cvtColor(cv2.imdecode(np.frombuffer(record.frames[3], np.uint8), cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB)
  assert jpg.shape == (96, 128, 3)
  assert np.abs(jpg.astype(float) - rgb).mean() < 4.0
  np.testing.assert_allclose(depth[3], np.round(exact_depth * 1000) / 1000, atol=1e-9)


def test_every_surface_is_textured():
  room = synthetic.generate_room(DEFAULT, 'val', 3)
  checked = 0
  for pose in room.cam2world[::10]:
    rgb, _, instance = synthetic.render_view(room, pose)
    gray = rgb.astype(float).mean(-1)
    for obj in np.unique(instance):
      region = instance == obj
      if region.sum() < 400:
        continue
      # Lambertian shading alone is constant on a flat face; the texture must vary within the object's pixels
      # after removing the per-face shading, so look at neighbouring-pixel differences.
      dx = np.abs(np.diff(gray, axis=1))[region[:, 1:] & region[:, :-1]]
      assert np.percentile(dx, 75) > 0.5, obj
      assert gray[region].std() > 3.0, obj
      checked += 1
  assert checked >= 8


def test_generation_is_deterministic_and_seeded():
  a = synthetic.generate_room(DEFAULT, 'train', 5)
  b = synthetic.generate_room(DEFAULT, 'train', 5)
  c = synthetic.generate_room(dict(DEFAULT, seed=1), 'train', 5)
  np.testing.assert_array_equal(a.boxes, b.boxes)
  np.testing.assert_array_equal(a.cam2world, b.cam2world)
  np.testing.assert_array_equal(synthetic.render_view(a, a.cam2world[0])[0], synthetic.render_view(b, b.cam2world[0])[0])
  assert a.boxes.shape != c.boxes.shape or not np.allclose(a.boxes, c.boxes)
  # The split streams are independent: validation scene 5 is not training scene 5.
  assert not np.allclose(synthetic.generate_room(DEFAULT, 'val', 5).cam2world, a.cam2world)


def _tree_bytes(root):
  found = {}
  for folder, _, files in os.walk(root):
    for name in files:
      path = os.path.join(folder, name)
      with open(path, 'rb') as f:
        found[os.path.relpath(path, root)] = f.read()
  return found


def test_workers_write_the_same_bytes_and_resume(tiny_root, tmp_path):
  # Two spawned workers produce byte-identical files to the in-process run.
  other = synthetic.ensure_dataset(_tiny_data_config(tmp_path / 'two'), num_workers=2, progress=False)
  assert _tree_bytes(other) == _tree_bytes(tiny_root)
  # An interrupted run (one scene missing, a stale temporary folder) is completed; finished scenes are kept.
  shutil.rmtree(os.path.join(other, 'posed_images', 'val_0001'))
  os.makedirs(os.path.join(other, '.incomplete', 'val_0001.999.dead'))
  kept = os.path.join(other, 'posed_images', 'train_0000', '00000.jpg')
  before = os.stat(kept).st_mtime_ns
  assert not synthetic.dataset_complete(other, synthetic.generator_settings(_tiny_data_config(other)))
  synthetic.ensure_dataset(_tiny_data_config(other), num_workers=1, progress=False)
  assert os.stat(kept).st_mtime_ns == before
  after = _tree_bytes(other)
  assert {k: v for k, v in after.items() if not k.startswith('.incomplete')} == _tree_bytes(tiny_root)


def test_mismatching_or_foreign_folder_is_an_error(tiny_root, tmp_path):
  data = _tiny_data_config(tiny_root)
  data.synthetic.frames_per_scene = 9   # an existing field: allowed on a locked config
  with pytest.raises(ValueError, match=r'frames_per_scene: folder has 8, config wants 9') as error:
    synthetic.ensure_dataset(data, progress=False)
  assert tiny_root in str(error.value)
  foreign = tmp_path / 'foreign'
  foreign.mkdir()
  (foreign / 'notes.txt').write_text('mine')
  with pytest.raises(ValueError, match='not a synthetic dataset folder'):
    synthetic.ensure_dataset(_tiny_data_config(foreign), progress=False)


def test_surface_distance_by_hand():
  import types
  room = types.SimpleNamespace(room_lo=np.array([-2.0, -2.0, 0.0]), room_hi=np.array([2.0, 2.0, 3.0]),
                               part_lo=np.array([[0.0, 0.0, 0.0]]), part_hi=np.array([1.0, 1.0, 1.0]),
                               part_object=np.array([0]), boxes=np.array([[0.5, 0.5, 0.5, 1.0, 1.0, 1.0]]),
                               object_yaws=lambda: np.zeros(1))
  points = np.array([[-1.0, -1.0, 1.5],    # free: 1 m to the walls at x = -2, y = -2
                     [0.5, 0.5, 1.2],      # free: 0.2 m above the part's top
                     [0.5, 0.5, 0.9],      # inside the part: 0.1 m under its top
                     [1.5, 1.5, 1.5],      # free: to the part's corner edge (0.5, 0.5 in x, y) and walls 0.5
                     [3.0, 0.0, 1.0]])     # outside the room: 1 m beyond the wall x = 2
  distance, free = synthetic.surface_distance(room, points)
  np.testing.assert_allclose(distance, [1.0, 0.2, 0.1, 0.5, 1.0], atol=1e-9)
  np.testing.assert_array_equal(free, [True, True, False, True, False])
  # The unit cube turned by 45 degrees about its centre (an oriented room's object): a point 0.6 m along +x from
  # the centre is inside, 0.5 - 0.6 / sqrt(2) from the nearest turned face; one 0.8 m along +x is outside, beyond
  # a turned edge by 0.8 / sqrt(2) - 0.5 in both local axes.
  room.object_yaws = lambda: np.array([np.pi / 4])
  distance, free = synthetic.surface_distance(room, np.array([[1.1, 0.5, 0.5], [1.3, 0.5, 0.5]]))
  np.testing.assert_allclose(distance, [0.5 - 0.6 / np.sqrt(2), np.sqrt(2) * (0.8 / np.sqrt(2) - 0.5)], atol=1e-9)
  np.testing.assert_array_equal(free, [False, True])


def test_oriented_rooms_turn_objects_and_their_boxes_hold_them():
  """`data.synthetic.oriented`: every object has a yaw (quarter turns at the walls, any angle elsewhere); the
  surface points each view sees of an object (its depth unprojected) lie inside that object's oriented box, the
  box's faces are reached (the box is tight), and no two footprints overlap."""
  from nerfdet_jax import boxes as boxes_lib  # pylint: disable=g-import-not-at-top
  settings = dict(DEFAULT, render_size=[120, 160], oriented=True)
  yaws, slack, tight, seen = [], [], [], 0
  for index in range(3):
    room = synthetic.generate_room(settings, 'train', index)
    assert room.yaws is not None and len(room.yaws) == len(room.boxes)
    yaws.extend(room.yaws)
    oriented = np.concatenate([room.boxes, np.asarray(room.yaws)[:, None]], 1).astype(np.float32)
    bev = np.asarray(boxes_lib.oriented_iou(oriented, oriented, bev=True))
    np.testing.assert_allclose(bev - np.diag(np.diag(bev)), 0.0, atol=1e-6)
    k = room.intrinsics
    for pose in room.cam2world[::10]:
      _, depth, instance = synthetic.render_view(room, pose)
      rows, cols = np.mgrid[0:120, 0:160]
      z = depth.ravel()
      cam = np.stack([(cols.ravel() - k[0, 2]) / k[0, 0] * z, (rows.ravel() - k[1, 2]) / k[1, 1] * z, z], -1)
      world = cam @ pose[:3, :3].T + pose[:3, 3]
      for obj, box in enumerate(oriented):
        points = world[instance.ravel() == obj]
        if len(points) < 20:
          continue
        seen += 1
        c, s = np.cos(box[6]), np.sin(box[6])
        offset = points - box[:3]
        local = np.stack([c * offset[:, 0] + s * offset[:, 1], c * offset[:, 1] - s * offset[:, 0], offset[:, 2]], -1)
        slack.append(np.max(np.abs(local) - box[3:6] / 2))
        tight.append(np.max(np.abs(local[:, :2]) / (box[3:5] / 2)))
  assert seen >= 10
  assert max(slack) < 0.01, max(slack)                       # every seen point inside its box (1 cm)
  assert np.median(tight) > 0.95                              # the points reach the box's faces
  quarter = np.isclose(np.mod(np.asarray(yaws), np.pi / 2), 0, atol=1e-9)
  assert quarter.any() and (~quarter).sum() >= len(yaws) / 3
  # The axis-aligned rooms keep their settings (and folders) and have no yaws.
  assert 'oriented' not in synthetic.generator_settings({'synthetic': dict(DEFAULT)})
  assert synthetic.generate_room(dict(DEFAULT, render_size=[120, 160]), 'train', 0).yaws is None


def test_oriented_surface_distance_follows_the_turned_parts():
  settings = dict(DEFAULT, render_size=[60, 80], oriented=True)
  room = synthetic.generate_room(settings, 'train', 1)
  pose = room.cam2world[0]
  _, depth, instance = synthetic.render_view(room, pose, render_size=(60, 80),
                                              intrinsics=synthetic.camera_intrinsics((60, 80)))
  k = synthetic.camera_intrinsics((60, 80))
  rows, cols = np.mgrid[0:60, 0:80]
  on_object = instance.ravel() >= 0
  z = depth.ravel()[on_object]
  cam = np.stack([(cols.ravel()[on_object] - k[0, 2]) / k[0, 0] * z, (rows.ravel()[on_object] - k[1, 2]) / k[1, 1] * z,
                  z], -1)
  world = cam @ pose[:3, :3].T + pose[:3, 3]
  assert len(world) > 50
  distance, _ = synthetic.surface_distance(room, world)
  assert np.percentile(distance, 99) < 2e-3
  # 0.3 m in front of those surfaces, towards the camera, is free space at a distance.
  towards = pose[:3, 3] - world
  towards /= np.linalg.norm(towards, axis=1, keepdims=True)
  distance, free = synthetic.surface_distance(room, world + 0.05 * towards)
  assert np.median(distance) > 0.02 and free.mean() > 0.9
