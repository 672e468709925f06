"""Evaluates a trained NeRF-Det.

  python eval.py --ckpt=runs/scannet_r50                # latest checkpoint of a run, its own config
  python eval.py --ckpt=runs/scannet_r50/best            # the best checkpoint by mAP@0.25
  python eval.py --ckpt=runs/synthetic/checkpoints/1200 --nvs
  python eval.py --ckpt=... --config=configs/scannet.py  # another config (model fields must match the run's)
  python eval.py --ckpt=runs/scannet_r50 --visualize=4   # + pictures of 4 scenes: views with boxes, top view, PLY
  python eval.py --ckpt=runs/scannet_r50 --scene=my_room # detection on your own capture (README, "Your own capture")

Prints the per-class AP table at IoU 0.25 / 0.5 with mAP and mAR, writes results.json and predictions.json (boxes,
scores, labels per scene) into --out (default: <workdir>/eval_<step>); --visualize adds <out>/visualize, --nvs
<out>/nvs. With --scene, writes predictions.json, capture.json and the pictures of that capture into --out
(default: <workdir>/capture_<folder name>_<step>).
"""

import os

from absl import app
from absl import flags
from absl import logging
import jax
import numpy as np

from nerfdet_jax import capture
from nerfdet_jax import capture_eval
from nerfdet_jax import checkpoint as ckpt_lib
from nerfdet_jax import cli
from nerfdet_jax import eval_lib
from nerfdet_jax import files
from nerfdet_jax import metrics
from nerfdet_jax import sharding
from nerfdet_jax import train_lib

_CKPT = flags.DEFINE_string('ckpt', None, 'A training workdir, its best/ folder, or one checkpoint step folder.',
                            required=True)
_CONFIG = cli.define_config_file('config', None, 'Config (default: the one saved with the run).',
                                          lock_config=True)
_SPLIT = flags.DEFINE_string('split', None, 'Split to evaluate (default: config.data.val_split).')
_OUT = flags.DEFINE_string('out', None, 'Output folder (default: <workdir>/eval_<step>).')
_NVS = flags.DEFINE_bool('nvs', False, 'Also render the held-out target views: PSNR, SSIM, depth metrics, PNGs.')
_MAX_SCENES = flags.DEFINE_integer('max_scenes', -1, 'Evaluate at most this many scenes (-1: all).')
_VISUALIZE = flags.DEFINE_integer('visualize', None, 'Write pictures (views with boxes, top view, PLY) of this many '
                                  'scenes (default: config.eval.visualize).')
_SCENE = flags.DEFINE_string('scene', None, 'A capture folder in the ScanNet posed-images layout of one scene '
                             '(jpg + pose txt + intrinsic.txt, optional depth png): detect in it instead of '
                             'evaluating a split.')
_CENTER_GRID = flags.DEFINE_enum('center_grid', None, list(capture.CENTER_GRID_RULES),
                                 'With --scene: where the voxel grid goes (default: config.eval.center_grid): '
                                 '"none" = config.data.origin, "cameras" = over the mean camera centre, "depth" = '
                                 'over the median depth point (README, "Your own capture").')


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
      diff = ckpt_lib.diff_configs(saved, ckpt_lib.config_dict(config), only=ckpt_lib.MODEL_PREFIXES,
                                    ignore=('model.backbone.pretrained',))
      if diff:
        raise ckpt_lib.IncompatibleCheckpointError(
            f'--config does not match the model of {workdir!r}:\n{ckpt_lib.format_diff(diff)}')
  config = ckpt_lib.with_defaults(config)
  if _CENTER_GRID.value is not None:
    with config.unlocked():
      config.eval.center_grid = _CENTER_GRID.value
  sharding.start_runtime(config.runtime)
  restored = ckpt_lib.restore_variables(state_dir)
  step = restored.pop('step')
  logging.info('Evaluating %s (step %d)', state_dir, step)
  model = train_lib.create_model(config)
  if _NVS.value and not config.nerf.enabled:
    raise app.UsageError(f'--nvs: the run in {workdir} has no NeRF branch (config.nerf.enabled=False), so it '
                         'renders no views.')
  nvs = _NVS.value or (config.eval.nvs and config.nerf.enabled)
  if _SCENE.value:
    folder = os.path.abspath(os.path.expanduser(_SCENE.value))
    out_dir = files.ensure_writable_dir(
        _OUT.value or os.path.join(workdir, f'capture_{os.path.basename(folder)}_{step}'), 'The output folder',
        'pass --out=<a writable folder>.')
    summary = capture_eval.run_capture(config, model, restored, folder, out_dir, nvs=nvs, step=step)
    prediction = summary['predictions']
    print(f'{summary["scene_id"]}: {summary["num_detections"]} detections ({summary["num_shown"]} with score >= '
          f'{summary["visualize_score_thr"]:g} drawn), grid centre {summary["origin"]} '
          f'(center_grid={summary["center_grid"]})')
    names = tuple(config.data.class_names)
    for box, score, label in list(zip(prediction['boxes'], prediction['scores'], prediction['labels']))[:10]:
      print(f'  {names[int(label)]:>14s} {score:.3f}  centre {np.round(box[:3], 2)}  size {np.round(box[3:6], 2)}')
    for record in summary['nvs']:
      print('NVS: ' + ', '.join(f'{k}={v:.4f}' for k, v in record.items() if k != 'scene_id'))
    print(f'Wrote {os.path.join(out_dir, "predictions.json")} and the pictures in {os.path.join(out_dir, "visualize")}')
    return
  mesh = sharding.make_mesh()
  variables = jax.device_put(restored, sharding.replicated(mesh))
  out_dir = files.ensure_writable_dir(_OUT.value or os.path.join(workdir, f'eval_{step}'), 'The output folder',
                                     'pass --out=<a writable folder>.')
  visualize = config.eval.visualize if _VISUALIZE.value is None else _VISUALIZE.value
  results, _ = eval_lib.Evaluator(config, model, mesh)(variables, split=_SPLIT.value, max_scenes=_MAX_SCENES.value,
                                                       out_dir=out_dir, nvs=nvs, step=step, visualize=visualize,
                                                       log_table=False)
  print(metrics.format_ap_table(results, tuple(config.data.class_names), tuple(config.eval.iou_thresholds)))
  if 'nvs_psnr' in results:
    print('NVS: ' + ', '.join(f'{k[4:]}={v:.4f}' for k, v in results.items() if k.startswith('nvs_')))
  print(f'Wrote {os.path.join(out_dir, "results.json")}')
  if visualize > 0:
    print(f'Wrote pictures of {visualize} scene(s) in {os.path.join(out_dir, "visualize")}')


if __name__ == '__main__':
  cli.run(main)
