"""Pictures and exports: the drawing pieces on hand-made scenes (pixels computed independently), then
`eval.py --visualize --nvs`, `eval.py --scene=DIR` and the TensorBoard overlay of training's evaluation, on the tiny
synthetic rooms and on the real ScanNet sample, with a model initialised without training (its classification
bias raised, so that it predicts boxes) and the files they write checked."""

import json
import os
import shutil
import subprocess
import sys

import cv2
import jax
import numpy as np
import pytest
from tensorboard.backend.event_processing import event_accumulator

from nerfdet_jax import checkpoint as ckpt_lib
from nerfdet_jax import config_defaults
from nerfdet_jax import config_utils
from nerfdet_jax import eval_lib
from nerfdet_jax import pictures
from nerfdet_jax import sharding
from nerfdet_jax import train_lib
from nerfdet_jax import visualize
from nerfdet_jax.data import builders
from nerfdet_jax.data import pipeline
from tests import helpers

REPO = config_utils.REPO_ROOT
REAL_SCENE = 'scene0000_00'
WHITE = [255, 255, 255]


# ----------------------------------------------------------------------------------------------- drawing pieces

def _rgb(path):
  image = cv2.imread(str(path), cv2.IMREAD_COLOR)
  assert image is not None, path
  return image[..., ::-1]


def _corner_pixels(boxes, world2cam, intrinsics, hw, near=0.1):
  """(box, corner, (u, v)) of every box corner in front of the camera that projects inside the image, by hand."""
  out = []
  for b, box in enumerate(boxes):
    for c, corner in enumerate(visualize.box_corners(np.asarray(box)[None])[0]):
      cam = world2cam[:3, :3] @ corner + world2cam[:3, 3]
      if cam[2] < near:
        continue
      u, v = cam[0] / cam[2] * intrinsics[0, 0] + cam[1] / cam[2] * intrinsics[0, 1] + intrinsics[0, 2], \
          cam[1] / cam[2] * intrinsics[1, 1] + intrinsics[1, 2]
      if 0 <= round(u) < hw[1] and 0 <= round(v) < hw[0]:
        out.append((b, c, (int(round(u)), int(round(v)))))
  return out


def test_upscale_view_keeps_projections_on_their_pixels():
  image = np.random.default_rng(0).integers(0, 255, (10, 16, 3), dtype=np.uint8)
  intrinsics = np.array([[12.0, 0.0, 7.5], [0.0, 12.0, 4.5], [0.0, 0.0, 1.0]])
  big, big_k = visualize.upscale_view(image, intrinsics, min_width=320)
  assert big.shape == (200, 320, 3)                          # factor ceil(320 / 16) = 20
  point = np.array([0.3, -0.1, 2.0])
  u, v = point[:2] / point[2] * 12.0 + [7.5, 4.5]
  big_u, big_v = (big_k @ (point / point[2]))[:2]
  np.testing.assert_allclose([big_u, big_v], [20 * u + 9.5, 20 * v + 9.5])
  np.testing.assert_array_equal(big[int(round(big_v)), int(round(big_u))], image[int(round(v)), int(round(u))])
  same, same_k = visualize.upscale_view(big, big_k, min_width=320)
  assert same is big and np.all(same_k == big_k)


def test_draw_detections_puts_ground_truth_on_top_in_white():
  k = np.array([[100.0, 0.0, 50.0], [0.0, 100.0, 40.0], [0.0, 0.0, 1.0]])
  gt = np.array([[0.0, 0.0, 3.0, 1.0, 0.8, 0.6]])
  pred = np.array([[0.0, 0.0, 3.0, 1.0, 0.8, 0.6], [0.2, 0.1, 4.0, 0.4, 0.4, 0.4]])
  image = np.zeros((80, 100, 3), np.uint8)
  drawn = visualize.draw_detections(image, np.eye(4), k, pred, np.array([2, 3]), np.array([0.9, 0.5]), gt,
                                    class_names=[f'c{i}' for i in range(5)])
  alone = visualize.draw_detections(image, np.eye(4), k, pred, np.array([2, 3]), np.array([0.9, 0.5]))
  corners = _corner_pixels(gt, np.eye(4), k, (80, 100))
  assert len(corners) == 8
  for _, _, (u, v) in corners:
    np.testing.assert_array_equal(drawn[v, u], WHITE)         # over the identical prediction ...
    np.testing.assert_array_equal(alone[v, u], visualize.PALETTE[2])   # ... which is there without it
  for _, _, (u, v) in _corner_pixels(pred[1:], np.eye(4), k, (80, 100)):
    np.testing.assert_array_equal(drawn[v, u], visualize.PALETTE[3])


