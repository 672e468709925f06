"""`Predictor` and one-file weights on the tiny synthetic rooms: detections and rendered views on arrays in memory
equal those of the evaluation path on the same frames (which reads them from the files itself), a weights file
round-trips and is refused when it does not fit its config, bad arrays are refused by name, and
`python -m nerfdet_jax.export` + `eval.py --ckpt=FILE` run as a user runs them."""

import json
import os
import subprocess
import sys

import cv2
import jax
import numpy as np
import pytest

from nerfdet_jax import capture
from nerfdet_jax import checkpoint as ckpt_lib
from nerfdet_jax import config_utils
from nerfdet_jax import errors
from nerfdet_jax import eval_lib
from nerfdet_jax import export
from nerfdet_jax import novel_views
from nerfdet_jax import sharding
from nerfdet_jax import train_lib
from nerfdet_jax.data import builders
from tests import helpers
import nerfdet_jax

REPO = config_utils.REPO_ROOT
SCENE = 'val_0000'


def _config(base, **overrides):
  return config_utils.load_config('configs/synthetic.py:tiny', {
      'data.root': str(base / 'rooms'), 'data.data_dir': str(base / 'tfds'), **overrides})


@pytest.fixture(scope='module')
def run(tmp_path_factory):
  """A run folder holding an untrained model (classification bias raised so that it predicts boxes)."""
  base = tmp_path_factory.mktemp('predictor')
  config = _config(base)
  builders.ensure_prepared(config.data, progress=False)
  model = train_lib.create_model(config)
  variables = jax.device_get(train_lib.init_variables(config, model))
  variables['params']['head']['cls_conv']['bias'] = variables['params']['head']['cls_conv']['bias'] + 4.0
  workdir = base / 'run'
  helpers.write_run(workdir, config, variables, step=5)
  return dict(base=base, config=config, model=model, variables=variables, workdir=workdir,
              folder=base / 'rooms' / 'posed_images' / SCENE)


def _frames(folder, names):
  """RGB uint8 frames, the shared full-size intrinsics and the poses of frames `names`, read here with OpenCV."""
  images = np.stack([cv2.imread(str(folder / f'{n}.jpg'), cv2.IMREAD_COLOR)[..., ::-1] for n in names])
  intrinsics = np.loadtxt(folder / 'intrinsic.txt')[:3, :3]
  poses = np.stack([np.loadtxt(folder / f'{n}.txt') for n in names])
  return images, intrinsics, poses


@pytest.fixture(scope='module')
def reference(run):
  """The evaluation path on the capture folder: its batch, detections and rendered held-out view."""
  config, model = run['config'], run['model']
  batch, info = capture.make_capture_batch(config, str(run['folder']))
  mesh = sharding.make_mesh(jax.local_devices()[:1])
  variables = jax.device_put(run['variables'], sharding.replicated(mesh))
  dets = jax.device_get(eval_lib.make_predict_fn(config, model, mesh)(variables, sharding.device_batch(batch, mesh)))
  keep = np.asarray(dets['valid'][0], bool)
  view = jax.device_get(novel_views.make_render_fn(config, model)(variables, jax.tree.map(np.asarray, {
      k: v for k, v in batch.items() if k != 'scene_id'}), 0))
  return dict(info=info, boxes=np.asarray(dets['boxes'][0])[keep], scores=np.asarray(dets['scores'][0])[keep],
              labels=np.asarray(dets['labels'][0])[keep], view=view)


def _assert_same_detections(found, reference):
  assert len(found.scores) == len(reference['scores']) > 0
  order = np.argsort(-reference['scores'], kind='stable')
  np.testing.assert_allclose(found.scores, reference['scores'][order], rtol=1e-5, atol=1e-6)
  np.testing.assert_allclose(found.boxes, reference['boxes'][order], rtol=1e-5, atol=1e-5)
  np.testing.assert_array_equal(found.labels, reference['labels'][order])


def test_predict_and_render_equal_the_evaluation_path(run, reference):
  info = reference['info']
  predictor = nerfdet_jax.Predictor.from_checkpoint(str(run['workdir']))
  assert predictor.step == 5 and predictor.source.endswith(os.path.join('checkpoints', '5', 'state'))
  images, intrinsics, poses = _frames(run['folder'], info['source_frames'])
  found = predictor.predict(images, intrinsics, poses, grid_center=info['origin'])
  _assert_same_detections(found, reference)
  assert found.names == tuple(run['config'].data.class_names[int(l)] for l in found.labels)
  assert np.all(np.diff(found.scores) <= 0)
  # The per-frame form of the intrinsics gives the same.
  again = predictor.predict(images, np.broadcast_to(intrinsics, (len(images), 3, 3)), poses,
                            grid_center=info['origin'])
  np.testing.assert_array_equal(again.scores, found.scores)

  target = _frames(run['folder'], info['target_frames'])
  view = predictor.render(images, intrinsics, poses, target[1], target[2][0], grid_center=info['origin'])
  margin = run['config'].nerf.margin               # rendered inside the margin the training rays keep off
  assert view['rgb'].shape == tuple(np.asarray(run['config'].data.image_size) - 2 * margin) + (3,)
  for key in ('rgb', 'depth', 'opacity'):
    np.testing.assert_allclose(view[key], reference['view'][key], rtol=1e-4, atol=1e-5, err_msg=key)
  np.testing.assert_array_equal(view['valid'], reference['view']['valid'])
  assert view['valid'].any()


