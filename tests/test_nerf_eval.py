"""Measuring the NeRF branch: the step's diagnostics, the ceiling / floor references, the paper's novel-view
protocol (nearest sources), on hand-made cases and the tiny synthetic rooms."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from nerfdet_jax import config_utils
from nerfdet_jax import errors
from nerfdet_jax import geometry
from nerfdet_jax import lifting
from nerfdet_jax import eval_lib
from nerfdet_jax import novel_views
from nerfdet_jax import metrics
from nerfdet_jax import nerf_bounds
from nerfdet_jax import objective
from nerfdet_jax import train_lib
from nerfdet_jax.data import builders
from nerfdet_jax.data import pipeline
from nerfdet_jax.data import transforms
from nerfdet_jax.data import synthetic
from tests.helpers import look_at


def test_nerf_diagnostics_closed_forms():
  rgb = np.full((1, 4, 3), 0.5, np.float32)
  target = rgb + np.array([0.1, -0.1, 0.1], np.float32)     # per-channel squared error 0.01 -> 20 dB
  valid = np.array([[True, True, True, False]])
  target_rgb = target.copy()
  target_rgb[0, 3] = 0.0                                     # an invalid ray's error does not count
  depth = np.array([[1.0, 2.0, 3.0, 9.0]], np.float32)
  target_depth = np.array([[1.5, 0.0, 2.0, 1.0]], np.float32)  # ray 1 has no depth
  alpha = np.linspace(0.0, 1.0, 101, dtype=np.float32).reshape(1, 101)
  count = np.ones((1, 101), np.float32)
  count[0, 90:] = 0                                          # alphas 0.90 .. 1.00 unseen
  out = objective.nerf_diagnostics({
      'nerf': {'rgb': rgb, 'target_rgb': target_rgb, 'valid': valid, 'depth': depth, 'target_depth': target_depth},
      'alpha': alpha, 'count': count})
  np.testing.assert_allclose(out['nerf_psnr'], 20.0, rtol=1e-4)
  np.testing.assert_allclose(out['nerf_depth_mae'], (0.5 + 1.0) / 2, rtol=1e-6)
  seen = alpha[0, :90]
  np.testing.assert_allclose(out['alpha_mean'], seen.mean(), rtol=1e-5)
  np.testing.assert_allclose(out['alpha_q50'], np.quantile(seen, 0.5), rtol=1e-5)
  np.testing.assert_allclose(out['alpha_q95'], np.quantile(seen, 0.95), rtol=1e-5)
  np.testing.assert_allclose(out['alpha_above_0.5'], np.mean(seen > 0.5), rtol=1e-6)
  no_depth = objective.nerf_diagnostics({'nerf': {'rgb': rgb, 'target_rgb': target_rgb, 'valid': valid,
                                                  'depth': depth, 'target_depth': np.zeros_like(depth)}})
  assert np.isnan(no_depth['nerf_depth_mae']) and 'alpha_mean' not in no_depth


def test_nearest_sources_by_position_and_direction():
  eyes = [[0.0, 0, 1], [1.0, 0, 1], [0.5, 0, 1], [3.0, 0, 1], [0.2, 0.0, 1]]
  looks = [[0, 5, 1], [0, 5, 1], [0.5, -5, 1], [3, 5, 1], [0.2, 5, 1]]
  cam2world = np.stack([np.linalg.inv(look_at(e, t)) for e, t in zip(eyes, looks)])
  # From frame 0: frame 4 (0.2 m, same direction), frame 1 (1 m), frame 3 (3 m), and frame 2 last: 0.5 m away
  # but looking the other way (pi radians).
  np.testing.assert_array_equal(transforms.nearest_sources(cam2world, 0, 4), [4, 1, 3, 2])
  np.testing.assert_array_equal(transforms.nearest_sources(cam2world, 0, 6), [4, 1, 3, 2, 4, 1])
  # Position only when the angle weighs nothing.
  np.testing.assert_array_equal(transforms.nearest_sources(cam2world, 0, 2, metres_per_radian=0.0), [4, 2])


def test_foreground_pixels_are_those_before_their_rows_median():
  depth = np.array([[3.0, 3.0, 3.0, 2.4, 2.6],      # median 3: 2.4 is 0.6 m in front, 2.6 only 0.4
                    [0.0, 1.0, 4.0, 4.0, 0.0],      # no depth at 0 and 4; median of (1, 4, 4) = 4
                    [0.0, 0.0, 0.0, 0.0, 0.0]])     # a row without depth has no foreground
  np.testing.assert_array_equal(metrics.foreground_pixels(depth),
                                [[False, False, False, True, False], [False, True, False, False, False],
                                 [False] * 5])
  np.testing.assert_array_equal(metrics.foreground_pixels(depth, gap=0.3)[0], [False] * 3 + [True, True])


def _room_views(room, frames, size=(48, 64)):
  intrinsics = synthetic.camera_intrinsics(size)
  out = [synthetic.render_view(room, room.cam2world[f], intrinsics, size) for f in frames]
  images = np.stack([o[0] for o in out])
  depth = np.stack([o[1] for o in out])
  world2cam = np.stack([np.linalg.inv(room.cam2world[f]) for f in frames]).astype(np.float32)
  return images, depth, world2cam, np.broadcast_to(intrinsics, (len(frames), 3, 3)).astype(np.float32)


def test_view_bounds_on_a_generated_room():
  settings = synthetic.generator_settings({'synthetic': dict(
      num_train_scenes=1, num_val_scenes=1, frames_per_scene=12, render_size=(48, 64), min_objects=3,
      max_objects=5, seed=3)})
  room = synthetic.generate_room(settings, 'val', 0)
  images, depth, world2cam, intrinsics = _room_views(room, range(12))
  kwargs = dict(near=0.2, far=8.0, n_samples=48, margin=4)
  # The target among its own sources: its colour at its own surface is the pixel itself (a closed form).
  own = nerf_bounds.view_bounds(images[5], depth[5], intrinsics[5], world2cam[5], images[5:6], world2cam[5:6],
                                intrinsics[5:6], min_views=1, **kwargs)
  assert own['true_depth_psnr'] > 60 and own['true_depth_seen'] == 1.0
  # Held out from 11 other views: the true-depth colours beat the lowest-variance sample, which beats a blur.
  sources = [f for f in range(12) if f != 5]
  held = nerf_bounds.view_bounds(images[5], depth[5], intrinsics[5], world2cam[5], images[sources],
                                 world2cam[sources], intrinsics[sources], **kwargs)
  assert held['true_depth_psnr'] > held['constant_psnr'] + 5
  assert held['min_variance_psnr'] > held['constant_psnr'] + 2
  assert 0.5 < held['true_depth_seen'] <= 1.0
  assert 0 < held['min_variance_depth_within_0.3m'] <= 1.0
  assert 'true_depth_weighted_psnr' not in held
  # The sources weighted by their direction: a vanishing sharpness is the plain mean, a finite one another colour.
  flat = nerf_bounds.view_bounds(images[5], depth[5], intrinsics[5], world2cam[5], images[sources],
                                 world2cam[sources], intrinsics[sources], color_sharpness=1e-6, **kwargs)
  assert flat['true_depth_weighted_psnr'] == pytest.approx(held['true_depth_psnr'], abs=1e-3)
  sharp = nerf_bounds.view_bounds(images[5], depth[5], intrinsics[5], world2cam[5], images[sources],
                                  world2cam[sources], intrinsics[sources], color_sharpness=10.0, **kwargs)
  assert abs(sharp['true_depth_weighted_psnr'] - held['true_depth_psnr']) > 0.01
  assert sharp['true_depth_psnr'] == held['true_depth_psnr']
  # Without the true geometry (the lowest-variance sample, a plane at the median depth) the weighted colours beat
  # a blur and stay under those at the true surface; with a vanishing sharpness, at the lowest-variance sample,
  # they are that bound's own mean colour.
  assert held['constant_psnr'] < sharp['plane_weighted_psnr'] < sharp['true_depth_weighted_psnr']
  assert sharp['min_variance_weighted_psnr'] < sharp['true_depth_weighted_psnr']
  assert flat['min_variance_weighted_psnr'] == pytest.approx(held['min_variance_psnr'], abs=1e-3)
  # View 5 has nothing before the walls: no foreground share to score.
  assert held['foreground_share'] == 0 and np.isnan(held['min_variance_foreground_within_0.3m'])
  assert np.isnan(held['min_variance_foreground_rmse']) and np.isnan(held['min_variance_foreground_delta_1_25'])
  assert held['min_variance_background_rmse'] == pytest.approx(held['min_variance_depth_rmse'])
  # View 3 has (a piece 0.5 m in front of its row's median depth): the share within 0.3 m is the pixel-weighted
  # mean of its foreground and background shares.
  others = [f for f in range(12) if f != 3]
  third = nerf_bounds.view_bounds(images[3], depth[3], intrinsics[3], world2cam[3], images[others],
                                  world2cam[others], intrinsics[others], **kwargs)
  front = metrics.foreground_pixels(depth[3, 4:-4, 4:-4])
  share = front[depth[3, 4:-4, 4:-4] > 0].mean()
  assert third['foreground_share'] == pytest.approx(share) and 0 < share < 0.5
  np.testing.assert_allclose(third['min_variance_depth_within_0.3m'],
                             share * third['min_variance_foreground_within_0.3m']
                             + (1 - share) * third['min_variance_background_within_0.3m'], rtol=1e-5)
  # So are delta1 and the squared error (the RMSE's square) of the two sides.
  np.testing.assert_allclose(third['min_variance_depth_delta_1_25'],
                             share * third['min_variance_foreground_delta_1_25']
                             + (1 - share) * third['min_variance_background_delta_1_25'], rtol=1e-5)
  np.testing.assert_allclose(third['min_variance_depth_rmse'] ** 2,
                             share * third['min_variance_foreground_rmse'] ** 2
                             + (1 - share) * third['min_variance_background_rmse'] ** 2, rtol=1e-5)
  # The constant floor by hand.
  crop = images[5, 4:-4, 4:-4].astype(np.float64) / 255
  mse = np.mean((crop - crop.reshape(-1, 3).mean(0)) ** 2)
  np.testing.assert_allclose(held['constant_psnr'], -10 * np.log10(mse), rtol=1e-4)


def test_patch_variance_is_the_mean_of_the_shifted_pixels_variances():
  """The lowest-variance bound's patch variance: per pixel of the patch, i.e. the mean over the patch's offsets
  of the plain colour variance of the sources shifted by that offset (numpy shifts, border pixels repeated); the
  mean colour is the pixel's own."""
  settings = synthetic.generator_settings({'synthetic': dict(
      num_train_scenes=1, num_val_scenes=1, frames_per_scene=8, render_size=(48, 64), min_objects=3,
      max_objects=4, seed=4)})
  images, depth, world2cam, intrinsics = _room_views(synthetic.generate_room(settings, 'val', 0), range(8))
  rgb = jnp.asarray(images[1:], jnp.float32) / 255.0
  cam2world = geometry.invert_rigid(jnp.asarray(world2cam[0]))
  pixels = jnp.asarray([[10.0, 12.0], [31.5, 20.0], [50.0, 30.0], [5.0, 40.0]])
  origins, directions = geometry.pixel_rays(pixels, jnp.asarray(intrinsics[0]), cam2world)
  points = jnp.concatenate([origins + t * directions for t in (1.5, 3.0)])
  w2c, intr = jnp.asarray(world2cam[1:]), jnp.asarray(intrinsics[1:])
  height, width = rgb.shape[1:3]
  patch_mean, patch_var, patch_views = nerf_bounds.colour_statistics(
      points, lifting.patch_colors(rgb, 1, 2), w2c, intr)
  variances = []
  for dy in (-1, 0, 1):
    for dx in (-1, 0, 1):
      rows = np.clip(np.arange(height) + 2 * dy, 0, height - 1)
      columns = np.clip(np.arange(width) + 2 * dx, 0, width - 1)
      shifted = np.asarray(rgb)[:, rows][:, :, columns]
      mean, variance, n_views = nerf_bounds.colour_statistics(points, jnp.asarray(shifted), w2c, intr)
      variances.append(np.asarray(variance))
      if (dy, dx) == (0, 0):
        np.testing.assert_allclose(patch_mean, mean, rtol=1e-6)
        np.testing.assert_array_equal(patch_views, n_views)
  assert (np.asarray(patch_views) >= 2).sum() >= 6     # variances of two or more views
  np.testing.assert_allclose(patch_var, np.mean(variances, axis=0), rtol=1e-3, atol=1e-7)
  # The bound with patches runs on the same view and scores a depth.
  kwargs = dict(near=0.2, far=8.0, n_samples=32, margin=4)
  patched = nerf_bounds.view_bounds(images[0], depth[0], intrinsics[0], world2cam[0], images[1:], world2cam[1:],
                                    intrinsics[1:], patch_radius=1, **kwargs)
  plain = nerf_bounds.view_bounds(images[0], depth[0], intrinsics[0], world2cam[0], images[1:], world2cam[1:],
                                  intrinsics[1:], **kwargs)
  assert 0 < patched['min_variance_depth_within_0.3m'] <= 1
  assert patched['min_variance_depth_rmse'] != plain['min_variance_depth_rmse']
  assert patched['true_depth_psnr'] == plain['true_depth_psnr']