def test_bird_eye_view_places_boxes_cameras_and_points_on_their_pixels():
  cam2world = np.eye(4)[None].repeat(2, 0)
  cam2world[:, :3, :3] = [[1, 0, 0], [0, 0, 1], [0, -1, 0]]   # level cameras looking along +y
  cam2world[:, :3, 3] = [[-1.0, -2.0, 1.4], [1.5, -2.5, 1.3]]
  pred = np.array([[0.5, 1.0, 0.5, 1.0, 0.6, 1.0]])
  gt = np.array([[-1.5, 1.5, 0.4, 0.8, 0.8, 0.8], [0.5, 1.0, 0.5, 1.0, 0.6, 1.0]])
  points = np.array([[2.5, 0.0, 0.2], [-2.0, 2.2, 1.0]])
  image, frame = visualize.bird_eye_view(cam2world, (-3.2, -3.2, -1.1), (3.2, 3.2, 2.1), pred, np.array([4]),
                                         np.array([0.8]), gt, [f'c{i}' for i in range(5)], points=points,
                                         point_colors=np.array([[200, 0, 0], [0, 200, 0]]), size=400)
  # The grid (6.4 m) plus 0.4 m margins spans the picture: 400 / 7.2 pixels per metre.
  assert frame.pixels_per_metre == pytest.approx(400 / 7.2)
  assert image.shape == (401, 401, 3)
  ppm = 400 / 7.2
  to_pixel = lambda x, y: (int(round((x + 3.6) * ppm)), int(round((3.6 - y) * ppm)))
  np.testing.assert_array_equal(frame.to_pixel(np.array([1.0, 2.0])), [(1.0 + 3.6) * ppm, (3.6 - 2.0) * ppm])
  # Ground truth on top: the corners of the first box, and of the second (drawn over the prediction).
  for x, y in ((-1.9, 1.1), (-1.1, 1.9), (0.0, 0.7), (1.0, 1.3)):
    u, v = to_pixel(x, y)
    np.testing.assert_array_equal(image[v, u], WHITE, err_msg=str((x, y)))
  # The prediction's edge midpoint (not a corner: the white lies over its 1 px core, its 2 px side shows).
  u, v = to_pixel(0.5, 0.7)
  assert any(np.array_equal(image[v + dv, u], visualize.PALETTE[4]) for dv in (-1, 1))
  for x, y in cam2world[:, :2, 3]:
    u, v = to_pixel(x, y)
    np.testing.assert_array_equal(image[v, u], (250, 210, 40))
  for (x, y, _), color in zip(points, ([200, 0, 0], [0, 200, 0])):
    u, v = to_pixel(x, y)
    np.testing.assert_array_equal(image[v, u], (0.85 * np.array(color) + 0.15 * 24).astype(np.uint8))


def _read_ply(path):
  """An independent ASCII PLY reader: header comments, vertices [V, 3], vertex colours, edges [E, 2] + colours."""
  with open(path) as f:
    lines = f.read().splitlines()
  end = lines.index('end_header')
  header = lines[:end]
  assert header[:2] == ['ply', 'format ascii 1.0']
  counts = {line.split()[1]: int(line.split()[2]) for line in header if line.startswith('element')}
  comments = [line[len('comment '):] for line in header if line.startswith('comment')]
  body = [line.split() for line in lines[end + 1:]]
  assert len(body) == counts['vertex'] + counts['edge']
  vertices = np.array([[float(x) for x in row[:3]] for row in body[:counts['vertex']]]).reshape(-1, 3)
  vertex_colors = np.array([[int(x) for x in row[3:]] for row in body[:counts['vertex']]]).reshape(-1, 3)
  edges = np.array([[int(x) for x in row] for row in body[counts['vertex']:]]).reshape(-1, 5)
  return comments, vertices, vertex_colors, edges


def _ply_boxes(vertices, first, count):
  """Axis-aligned boxes (centre, size) back from their 8 corners."""
  corners = vertices[8 * first:8 * (first + count)].reshape(count, 8, 3)
  lo, hi = corners.min(1), corners.max(1)
  return np.concatenate([(lo + hi) / 2, hi - lo], axis=1)