def test_predict_refuses_bad_arrays_by_name(run, reference):
  predictor = nerfdet_jax.Predictor(run['config'], run['variables'])
  images, intrinsics, poses = _frames(run['folder'], reference['info']['source_frames'])
  with pytest.raises(errors.InputError, match='dtype float32; pass uint8'):
    predictor.predict(images.astype(np.float32) / 255, intrinsics, poses)
  with pytest.raises(errors.InputError, match=r'cam2world of shape \(3, 4, 4\) for 4 frames'):
    predictor.predict(images, intrinsics, poses[:3])
  halved = intrinsics.copy()
  halved[:2] *= 0.5                                   # intrinsics of frames half the size
  with pytest.raises(capture.CaptureError, match='another resolution'):
    predictor.predict(images, halved, poses)
  millimetres = poses.copy()
  millimetres[:, :3, 3] *= 1000
  with pytest.raises(capture.CaptureError, match='millimetres'):
    predictor.predict(images, intrinsics, millimetres)
  with pytest.raises(errors.InputError, match='grid_center'):
    predictor.predict(images, intrinsics, poses, grid_center=(0.0, 1.0))


def test_weights_file_round_trip_and_refusal(run, reference, tmp_path):
  path, step = export.export_checkpoint(str(run['workdir']), str(tmp_path / 'model.safetensors'))
  assert step == 5
  umask = os.umask(0)
  os.umask(umask)
  assert os.stat(path).st_mode & 0o777 == 0o666 & ~umask          # as any file the user writes
  config, variables, step = export.read_weights(path)
  assert step == 5 and ckpt_lib.config_hash(config) == ckpt_lib.config_hash(run['config'])
  for a, b in zip(jax.tree.leaves(variables), jax.tree.leaves(run['variables'])):
    np.testing.assert_array_equal(a, b)
  assert jax.tree.structure(variables) == jax.tree.structure(
      {k: run['variables'][k] for k in ('params', 'batch_stats')})
  info = reference['info']
  images, intrinsics, poses = _frames(run['folder'], info['source_frames'])
  _assert_same_detections(nerfdet_jax.Predictor.from_checkpoint(path).predict(images, intrinsics, poses,
                                                                  grid_center=info['origin']), reference)
  with pytest.raises(errors.OutputExistsError, match='--overwrite'):
    export.export_checkpoint(str(run['workdir']), path)
  # A file whose config builds another model (a narrower neck) is refused with the arrays that differ.
  narrow = _config(run['base'], **{'model.neck_channels': 8})
  bad = export.write_weights(str(tmp_path / 'narrow.safetensors'), narrow, run['variables'], 5)
  with pytest.raises(ckpt_lib.IncompatibleCheckpointError,
                     match=r'neck/out_block_0/norm/mean: \(16,\) in the file, \(8,\) in the model'):
    export.read_weights(bad)
  # A config given beside the file must match its model.
  with pytest.raises(ckpt_lib.IncompatibleCheckpointError, match='model.neck_channels'):
    export.read_weights(path, narrow)
  assert sorted(os.listdir(tmp_path)) == ['model.safetensors', 'narrow.safetensors']   # no temporary left


def test_export_and_eval_from_the_file_as_a_user(run, tmp_path):
  env = helpers.subprocess_env()
  out = tmp_path / 'model.safetensors'
  exported = subprocess.run([sys.executable, '-m', 'nerfdet_jax.export', f'--ckpt={run["workdir"]}', f'--out={out}'],
                            cwd=REPO, env=env, capture_output=True, text=True, timeout=600)
  assert exported.returncode == 0, exported.stderr[-3000:]
  assert f'Wrote {out} (step 5' in exported.stdout
  evaluated = subprocess.run([sys.executable, os.path.join(REPO, 'eval.py'), f'--ckpt={out}'], cwd=REPO, env=env,
                             capture_output=True, text=True, timeout=600)
  assert evaluated.returncode == 0, evaluated.stderr[-3000:]
  results = json.loads((tmp_path / 'eval' / '5' / 'results.json').read_text())
  assert results['provenance']['checkpoint'] == str(out) and results['num_scenes'] == 2
  assert 'mAP_0.25' in results
  again = subprocess.run([sys.executable, '-m', 'nerfdet_jax.export', f'--ckpt={run["workdir"]}', f'--out={out}'],
                         cwd=REPO, env=env, capture_output=True, text=True, timeout=600)
  assert again.returncode == 2 and again.stderr.strip().endswith('another --out.'), again.stderr[-2000:]