@pytest.fixture(scope='module')
def tiny(tmp_path_factory):
  root = tmp_path_factory.mktemp('nerf_eval')
  config = config_utils.load_config('configs/synthetic.py:tiny', {
      'data.root': str(root / 'rooms'), 'data.data_dir': str(root / 'tfds'), 'eval.nvs_novel_views': 2,
      'eval.nvs_nearest_sources': 3})
  builders.ensure_prepared(config.data, progress=False)
  return config


def test_novel_view_examples_use_the_nearest_frames(tiny):
  scenes = list(pipeline.novel_view_examples(tiny, 'validation', 2, 3))
  assert len(scenes) == tiny.data.synthetic.num_val_scenes
  for examples in scenes:
    assert len(examples) == 2
    for example in examples:
      assert example['images'].shape[0] == 3 and example['target_images'].shape[0] == 1
      assert not np.any(np.all(np.isclose(example['world2cam'], example['target_world2cam'][0], atol=1e-6),
                               axis=(1, 2))), 'the novel view is among its sources'


def test_evaluate_novel_views_averages_per_scene(tiny, tmp_path):
  model = train_lib.create_model(tiny)
  variables = train_lib.init_variables(tiny, model)
  render = novel_views.make_render_fn(tiny, model)
  results = novel_views.evaluate_novel_views(tiny, model, variables, out_dir=str(tmp_path), render=render)
  assert results['nvs_nearest_scenes'] == tiny.data.synthetic.num_val_scenes
  # By hand: each view rendered alone, averaged per scene, then over scenes.
  per_scene, per_scene_median, per_scene_sides = [], [], []
  for examples in pipeline.novel_view_examples(tiny, 'validation', 2, 3):
    values, median_rmse, sides = [], [], {'foreground': [], 'background': []}
    for example in examples:
      batch = {k: jnp.asarray(np.asarray(v)[None]) for k, v in example.items() if k != 'scene_id'}
      out = jax.device_get(render(variables, batch, 0))
      margin = tiny.nerf.margin
      gt = example['target_images'][0, margin:-margin, margin:-margin].astype(np.float32) / 255
      values.append(-10 * np.log10(np.mean((np.clip(out['rgb'], 0, 1) - gt) ** 2)))
      gt_depth = example['target_depth'][0, margin:-margin, margin:-margin]
      has = gt_depth > 0
      median_rmse.append(np.sqrt(np.mean((out['median_depth'][has] - gt_depth[has]) ** 2)))
      # Foreground: more than 0.5 m before the median depth of its row; each side over the views that have it.
      row_median = np.array([np.median(row[row > 0]) if np.any(row > 0) else -np.inf for row in gt_depth])
      front = has & (gt_depth < row_median[:, None] - 0.5)
      for side, mask in (('foreground', front), ('background', has & ~front)):
        if mask.any():
          sides[side].append(np.sqrt(np.mean((out['depth'][mask] - gt_depth[mask]) ** 2)))
    per_scene.append(np.mean(values))
    per_scene_median.append(np.mean(median_rmse))
    per_scene_sides.append({side: np.mean(v) for side, v in sides.items() if v})
  np.testing.assert_allclose(results['nvs_nearest_psnr'], np.mean(per_scene), rtol=1e-4)
  np.testing.assert_allclose(results['nvs_nearest_median_depth_rmse'], np.mean(per_scene_median), rtol=1e-4)
  for side in ('foreground', 'background'):
    values = [scene[side] for scene in per_scene_sides if side in scene]
    assert values, f'no {side} pixels in the tiny rooms\' novel views'
    np.testing.assert_allclose(results[f'nvs_nearest_depth_{side}_rmse'], np.mean(values), rtol=1e-4)
  assert len(list(tmp_path.glob('nvs/*_novel1_view0.png'))) == tiny.data.synthetic.num_val_scenes