def test_ply_holds_the_boxes_as_wireframes_and_the_points(tmp_path):
  pred = np.array([[1.0, 2.0, 0.5, 0.4, 0.6, 1.0], [-1.0, 0.0, 1.0, 2.0, 1.0, 0.5]])
  gt = np.array([[0.0, 0.0, 0.3, 1.0, 1.0, 0.6]])
  points = np.array([[0.1, 0.2, 0.3], [4.0, 5.0, 6.0], [7.5, -1.0, 0.0]])
  colors = np.array([[1, 2, 3], [4, 5, 6], [7, 8, 9]], np.uint8)
  path = tmp_path / 'boxes.ply'
  counts = visualize.write_boxes_ply(str(path), pred, np.array([3, 0]), np.array([0.9, 0.4]), gt,
                                     [f'c{i}' for i in range(4)], points, colors)
  assert counts == {'predictions': 2, 'ground_truth': 1, 'points': 3, 'vertices': 27, 'edges': 36}
  comments, vertices, vertex_colors, edges = _read_ply(path)
  assert 'prediction 0 label 3 class c3 score 0.90000' in comments and 'ground_truth 0' in comments
  np.testing.assert_allclose(_ply_boxes(vertices, 0, 2), pred, atol=1e-5)
  np.testing.assert_allclose(_ply_boxes(vertices, 2, 1), gt, atol=1e-5)
  np.testing.assert_allclose(vertices[24:], points, atol=1e-5)
  np.testing.assert_array_equal(vertex_colors[24:], colors)
  np.testing.assert_array_equal(vertex_colors[:8], np.tile(visualize.PALETTE[3], (8, 1)))
  np.testing.assert_array_equal(vertex_colors[16:24], np.tile(WHITE, (8, 1)))
  # Each box: 12 edges between its own corners, along one axis each, in its colour.
  for b, color in enumerate((visualize.PALETTE[3], visualize.PALETTE[0], WHITE)):
    own = edges[12 * b:12 * (b + 1)]
    assert np.all((own[:, :2] >= 8 * b) & (own[:, :2] < 8 * b + 8))
    steps = vertices[own[:, 0]] - vertices[own[:, 1]]
    assert np.all(np.count_nonzero(np.abs(steps) > 1e-9, axis=1) == 1)
    assert len({tuple(sorted(e)) for e in own[:, :2].tolist()}) == 12
    np.testing.assert_array_equal(own[:, 2:], np.tile(color, (12, 1)))


def test_depth_colours_scale_bar_and_nvs_layout():
  turbo = lambda value: cv2.applyColorMap(np.array([[value]], np.uint8), cv2.COLORMAP_TURBO)[0, 0, ::-1]
  depth = np.array([[0.0, 1.0, 2.0, 4.0, 9.0]])
  colors = visualize.colorize_depth(depth, 4.0)
  np.testing.assert_array_equal(colors[0, 0], [0, 0, 0])
  for column, value in ((1, 64), (2, 128), (3, 255), (4, 255)):
    np.testing.assert_array_equal(colors[0, column], turbo(value))
  masked = visualize.colorize_depth(depth, 4.0, valid=np.array([[True, True, False, True, True]]))
  np.testing.assert_array_equal(masked[0, 2], [0, 0, 0])
  assert visualize.nice_max_depth(np.array([0.0, 1.2, 3.3])) == 3.5
  # The bar's colour at a row is the colour of the depth that row stands for (top 14 -> max, bottom h - 6 -> 0).
  bar = visualize.depth_scale_bar(200, 5.0)
  for row in (14, 60, 150, 194):
    value = (194 - row) / 180 * 5.0
    np.testing.assert_array_equal(bar[row, 8], visualize.colorize_depth(np.array([[value + 1e-9]]), 5.0)[0, 0])
  pred = np.random.default_rng(0).uniform(0, 1, (30, 40, 3))
  gt = np.random.default_rng(1).uniform(0, 1, (30, 40, 3))
  panel = visualize.nvs_comparison(pred, gt, np.full((30, 40), 2.0), np.full((30, 40), 3.0), title='t')
  # factor ceil(240 / 30) = 8: panels 240 x 320, 4 panels with 4 px gaps, a 64 px bar, a 34 px header.
  assert panel.shape == (240 + 34, 4 * (320 + 4) + 64, 3)
  np.testing.assert_array_equal(panel[34:, :320], cv2.resize((pred * 255).round().astype(np.uint8), None, fx=8, fy=8,
                                                              interpolation=cv2.INTER_NEAREST))
  np.testing.assert_array_equal(panel[100, 2 * 324 + 10], visualize.colorize_depth(np.array([[2.0]]), 3.0)[0, 0])
  no_gt_depth = visualize.nvs_comparison(pred, gt, np.full((30, 40), 2.0), np.zeros((30, 40)))
  assert no_gt_depth.shape[1] == 3 * 324 + 64


