"""The whole model: a forward and backward pass at the tiny config with all three detection levels and the NeRF
branch on, and the R50 parameter count against the original's layer list
(docs/conventions.md)."""

import copy

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from nerfdet_jax import config_utils
from nerfdet_jax import errors
from nerfdet_jax import objective
from nerfdet_jax import train_lib
from nerfdet_jax.data import builders
from nerfdet_jax.data import pipeline


def _tiny(tmp_path, *variants):
  return config_utils.load_config('configs/synthetic.py:' + ','.join(('tiny',) + variants), {
      'data.root': str(tmp_path / 'rooms'), 'data.data_dir': str(tmp_path / 'tfds')})


@pytest.fixture(scope='module')
def tiny(tmp_path_factory):
  config = _tiny(tmp_path_factory.mktemp('model'), 'depth')
  builders.ensure_prepared(config.data, progress=False)
  batch = next(pipeline.make_loader(config, 'train', train=True, batch_size=1, process_index=0, process_count=1))
  return config, {k: jnp.asarray(v) for k, v in batch.items() if k != 'scene_id'}


def test_forward_backward_every_level_every_loss(tiny):
  config, batch = tiny
  model = train_lib.create_model(config)
  variables = train_lib.init_variables(config, model)
  key = jax.random.key(3, impl=config.rng_impl)
  terms, grads, _ = jax.jit(lambda v, b, k: train_lib.loss_and_grads(config, model, v['params'], v['batch_stats'],
                                                                    b, k))(variables, batch, key)
  for name in ('cls', 'centerness', 'bbox', 'photometric', 'depth', 'total'):
    value = float(terms[name])
    assert np.isfinite(value) and value > 0, (name, value)
  assert float(terms['n_pos']) > 0 and 0 < float(terms['ray_valid']) <= 1

  # Every part of the model receives a finite, non-zero gradient: the G-MLP through both the opacity and the
  # rendering, the backbone through lifting, statistics and the opacity.
  for module, subtree in grads.items():
    leaves = jax.tree.leaves(subtree)
    assert all(bool(jnp.all(jnp.isfinite(g))) for g in leaves), module
    assert sum(float(jnp.sum(jnp.abs(g))) for g in leaves) > 0, module
  assert set(grads) == {'backbone', 'fpn', 'mapping', 'gmlp', 'neck', 'head'}

  outputs = jax.jit(lambda v, b: model.apply(v, b, train=False, render=False))(variables, batch)
  shapes = [c.shape[1:4] for c in outputs['cls']]
  x, y, z = config.model.n_voxels
  assert shapes == [(x, y, z), (x // 2, y // 2, z // 2), (x // 4, y // 4, z // 4)]
  # Positives land on every level the boxes ask for, and the valid masks of all levels are non-empty.
  geometry = objective.scene_geometry(batch['origin'][0], outputs['count'][0], config, 3)
  config_points, valid = geometry.points, geometry.valid
  assert int(valid.sum()) > 0 and config_points.shape[0] == sum(a * b * c for a, b, c in shapes)


def test_baseline_has_no_geometry_mlp(tmp_path):
  config = _tiny(tmp_path, 'baseline')
  shapes = train_lib.init_variables(config, abstract=True)['params']
  assert 'gmlp' not in shapes and 'mapping' not in shapes


def test_gmlp_parameter_tree_is_one_shared_tree(tmp_path):
  """The tree a checkpoint converter writes into: params['gmlp'][layer]{'kernel', 'bias'}, one tree used by the
  voxel opacity and the rays (config.nerf.mlp_width 32, colour width 16, 8 mapped features at the tiny config:
  statistics 2 * (3 + 8) = 22, input 63 + 22 = 85, skip 32 + 85 = 117, direction encoding 27)."""
  config = _tiny(tmp_path)
  params = train_lib.init_variables(config, abstract=True)['params']
  shapes = {name: {k: v.shape for k, v in layer.items()} for name, layer in params['gmlp'].items()}
  want = {'trunk_0': (85, 32), 'trunk_1': (32, 32), 'trunk_2': (32, 32), 'trunk_3': (32, 32),
          'sigma_head': (117, 1), 'bottleneck': (117, 32), 'color_hidden': (59, 16), 'color_out': (16, 3)}
  assert shapes == {name: {'kernel': k, 'bias': (k[1],)} for name, k in want.items()}
  # Without the NeRF branch only the density layers exist.
  no_nerf = _tiny(tmp_path, 'baseline')
  with no_nerf.unlocked():
    no_nerf.model.use_opacity = True
  density_only = train_lib.init_variables(no_nerf, abstract=True)['params']['gmlp']
  assert set(density_only) == {'trunk_0', 'trunk_1', 'trunk_2', 'trunk_3', 'sigma_head'}


def test_variance_contrast_widens_the_gmlp_input_on_both_paths(tiny):
  """nerf.contrast_radius adds one statistic: the G-MLP's input grows by one, and the whole forward pass (voxel
  opacity and rays) traces with it; the original's statistics refuse it."""
  config, batch = copy.deepcopy(tiny[0]), tiny[1]      # the module's config stays as it is
  with config.unlocked():
    config.nerf.contrast_radius = 1
  model = train_lib.create_model(config)
  variables = train_lib.init_variables(config, model, abstract=True)
  params = variables['params']['gmlp']
  assert params['trunk_0']['kernel'].shape[0] == 63 + 2 * (3 + 8) + 1
  assert params['sigma_head']['kernel'].shape[0] == 32 + 63 + 2 * (3 + 8) + 1
  rngs = {'nerf': jax.random.key(0)}
  outputs = jax.eval_shape(lambda v, b: model.apply(v, b, train=True, render=True, rngs=rngs,
                                                    mutable=['batch_stats'])[0], variables, batch)
  assert outputs['alpha'].shape == batch['origin'].shape[:1] + tuple(config.model.n_voxels)
  assert outputs['nerf']['rgb'].shape[-1] == 3
  with config.unlocked():
    config.model.original.ray_statistics = True
  with pytest.raises(errors.ConfigError, match='contrast_radius'):
    jax.eval_shape(lambda v, b: train_lib.create_model(config).apply(v, b, train=False, render=False),
                   variables, batch)


def test_patch_colours_widen_the_gmlp_input_on_every_path(tiny):
  """nerf.patch_radius = 1: every source pixel reads 9 RGB values, so the statistics' colour part grows from 3 + 3
  to 27 + 27 channels on the voxel, context and ray paths alike (the context CNN's first layer reads them too),
  the fields hand the patch images to the whole-view rendering, and the original's statistics refuse it."""
  config, batch = copy.deepcopy(tiny[0]), tiny[1]
  with config.unlocked():
    config.nerf.patch_radius = 1
    config.nerf.context_channels = 4
  model = train_lib.create_model(config)
  variables = train_lib.init_variables(config, model, abstract=True)
  params = variables['params']
  width = 2 * (27 + 8)
  assert params['gmlp']['trunk_0']['kernel'].shape[0] == 63 + width + 4
  assert params['context']['conv_0']['kernel'].shape[-2] == width + 1
  rngs = {'nerf': jax.random.key(0)}
  outputs = jax.eval_shape(lambda v, b: model.apply(v, b, train=True, render=True, return_fields=True, rngs=rngs,
                                                    mutable=['batch_stats'])[0], variables, batch)
  assert outputs['fields']['images'].shape[-1] == 27
  assert outputs['nerf']['rgb'].shape[-1] == 3
  for switch in ('voxel_statistics', 'ray_statistics'):
    original = copy.deepcopy(config)
    with original.unlocked():
      original.model.original[switch] = True
    with pytest.raises(errors.ConfigError, match='patch_radius=1'):
      jax.eval_shape(lambda v, b: train_lib.create_model(original).apply(v, b, train=False, render=False),
                     variables, batch)


@pytest.mark.parametrize('name, value', [('contrast_radius', 1), ('patch_radius', 1), ('view_depth_scale', 0.5)])
def test_the_original_statistics_refuse_the_switches_that_change_them(tiny, name, value):
  """Each switch that changes what lifting.view_statistics computes is refused beside the original's statistics,
  naming the field and its value."""
  config, batch = copy.deepcopy(tiny[0]), tiny[1]
  with config.unlocked():
    config.nerf[name] = value
    config.model.original.voxel_statistics = True
  with pytest.raises(errors.ConfigError, match=f'config.nerf.{name}={value} reads the statistics'):
    jax.eval_shape(lambda b: train_lib.create_model(config).init(
        {'params': jax.random.key(0), 'nerf': jax.random.key(1)}, b, train=False, render=False), batch)


def _conv(cin, cout, k, bias=False):
  return cin * cout * k ** 3 + (cout if bias else 0)


def _conv2d(cin, cout, k, bias=False):
  return cin * cout * k ** 2 + (cout if bias else 0)


def _bn(c):
  return 2 * c


def _linear(cin, cout):
  return cin * cout + cout


def original_r50_parameter_count(n_classes=18) -> dict[str, int]:
  """The original's trainable + frozen parameters (no buffers) of the modules the forward pass uses, from the layer
  lists of docs/conventions.md (ResNet-50 without fc, FPN laterals + the P2 output conv, mapping, G-MLP / C-MLP,
  FastIndoorImVoxelNeck(256 -> 128), ImVoxelHead). The original also instantiates unused modules (FPN P3-P5 output
  convs, cov, mean_mapping, ...), which are not created here."""
  # ResNet-50: stem + 16 bottlenecks (torchvision layout), BN weight + bias.
  resnet = _conv2d(3, 64, 7) + _bn(64)
  cin = 64
  for width, blocks in zip((64, 128, 256, 512), (3, 4, 6, 3)):
    for index in range(blocks):
      resnet += _conv2d(cin, width, 1) + _bn(width) + _conv2d(width, width, 3) + _bn(width)
      resnet += _conv2d(width, 4 * width, 1) + _bn(4 * width)
      if index == 0:
        resnet += _conv2d(cin, 4 * width, 1) + _bn(4 * width)
      cin = 4 * width
  fpn = sum(_conv2d(c, 256, 1, bias=True) for c in (256, 512, 1024, 2048)) + _conv2d(256, 256, 3, bias=True)
  mapping = _linear(256, 32)
  gmlp = (_linear(133, 256) + 3 * _linear(256, 256) + _linear(389, 1) + _linear(389, 256) + _linear(283, 128)
          + _linear(128, 3))

  def basic_block(ci, co, stride):
    total = _conv(ci, co, 3) + _bn(co) + _conv(co, co, 3) + _bn(co)
    return total + (_conv(ci, co, 1) + _bn(co) if stride != 1 else 0)

  neck = basic_block(256, 256, 1) + basic_block(256, 512, 2) + basic_block(512, 1024, 2)
  for c in (512, 1024):  # up blocks: ConvTranspose3d(C -> C/2, k2) + BN + conv3 + BN
    neck += c * (c // 2) * 8 + _bn(c // 2) + _conv(c // 2, c // 2, 3) + _bn(c // 2)
  neck += sum(_conv(c, 128, 3) + _bn(128) for c in (256, 512, 1024))
  head = _conv(128, 1, 3) + _conv(128, 6, 3) + _conv(128, n_classes, 3, bias=True) + 3
  return dict(backbone=resnet, fpn=fpn, mapping=mapping, gmlp=gmlp, neck=neck, head=head)


def test_r50_parameter_count_matches_the_original():
  expected = original_r50_parameter_count()
  assert expected['backbone'] == 23_508_032          # torchvision resnet50 (25,557,032) minus fc (2,049,000)
  config = config_utils.load_config('configs/scannet.py')
  shapes = train_lib.init_variables(config, abstract=True)['params']
  counted = {name: sum(int(np.prod(x.shape)) for x in jax.tree.leaves(tree)) for name, tree in shapes.items()}
  assert counted == expected
