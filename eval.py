"""Evaluates a trained NeRF-Det.

  python eval.py --ckpt=runs/scannet_r50                # latest checkpoint of a run, its own config
  python eval.py --ckpt=runs/scannet_r50/best            # the best checkpoint by mAP@0.25
  python eval.py --ckpt=runs/synthetic/checkpoints/1200 --nvs
  python eval.py --ckpt=... --config=configs/scannet.py  # another config (model fields must match the run's)

Prints the per-class AP table at IoU 0.25 / 0.5 with mAP and mAR, writes results.json and predictions.json (boxes,
scores, labels per scene) into --out (default: <workdir>/eval_<step>).
"""

import os

from absl import app
from absl import flags
from absl import logging
import jax
from ml_collections import config_flags

from nerfdet_jax import checkpoint as ckpt_lib
from nerfdet_jax import cli
from nerfdet_jax import eval_lib
from nerfdet_jax import metrics
from nerfdet_jax import sharding
from nerfdet_jax import train_lib

_CKPT = flags.DEFINE_string('ckpt', None, 'A training workdir, its best/ folder, or one checkpoint step folder.',
                            required=True)
_CONFIG = config_flags.DEFINE_config_file('config', None, 'Config (default: the one saved with the run).',
                                          lock_config=True)
_SPLIT = flags.DEFINE_string('split', None, 'Split to evaluate (default: config.data.val_split).')
_OUT = flags.DEFINE_string('out', None, 'Output folder (default: <workdir>/eval_<step>).')
_NVS = flags.DEFINE_bool('nvs', False, 'Also render the held-out target views: PSNR, SSIM, depth metrics, PNGs.')
_MAX_SCENES = flags.DEFINE_integer('max_scenes', -1, 'Evaluate at most this many scenes (-1: all).')


def main(argv):
  cli.quiet_library_logs()
  if len(argv) > 1:
    raise app.UsageError(f'Unexpected arguments: {argv[1:]}')
  workdir, state_dir = ckpt_lib.resolve_checkpoint(_CKPT.value)
  config = _CONFIG.value
  if config is None:
    config = ckpt_lib.load_run_config(workdir)
  else:
    saved = ckpt_lib.read_config_dict(workdir)
    if saved is not None:
      diff = ckpt_lib.diff_configs(saved, ckpt_lib.config_dict(config), only=ckpt_lib.MODEL_PREFIXES)
      if diff:
        raise ckpt_lib.IncompatibleCheckpointError(
            f'--config does not match the model of {workdir!r}:\n{ckpt_lib.format_diff(diff)}')
  sharding.set_cpu_devices(config.train.cpu_devices)
  sharding.initialize_distributed(config.train.coordinator_address, config.train.num_processes,
                                  config.train.process_id)
  restored = ckpt_lib.restore_variables(state_dir)
  step = restored.pop('step')
  logging.info('Evaluating %s (step %d)', state_dir, step)
  mesh = sharding.make_mesh()
  model = train_lib.create_model(config)
  variables = jax.device_put(restored, sharding.replicated(mesh))
  out_dir = _OUT.value or os.path.join(workdir, f'eval_{step}')
  results, _ = eval_lib.evaluate(config, model, variables, mesh, split=_SPLIT.value, max_scenes=_MAX_SCENES.value,
                                 out_dir=out_dir, nvs=_NVS.value or config.eval.nvs, step=step)
  print(metrics.format_ap_table(results, tuple(config.data.class_names), tuple(config.eval.iou_thresholds)))
  if 'nvs_psnr' in results:
    print('NVS: ' + ', '.join(f'{k[4:]}={v:.4f}' for k, v in results.items() if k.startswith('nvs_')))
  print(f'Wrote {os.path.join(out_dir, "results.json")}')


if __name__ == '__main__':
  app.run(main)