def test_shown_predictions_and_old_run_configs():
  prediction = {'boxes': np.arange(18.0).reshape(3, 6), 'scores': np.array([0.5, 0.1, 0.3]),
                'labels': np.array([1, 2, 3])}
  shown = pictures.shown_predictions(prediction, 0.3)
  np.testing.assert_array_equal(shown['labels'], [1, 3])
  np.testing.assert_array_equal(shown['boxes'], prediction['boxes'][[0, 2]])
  config = config_utils.load_config('configs/synthetic.py:tiny')
  old = config.to_dict()
  del old['eval']['visualize_score_thr'], old['eval']['visualize_views']
  del old['nerf']['color_mode'], old['nerf']['density_activation'], old['model']['detector']
  import ml_collections  # pylint: disable=import-outside-toplevel
  filled = ckpt_lib.with_defaults(ml_collections.ConfigDict(old))
  assert filled.eval.visualize_score_thr == config.eval.visualize_score_thr and filled.eval.visualize_views == 3
  # A run saved before the NeRF options existed computed the original's field.
  assert (filled.nerf.color_mode, filled.nerf.density_activation, filled.model.detector) == ('mlp', 'relu', True)



def test_old_run_config_layout_is_migrated(tmp_path):
  """A config.json of an older version (runtime fields under train / data, head.n_classes) reads in today's
  layout, resumes without a difference, and an n_classes that contradicts the class names is refused."""
  import json  # pylint: disable=import-outside-toplevel
  config = config_utils.load_config('configs/synthetic.py:tiny')
  old = ckpt_lib.config_dict(config)
  runtime = old.pop('runtime')
  for name in ('cpu_devices', 'coordinator_address', 'num_processes', 'process_id', 'log_every',
               'checkpoint_every', 'keep_checkpoints'):
    old['train'][name] = runtime[name]
  old['data']['worker_count'], old['data']['worker_buffer_size'] = runtime['worker_count'], 5
  old['head']['n_classes'] = len(config.data.class_names)
  (tmp_path / 'config.json').write_text(json.dumps(old))
  migrated = ckpt_lib.read_config_dict(str(tmp_path))
  assert migrated['runtime'] == {**runtime, 'worker_buffer_size': 5}
  assert 'n_classes' not in migrated['head'] and 'cpu_devices' not in migrated['train']
  assert 'worker_count' not in migrated['data']
  ckpt_lib.check_resumable(str(tmp_path), config)          # the same run: nothing differs
  assert ckpt_lib.load_run_config(str(tmp_path)).runtime.worker_buffer_size == 5
  old['head']['n_classes'] = len(config.data.class_names) + 1
  (tmp_path / 'config.json').write_text(json.dumps(old))
  with pytest.raises(ckpt_lib.IncompatibleCheckpointError, match=r'head\.n_classes is \d+ but data\.class_names'):
    ckpt_lib.read_config_dict(str(tmp_path))


def test_a_config_given_for_a_run_saved_before_a_field_existed(tmp_path):
  """The saved fields that did not exist yet read as their base_config values: a config that keeps them there
  matches the run's model, one that sets another value is refused, naming the field."""
  import json  # pylint: disable=import-outside-toplevel
  config = config_utils.load_config('configs/synthetic.py:tiny')
  old = ckpt_lib.config_dict(config)
  del old['nerf']['contrast_radius'], old['nerf']['color_mode']
  (tmp_path / 'config.json').write_text(json.dumps(old))
  saved = ckpt_lib.read_config_dict(str(tmp_path))
  assert (saved['nerf']['contrast_radius'], saved['nerf']['color_mode']) == (0, 'mlp')   # the original's
  with pytest.raises(ckpt_lib.IncompatibleCheckpointError) as refused:
    ckpt_lib.check_same_model(saved, config, str(tmp_path))
  assert "nerf.color_mode: checkpoint has 'mlp', this run has 'residual'" in str(refused.value)
  assert 'contrast_radius' not in str(refused.value)
  ckpt_lib.check_same_model(saved, config_utils.load_config('configs/synthetic.py:tiny', {'nerf.color_mode': 'mlp'}),
                            str(tmp_path))


def test_a_config_that_differs_only_in_loss_weights_matches_the_model(tmp_path):
  """The loss-only NeRF fields (weights, the loss kind, the training rays) do not change what the weights compute:
  evaluating a :depth run with the default config is accepted; a field of the network is still refused."""
  saved = ckpt_lib.config_dict(config_utils.load_config('configs/synthetic.py:tiny,depth', {
      'nerf.depth_weight': 1.0, 'nerf.photometric_loss': 'l2', 'nerf.n_rays': 32, 'nerf.opacity_grad_scale': 1.0}))
  config = config_utils.load_config('configs/synthetic.py:tiny')
  assert saved['nerf']['depth_supervision'] and not config.nerf.depth_supervision
  ckpt_lib.check_same_model(saved, config, str(tmp_path))
  with pytest.raises(ckpt_lib.IncompatibleCheckpointError, match=r'nerf\.mlp_width: checkpoint has 32'):
    ckpt_lib.check_same_model(saved, config_utils.load_config('configs/synthetic.py:tiny', {'nerf.mlp_width': 16}),
                              str(tmp_path))


