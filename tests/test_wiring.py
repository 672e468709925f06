"""Wiring of the whole model: each loss reaches the parameters it must (and not those it must not), values computed
inside the model equal the public functions recomputed outside it, a perfect head scores perfectly through the
evaluation path, and scenes batched together behave as scenes run alone."""

import functools

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest

from nerfdet_jax import config_defaults
from nerfdet_jax import config_utils
from nerfdet_jax import errors
from nerfdet_jax import eval_lib
from nerfdet_jax import novel_views
from nerfdet_jax import geometry
from nerfdet_jax import lifting
from nerfdet_jax import losses
from nerfdet_jax import metrics
from nerfdet_jax import objective
from nerfdet_jax import targets as targets_lib
from nerfdet_jax import train_lib
from nerfdet_jax.data import builders
from nerfdet_jax.data import pipeline
from nerfdet_jax.models import gmlp as gmlp_lib
from tests import helpers

DENSITY_ONLY = ('sigma_head',)                      # reached only through the density
COLOUR_LAYERS = ('bottleneck', 'color_hidden', 'color_out')
# The learning test: steps of NeRF-only training on one room, and the PSNR gain (dB) they must give at least.
LEARNING_STEPS = 60
LEARNING_MARGIN_DB = 2.0


def _tiny(root, *variants, **overrides):
  return config_utils.load_config('configs/synthetic.py:' + ','.join(('tiny',) + variants), {
      'data.root': str(root / 'rooms'), 'data.data_dir': str(root / 'tfds'), **overrides})


@pytest.fixture(scope='module')
def root(tmp_path_factory):
  root = tmp_path_factory.mktemp('wiring')
  builders.ensure_prepared(_tiny(root).data, progress=False)
  return root


def _batch(config, num_scenes=1, train=True):
  loader = pipeline.make_loader(config, 'train' if train else 'validation', train=train, batch_size=num_scenes,
                                process_index=0, process_count=1)
  batch = next(iter(loader))
  return {k: jnp.asarray(v) for k, v in batch.items() if k != 'scene_id'}


def _abs_sum(tree) -> float:
  return float(sum(jnp.sum(jnp.abs(x)) for x in jax.tree.leaves(tree)))


def test_each_loss_reaches_the_layers_it_must(root):
  # The original's wiring: the detection loss trains the G-MLP through the opacity (the synthetic default stops
  # that gradient; the next test covers it).
  config = _tiny(root, **{'nerf.opacity_grad_scale': 1.0})
  model = train_lib.create_model(config)
  variables = train_lib.init_variables(config, model)
  batch = _batch(config)
  key = jax.random.key(1, impl=config.rng_impl)

  def loss(params, names):
    outputs, _ = model.apply({'params': params, 'batch_stats': variables['batch_stats']}, batch, train=True,
                             rngs={'nerf': key}, mutable=['batch_stats'])
    terms = objective.compute_losses(outputs, batch, config)
    return sum(terms[n] for n in names)

  # Both gradients in one program (one compilation).
  photometric, detection = jax.jit(lambda p: tuple(
      jax.grad(loss)(p, names)['gmlp'] for names in (('photometric',), ('cls', 'centerness', 'bbox'))))(
          variables['params'])
  for name in DENSITY_ONLY:
    assert _abs_sum(photometric[name]) > 0, f'the photometric loss does not reach {name}'
    assert _abs_sum(detection[name]) > 0, f'the detection loss does not reach {name} (through the opacity)'
  for name in COLOUR_LAYERS:
    assert _abs_sum(photometric[name]) > 0, name
    assert _abs_sum(detection[name]) == 0, f'the detection loss reaches the colour layer {name}'


def test_stopped_opacity_gradient_keeps_the_detector_off_the_gmlp(root):
  config = _tiny(root, **{'nerf.opacity_grad_scale': 0.0, 'nerf.enabled': False})
  model = train_lib.create_model(config)
  variables = train_lib.init_variables(config, model)
  batch = _batch(config)

  def loss(params):
    outputs, _ = model.apply({'params': params, 'batch_stats': variables['batch_stats']}, batch, train=True,
                             mutable=['batch_stats'])
    return objective.compute_losses(outputs, batch, config)['total']

  grads = jax.jit(jax.grad(loss))(variables['params'])
  assert _abs_sum(grads['gmlp']) == 0 and _abs_sum(grads['mapping']) == 0
  assert _abs_sum(grads['head']) > 0
  # The opacity still gates the volume in the forward pass: a denser field changes the detector's outputs.
  denser = jax.tree.map(lambda x: x, variables['params'])
  denser['gmlp'] = dict(denser['gmlp'], sigma_head={'kernel': denser['gmlp']['sigma_head']['kernel'],
                                                    'bias': denser['gmlp']['sigma_head']['bias'] + 2.0})
  run = jax.jit(lambda p: model.apply({'params': p, 'batch_stats': variables['batch_stats']}, batch, train=False))
  before, after = run(variables['params']), run(denser)
  assert float(jnp.mean(after['alpha'])) > float(jnp.mean(before['alpha'])) + 0.05
  assert float(jnp.max(jnp.abs(after['cls'][0] - before['cls'][0]))) > 1e-3


@pytest.mark.parametrize('scale', [1.0, 0.25, 0.0])
def test_scaled_gradient_closed_form(scale):
  from nerfdet_jax.models import nerfdet  # pylint: disable=g-import-not-at-top
  x = jnp.asarray([0.5, -2.0, 3.0])
  c = jnp.asarray([1.0, 2.0, -4.0])
  np.testing.assert_array_equal(nerfdet.scaled_gradient(x, scale), x)
  grad = jax.grad(lambda v: jnp.sum(nerfdet.scaled_gradient(v, scale) ** 2 * c))(x)
  np.testing.assert_allclose(grad, scale * 2 * x * c, rtol=1e-6)


@pytest.mark.parametrize('scale', [1.0, 0.0])
def test_feature_grad_scale_keeps_the_nerf_loss_off_the_2d_network(root, scale):
  """The photometric loss trains the backbone and FPN through the mapped features (the original, scale 1) or not
  at all (0); the mapping and the G-MLP learn from it either way, and the forward pass is the same."""
  config = _tiny(root, 'nerf_only', **{'nerf.feature_grad_scale': scale})
  model = train_lib.create_model(config)
  variables = train_lib.init_variables(config, model)
  batch = _batch(config)
  key = jax.random.key(3, impl=config.rng_impl)

  def photometric(params):
    outputs, _ = model.apply({'params': params, 'batch_stats': variables['batch_stats']}, batch, train=True,
                             rngs={'nerf': key}, mutable=['batch_stats'])
    return objective.compute_losses(outputs, batch, config)['photometric']

  value, grads = jax.jit(jax.value_and_grad(photometric))(variables['params'])
  assert _abs_sum(grads['mapping']) > 0 and _abs_sum(grads['gmlp']) > 0
  reaches_2d = _abs_sum(grads['backbone']) > 0 and _abs_sum(grads['fpn']) > 0
  assert reaches_2d == (scale == 1.0)
  reference = _tiny(root, 'nerf_only')
  ref_model = train_lib.create_model(reference)
  ref_value = jax.jit(lambda p: objective.compute_losses(
      ref_model.apply({'params': p, 'batch_stats': variables['batch_stats']}, batch, train=True, rngs={'nerf': key},
                      mutable=['batch_stats'])[0], batch, reference)['photometric'])(variables['params'])
  # Two programs (value_and_grad and the forward alone) fuse differently: float32 rounding apart, the same value.
  np.testing.assert_allclose(float(value), float(ref_value), rtol=1e-5)


