"""Writes a small ARKitScenes 3DOD folder from generated rooms (tests/data/arkitscenes_mini):

  python -m tests.arkit_fixture --out=tests/data/arkitscenes_mini

Each video is an oriented synthetic room (`data.synthetic.oriented`) rendered at the 256 x 192 of `lowres_wide`,
written in the dataset's own layout and conventions (`nerfdet_jax/data/arkitscenes.py`): a world turned by PHI about
z and moved so that the first camera's position is the origin, as ARKit's session frame (so the floor is at about
-1.5 m); `.traj` lines of the world-to-camera axis-angle and translation at 10 fps with 8-decimal timestamps; frames
named with 3-decimal timestamps up to 3 ms off their pose (one frame per video 50 ms away from any pose, which the
reader must skip; one `.pincam` named 1 ms off its frame); uint16 millimetre depth; an annotation JSON whose
`segments.obbAligned` rows are the box axes (one box written with its vertical axis first, one box of a class
outside the taxonomy).
"""

import argparse
import json
import os

import cv2
import numpy as np

from nerfdet_jax.data import synthetic

PHI = 0.7                                   # the ARKit world's turn about z against the room's frame
VIDEOS = (('41000001', 'Training', 1), ('41000002', 'Validation', 2))   # id, fold, room index
FRAMES = 6                                  # posed frames per video
HW = (192, 256)
# The generator's classes in the ARKitScenes taxonomy (desk has no class of its own there).
LABELS = {'cabinet': 'cabinet', 'bed': 'bed', 'chair': 'chair', 'sofa': 'sofa', 'table': 'table',
          'bookshelf': 'shelf', 'desk': 'table'}
SETTINGS = {'version': synthetic.GENERATOR_VERSION, 'num_train_scenes': 4, 'num_val_scenes': 1,
            'frames_per_scene': 40, 'render_size': list(HW), 'min_objects': 4, 'max_objects': 6, 'seed': 5,
            'oriented': True}


def arkit_from_room(first_cam2world: np.ndarray) -> np.ndarray:
  """The rigid transform room frame -> this video's ARKit world: turned by PHI, the first camera at the origin."""
  c, s = np.cos(PHI), np.sin(PHI)
  turn = np.eye(4)
  turn[:3, :3] = [[c, -s, 0], [s, c, 0], [0, 0, 1]]
  turn[:3, 3] = -(turn[:3, :3] @ first_cam2world[:3, 3])
  return turn


def write_video(root: str, video_id: str, fold: str, room_index: int) -> dict:
  room = synthetic.generate_room(SETTINGS, 'train', room_index)
  intrinsics = synthetic.camera_intrinsics(HW)
  folder = os.path.join(root, fold, video_id)
  frames_dir = os.path.join(folder, f'{video_id}_frames')
  for sub in ('lowres_wide', 'lowres_depth', 'lowres_wide_intrinsics'):
    os.makedirs(os.path.join(frames_dir, sub), exist_ok=True)
  picks = np.linspace(0, len(room.cam2world) - 1, FRAMES + 1).astype(int)
  to_arkit = arkit_from_room(room.cam2world[picks[0]])
  rng = np.random.default_rng(int(video_id))
  lines, names = [], []
  for k, index in enumerate(picks):
    stamp = 3000.0 + 0.1 * index + rng.uniform(0, 1e-6)
    world2cam = np.linalg.inv(to_arkit @ room.cam2world[index])
    rvec, _ = cv2.Rodrigues(world2cam[:3, :3])
    lines.append(f'{stamp:.8f} ' + ' '.join(f'{v:.10f}' for v in rvec.ravel()) + ' '
                 + ' '.join(f'{v:.10f}' for v in world2cam[:3, 3]))
    # The last pick is written as a frame without a pose: 50 ms after it (and its pose line is left out).
    frame_stamp = round(stamp + (0.05 if k == FRAMES else rng.uniform(-0.003, 0.003)), 3)
    name = f'{video_id}_{frame_stamp:.3f}'
    rgb, depth, _ = synthetic.render_view(room, room.cam2world[index], intrinsics, HW)
    cv2.imwrite(os.path.join(frames_dir, 'lowres_wide', name + '.png'), rgb[..., ::-1])
    cv2.imwrite(os.path.join(frames_dir, 'lowres_depth', name + '.png'),
                np.clip(np.round(depth * 1000), 0, 65535).astype(np.uint16))
    pincam_stamp = frame_stamp + (0.001 if k == 1 else 0.0)
    with open(os.path.join(frames_dir, 'lowres_wide_intrinsics', f'{video_id}_{pincam_stamp:.3f}.pincam'), 'w') as f:
      f.write(f'{HW[1]} {HW[0]} {intrinsics[0, 0]} {intrinsics[1, 1]} {intrinsics[0, 2]} {intrinsics[1, 2]}\n')
    names.append(name)
  with open(os.path.join(frames_dir, 'lowres_wide.traj'), 'w') as f:
    f.write('\n'.join(lines[:FRAMES]) + '\n')

  items = []
  for k, (box, yaw, cls) in enumerate(zip(room.boxes, room.object_yaws(), room.object_classes)):
    centre = to_arkit[:3, :3] @ box[:3] + to_arkit[:3, 3]
    turn = yaw + PHI
    axes = np.array([[np.cos(turn), np.sin(turn), 0.0], [-np.sin(turn), np.cos(turn), 0.0], [0.0, 0.0, 1.0]])
    lengths = np.asarray(box[3:6], np.float64)
    if k == 0:                      # the vertical axis first: the reader must find it
      axes, lengths = axes[[2, 0, 1]], lengths[[2, 0, 1]]
    obb = {'centroid': centre.tolist(), 'axesLengths': lengths.tolist(), 'normalizedAxes': axes.ravel().tolist()}
    items.append({'uid': f'{video_id}-{k}', 'label': LABELS[cls], 'segments': {'obbAligned': obb, 'obb': obb}})
  items.append({'uid': f'{video_id}-plant', 'label': 'plant', 'segments': {'obbAligned': {
      'centroid': [0.0, 0.0, 0.0], 'axesLengths': [0.3, 0.3, 0.8], 'normalizedAxes': np.eye(3).ravel().tolist()}}})
  with open(os.path.join(folder, f'{video_id}_3dod_annotation.json'), 'w') as f:
    json.dump({'data': items, 'stats': {}, 'comment': 'generated', 'confirm': [], 'skipped': []}, f)
  return {'video_id': video_id, 'frames': names}


def write_fixture(root: str) -> None:
  os.makedirs(root, exist_ok=True)
  for video_id, fold, index in VIDEOS:
    write_video(root, video_id, fold, index)
  with open(os.path.join(root, '3dod_train_val_splits.csv'), 'w') as f:
    f.write('video_id,visit_id,fold\n' + ''.join(f'{v},{420000 + i},{fold}\n'
                                                  for i, (v, fold, _) in enumerate(VIDEOS)))


def main():
  # argparse, not absl flags: the tests import this module beside modules that define absl flags.
  parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
  parser.add_argument('--out', default='tests/data/arkitscenes_mini', help='Where to write the fixture.')
  write_fixture(parser.parse_args().out)


if __name__ == '__main__':
  main()