def test_resume_check_ignores_the_runtime_section(tmp_path):
  config = config_utils.load_config('configs/synthetic.py:tiny')
  ckpt_lib.write_config(str(tmp_path), config)
  (tmp_path / 'checkpoints' / '1').mkdir(parents=True)                 # the run has checkpointed
  changed = config_utils.load_config('configs/synthetic.py:tiny', {
      'runtime.cpu_devices': 1, 'runtime.worker_count': 3, 'runtime.log_every': 7, 'runtime.process_id': 0})
  ckpt_lib.check_resumable(str(tmp_path), changed)
  with pytest.raises(ckpt_lib.IncompatibleCheckpointError, match='optim.lr'):
    ckpt_lib.check_resumable(str(tmp_path), config_utils.load_config('configs/synthetic.py:tiny', {'optim.lr': 0.5}))


# ----------------------------------------------------------------------------------------------- the commands

def _config(base, **fields):
  # ScanNet's 18 classes for both workdirs (the synthetic ids map into them), so one model serves both.
  return config_utils.load_config('configs/synthetic.py:tiny', {
      'data.class_names': config_defaults.SCANNET_CLASSES, 'data.nyu40_ids': config_defaults.SCANNET_NYU40_IDS,
      'data.data_dir': str(base / 'tfds'), 'eval.visualize_score_thr': 0.0,
      **{key.replace('__', '.'): value for key, value in fields.items()}})


@pytest.fixture(scope='module')
def runs(tmp_path_factory, scannet_mini_root):
  base = tmp_path_factory.mktemp('outputs')
  synthetic = _config(base, data__root=str(base / 'rooms'))
  real = _config(base, data__name='scannet_multiview', data__root=str(scannet_mini_root), data__image_size=(120, 160),
                 data__eval_n_images=3, data__eval_target_views=0, data__max_boxes=32, data__use_depth=False,
                 data__val_split='train')
  builders.ensure_prepared(synthetic.data, progress=False)
  builders.prepare_scannet(str(scannet_mini_root), str(base / 'tfds'))
  model = train_lib.create_model(synthetic)
  variables = jax.device_get(train_lib.init_variables(synthetic, model))
  # Raise the classification bias: an untrained model then scores ~0.05 everywhere (above score_thr), so NMS
  # keeps head.max_outputs boxes.
  variables['params']['head']['cls_conv']['bias'] = variables['params']['head']['cls_conv']['bias'] + 4.0
  workdirs = {}
  for name, config in (('synthetic', synthetic), ('real', real)):
    workdir = base / name
    helpers.write_run(workdir, config, variables, step=0)
    workdirs[name] = workdir
  return dict(base=base, synthetic_config=synthetic, real_config=real, model=model, variables=variables,
              **workdirs)


def _eval(*flags, check=True):
  env = helpers.subprocess_env()
  result = subprocess.run([sys.executable, os.path.join(REPO, 'eval.py'), *flags], cwd=REPO, env=env,
                          capture_output=True, text=True, timeout=600)
  if check:
    assert result.returncode == 0, result.stderr[-4000:]
  return result


def _check_ply_against(path, prediction, gt_boxes):
  comments, vertices, _, edges = _read_ply(path)
  count = len(prediction['boxes'])
  assert comments[0].startswith(f'nerfdet_jax boxes: {count} predictions, then {len(gt_boxes)} ground truth')
  np.testing.assert_allclose(_ply_boxes(vertices, 0, count), np.asarray(prediction['boxes']).reshape(-1, 6),
                             atol=2e-5)
  np.testing.assert_allclose(_ply_boxes(vertices, count, len(gt_boxes)), np.asarray(gt_boxes).reshape(-1, 6),
                             atol=2e-5)
  assert len(edges) == 12 * (count + len(gt_boxes))
  return len(vertices) - 8 * (count + len(gt_boxes))