def test_mean_records_averages_each_key_over_the_records_that_have_it():
  records = [{'scene_id': 'a', 'psnr': 20.0, 'depth_background_rmse': 1.0},
             {'scene_id': 'b', 'psnr': 30.0, 'depth_foreground_rmse': 0.5, 'depth_background_rmse': 3.0},
             {'scene_id': 'c', 'psnr': np.nan, 'depth_foreground_rmse': 1.5}]
  assert metrics.mean_records(records) == {'psnr': 25.0, 'depth_background_rmse': 2.0,
                                               'depth_foreground_rmse': 1.0}


def test_novel_views_render_with_the_evaluation_sample_count(tiny):
  """config.eval.nvs_samples renders whole views with another sample count than training's (0: the same)."""
  model = train_lib.create_model(tiny)
  variables = train_lib.init_variables(tiny, model)
  example = next(iter(pipeline.novel_view_examples(tiny, 'validation', 1, 3)))[0]
  batch = {k: jnp.asarray(np.asarray(v)[None]) for k, v in example.items() if k != 'scene_id'}

  def rendered(samples):
    config = config_utils.load_config('configs/synthetic.py:tiny', {
        'data.root': tiny.data.root, 'data.data_dir': tiny.data.data_dir, 'eval.nvs_samples': samples})
    return jax.device_get(novel_views.make_render_fn(config, model)(variables, batch, 0))

  default, same, more = rendered(0), rendered(tiny.nerf.n_samples), rendered(3 * tiny.nerf.n_samples)
  np.testing.assert_array_equal(same['rgb'], default['rgb'])
  assert not np.allclose(more['depth'], default['depth'])
  # The samples span [near, far] either way: the expected depths stay inside it.
  assert np.all((more['depth'] >= tiny.nerf.near - 1e-5) & (more['depth'] <= tiny.nerf.far + 1e-5))
  with pytest.raises(errors.ConfigError, match='nvs_samples'):
    rendered(1)


