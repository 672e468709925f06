"""How much geometry the shared G-MLP has learnt: the opacity of the voxels the views see, against the surfaces.

  .venv/bin/python tools/opacity_stats.py --ckpt=runs/synthetic [--scenes=8] [--split=validation] [--init]
      [--config=configs/synthetic.py]   (with --init: the config to initialise)

For a checkpoint (a training workdir, or one of its step folders) and the config it was trained with, runs the
model in evaluation mode (the evaluation's views, no origin shift; the NeRF branch's rays from the held-out target
view with deterministic samples) on the first --scenes scenes of --split and prints one JSON line:
  - quantiles of alpha over the observed voxels, its mean and the share above 0.95;
  - on the synthetic rooms, from the generator's geometry: the share of alpha > 0.5 at observed voxels within one
    voxel edge of a surface ('surface') and at those in free space farther than 0.5 m from any surface ('free'):
    a density that follows the scene has the first high and the second low;
  - quantiles of the rendered and the true depth of the valid rays, and their mean absolute difference;
  - the views' transmittance through that opacity (`lifting.view_transmittance`, what `model.view_visibility`
    weights the lifting by, computed whether or not the checkpoint uses it): over the (voxel, view) pairs the
    lifting reads at observed voxels, the share with T < 0.5 ('hidden'), overall and at the surface / free voxels,
    and the mean over observed voxels of sum_v T_v / count (the share of a voxel's views that reach it).
"""

import json

from absl import app
from absl import flags
import jax
import jax.numpy as jnp
import numpy as np

from nerfdet_jax import checkpoint
from nerfdet_jax import cli
from nerfdet_jax import geometry
from nerfdet_jax import lifting
from nerfdet_jax import metrics
from nerfdet_jax import train_lib
from nerfdet_jax.data import builders
from nerfdet_jax.data import pipeline
from nerfdet_jax.data import synthetic
from nerfdet_jax.models import nerfdet

_CKPT = flags.DEFINE_string('ckpt', None, 'training workdir or checkpoint step folder (not needed with --init)')
_CONFIG = cli.define_config_file('config', None, 'with --init: the config to initialise', lock_config=True)
_SCENES = flags.DEFINE_integer('scenes', 8, 'scenes to average over')
_SPLIT = flags.DEFINE_string('split', None, 'dataset split (default: config.data.val_split)')
_INIT = flags.DEFINE_bool('init', False, 'use freshly initialised variables (seed 0) instead of a checkpoint\'s')
QUANTILES = (0.05, 0.25, 0.5, 0.75, 0.95)
FREE_DISTANCE = 0.5    # metres: "in front of a surface", well away from it


def _quantiles(values: np.ndarray) -> list[float] | None:
  return [round(float(q), 3) for q in np.quantile(values, QUANTILES)] if values.size else None


def surface_masks(room: synthetic.Room, points: np.ndarray, observed: np.ndarray,
                  voxel_edge: float) -> tuple[np.ndarray, np.ndarray]:
  """Flat masks of the observed voxels near a surface (within `voxel_edge`) and of those in free space farther
  than FREE_DISTANCE from one."""
  distance, free = synthetic.surface_distance(room, points.reshape(-1, 3))
  observed = observed.reshape(-1)
  return observed & (distance <= voxel_edge), observed & free & (distance > FREE_DISTANCE)


