"""How much geometry the shared G-MLP has learnt: the opacity of the voxels the views see, and the rendered depth.

  .venv/bin/python tools/opacity_stats.py --ckpt=runs/synthetic [--scenes=4] [--split=validation] [--init]

For a checkpoint (a training workdir, or one of its step folders) and the config it was trained with, runs the
model in training mode (the NeRF branch on: rays from the target views) on the first --scenes scenes of --split and
prints one JSON line: quantiles of alpha over the observed voxels, and of the rendered and the true depth of the
valid rays (true depth only where the dataset has it). An alpha near 1 everywhere means the opacity weighting is
a constant and the volume carries no geometry (README, Results). Training mode only for the rays and samples: the
BatchNorm statistics are the checkpoint's when the config freezes them, else the batch's.
"""

import json
import os
import sys

from absl import app
from absl import flags
import jax
import jax.numpy as jnp
import numpy as np

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

from nerfdet_jax import checkpoint  # noqa: E402
from nerfdet_jax import train_lib  # noqa: E402
from nerfdet_jax.data import builders  # noqa: E402
from nerfdet_jax.data import pipeline  # noqa: E402

_CKPT = flags.DEFINE_string('ckpt', None, 'training workdir or checkpoint step folder', required=True)
_SCENES = flags.DEFINE_integer('scenes', 4, 'scenes to average over')
_SPLIT = flags.DEFINE_string('split', 'validation', 'dataset split')
_INIT = flags.DEFINE_bool('init', False, 'use freshly initialised variables (seed 0) instead of the checkpoint\'s')
QUANTILES = (0.05, 0.25, 0.5, 0.75, 0.95)


def _quantiles(values: np.ndarray) -> list[float] | None:
  return [round(float(q), 3) for q in np.quantile(values, QUANTILES)] if values.size else None


def main(argv):
  del argv
  workdir, state_dir = checkpoint.resolve_checkpoint(_CKPT.value)
  config = checkpoint.load_run_config(workdir)
  with config.unlocked():
    # Load the target views' depth and draw the rays where it is known, to compare with; only the losses (not
    # computed here) would read it otherwise.
    config.data.use_depth = True
    config.nerf.depth_supervision = config.nerf.enabled
  builders.ensure_prepared(config.data, progress=False)
  model = train_lib.create_model(config)
  if _INIT.value:
    restored = dict(train_lib.init_variables(config, model), step=0)
  else:
    restored = checkpoint.restore_variables(state_dir)
  variables = {'params': restored['params'], 'batch_stats': restored['batch_stats']}
  loader = pipeline.make_loader(config, _SPLIT.value, train=True, batch_size=1, process_index=0, process_count=1)

  @jax.jit
  def run(variables, batch, key):
    out, _ = model.apply(variables, batch, train=True, render=config.nerf.enabled, rngs={'nerf': key},
                         mutable=['batch_stats'])
    return out

  alphas, depths, true_depths = [], [], []
  for index in range(_SCENES.value):
    batch = {k: jnp.asarray(v) for k, v in next(loader).items() if k != 'scene_id'}
    out = run(variables, batch, jax.random.key(index, impl=config.rng_impl))
    alphas.append(np.asarray(out['alpha'])[np.asarray(out['count']) > 0])
    if 'nerf' in out:
      valid = np.asarray(out['nerf']['valid']).astype(bool)
      depths.append(np.asarray(out['nerf']['depth'])[valid])
      true = np.asarray(out['nerf']['target_depth'])[valid]
      true_depths.append(true[true > 0])
  alpha = np.concatenate(alphas)
  record = {'ckpt': 'init' if _INIT.value else state_dir, 'step': restored['step'], 'scenes': _SCENES.value,
            'quantiles': QUANTILES,
            'alpha_mean': round(float(alpha.mean()), 3), 'alpha': _quantiles(alpha),
            'alpha_above_0.95': round(float(np.mean(alpha > 0.95)), 3)}
  if depths:
    record['rendered_depth'] = _quantiles(np.concatenate(depths))
    record['true_depth'] = _quantiles(np.concatenate(true_depths))
  print(json.dumps(record))


if __name__ == '__main__':
  app.run(main)