def test_novel_views_render_with_the_evaluation_colour_sharpness(tiny):
  """config.eval.nvs_color_sharpness renders whole views with another colour sharpness than training's (< 0: the
  same): the colours change, the depth does not (the density never reads the weighted colour)."""
  model = train_lib.create_model(tiny)
  variables = train_lib.init_variables(tiny, model)
  example = next(iter(pipeline.novel_view_examples(tiny, 'validation', 1, 3)))[0]
  batch = {k: jnp.asarray(np.asarray(v)[None]) for k, v in example.items() if k != 'scene_id'}

  def rendered(sharpness, **overrides):
    config = config_utils.load_config('configs/synthetic.py:tiny', {
        'data.root': tiny.data.root, 'data.data_dir': tiny.data.data_dir, 'eval.nvs_color_sharpness': sharpness,
        **overrides})
    return jax.device_get(novel_views.make_render_fn(config, model)(variables, batch, 0))

  default, plain, sharp = rendered(-1.0), rendered(0.0), rendered(50.0)
  np.testing.assert_array_equal(plain['rgb'], default['rgb'])
  assert np.abs(sharp['rgb'] - default['rgb']).max() > 0.01
  np.testing.assert_array_equal(sharp['depth'], default['depth'])
  # Training's sharpness is what < 0 renders with.
  trained = rendered(-1.0, **{'nerf.color_sharpness': 50.0})
  np.testing.assert_allclose(trained['rgb'], sharp['rgb'], rtol=1e-6)
  with pytest.raises(errors.ConfigError, match='config.eval.nvs_color_sharpness=50.0 weights'):
    rendered(50.0, **{'nerf.color_mode': 'mlp'})