def main(argv):
  del argv
  if _INIT.value:
    if _CONFIG.value is None:
      raise app.UsageError('--init needs --config=<config file[:variant]>.')
    config, restored = _CONFIG.value, None
  else:
    if not _CKPT.value:
      raise app.UsageError('--ckpt=<run folder or checkpoint step folder> is required (or --init --config=...).')
    workdir, state_dir = checkpoint.resolve_checkpoint(_CKPT.value)
    config = checkpoint.with_defaults(checkpoint.load_run_config(workdir))
    restored = checkpoint.restore_variables(state_dir)
  with config.unlocked():
    config.data.use_depth = True        # the true depth of the rays, to compare with
    config.runtime.worker_count = 0
  builders.ensure_prepared(config.data, progress=False)
  model = train_lib.create_model(config)
  if restored is None:
    restored = dict(train_lib.init_variables(config, model), step=0)
  variables = {'params': restored['params'], 'batch_stats': restored['batch_stats']}
  split = _SPLIT.value or config.data.val_split
  loader = pipeline.make_loader(config, split, train=False, batch_size=1, process_index=0, process_count=1)
  render = bool(config.nerf.enabled)

  @jax.jit
  def run(variables, batch):
    return model.apply(variables, batch, train=False, render=render)

  settings = synthetic.generator_settings(config.data) if config.data.name == 'synthetic_rooms' else None
  m = config.model
  voxel_edge = float(max(m.voxel_size))
  alphas, near_hits, far_hits, depths, true_depths = [], [], [], [], []
  hidden = {}
  feat_hw = nerfdet.lifted_map_hw(config)
  for index, host_batch in enumerate(loader):
    if index >= _SCENES.value:
      break
    batch = {k: jnp.asarray(v) for k, v in host_batch.items() if k != 'scene_id'}
    out = jax.device_get(run(variables, batch))
    alpha, observed = np.asarray(out['alpha'][0]), np.asarray(out['count'][0]) > 0
    alphas.append(alpha[observed])
    points = np.asarray(geometry.voxel_points(jnp.asarray(host_batch['origin'][0]), m.n_voxels, m.voxel_size))
    near_mask = free_mask = None
    if settings is not None:
      scene_id = str(host_batch['scene_id'][0])
      split_name, scene_index = scene_id.rsplit('_', 1)
      room = synthetic.generate_room(settings, split_name, int(scene_index))
      near_mask, free_mask = surface_masks(room, points, observed, voxel_edge)
      near_hits.append(alpha.reshape(-1)[near_mask] > 0.5)
      far_hits.append(alpha.reshape(-1)[free_mask] > 0.5)
    world2cam = batch['world2cam'][0]
    transmittance = lifting.view_transmittance(alpha, points[0, 0, 0], m.voxel_size, world2cam, points,
                                               n_steps=m.visibility_steps)
    seen = lifting.lifted_views(world2cam, geometry.scale_intrinsics(batch['intrinsics'][0], 1.0 / m.feature_stride),
                                points, feat_hw)
    views = transmittance.shape[0]
    shares = metrics.hidden_view_shares(np.asarray(transmittance).reshape(views, -1),
                                        np.asarray(seen).reshape(views, -1), near_mask, free_mask)
    for key, values in shares.items():
      hidden.setdefault(key, []).append(values)
    if 'nerf' in out:
      valid = np.asarray(out['nerf']['valid'][0]).astype(bool)
      true = np.asarray(out['nerf']['target_depth'][0])
      has = valid & (true > 0)
      depths.append(np.asarray(out['nerf']['depth'][0])[has])
      true_depths.append(true[has])
  alpha = np.concatenate(alphas)
  record = {'ckpt': 'init' if _INIT.value else state_dir, 'step': int(restored['step']), 'split': split,
            'scenes': len(alphas), 'quantiles': QUANTILES, 'alpha_mean': round(float(alpha.mean()), 3),
            'alpha': _quantiles(alpha), 'alpha_above_0.95': round(float(np.mean(alpha > 0.95)), 3)}
  if near_hits:
    record['surface_alpha_above_0.5'] = round(float(np.mean(np.concatenate(near_hits))), 3)
    record['free_alpha_above_0.5'] = round(float(np.mean(np.concatenate(far_hits))), 3)
  joined = {key: np.concatenate(values) for key, values in hidden.items()}
  for key, name in (('all', 'hidden_views'), ('near', 'surface_hidden_views'), ('free', 'free_hidden_views')):
    if key in joined and joined[key].size:
      record[name] = round(float(np.mean(joined[key])), 3)
  if 'reach' in joined:
    record['views_reaching'] = round(float(np.mean(joined['reach'])), 3)
  if depths:
    depth, true = np.concatenate(depths), np.concatenate(true_depths)
    record['rendered_depth'] = _quantiles(depth)
    record['true_depth'] = _quantiles(true)
    record['depth_mae'] = round(float(np.mean(np.abs(depth - true))), 3) if depth.size else None
  print(json.dumps(record))


if __name__ == '__main__':
  app.run(main)
