"""The training step and its pieces on the tiny synthetic config: the schedule, the frozen parameters and the
backbone learning rate, the data-parallel step against the same scenes run one after the other, and the stop on a
non-finite loss."""

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest

from nerfdet_jax import config_utils
from nerfdet_jax import sharding
from nerfdet_jax import train_lib
from nerfdet_jax.data import builders
from nerfdet_jax.data import pipeline



def tiny_config(base, overrides=None):
  return config_utils.load_config('configs/synthetic.py:tiny', {
      'data.root': str(base / 'rooms'), 'data.data_dir': str(base / 'tfds'), **(overrides or {})})


@pytest.fixture(scope='module')
def base(tmp_path_factory):
  """A folder with the tiny rooms prepared (rooms/, tfds/), shared by the module's tests."""
  folder = tmp_path_factory.mktemp('train')
  builders.ensure_prepared(tiny_config(folder).data, progress=False)
  return folder


@pytest.fixture(scope='module')
def setup(base):
  # The synthetic configs train the backbone from scratch; these tests run the original's freezing (stage 1 and
  # every BatchNorm frozen, as in configs/scannet.py).
  config = tiny_config(base, {'model.backbone.frozen_stages': 1, 'model.backbone.norm_eval': True})
  mesh = sharding.make_mesh()
  assert mesh.size == 2, 'tests/conftest.py gives 2 CPU devices'
  model = train_lib.create_model(config)
  tx = train_lib.make_optimizer(config, train_lib.init_variables(config, model, abstract=True)['params'],
                                steps_per_epoch=10)
  state = train_lib.init_state(config, model, tx, mesh)
  step = train_lib.make_train_step(config, model, tx, mesh, donate=False)
  loader = pipeline.make_loader(config, 'train', train=True, batch_size=2, process_index=0, process_count=1)
  batch = next(loader)
  return dict(config=config, mesh=mesh, model=model, tx=tx, state=state, step=step, batch=batch,
              plain_config=tiny_config(base))