def _check_view_picture(path, boxes, world2cam, intrinsics, image_hw):
  """The picture has the upscaled size and every ground-truth corner in view is white at its own pixel."""
  picture = _rgb(path)
  height, width = image_hw
  factor = -(-320 // width)
  assert picture.shape == (factor * height, factor * width, 3)
  big_k = np.array([[factor, 0, (factor - 1) / 2], [0, factor, (factor - 1) / 2], [0, 0, 1]]) @ intrinsics
  corners = _corner_pixels(boxes, world2cam, big_k, picture.shape[:2])
  for _, _, (u, v) in corners:
    np.testing.assert_array_equal(picture[v, u], WHITE, err_msg=f'{path} ({u}, {v})')
  return len(corners)


@pytest.mark.slow
def test_eval_visualize_and_nvs_on_the_synthetic_rooms(runs):
  config, out = runs['synthetic_config'], runs['base'] / 'synthetic_eval'
  result = _eval(f'--ckpt={runs["synthetic"]}', '--visualize=1', '--nvs', '--max_scenes=1', f'--out={out}')
  assert 'Wrote pictures of 1 scene(s)' in result.stdout
  [prediction] = json.loads((out / 'predictions.json').read_text())
  scene = prediction['scene_id']
  assert len(prediction['boxes']) == config.head.max_outputs
  # The views of that scene, as the evaluation loader draws them (fixed per scene).
  batch = next(pipeline.make_loader(config, config.data.val_split, train=False, batch_size=1, process_index=0,
                                    process_count=1))
  assert str(batch['scene_id'][0]) == scene
  gt = batch['boxes'][0][batch['box_mask'][0]]
  assert len(gt) > 0
  folder = out / 'visualize'
  seen = 0
  for k in (0, 2, 3):                                        # 3 of the 4 sources, evenly spread
    seen += _check_view_picture(folder / f'{scene}_view{k}.png', gt, batch['world2cam'][0, k],
                                batch['intrinsics'][0, k], config.data.image_size)
  assert seen > 0
  assert sorted(os.listdir(folder)) == sorted([f'{scene}_view{k}.png' for k in (0, 2, 3)] +
                                              [f'{scene}_bev.png', f'{scene}_boxes.ply'])
  top = _rgb(folder / f'{scene}_bev.png')
  assert min(top.shape[:2]) > 200 and np.any(np.all(top == WHITE, axis=-1))
  points = _check_ply_against(folder / f'{scene}_boxes.ply', prediction, gt)
  assert points > 100                                        # the target view's depth, back-projected
  # NVS: the 28 x 44 crop (margin 10) upscaled 9x, 4 panels (the rooms have depth), the bar, the header.
  nvs = _rgb(out / 'nvs' / f'{scene}_view0.png')
  assert nvs.shape == (9 * 28 + 34, 4 * (9 * 44 + 4) + 64, 3)
  depth = cv2.imread(str(out / 'nvs' / f'{scene}_view0_depth.png'), cv2.IMREAD_UNCHANGED)
  assert depth.dtype == np.uint16 and depth.shape == (28, 88)
  assert json.loads((out / 'results.json').read_text())['nvs_psnr'] > 0


@pytest.mark.slow
def test_scene_capture_on_a_synthetic_folder(runs):
  config = runs['synthetic_config']
  folder = runs['base'] / 'my capture'
  shutil.copytree(os.path.join(config.data.root, 'posed_images', 'val_0001'), folder)
  out = runs['base'] / 'capture_out'
  result = _eval(f'--ckpt={runs["synthetic"]}', f'--scene={folder}', '--nvs', '--center_grid=cameras',
                 f'--out={out}')
  assert 'my capture: 50 detections' in result.stdout
  [prediction] = json.loads((out / 'predictions.json').read_text())
  summary = json.loads((out / 'capture.json').read_text())
  stems = sorted(f[:-4] for f in os.listdir(folder) if f.endswith('.jpg'))
  centres = np.stack([np.loadtxt(folder / f'{s}.txt')[:3, 3] for s in stems])
  np.testing.assert_allclose(prediction['origin'], [*centres[:, :2].mean(0), 0.5], atol=1e-4)
  assert summary['center_grid'] == 'cameras' and summary['num_frames'] == 8 and not summary['dataset_scene']
  assert sorted(summary['source_frames'] + summary['target_frames']) == [stems[i] for i in (0, 2, 4, 5, 7)]
  assert len(prediction['boxes']) == summary['num_detections'] == summary['num_shown'] == 50
  pictures = out / 'visualize'
  points = _check_ply_against(pictures / 'my capture_boxes.ply', prediction, np.zeros((0, 6)))
  assert points > 1000 and summary['num_points'] == points     # depth of the chosen frames
  for k in (0, 2, 3):
    assert _rgb(pictures / f'my capture_view{k}.png').shape == (240, 320, 3)
  assert summary['nvs'] and summary['nvs'][0]['psnr'] > 0
  assert _rgb(out / 'nvs' / 'my capture_view0.png').shape[0] == 9 * 28 + 34


@pytest.mark.slow
def test_real_scannet_sample_visualize_and_scene(runs, scannet_mini_root, tmp_path):
  config = runs['real_config']
  scene_dir = scannet_mini_root / 'posed_images' / REAL_SCENE
  align = np.load(scannet_mini_root / 'scannet_instance_data' / f'{REAL_SCENE}_axis_align_matrix.npy')
  bbox = np.load(scannet_mini_root / 'scannet_instance_data' / f'{REAL_SCENE}_aligned_bbox.npy')
  intrinsics = np.loadtxt(scene_dir / 'intrinsic.txt')[:3, :3] * np.array([[160 / 1296], [120 / 968], [1.0]])
  evaluated, captured = tmp_path / 'eval', tmp_path / 'capture'
  _eval(f'--ckpt={runs["real"]}', '--split=train', '--visualize=1', f'--out={evaluated}')
  result = _eval(f'--ckpt={runs["real"]}', f'--scene={scene_dir}', f'--out={captured}')
  assert f'{REAL_SCENE}: 50 detections' in result.stdout
  for out in (evaluated, captured):
    [prediction] = json.loads((out / 'predictions.json').read_text())
    assert prediction['scene_id'] == REAL_SCENE
    seen = 0
    for k, stem in enumerate(('00000', '00011', '00102')):
      world2cam = np.linalg.inv(align @ np.loadtxt(scene_dir / f'{stem}.txt'))
      seen += _check_view_picture(out / 'visualize' / f'{REAL_SCENE}_view{k}.png', bbox[:, :6], world2cam,
                                  intrinsics, config.data.image_size)
    assert seen >= 10, seen
    assert _check_ply_against(out / 'visualize' / f'{REAL_SCENE}_boxes.ply', prediction, bbox[:, :6]) == 0
  # The same frames and model give the same detections by both roads.
  first, second = (json.loads((o / 'predictions.json').read_text())[0] for o in (evaluated, captured))
  np.testing.assert_allclose(first['boxes'], second['boxes'], atol=1e-4)
  # A capture with fewer frames than the config's views fails with the message, not a traceback.
  few = tmp_path / 'two_frames'
  os.makedirs(few)
  for name in ('00000.jpg', '00000.txt', '00011.jpg', '00011.txt', 'intrinsic.txt'):
    shutil.copy(scene_dir / name, few)
  refused = _eval(f'--ckpt={runs["real"]}', f'--scene={few}', check=False)
  assert refused.returncode == 2 and 'has 2 usable frames, fewer than the 3 views' in refused.stderr
  assert 'Traceback' not in refused.stderr
  assert 'Traceback' not in refused.stderr


def test_training_evaluation_logs_the_box_overlay(runs, tmp_path):
  config, model = runs['synthetic_config'], runs['model']
  mesh = sharding.make_mesh()
  variables = jax.device_put(runs['variables'], sharding.replicated(mesh))
  logger = train_lib.MetricLogger(str(tmp_path))
  _, predictions = eval_lib.evaluate(config, model, variables, mesh, max_scenes=1, logger=logger, step=7)
  logger.close()
  [events] = [f for f in os.listdir(tmp_path) if f.startswith('events.out.tfevents')]
  acc = event_accumulator.EventAccumulator(str(tmp_path / events), size_guidance={'images': 0, 'histograms': 0})
  acc.Reload()
  # The histograms of the evaluation: the observed voxels' opacity and the detections' scores, at the step.
  [opacity] = acc.Histograms('val/opacity')
  first = next(iter(pipeline.make_loader(config, 'validation', train=False)))
  # Jitted: only the geometry is needed for the count, the rest is compiled away (op by op it runs the model).
  count = jax.jit(lambda v, b: runs['model'].apply(v, b, train=False, render=False)['count'])(
      runs['variables'], {k: v[:1] for k, v in first.items() if k != 'scene_id'})
  observed = int(np.sum(np.asarray(count) > 0))
  assert opacity.step == 7 and opacity.histogram_value.num == observed > 0
  assert 0.0 <= opacity.histogram_value.min < opacity.histogram_value.max <= 1.0
  [scores] = acc.Histograms('val/scores')
  assert scores.step == 7 and scores.histogram_value.num == len(predictions[0]['scores']) > 0
  [image] = acc.Images('val/boxes')
  assert image.step == 7 and (image.height, image.width) == (240, 3 * 320 + 2 * 4)
  decoded = cv2.imdecode(np.frombuffer(image.encoded_image_string, np.uint8), cv2.IMREAD_COLOR)[..., ::-1]
  # The views as evaluate drew them: ground truth white, predictions in the palette.
  assert np.any(np.all(decoded == WHITE, axis=-1))
  palette = np.array(visualize.PALETTE)
  assert np.any(np.all(decoded[..., None, :] == palette[None, None], axis=-1))


@pytest.mark.slow
def test_oriented_model_visualize_and_scene_on_an_arkitscenes_video(tmp_path):
  """An ARKitScenes-config model (oriented head): `eval.py --visualize` on the prepared fixture and `--scene` on one
  of its videos give [K, 7] boxes, drawn as turned wireframes in the PLY (its vertices are `box_corners` of the
  yawed boxes) and the pictures; both roads detect alike."""
  fixture = os.path.join(REPO, 'tests', 'data', 'arkitscenes_mini')
  config = config_utils.load_config('configs/arkitscenes.py', {
      'data.data_dir': str(tmp_path / 'tfds'), 'data.eval_n_images': 5, 'data.eval_target_views': 0,
      'data.train_n_images': 5, 'data.train_target_views': 1, 'runtime.worker_count': 0,
      'model.backbone.depth': 18, 'model.backbone.frozen_stages': -1, 'model.fpn_channels': 16,
      'model.neck_channels': 16, 'model.n_voxels': (16, 16, 8), 'model.voxel_size': (0.4, 0.4, 0.4),
      'nerf.feature_channels': 8, 'nerf.mlp_width': 32, 'nerf.color_width': 16, 'head.nms_pre': 100,
      'head.max_outputs': 30, 'eval.visualize_score_thr': 0.0, 'data.val_split': 'validation'})
  builders.prepare_arkitscenes(fixture, str(tmp_path / 'tfds'))
  model = train_lib.create_model(config)
  variables = jax.device_get(train_lib.init_variables(config, model))
  variables['params']['head']['cls_conv']['bias'] = variables['params']['head']['cls_conv']['bias'] + 4.0
  # Turned boxes out of the untrained head: its yaw channel's weights scaled up (the regression has no bias).
  kernel = np.array(variables['params']['head']['reg_conv']['kernel'])
  kernel[..., 6] *= 300.0
  variables['params']['head']['reg_conv']['kernel'] = kernel
  workdir = tmp_path / 'run'
  helpers.write_run(workdir, config, variables, step=0)
  evaluated, captured = tmp_path / 'eval', tmp_path / 'capture'
  _eval(f'--ckpt={workdir}', '--visualize=1', f'--out={evaluated}')
  # The validation video as a capture folder (jpg frames, camera-to-world poses, intrinsic.txt), for --scene.
  from nerfdet_jax.data import arkitscenes  # pylint: disable=import-outside-toplevel
  record = arkitscenes.read_video(os.path.join(fixture, 'Validation', '41000002'))
  folder = tmp_path / 'my arkit capture'
  os.makedirs(folder)
  for k, (frame, pose) in enumerate(zip(record.frames, record.cam2world)):
    image = cv2.imdecode(np.frombuffer(frame, np.uint8), cv2.IMREAD_COLOR)
    cv2.imwrite(str(folder / f'{k:05d}.jpg'), image, [cv2.IMWRITE_JPEG_QUALITY, 95])
    np.savetxt(folder / f'{k:05d}.txt', pose)
  intrinsic = np.eye(4)
  intrinsic[:3, :3] = record.intrinsics
  np.savetxt(folder / 'intrinsic.txt', intrinsic)
  result = _eval(f'--ckpt={workdir}', f'--scene={folder}', '--center_grid=cameras', f'--out={captured}')
  assert 'my arkit capture: 30 detections' in result.stdout
  for out in (evaluated, captured):
    [prediction] = json.loads((out / 'predictions.json').read_text())
    boxes = np.asarray(prediction['boxes'])
    assert boxes.shape == (30, 7) and np.std(boxes[:, 6]) > 0.05
    scene = prediction['scene_id']
    comments, vertices, _, edges = _read_ply(out / 'visualize' / f'{scene}_boxes.ply')
    count, gt_count = (int(w) for w in comments[0].split(': ')[1].split()[::3][:2])
    assert count == 30 and len(edges) == 12 * (count + gt_count)
    np.testing.assert_allclose(vertices[:8 * count].reshape(-1, 8, 3), visualize.box_corners(boxes), atol=2e-5)
    assert _rgb(out / 'visualize' / f'{scene}_bev.png').ndim == 3
  # The dataset road draws the video's ground truth, turned as well.
  _, vertices, _, _ = _read_ply(evaluated / 'visualize' / '41000002_boxes.ply')
  gt = np.concatenate([record.boxes, record.box_yaws[:, None]], 1)
  np.testing.assert_allclose(vertices[8 * 30:8 * (30 + len(gt))].reshape(-1, 8, 3), visualize.box_corners(gt),
                             atol=2e-5)