def test_no_mapped_features_the_gmlp_reads_the_colour_statistics_alone(root):
  """feature_channels=0: no `mapping`, G-MLP input [PE(point), rgb mean, exp(-k rgb var)], the photometric loss
  trains the G-MLP and nothing of the 2D network; the opacity is voxel_opacity with zero-channel features."""
  config = _tiny(root, 'nerf_only', **{'nerf.feature_channels': 0})
  n, m = config.nerf, config.model
  model = train_lib.create_model(config)
  variables = train_lib.init_variables(config, model)
  assert 'mapping' not in variables['params']
  assert variables['params']['gmlp']['trunk_0']['kernel'].shape[0] == 3 + 6 * n.pe_freqs + 2 * 3
  batch = _batch(config)
  key = jax.random.key(4, impl=config.rng_impl)

  def photometric(params):
    outputs, _ = model.apply({'params': params, 'batch_stats': variables['batch_stats']}, batch, train=True,
                             rngs={'nerf': key}, mutable=['batch_stats'])
    return objective.compute_losses(outputs, batch, config)['photometric'], outputs['alpha']

  (value, alpha), grads = jax.jit(jax.value_and_grad(photometric, has_aux=True))(variables['params'])
  assert np.isfinite(float(value)) and _abs_sum(grads['gmlp']) > 0
  assert _abs_sum(grads['backbone']) == 0 and _abs_sum(grads['fpn']) == 0
  density = functools.partial(gmlp_lib.density_fn, gmlp_lib.from_config(n), variables['params']['gmlp'])
  points = geometry.voxel_points(batch['origin'][0], m.n_voxels, m.voxel_size)
  images = batch['images'][0].astype(jnp.float32) / 255.0
  empty = jnp.zeros(images.shape[:1] + (images.shape[1] // m.feature_stride, images.shape[2] // m.feature_stride, 0))
  spacing = float(np.mean(m.voxel_size)) if n.alpha_spacing else None
  want, _ = jax.jit(lambda: lifting.voxel_opacity(density, points, images, empty, batch['world2cam'][0],
                                                  batch['intrinsics'][0], m.feature_stride,
                                                  variance_scale=n.variance_scale, spacing=spacing))()
  np.testing.assert_allclose(np.asarray(alpha[0]), np.asarray(want), rtol=1e-3, atol=1e-4)


def test_view_depth_map_feeds_the_field_and_learns_from_both_losses(root):
  """nerf.view_depth_scale: the mapped features get one more channel, the sources' depth maps (near + softplus
  of the `view_depth` layer, which starts at zero: 3 m everywhere); the G-MLP reads their agreement in its place;
  the logged / weighted 'view_depth' term is `lifting.view_depth_error` recomputed outside from the captured maps
  and the rays' true surface points; it trains the layer (and, through it, the 2D network), never the G-MLP, and
  the photometric loss reaches the layer through the agreement."""
  scale, weight = 0.5, 0.3
  config = _tiny(root, 'depth', **{'nerf.view_depth_scale': scale, 'nerf.view_depth_weight': weight})
  n, m = config.nerf, config.model
  model = train_lib.create_model(config)
  variables = train_lib.init_variables(config, model)
  params = variables['params']
  assert params['mapping']['kernel'].shape[-1] == n.feature_channels
  assert params['view_depth']['kernel'].shape[-1] == 1 and _abs_sum(params['view_depth']['kernel']) == 0
  # A perturbed layer, so the maps vary and their gradient reaches the FPN.
  params = dict(params, view_depth={'kernel': 0.05 * jax.random.normal(jax.random.key(7),
                                                                       params['view_depth']['kernel'].shape),
                                    'bias': params['view_depth']['bias']})
  want_width = 3 + 6 * n.pe_freqs + 2 * (3 + n.feature_channels + 1)
  assert variables['params']['gmlp']['trunk_0']['kernel'].shape[0] == want_width
  batch = _batch(config)
  key = jax.random.key(6, impl=config.rng_impl)

  def terms_of(params):
    outputs, state = model.apply({'params': params, 'batch_stats': variables['batch_stats']}, batch, train=True,
                                 rngs={'nerf': key}, mutable=['batch_stats', 'intermediates'],
                                 capture_intermediates=lambda mdl, _: mdl.name == 'view_depth')
    return objective.compute_losses(outputs, batch, config), (outputs['nerf'], state['intermediates'])

  bias = np.log(np.expm1(2.8))                  # softplus^-1 of the 2.8 m a fresh map lies beyond the near plane
  fresh = jax.jit(terms_of)(variables['params'])[1][1]['view_depth']['__call__'][0]
  np.testing.assert_allclose(n.near + np.logaddexp(0.0, np.asarray(fresh, np.float64) + bias), 3.0, rtol=1e-4)
  terms, (rays, captured) = jax.jit(terms_of)(params)
  maps = n.near + np.logaddexp(0.0, np.asarray(captured['view_depth']['__call__'][0][..., 0], np.float64) + bias)
  assert maps.min() > n.near and maps.std() > 0.05
  seen, truth = np.asarray(rays['view_depth_seen'][0]), np.asarray(rays['target_depth'][0])
  assert seen.sum() > 0 and np.all(truth[seen] > 0)
  # The rays' directions have camera z = 1, so the surface point of pixel (u, v) is the target's camera centre
  # plus depth times the back-projected pixel.
  w2c = np.asarray(batch['target_world2cam'][0], np.float64)
  intr = np.asarray(batch['target_intrinsics'][0], np.float64)
  view, pixels = np.asarray(rays['view'][0]), np.asarray(rays['pixels'][0], np.float64)
  homogeneous = np.concatenate([pixels, np.ones_like(pixels[:, :1])], -1)
  cam = np.einsum('rij,rj->ri', np.linalg.inv(intr[view]), homogeneous) * truth[:, None]
  c2w = np.linalg.inv(w2c[view])
  surface = np.einsum('rij,rj->ri', c2w[:, :3, :3], cam) + c2w[:, :3, 3]
  error, n_views = lifting.view_depth_error(jnp.asarray(surface, jnp.float32), jnp.asarray(maps[0], jnp.float32),
                                            batch['world2cam'][0], batch['intrinsics'][0],
                                            batch['images'].shape[2:4], m.feature_stride)
  keep = (np.asarray(n_views) > 0) & (truth > 0)
  np.testing.assert_array_equal(keep, seen)
  np.testing.assert_allclose(float(terms['view_depth']), np.asarray(error)[keep].mean(), rtol=1e-3)
  assert float(terms['view_depth']) > 0.3
  want = (terms['cls'] + terms['centerness'] + terms['bbox'] + terms['photometric'] + n.depth_weight * terms['depth']
          + weight * terms['view_depth'])
  np.testing.assert_allclose(float(terms['total']), float(want), rtol=1e-6)

  grad = lambda name: jax.jit(jax.grad(lambda p: terms_of(p)[0][name]))(params)
  view_depth, photometric = grad('view_depth'), grad('photometric')
  assert _abs_sum(view_depth['gmlp']) == 0 and _abs_sum(view_depth['mapping']) == 0
  assert _abs_sum(view_depth['view_depth']) > 0 and _abs_sum(view_depth['fpn']) > 0
  assert _abs_sum(photometric['view_depth']) > 0 and _abs_sum(photometric['gmlp']) > 0
  with pytest.raises(errors.ConfigError, match='view_depth_weight=0.3 weighs the view depth maps'):
    objective.compute_losses({'nerf': {k: v for k, v in rays.items() if not k.startswith('view_depth')}}, batch,
                             _tiny(root, 'depth', **{'nerf.view_depth_weight': weight}))


def test_total_is_the_weighted_sum_of_its_terms(root):
  weights = {'head.cls_weight': 0.7, 'head.centerness_weight': 1.3, 'head.bbox_weight': 2.0,
             'nerf.photometric_weight': 0.4, 'nerf.depth_weight': 3.0, 'nerf.distortion_weight': 0.05}
  config = _tiny(root, 'depth', **weights)
  model = train_lib.create_model(config)
  variables = train_lib.init_variables(config, model)
  batch = _batch(config)
  outputs, _ = jax.jit(lambda v, b: model.apply(v, b, train=True, rngs={'nerf': jax.random.key(2)},
                                                mutable=['batch_stats']))(variables, batch)
  terms = jax.jit(lambda o, b: objective.compute_losses(o, b, config))(outputs, batch)   # op by op: ~40 s
  want = (0.7 * terms['cls'] + 1.3 * terms['centerness'] + 2.0 * terms['bbox'] + 0.4 * terms['photometric']
          + 3.0 * terms['depth'] + 0.05 * terms['distortion'])
  assert all(float(terms[k]) > 0 for k in ('cls', 'centerness', 'bbox', 'photometric', 'depth', 'distortion'))
  np.testing.assert_allclose(float(terms['total']), float(want), rtol=1e-6)


def _depth_terms(configs, batch, key):
  """The depth terms that `configs` (one model: they differ in loss-only fields) compute on one training apply of a
  fresh model, traced and compiled once: (the terms, the rays they scored as numpy, their gradients), a list each."""
  model = train_lib.create_model(configs[0])
  variables = train_lib.init_variables(configs[0], model)

  def depth_terms(params):
    outputs, _ = model.apply({'params': params, 'batch_stats': variables['batch_stats']}, batch, train=True,
                             rngs={'nerf': key}, mutable=['batch_stats'])
    terms = [objective.compute_losses(outputs, batch, config)['depth'] for config in configs]
    return terms, (terms, outputs['nerf'])

  grads, (terms, rays) = jax.jit(jax.jacrev(depth_terms, has_aux=True))(variables['params'])
  return terms, jax.tree.map(np.asarray, rays), grads


def _assert_density_only(grads, what):
  for name in DENSITY_ONLY:
    assert _abs_sum(grads['gmlp'][name]) > 0, f'{what} does not reach {name}'
  for name in COLOUR_LAYERS:
    assert _abs_sum(grads['gmlp'][name]) == 0, f'{what} reaches the colour layer {name}'


def test_weights_depth_loss_scores_the_models_weights_and_reaches_only_the_density(root):
  """`nerf.depth_loss='weights'`: the depth term is the weights' mean distance from the true depth, recomputed in
  numpy from the rays the model returns (their weights sum to the rays' opacity, their depths are the stratified
  samples), never below the expected depth's L1; alone it trains the density layers and no colour layer."""
  config = _tiny(root, 'depth', **{'nerf.depth_loss': 'weights'})
  batch = _batch(config)
  (term,), rays, (grads,) = _depth_terms([config], batch, jax.random.key(3))
  n = config.nerf
  assert rays['t'].shape == rays['weights'].shape == (1, n.n_rays, n.n_samples)
  bins = np.linspace(n.near, n.far, n.n_samples)
  assert np.all(np.diff(rays['t'], axis=-1) > 0) and np.all(np.abs(rays['t'] - bins) <= (bins[1] - bins[0]))
  np.testing.assert_allclose(rays['weights'].sum(-1), rays['opacity'], rtol=1e-5, atol=1e-6)
  valid, truth = rays['valid'][0], rays['target_depth'][0]
  assert valid.sum() > 0 and np.all(truth[valid] > 0)
  w, t = rays['weights'][0].astype(np.float64), rays['t'][0].astype(np.float64)
  per_ray = (w * np.abs(t - truth[:, None])).sum(-1) / (w.sum(-1) + 1e-3)
  np.testing.assert_allclose(float(term), per_ray[valid].mean(), rtol=1e-4)
  expected_l1 = np.abs(rays['depth'][0] - truth) * w.sum(-1) / (w.sum(-1) + 1e-3)
  assert np.all(per_ray[valid] >= expected_l1[valid] - 1e-4) and float(term) > expected_l1[valid].mean()
  _assert_density_only(grads, 'the depth term')
  with pytest.raises(errors.ConfigError, match="config.nerf.depth_loss must be one of .* got 'median'"):
    objective.compute_losses({'nerf': rays}, batch, _tiny(root, 'depth', **{'nerf.depth_loss': 'median'}))


def test_squared_depth_error_scores_the_models_rays_in_both_depth_losses(root):
  """`nerf.depth_error='l2'`: the depth term is the mean over the valid rays of the squared distance, recomputed in
  numpy from the rays the model returns, for the expected depth and for the weights; it still reaches the density
  layers and no colour layer; an unknown error is refused by name."""
  batch = _batch(_tiny(root, 'depth'))
  configs = [_tiny(root, 'depth', **{'nerf.depth_loss': kind, 'nerf.depth_error': 'l2'}) for kind in losses.DEPTH_KINDS]
  terms, rays, grads = _depth_terms(configs, batch, jax.random.key(5))
  valid, truth = rays['valid'][0], rays['target_depth'][0].astype(np.float64)
  assert valid.sum() > 0
  w, t = rays['weights'][0].astype(np.float64), rays['t'][0].astype(np.float64)
  per_ray = {'weights': (w * (t - truth[:, None]) ** 2).sum(-1) / (w.sum(-1) + 1e-3),
             'expected': (rays['depth'][0].astype(np.float64) - truth) ** 2}
  for kind, term, grad in zip(losses.DEPTH_KINDS, terms, grads):
    np.testing.assert_allclose(float(term), per_ray[kind][valid].mean(), rtol=1e-4)
    _assert_density_only(grad, f'the squared depth term ({kind})')
  with pytest.raises(errors.ConfigError, match="config.nerf.depth_error must be one of .* got 'huber'"):
    objective.compute_losses({'nerf': rays}, batch, _tiny(root, 'depth', **{'nerf.depth_error': 'huber'}))


@pytest.mark.parametrize('variant', [{}, {'nerf.variance_scale': 50.0, 'nerf.alpha_spacing': True,
                                          'nerf.density_activation': 'softplus', 'nerf.density_bias': -1.0,
                                          'nerf.rgb_variance_scale': 200.0},
                                     {'nerf.patch_radius': 1, 'nerf.patch_step': 2}])
def test_model_alpha_is_voxel_opacity_recomputed_outside(root, variant):
  config = _tiny(root, **variant)
  n, m = config.nerf, config.model
  model = train_lib.create_model(config)
  variables = train_lib.init_variables(config, model)
  batch = _batch(config, train=False)
  outputs, state = jax.jit(lambda v, b: model.apply(
      v, b, train=False, render=False, capture_intermediates=lambda mdl, _: mdl.name == 'mapping'))(
          variables, batch)
  mapped = state['intermediates']['mapping']['__call__'][0][0]
  mlp = gmlp_lib.GeometryMLP(width=n.mlp_width, depth=n.mlp_depth, pe_freqs=n.pe_freqs, dir_freqs=n.dir_freqs,
                             color_width=n.color_width, density_activation=n.density_activation,
                             density_bias=n.density_bias)
  density = lambda p, s: mlp.apply({'params': variables['params']['gmlp']}, p, s, None)[0]
  points = geometry.voxel_points(batch['origin'][0], m.n_voxels, m.voxel_size)
  spacing = float(np.mean(m.voxel_size)) if n.alpha_spacing else None
  # The colours' own k when set: (k_rgb, k_features).
  scale = (n.rgb_variance_scale, n.variance_scale) if n.rgb_variance_scale > 0 else n.variance_scale
  images = batch['images'][0].astype(jnp.float32) / 255.0
  if n.patch_radius > 0:
    # The statistics read each pixel's patch (lifting.patch_colors, tested against a pixel loop).
    images = lifting.patch_colors(images, n.patch_radius, n.patch_step)
  alpha, _ = jax.jit(lambda f: lifting.voxel_opacity(
      density, points, images, f, batch['world2cam'][0], batch['intrinsics'][0], m.feature_stride,
      variance_scale=scale, spacing=spacing))(mapped)
  # Float32 rounding of two differently fused programs; a replaced or mis-wired opacity differs by O(0.1).
  np.testing.assert_allclose(np.asarray(outputs['alpha'][0]), np.asarray(alpha), rtol=1e-3, atol=1e-4)
  seen = np.asarray(outputs['count'][0]) > 0
  inside = (np.asarray(alpha) > 0) & (np.asarray(alpha) < 1)
  assert np.any(inside & seen)


def test_context_volume_feeds_both_paths_and_learns_from_both_losses(root):
  """nerf.context_channels > 0: the model's context is the CNN (written with lax.conv) on the statistics of the
  voxel points and the share of the views that see them; the opacity is voxel_opacity of a G-MLP that reads, at
  each voxel, that context's value; the rendered field is the same G-MLP with the same context
  (`scene_field_fn`); the photometric loss trains every context layer, the detection loss too through the opacity,
  and none when the opacity's gradient is stopped."""
  config = _tiny(root, **{'nerf.context_channels': 4, 'nerf.opacity_grad_scale': 1.0})
  n, m = config.nerf, config.model
  model = train_lib.create_model(config)
  variables = train_lib.init_variables(config, model)
  params = dict(variables['params'])
  # Any context (the last layer starts at zero, which would make the comparisons below vacuous).
  params['context'] = jax.tree.map(lambda x: 0.2 * jax.random.normal(jax.random.key(x.size), x.shape),
                                   params['context'])
  batch = _batch(config, train=False)
  outputs, state = jax.jit(lambda p, b: model.apply(
      {'params': p, 'batch_stats': variables['batch_stats']}, b, train=False, render=False, return_fields=True,
      capture_intermediates=lambda mdl, _: mdl.name == 'mapping'))(params, batch)
  mapped = state['intermediates']['mapping']['__call__'][0][0]
  images = batch['images'][0].astype(jnp.float32) / 255.0
  points = geometry.voxel_points(batch['origin'][0], m.n_voxels, m.voxel_size)
  scale = gmlp_lib.variance_scales(n)
  stats, n_views = lifting.view_statistics(jnp.reshape(points, (-1, 3)), images, mapped, batch['world2cam'][0],
                                           batch['intrinsics'][0], m.feature_stride, variance_scale=scale)
  grid = np.concatenate([np.asarray(stats), np.asarray(n_views)[:, None] / images.shape[0]], -1)
  context = helpers.reference_context(params['context'], grid.reshape(points.shape[:3] + (-1,)), n.context_layers)
  assert np.abs(context).max() > 0.1
  fields = outputs['fields']
  np.testing.assert_allclose(np.asarray(fields['context'][0]), context, rtol=1e-3, atol=1e-4)
  flat_context = jnp.asarray(context.reshape(-1, n.context_channels))
  mlp = gmlp_lib.from_config(n)
  density = lambda p, s: gmlp_lib.density_fn(mlp, params['gmlp'], p, jnp.concatenate([s, flat_context], -1))
  spacing = float(np.mean(m.voxel_size)) if n.alpha_spacing else None
  alpha, _ = jax.jit(lambda: lifting.voxel_opacity(density, points, images, mapped, batch['world2cam'][0],
                                                   batch['intrinsics'][0], m.feature_stride, variance_scale=scale,
                                                   spacing=spacing))()
  np.testing.assert_allclose(np.asarray(outputs['alpha'][0]), np.asarray(alpha), rtol=1e-3, atol=1e-4)
  # The rendered field at the voxel points: the G-MLP on [statistics, context] along any direction.
  sigma, _ = gmlp_lib.scene_field_fn(n, fields)(jnp.reshape(points, (-1, 3)), stats, jnp.asarray([0.0, 0.0, 1.0]))
  want = gmlp_lib.field_fn(mlp, params['gmlp'], jnp.reshape(points, (-1, 3)),
                           jnp.concatenate([stats, flat_context], -1), jnp.asarray([0.0, 0.0, 1.0]))[0]
  np.testing.assert_allclose(np.asarray(sigma), np.asarray(want), rtol=1e-3, atol=1e-5)

  train_batch = _batch(config)
  key = jax.random.key(5, impl=config.rng_impl)
  stopped = _tiny(root, **{'nerf.context_channels': 4, 'nerf.opacity_grad_scale': 0.0})

  def loss(p, names, cfg):
    out, _ = train_lib.create_model(cfg).apply({'params': p, 'batch_stats': variables['batch_stats']},
                                               train_batch, train=True, rngs={'nerf': key}, mutable=['batch_stats'])
    terms = objective.compute_losses(out, train_batch, cfg)
    return sum(terms[name] for name in names)

  detection = ('cls', 'centerness', 'bbox')
  grads = jax.jit(lambda p: [jax.grad(loss)(p, names, cfg)['context'] for names, cfg in (
      (('photometric',), config), (detection, config), (detection, stopped))])(params)
  for layer in params['context']:
    assert _abs_sum(grads[0][layer]) > 0, f'the photometric loss does not reach context/{layer}'
    assert _abs_sum(grads[1][layer]) > 0, f'the detection loss does not reach context/{layer} (through the opacity)'
  assert _abs_sum(grads[2]) == 0


def test_nerf_targets_come_from_the_held_out_views(root):
  config = _tiny(root)
  model = train_lib.create_model(config)
  variables = train_lib.init_variables(config, model)
  batch = _batch(config)
  outputs, _ = jax.jit(lambda v, b: model.apply(v, b, train=True, rngs={'nerf': jax.random.key(5)},
                                                mutable=['batch_stats']))(variables, batch)
  rays = jax.device_get(outputs['nerf'])
  view, pixels = rays['view'][0], rays['pixels'][0].astype(int)
  margin = config.nerf.margin
  height, width = config.data.image_size
  assert np.all((view >= 0) & (view < batch['target_images'].shape[1]))
  assert np.all((pixels[:, 0] >= margin) & (pixels[:, 0] < width - margin))
  assert np.all((pixels[:, 1] >= margin) & (pixels[:, 1] < height - margin))
  targets = np.asarray(batch['target_images'][0])
  want = targets[view, pixels[:, 1], pixels[:, 0]].astype(np.float32) / 255.0
  # Equal up to x / 255 computed as a multiply by 1 / 255 inside XLA (one ulp).
  np.testing.assert_allclose(rays['target_rgb'][0], want, rtol=0, atol=1e-7)
  # ... and not from the sources at the same pixels (the views differ).
  sources = np.asarray(batch['images'][0])
  from_source = sources[view % sources.shape[0], pixels[:, 1], pixels[:, 0]].astype(np.float32) / 255.0
  assert np.mean(np.abs(from_source - want)) > 0.02


def _per_level(points, cls, ctr, reg):
  """Flat [N, ...] head outputs split into the levels' [X, Y, Z, ...] arrays."""
  outputs, start = {'cls': [], 'ctr': [], 'reg': []}, 0
  for p in points:
    size = int(np.prod(p.shape[:3]))
    for key, value in (('cls', cls), ('ctr', ctr), ('reg', reg)):
      outputs[key].append(value[start:start + size].reshape(p.shape[:3] + value.shape[1:]))
    start += size
  return outputs


def _perfect_outputs(config, origin, boxes, labels, box_mask):
  """Head outputs that predict exactly the assigned targets: large logits at positives, exact face distances."""
  m = config.model
  points = targets_lib.level_points(origin, m.n_voxels, m.voxel_size, 3)
  assigned = targets_lib.assign_targets(points, boxes, labels, box_mask, limit=config.head.limit,
                                        topk=config.head.centerness_topk)
  flat = jnp.concatenate([p.reshape(-1, 3) for p in points])
  positive = assigned['labels'] >= 0
  n_classes = len(config.data.class_names)
  cls = jnp.where(positive[:, None] & (jnp.arange(n_classes) == assigned['labels'][:, None]), 12.0, -12.0)
  ctr = jnp.where(positive, 4.0 + 4.0 * assigned['centerness'], -12.0)
  corners = assigned['box_targets']
  reg = jnp.stack([flat[:, 0] - corners[:, 0], corners[:, 3] - flat[:, 0], flat[:, 1] - corners[:, 1],
                   corners[:, 4] - flat[:, 1], flat[:, 2] - corners[:, 2], corners[:, 5] - flat[:, 2]], -1)
  return _per_level(points, cls, ctr, jnp.where(positive[:, None], reg, 0.1)), assigned


def test_perfect_head_outputs_score_map_one_on_every_level(root):
  # 16^3 voxels of 0.4 m (the coarsest level then has 4 locations per axis, enough for the level rule to pick
  # it): a small, a middle and a room-sized box land on levels 0, 1 and 2.
  config = _tiny(root, **{'model.n_voxels': (16, 16, 16)})
  origin = jnp.asarray([0.0, 0.0, 1.0])
  boxes = jnp.asarray([[-1.6, -1.6, 0.6, 0.9, 0.9, 0.9], [1.0, 1.0, 1.0, 3.0, 3.0, 3.0],
                       [0.0, 0.0, 1.0, 5.6, 5.6, 5.6]], jnp.float32)
  labels = jnp.asarray([2, 0, 4], jnp.int32)
  mask = jnp.ones((3,), bool)
  outputs, assigned = _perfect_outputs(config, origin, boxes, labels, mask)
  assert sorted(np.asarray(assigned['level_of_box']).tolist()) == [0, 1, 2]
  outputs['count'] = jnp.ones(tuple(config.model.n_voxels), jnp.float32)
  dets = jax.device_get(jax.jit(lambda o: eval_lib.detect_scene(o, origin, config))(outputs))
  keep = dets['valid'].astype(bool)
  prediction = {k: dets[k][keep] for k in ('boxes', 'scores', 'labels')}
  results = metrics.indoor_map([prediction], [{'boxes': np.asarray(boxes), 'labels': np.asarray(labels)}],
                               iou_thresholds=(0.25, 0.5), class_names=tuple(config.data.class_names))
  assert results['mAP_0.25'] == pytest.approx(1.0) and results['mAP_0.50'] == pytest.approx(1.0)


def _perfect_oriented_outputs(config, origin, boxes, labels, box_mask):
  """Oriented head outputs that predict the assigned boxes exactly: the face distances in each box's own frame
  (the location's offset turned by -yaw) and the box's yaw."""
  m = config.model
  points = targets_lib.level_points(origin, m.n_voxels, m.voxel_size, 3)
  assigned = targets_lib.assign_targets(points, boxes, labels, box_mask, limit=config.head.limit,
                                        topk=config.head.centerness_topk, oriented=True)
  flat = jnp.concatenate([p.reshape(-1, 3) for p in points])
  positive = assigned['labels'] >= 0
  n_classes = len(config.data.class_names)
  cls = jnp.where(positive[:, None] & (jnp.arange(n_classes) == assigned['labels'][:, None]), 12.0, -12.0)
  ctr = jnp.where(positive, 4.0 + 4.0 * assigned['centerness'], -12.0)
  box = assigned['box_targets']
  yaw = box[:, 6]
  dx, dy = flat[:, 0] - box[:, 0], flat[:, 1] - box[:, 1]
  local = jnp.stack([jnp.cos(yaw) * dx + jnp.sin(yaw) * dy, jnp.cos(yaw) * dy - jnp.sin(yaw) * dx,
                     flat[:, 2] - box[:, 2]], -1)
  half = box[:, 3:6] / 2
  reg = jnp.stack([local[:, 0] + half[:, 0], half[:, 0] - local[:, 0], local[:, 1] + half[:, 1],
                   half[:, 1] - local[:, 1], local[:, 2] + half[:, 2], half[:, 2] - local[:, 2], yaw], -1)
  return _per_level(points, cls, ctr, jnp.where(positive[:, None], reg, 0.1)), assigned


def test_perfect_oriented_head_outputs_score_map_one_on_every_level(root):
  config = _tiny(root, **{'model.n_voxels': (16, 16, 16), 'head.oriented': True})
  origin = jnp.asarray([0.0, 0.0, 1.0])
  boxes = jnp.asarray([[-1.6, -1.6, 0.6, 1.6, 0.5, 0.9, 1.3], [1.0, 1.0, 1.0, 3.4, 2.4, 3.0, -1.1],
                       [0.0, 0.0, 1.0, 5.6, 5.0, 5.6, 0.3]], jnp.float32)
  labels = jnp.asarray([2, 0, 4], jnp.int32)
  mask = jnp.ones((3,), bool)
  outputs, assigned = _perfect_oriented_outputs(config, origin, boxes, labels, mask)
  assert sorted(np.asarray(assigned['level_of_box']).tolist()) == [0, 1, 2]
  outputs['count'] = jnp.ones(tuple(config.model.n_voxels), jnp.float32)
  dets = jax.device_get(jax.jit(lambda o: eval_lib.detect_scene(o, origin, config))(outputs))
  keep = dets['valid'].astype(bool)
  assert dets['boxes'].shape[-1] == 7
  prediction = {k: dets[k][keep] for k in ('boxes', 'scores', 'labels')}
  truth = {'boxes': np.asarray(boxes), 'labels': np.asarray(labels)}
  results = metrics.indoor_map([prediction], [truth], iou_thresholds=(0.25, 0.5),
                               class_names=tuple(config.data.class_names))
  assert results['mAP_0.25'] == pytest.approx(1.0) and results['mAP_0.50'] == pytest.approx(1.0)
  # The same predictions with their yaw dropped miss the turned boxes: the metric reads the yaw.
  flat = dict(prediction, boxes=prediction['boxes'][:, :6])
  assert metrics.indoor_map([flat], [truth], iou_thresholds=(0.5,),
                            class_names=tuple(config.data.class_names))['mAP_0.50'] < 1.0


def test_two_scenes_on_one_device_are_the_mean_of_each_alone(root):
  config = _tiny(root, 'depth')
  model = train_lib.create_model(config)
  variables = train_lib.init_variables(config, model)
  pair = _batch(config, num_scenes=2, train=False)
  # Evaluation mode (running statistics, deterministic rays) so that a scene does not see its batch mates.
  terms_of = jax.jit(lambda b: objective.compute_losses(model.apply(variables, b, train=False, render=True), b,
                                                        config))
  together = terms_of(pair)
  alone = [terms_of(jax.tree.map(lambda x, s=s: x[s:s + 1], pair)) for s in range(2)]
  for name in ('cls', 'centerness', 'bbox', 'photometric', 'depth', 'total'):
    want = 0.5 * (float(alone[0][name]) + float(alone[1][name]))
    np.testing.assert_allclose(float(together[name]), want, rtol=2e-5, err_msg=name)


def test_nerf_only_training_raises_the_held_out_psnr(root):
  """A short NeRF-only run on one room (fixed seeds) must render its held-out target view better than the
  initialisation does: a change that cuts the rendering's gradient path fails here.

  With the squared colour error: the path from the rendering to the field is the same for both kinds, and the
  margin was set on it (14.4 -> 18.3 dB). The default's absolute error climbs slower on this room (14.40 -> 16.11
  dB at step 60, measured), so the same margin would test the loss's speed rather than the path; its own value
  and gradient are checked in tests/test_losses.py."""
  config = _tiny(root, 'nerf_only', **{'nerf.photometric_loss': 'l2'})
  model = train_lib.create_model(config)
  variables = train_lib.init_variables(config, model, seed=0)
  batch = _batch(config)
  # The config's own rate (1e-3): at 3e-3 the held-out PSNR swung by 3-6 dB from one step to the next (measured
  # every 6 steps), so where step 60 landed depended on float rounding (17.9 dB at XLA's optimisation level 2, 16.0 at
  # level 0, from 14.4). At 1e-3 it climbs steadily: 18.3 and 18.5 dB at step 60 on the two levels.
  tx = optax.adam(config.optim.lr)
  params, batch_stats = variables['params'], variables['batch_stats']
  opt_state = tx.init(params)

  @jax.jit
  def step(params, batch_stats, opt_state, key):
    terms, grads, batch_stats = train_lib.loss_and_grads(config, model, params, batch_stats, batch, key)
    updates, opt_state = tx.update(grads, opt_state, params)
    return optax.apply_updates(params, updates), batch_stats, opt_state, terms

  render = novel_views.make_render_fn(config, model)
  margin = config.nerf.margin
  target = np.asarray(batch['target_images'][0, 0], np.float32)[margin:-margin, margin:-margin] / 255.0

  def held_out_psnr(params, batch_stats):
    out = jax.device_get(render({'params': params, 'batch_stats': batch_stats}, batch, 0))
    return metrics.psnr(np.clip(out['rgb'], 0.0, 1.0), target)

  before = held_out_psnr(params, batch_stats)
  for index in range(LEARNING_STEPS):
    params, batch_stats, opt_state, terms = step(params, batch_stats, opt_state,
                                                 jax.random.key(index, impl=config.rng_impl))
  after = held_out_psnr(params, batch_stats)
  assert np.isfinite(float(terms['photometric']))
  assert after >= before + LEARNING_MARGIN_DB, (before, after)


def test_nerf_variants_switch_between_the_original_and_the_learning_branch(root):
  original = _tiny(root, 'nerf_original').nerf
  changed = _tiny(root, **{'nerf.depth_loss': 'weights'})
  config_defaults.apply_common_variant(changed, 'nerf_original')
  assert changed.nerf.depth_loss == 'expected'        # the variant restores it whatever came before
  assert (original.density_activation, original.density_bias, original.alpha_spacing, original.color_mode,
          original.opacity_grad_scale, original.variance_scale, original.n_importance,
          original.depth_weight, original.photometric_loss) == ('relu', 0.0, False, 'mlp', 1.0, 1.0, 0, 1.0, 'l2')
  scannet = config_utils.load_config('configs/scannet.py:depth').nerf
  assert (scannet.density_activation, scannet.color_mode, scannet.opacity_grad_scale,
          scannet.depth_weight, scannet.photometric_loss, scannet.depth_loss) == ('relu', 'mlp', 1.0, 1.0, 'l2',
                                                                                  'expected')
  learns = config_utils.load_config('configs/scannet.py:nerf_learns')
  default = _tiny(root)
  assert (default.nerf.depth_weight, default.nerf.photometric_loss) == (0.1, 'l1')
  for key in ('density_activation', 'density_bias', 'alpha_spacing', 'color_mode', 'opacity_grad_scale',
              'depth_weight', 'photometric_loss'):
    assert learns.nerf[key] == default.nerf[key], key
  assert learns.model.opacity_floor == default.model.opacity_floor == 0.5
  assert _tiny(root, 'nerf_original').model.opacity_floor == 0.0
  assert config_utils.load_config('configs/scannet.py').model.opacity_floor == 0.0
  # The synthetic default has the density's spatial context, the NeRF rate x 3 and the sharp rendering colour
  # (so has `depth`, which adds the depth loss); the tiny config and ScanNet's have none of them, `context` turns
  # the context on anywhere and `nerf_original` all three off.
  synthetic_default = config_utils.load_config('configs/synthetic.py:depth')
  assert synthetic_default.nerf.context_channels == 16 and synthetic_default.nerf.depth_supervision
  assert (synthetic_default.optim.nerf_lr_mult, synthetic_default.eval.nvs_color_sharpness) == (3.0, 1000.0)
  assert synthetic_default.nerf.color_sharpness == 0.0
  original_branch = config_utils.load_config('configs/synthetic.py:nerf_original')
  assert (original_branch.nerf.context_channels, original_branch.optim.nerf_lr_mult,
          original_branch.eval.nvs_color_sharpness) == (0, 1.0, -1.0)
  assert (default.optim.nerf_lr_mult, default.eval.nvs_color_sharpness) == (1.0, -1.0)
  depth_context = config_utils.load_config('configs/synthetic.py:depth,context')
  assert depth_context.nerf.context_channels == 16 and depth_context.nerf.depth_supervision
  assert config_utils.load_config('configs/synthetic.py:context,nerf_original').nerf.context_channels == 0
  assert config_utils.load_config('configs/scannet.py:context').nerf.context_channels == 16
  per_point = config_utils.load_config('configs/synthetic.py:depth,per_point')
  assert (per_point.nerf.context_channels, per_point.optim.nerf_lr_mult, per_point.eval.nvs_color_sharpness,
          per_point.nerf.depth_supervision) == (0, 1.0, -1.0, True)
  with_context = _tiny(root, **{'nerf.context_channels': 8})
  with with_context.unlocked():
    config_defaults.apply_common_variant(with_context, 'nerf_original')
  assert with_context.nerf.context_channels == 0
  assert default.nerf.context_channels == scannet.context_channels == 0
  # The synthetic schedule: 14 epochs evaluated at the end; `epochs12` the earlier 12 evaluated every 4, with the
  # rest of the config (here `:depth`'s) kept.
  schedule = lambda c: (c.optim.epochs, tuple(c.optim.decay_epochs), c.train.eval_every_epochs, c.train.eval_at_end)
  assert schedule(synthetic_default) == (14, (10, 13), 0, True)
  depth_12 = config_utils.load_config('configs/synthetic.py:depth,epochs12')
  assert schedule(depth_12) == (12, (8, 11), 4, True)
  assert depth_12.nerf.depth_supervision and depth_12.nerf.context_channels == 16
  # `epochs28` doubles the default's schedule, combined with any other variant (here `:baseline`, whose NeRF
  # branch stays off).
  baseline_28 = config_utils.load_config('configs/synthetic.py:baseline,epochs28')
  assert schedule(baseline_28) == (28, (20, 26), 0, True)
  assert not baseline_28.nerf.enabled and baseline_28.seed == synthetic_default.seed
  # An unknown name is refused with every known one listed: the common variants and the file's own.
  with pytest.raises(errors.ConfigError, match="Unknown variant 'tinny'") as refused:
    config_utils.load_config('configs/synthetic.py:tinny')
  for name in (*config_defaults.COMMON_VARIANTS, 'tiny', 'per_point', 'epochs12', 'epochs28'):
    assert name in str(refused.value), name


def _with_neck_input(model):
  """A jitted (variables, batch) -> (evaluation outputs, the volume the 3D neck is called with)."""
  return jax.jit(lambda v, b: helpers.apply_with_neck_input(model, v, b, train=False))


def _variables_for(config, variables):
  """`variables` for another neck input width: the leaves whose shape the config changes (the neck's first
  convolutions) are zeros, every other leaf is the given one."""
  shapes = train_lib.init_variables(config, abstract=True)
  return jax.tree.map(lambda shape, value: value if value.shape == shape.shape else jnp.zeros(shape.shape,
                                                                                            shape.dtype),
                      shapes, variables)


def test_opacity_mode_builds_the_neck_input(root):
  """'gate' (the original): the neck reads g * V; 'concat': [V, g * V, alpha], with the gate g = f + (1 - f) alpha
  (f = model.opacity_floor; the original's f = 0 gives alpha * V, f = 1 the ungated V); V is the lifted volume of
  the model without opacity (same backbone parameters), and unobserved voxels are zero in every channel. One set
  of parameters serves every case (the concat neck's wider first layers are zeros: the neck's input does not
  depend on them)."""
  base = _tiny(root)
  variables = train_lib.init_variables(base, train_lib.create_model(base))
  batch = _batch(base, train=False)
  plain_config = _tiny(root, **{'model.use_opacity': False})
  _, plain = _with_neck_input(train_lib.create_model(plain_config))(variables, batch)
  plain = np.asarray(plain, np.float64)
  c = plain.shape[-1]
  for mode, floor in (('gate', 0.0), ('concat', 0.0), ('gate', 0.5), ('gate', 1.0), ('concat', 0.25)):
    config = _tiny(root, **{'model.opacity_mode': mode, 'model.opacity_floor': floor})
    outputs, volume = _with_neck_input(train_lib.create_model(config))(_variables_for(config, variables), batch)
    alpha, observed = np.asarray(outputs['alpha']), np.asarray(outputs['count']) > 0
    assert 0.0 < alpha[observed].min() < alpha[observed].max() < 1.0
    volume = np.asarray(volume, np.float64)
    gated = plain * (floor + (1.0 - floor) * alpha[..., None])
    if mode == 'gate':
      assert volume.shape == plain.shape
      np.testing.assert_allclose(volume, gated, rtol=1e-4, atol=1e-4, err_msg=f'{mode} {floor}')
    else:
      assert volume.shape[-1] == 2 * c + 1
      np.testing.assert_allclose(volume[..., :c], plain, rtol=1e-5, atol=1e-6)
      np.testing.assert_allclose(volume[..., c:2 * c], gated, rtol=1e-4, atol=1e-4, err_msg=f'{mode} {floor}')
      np.testing.assert_allclose(volume[..., 2 * c], np.where(observed, alpha, 0.0), rtol=1e-4, atol=1e-5)
    assert not np.any(volume[~observed]) and np.any(volume[observed])
    if floor == 1.0:
      np.testing.assert_allclose(volume, plain, rtol=1e-5, atol=1e-6)
  with pytest.raises(ValueError, match='opacity_mode'):
    bad = _tiny(root, **{'model.opacity_mode': 'sum'})
    train_lib.init_variables(bad, train_lib.create_model(bad), abstract=True)
  with pytest.raises(ValueError, match='opacity_floor=1.5'):
    bad = _tiny(root, **{'model.opacity_floor': 1.5})
    train_lib.init_variables(bad, train_lib.create_model(bad), abstract=True)


def test_a_nerf_branch_cut_off_from_the_detector_leaves_it_bit_identical(root):
  """Same seed, same batch: with the opacity unused and the NeRF gradient kept off the 2D network, an AdamW step
  gives the detector (backbone, FPN, neck, head) exactly the parameters of `:baseline`. So nothing else
  couples the two (no shared random stream, no gradient clipping across them, no BatchNorm statistics, the same
  initial values), and a run with the NeRF branch differs from the baseline of its seed only through the opacity
  and the NeRF gradient into the backbone: a paired comparison. (With the NeRF gradient into the backbone it fails:
  after three training steps of this config the backbone differs from the baseline's by up to 6e-4, the FPN by
  6e-3.)"""
  from nerfdet_jax import sharding  # pylint: disable=import-outside-toplevel
  mesh = sharding.make_mesh(jax.devices()[:1])
  configs = {'baseline': _tiny(root, 'baseline'),
             'cut_off': _tiny(root, **{'model.use_opacity': False, 'nerf.feature_grad_scale': 0.0})}
  batch = {k: np.asarray(v) for k, v in _batch(configs['baseline']).items()}
  params = {}
  for name, config in configs.items():
    model = train_lib.create_model(config)
    tx = train_lib.make_optimizer(config, train_lib.init_variables(config, model, abstract=True)['params'], 4)
    state = train_lib.init_state(config, model, tx, mesh)
    step = train_lib.make_train_step(config, model, tx, mesh, donate=False)
    state, metrics = step(state, sharding.device_batch(batch, mesh))
    params[name] = jax.device_get(state.params)
    if name != 'baseline':
      assert float(metrics['photometric']) > 0         # the NeRF branch did train
  for module in ('backbone', 'fpn', 'neck', 'head'):
    for a, b in zip(jax.tree.leaves(params['baseline'][module]), jax.tree.leaves(params['cut_off'][module])):
      np.testing.assert_array_equal(a, b, err_msg=module)


def test_view_visibility_lifts_each_view_by_its_transmittance(root):
  """`model.view_visibility`: the neck reads the gate times the lifted P2 whose views are weighted by
  f + (1 - f) T, T = `lifting.view_transmittance` of the model's own voxel opacity from each camera, recomputed
  here from the model's P2 and alpha; f = 1 gives back the plain mean."""
  config = _tiny(root, **{'model.view_visibility': True, 'model.visibility_floor': 0.05})
  m = config.model
  model = train_lib.create_model(config)
  variables = train_lib.init_variables(config, model)
  batch = _batch(config, train=False)

  def apply(v, b):
    outputs, volume = helpers.apply_with_neck_input(
        model, v, b, train=False, render=False, capture_intermediates=lambda mdl, _: mdl.name == 'fpn')
    outputs, state = outputs
    return outputs, volume, state['intermediates']['fpn']['__call__'][0]

  outputs, volume, p2 = jax.jit(apply)(variables, batch)
  num_views = batch['images'].shape[1]
  p2 = np.asarray(p2, np.float32).reshape((num_views,) + p2.shape[1:])       # one scene
  alpha = np.asarray(outputs['alpha'][0])
  points = geometry.voxel_points(batch['origin'][0], m.n_voxels, m.voxel_size)
  world2cam = batch['world2cam'][0]
  transmittance = lifting.view_transmittance(alpha, points[0, 0, 0], m.voxel_size, world2cam, points,
                                             n_steps=m.visibility_steps)
  transmittance = np.asarray(transmittance)
  observed = np.asarray(outputs['count'][0]) > 0
  # The tiny model's opacity at initialisation hides some views of some voxels, and not all of them.
  assert transmittance.min() < 0.5 and transmittance.max() == 1.0
  intrinsics = geometry.scale_intrinsics(batch['intrinsics'][0], 1.0 / m.feature_stride)
  lifted, count = lifting.lift_views(p2, world2cam, intrinsics, points,
                                     view_weights=0.05 + 0.95 * transmittance)
  gate = m.opacity_floor + (1.0 - m.opacity_floor) * alpha
  want = np.where(observed[..., None], np.asarray(lifted) * gate[..., None], 0.0)
  np.testing.assert_array_equal(np.asarray(outputs['count'][0]), np.asarray(count))
  np.testing.assert_allclose(np.asarray(volume[0]), want, rtol=1e-4, atol=1e-5)
  plain, _ = lifting.lift_views(p2, world2cam, intrinsics, points)
  assert np.abs(np.asarray(plain) - np.asarray(lifted))[observed].max() > 1e-3

  # Floor 1: every view counts alike, as without the switch (the same parameters: it adds none).
  off = _tiny(root)
  _, off_volume = _with_neck_input(train_lib.create_model(off))(variables, batch)
  one = _tiny(root, **{'model.view_visibility': True, 'model.visibility_floor': 1.0})
  _, one_volume = _with_neck_input(train_lib.create_model(one))(variables, batch)
  np.testing.assert_allclose(np.asarray(one_volume), np.asarray(off_volume), rtol=1e-5, atol=1e-6)
  for overrides, message in (({'model.use_opacity': False}, 'use_opacity=True'),
                             ({'model.visibility_floor': 1.5}, 'visibility_floor=1.5')):
    bad = _tiny(root, **{'model.view_visibility': True, **overrides})
    with pytest.raises(errors.ConfigError, match=message):
      train_lib.init_variables(bad, train_lib.create_model(bad), abstract=True)