def test_lr_schedule_steps_at_epochs_8_and_11():
  config = config_utils.load_config('configs/scannet.py')
  schedule = train_lib.lr_schedule(config, steps_per_epoch=100)
  lrs = np.array([schedule(s) for s in (0, 799, 800, 1099, 1100, 1199)])
  np.testing.assert_allclose(lrs, [2e-4, 2e-4, 2e-5, 2e-5, 2e-6, 2e-6], rtol=1e-6)
  # 1,201 ScanNet scenes repeated 6 times on 4 devices: ceil(7206 / 4) steps per epoch.
  config.unlock()
  config.train.scenes_per_device = 1
  assert train_lib.steps_per_epoch(config, 1201) == -(-1201 * 6 // jax.device_count())


def test_param_labels_follow_the_original_freezing(setup):
  params = setup['state'].params
  labels = train_lib.param_labels(params, setup['config'])
  flat = {'/'.join(str(k.key) for k in path): v for path, v in jax.tree_util.tree_leaves_with_path(labels)}
  assert flat['backbone/conv1/kernel'] == 'frozen'
  assert flat['backbone/bn1/scale'] == 'frozen'
  assert flat['backbone/layer1_0/conv1/kernel'] == 'frozen'
  assert flat['backbone/layer2_0/conv1/kernel'] == 'backbone'
  assert flat['backbone/layer4_1/bn2/bias'] == 'frozen'        # every backbone BatchNorm
  assert all(v == 'default' for k, v in flat.items() if not k.startswith('backbone/'))
  assert {'neck', 'head', 'gmlp', 'mapping', 'fpn'} <= set(params)


def test_abstract_state_from_the_variables_is_the_traced_one(setup):
  """The restore target built from the model's abstract variables (what training does, tracing the model once)
  has the tree, shapes, dtypes and shardings of the one traced from the whole state's initialisation."""
  config, model, tx, mesh = setup['config'], setup['model'], setup['tx'], setup['mesh']
  traced = train_lib.abstract_state(config, model, tx, mesh)
  shapes = train_lib.init_variables(config, model, abstract=True)
  built = train_lib.abstract_state(config, model, tx, mesh, shapes)
  assert jax.tree.structure(built) == jax.tree.structure(traced)
  for a, b in zip(jax.tree.leaves(built), jax.tree.leaves(traced)):
    assert (a.shape, a.dtype, a.sharding) == (b.shape, b.dtype, b.sharding)
  real = setup['state']
  assert [(x.shape, x.dtype) for x in jax.tree.leaves(real)] == [(x.shape, x.dtype) for x in jax.tree.leaves(built)]


def test_frozen_parameters_unchanged_and_backbone_lr_scaled(setup):
  config, state = setup['config'], setup['state']
  batch = sharding.device_batch(setup['batch'], setup['mesh'])
  new, metrics = setup['step'](state, batch)
  new, metrics = setup['step'](new, batch)
  assert int(new.step) == 2 and np.isfinite(float(metrics['total']))
  labels = train_lib.param_labels(state.params, config)
  deltas = jax.tree.map(lambda a, b: float(jnp.max(jnp.abs(a - b))), new.params, state.params)
  by_label = {'frozen': [], 'backbone': [], 'default': []}
  for label, delta in zip(jax.tree.leaves(labels), jax.tree.leaves(deltas)):
    by_label[label].append(delta)
  lr = config.optim.lr
  assert max(by_label['frozen']) == 0.0
  # Adam moves a parameter by at most ~lr per step (plus weight decay): x0.1 in the backbone.
  assert 0 < max(by_label['backbone']) <= 2 * lr * config.optim.backbone_lr_mult * 1.01
  assert 2 * lr * config.optim.backbone_lr_mult * 1.5 < max(by_label['default']) <= 2 * lr * 1.01
  # Frozen backbone BatchNorm statistics stay; the 3D neck's are updated.
  same = jax.tree.map(lambda a, b: bool(jnp.all(a == b)), new.batch_stats['backbone'],
                      state.batch_stats['backbone'])
  assert all(jax.tree.leaves(same))
  moved = jax.tree.map(lambda a, b: bool(jnp.any(a != b)), new.batch_stats['neck'], state.batch_stats['neck'])
  assert all(jax.tree.leaves(moved))


def test_sharded_step_equals_the_scenes_one_after_the_other(setup):
  """2 devices x 1 scene == each scene alone (with its device's rng), gradients averaged, then one update.

  The positive count of the head losses is averaged across devices (as the original's all-reduce), so the two
  scenes are built with the same boxes, origin and cameras (the same positives) but different pixels. The step
  is run with plain SGD (lr 1) so that the update IS the averaged gradient: Adam's first step (~lr * sign(g))
  would hide gradient errors and amplify rounding.

  It runs the synthetic config's own BatchNorm (batch statistics, nothing frozen): with the original's frozen
  statistics at initialisation (mean 0, variance 1) nothing normalises the random network's activations, and the
  float32 rounding of two differently compiled programs (Winograd convolutions on CPU) flips enough ReLUs to move
  deep backbone gradients by ~2%, which would hide nothing but blur the check.
  """
  config, mesh = setup['plain_config'], setup['mesh']
  model = train_lib.create_model(config)
  host = {k: v.copy() for k, v in setup['batch'].items()}
  for key in ('intrinsics', 'world2cam', 'target_intrinsics', 'target_world2cam', 'target_depth', 'origin',
              'boxes', 'labels', 'box_mask'):
    host[key][1] = host[key][0]
  host['images'][1] = 255 - host['images'][0]
  host['target_images'][1] = host['target_images'][0][..., ::-1]
  sgd = optax.sgd(1.0)
  state = train_lib.init_state(config, model, sgd, mesh)
  step = train_lib.make_train_step(config, model, sgd, mesh, donate=False)
  new, metrics = step(state, sharding.device_batch(host, mesh))

  arrays = {k: jnp.asarray(v) for k, v in host.items() if k != 'scene_id'}
  loss_and_grads = jax.jit(lambda p, b, k: train_lib.loss_and_grads(config, model, p, state.batch_stats, b, k))
  per_scene = [loss_and_grads(state.params, jax.tree.map(lambda x: x[s:s + 1], arrays),
                              train_lib.step_key(state, config, s)) for s in range(2)]
  mean = lambda i: jax.tree.map(lambda a, b: (a + b) / 2, per_scene[0][i], per_scene[1][i])
  terms, grads, stats = mean(0), mean(1), mean(2)

  assert float(per_scene[0][0]['n_pos']) == float(per_scene[1][0]['n_pos']) > 0
  assert abs(float(per_scene[0][0]['total']) - float(per_scene[1][0]['total'])) > 1e-3   # different scenes
  for name in ('total', 'cls', 'centerness', 'bbox', 'photometric'):
    np.testing.assert_allclose(metrics[name], terms[name], rtol=1e-5, err_msg=name)
  np.testing.assert_allclose(metrics['grad_norm'], optax.tree.norm(grads), rtol=1e-4)
  # Per parameter: relative error of the update against the averaged gradient (float32 rounding of two
  # differently compiled programs: ~1e-5; summing instead of averaging, or one device's gradient alone, is ~1).
  # Gradients that nearly cancel (a BatchNorm bias before another BatchNorm) get an absolute floor.
  update = jax.tree.map(lambda a, b: a - b, new.params, state.params)
  floor = 1e-5 * float(optax.tree.norm(grads))
  for (path, got), want in zip(jax.tree_util.tree_leaves_with_path(update), jax.tree.leaves(grads)):
    error, size = float(jnp.linalg.norm(got + want)), float(jnp.linalg.norm(want))
    assert error < 1e-3 * size + floor, (jax.tree_util.keystr(path), error, size)
  for got, want in zip(jax.tree.leaves(new.batch_stats), jax.tree.leaves(stats)):
    np.testing.assert_allclose(got, want, atol=1e-5, rtol=1e-5)


def test_non_finite_step_keeps_the_state(setup):
  # A NaN classification bias makes every focal term NaN (the inputs themselves are masked robustly).
  state = setup['state']
  params = jax.tree_util.tree_map_with_path(
      lambda path, x: x * jnp.nan if 'cls_conv' in jax.tree_util.keystr(path) else x, state.params)
  state = state.replace(params=params)
  new, metrics = setup['step'](state, sharding.device_batch(setup['batch'], setup['mesh']))
  assert not np.isfinite(float(metrics['total']))
  assert int(new.step) == int(state.step) + 1
  for got, want in zip(jax.tree.leaves((new.params, new.batch_stats, new.opt_state)),
                       jax.tree.leaves((state.params, state.batch_stats, state.opt_state))):
    np.testing.assert_array_equal(got, want)


def test_training_stops_on_a_non_finite_loss(base, tmp_path):
  config = tiny_config(base, {'optim.lr': 1e38, 'train.num_steps': 4, 'runtime.log_every': 1,
                              'runtime.checkpoint_every': 1})
  with pytest.raises(train_lib.NonFiniteLossError) as error:
    train_lib.train_and_evaluate(config, str(tmp_path / 'run'))
  message = str(error.value)
  assert 'step 2' in message and 'cls=' in message and 'bbox=' in message
  assert str(tmp_path / 'run' / 'checkpoints' / '1') in message


def test_best_checkpoint_keeps_the_highest_map(tmp_path):
  """save_best replaces the best checkpoint only on a higher mAP@0.25, and the best value survives a reopening
  (read through orbax's public metrics)."""
  from nerfdet_jax import checkpoint as ckpt_lib  # pylint: disable=g-import-not-at-top
  state = {'w': jnp.arange(3.0)}
  runs = ckpt_lib.RunCheckpoints(str(tmp_path), keep=2)
  assert runs.best_metric() is None
  assert [runs.save_best(step, state, {ckpt_lib.BEST_METRIC: value})
          for step, value in ((1, 0.3), (2, 0.2), (3, 0.5), (4, 0.5))] == [True, False, True, False]
  assert runs.best_metric() == 0.5 and runs.best.best_step() == 3
  runs.close()
  reopened = ckpt_lib.RunCheckpoints(str(tmp_path), keep=2)
  assert reopened.best_metric() == 0.5
  reopened.close()


def test_evaluation_folders_and_the_config_hash(tmp_path):
  """One layout for evaluations (training's and eval.py's), and a config hash that follows the settings that
  change results: the same for the same settings in another key order or another runtime section, another for a
  changed model field."""
  from nerfdet_jax import checkpoint as ckpt_lib  # pylint: disable=import-outside-toplevel
  from nerfdet_jax import eval_lib  # pylint: disable=import-outside-toplevel
  assert eval_lib.eval_dir('/r', 576) == '/r/eval/576'
  assert eval_lib.eval_dir('/r', 576, 'validation', 'validation') == '/r/eval/576'
  assert eval_lib.eval_dir('/r', 576, 'train', 'validation') == '/r/eval/576_train'
  config = tiny_config(tmp_path)
  plain = ckpt_lib.config_dict(config)
  reordered = dict(reversed(list(plain.items())))
  assert ckpt_lib.config_hash(config) == ckpt_lib.config_hash(reordered)
  assert ckpt_lib.config_hash(tiny_config(tmp_path, {'runtime.log_every': 7})) == ckpt_lib.config_hash(config)
  assert ckpt_lib.config_hash(tiny_config(tmp_path, {'model.neck_channels': 8})) != ckpt_lib.config_hash(config)
  record = eval_lib.provenance(config, split='validation', step=3, checkpoint=str(tmp_path / 'checkpoints' / '3'),
                               max_scenes=-1, num_scenes=2)
  assert record['source_views'] == config.data.eval_n_images - config.data.eval_target_views == 4
  assert record['checkpoint'] == str(tmp_path / 'checkpoints' / '3') and record['config_sha256'] == (
      ckpt_lib.config_hash(config))


def test_oriented_rooms_train_and_evaluate_end_to_end(tmp_path):
  """`:tiny,oriented`: the generated yaws reach the batch (the prepared dataset's box_yaws), a short training
  trains the head's yaw channel (the box loss reaches it) and, with an evaluation at the end, writes [K, 7]
  predictions and an mAP computed with the oriented IoU."""
  import json  # pylint: disable=import-outside-toplevel
  from nerfdet_jax.data import synthetic  # pylint: disable=import-outside-toplevel
  config = config_utils.load_config('configs/synthetic.py:tiny,oriented', {
      'data.root': str(tmp_path / 'rooms'), 'data.data_dir': str(tmp_path / 'tfds'), 'train.num_steps': 2,
      'train.eval_every_epochs': 1, 'train.eval_max_scenes': 2, 'head.score_thr': 0.0,
      'runtime.checkpoint_every': 1})
  builders.ensure_prepared(config.data, progress=False)
  loader = pipeline.make_loader(config, 'validation', train=False, batch_size=1, process_index=0, process_count=1)
  batch = next(iter(loader))
  room = synthetic.generate_room(synthetic.generator_settings(config.data), 'val', 0)
  got = batch['boxes'][0][batch['box_mask'][0]]
  assert batch['scene_id'][0] == room.scene_id and got.shape[1] == 7
  want = np.concatenate([room.boxes, np.asarray(room.yaws)[:, None]], 1)
  np.testing.assert_allclose(got, want[np.isin(room.nyu40_ids, config.data.nyu40_ids)], atol=1e-5)
  assert np.any(np.abs(got[:, 6]) > 1e-3)
  loader.close()
  train_lib.train_and_evaluate(config, str(tmp_path / 'run'))
  # Adam's second step moves every entry whose gradient is not zero by ~lr (1e-3); with no gradient only the
  # decoupled weight decay would move it, by lr * 1e-4 * |w| (< 1e-7 here).
  from nerfdet_jax import checkpoint as ckpt_lib  # pylint: disable=import-outside-toplevel
  first, second = (ckpt_lib.restore_variables(str(tmp_path / 'run' / 'checkpoints' / str(s) / 'state'))
                   for s in (1, 2))
  kernels = [np.asarray(v['params']['head']['reg_conv']['kernel']) for v in (first, second)]
  assert kernels[0].shape[-1] == 7
  assert np.mean(np.abs(kernels[1][..., 6] - kernels[0][..., 6])) > 1e-5
  results = json.load(open(tmp_path / 'run' / 'eval' / '2' / 'results.json'))
  assert 0.0 <= results['mAP_0.25'] <= 1.0
  # With no score threshold, two steps already give boxes: every one with its yaw.
  predictions = json.load(open(tmp_path / 'run' / 'eval' / '2' / 'predictions.json'))
  boxes = [np.asarray(p['boxes']) for p in predictions]
  assert len(boxes) == 2 and all(b.ndim == 2 and b.shape[1] == 7 and len(b) for b in boxes)


@pytest.mark.parametrize('mult', [1.0, 3.0])
def test_nerf_lr_mult_scales_the_nerf_branch_first_step(base, mult):
  """Adam's first step moves every parameter by lr x its group's multiplier (gradients of ones: the clipping scales
  them all alike, which the first step does not see): the NeRF branch's parameters (G-MLP, mapping, context) by
  lr x nerf_lr_mult, the other trained ones by lr or lr x backbone_lr_mult; with the multiplier at 1 the labels,
  hence the optimiser state's layout, are those of a run without it."""
  config = tiny_config(base, {'optim.nerf_lr_mult': mult, 'nerf.context_channels': 4})
  abstract = train_lib.init_variables(config, train_lib.create_model(config), abstract=True)['params']
  params = jax.tree.map(lambda s: jnp.zeros(s.shape, s.dtype), abstract)
  tx = train_lib.make_optimizer(config, params, steps_per_epoch=10)
  # Jitted: op by op, the optimiser's update over every leaf dispatches (and compiles) thousands of small ops.
  updates = jax.jit(lambda p: tx.update(jax.tree.map(jnp.ones_like, p), tx.init(p), p)[0])(params)
  labels = train_lib.param_labels(params, config)
  lr, o = float(train_lib.lr_schedule(config, 10)(0)), config.optim
  want = {'default': lr, 'backbone': lr * o.backbone_lr_mult, 'nerf': lr * mult, 'frozen': 0.0}
  flat_labels = jax.tree.leaves(labels)
  for name in ('gmlp', 'mapping', 'context'):
    assert set(jax.tree.leaves(labels[name])) == {'nerf' if mult != 1.0 else 'default'}, name
  assert 'nerf' not in set(jax.tree.leaves({k: v for k, v in labels.items() if k not in train_lib.NERF_PARAMS}))
  for label, update in zip(flat_labels, jax.tree.leaves(updates)):
    np.testing.assert_allclose(np.asarray(update), -want[label], rtol=1e-5, atol=1e-12)