def test_second_evaluation_compiles_nothing(tiny, tmp_path):
  """The training loop keeps one Evaluator: its second call (new parameter values, same shapes) runs the programs
  compiled by the first, with detection, held-out views and the nearest-sources protocol all on."""
  from nerfdet_jax import compile_log  # pylint: disable=g-import-not-at-top
  from nerfdet_jax import sharding  # pylint: disable=g-import-not-at-top
  config = config_utils.load_config('configs/synthetic.py:tiny', {
      'data.root': tiny.data.root, 'data.data_dir': tiny.data.data_dir, 'eval.nvs_novel_views': 1,
      'eval.nvs_nearest_sources': tiny.data.eval_n_images - 1, 'eval.nvs_protocol': 'nearest'})
  model = train_lib.create_model(config)
  mesh = sharding.make_mesh()
  evaluator = eval_lib.Evaluator(config, model, mesh)
  first_variables, second_variables = (
      jax.device_put(train_lib.init_variables(config, model, seed=seed), sharding.replicated(mesh))
      for seed in (0, 1))
  with compile_log.backend_compilations() as compiles:
    first, _ = evaluator(first_variables, max_scenes=2, nvs=True)
    assert compiles, 'the listener saw no compilation: it measures nothing'
    compiled_by_first = len(compiles)
    second, _ = evaluator(second_variables, max_scenes=2, nvs=True, out_dir=str(tmp_path))
  assert len(compiles) == compiled_by_first, f'{len(compiles) - compiled_by_first} compilations in the second call'
  assert {'mAP_0.25', 'nvs_psnr', 'nvs_nearest_psnr'} <= set(second)
  assert first['nvs_psnr'] != second['nvs_psnr']      # other parameters were evaluated, not a cached result
