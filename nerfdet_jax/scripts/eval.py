"""Evaluates a trained NeRF-Det (`nerfdet-eval`, or `python eval.py` in a checkout).

  python eval.py --ckpt=runs/scannet_r50                # latest checkpoint of a run, its own config
  python eval.py --ckpt=runs/scannet_r50/best            # the best checkpoint by mAP@0.25
  python eval.py --ckpt=runs/synthetic/checkpoints/1200 --nvs
  python eval.py --ckpt=... --config=configs/scannet.py  # another config (model fields must match the run's)
  python eval.py --ckpt=runs/scannet_r50 --visualize=4   # + pictures of 4 scenes: views with boxes, top view, PLY
  python eval.py --ckpt=runs/scannet_r50 --scene=my_room # detection on your own capture (README, "Your own capture")

Prints the per-class AP table at IoU 0.25 / 0.5 with mAP and mAR, writes results.json and predictions.json (boxes,
scores, labels per scene) into --out (default: <workdir>/eval/<step>, the folder training's evaluations use;
<workdir>/eval/<step>_<split> for another split); --visualize adds <out>/visualize, --nvs
<out>/nvs. With --scene, writes predictions.json, capture.json and the pictures of that capture into --out
(default: <workdir>/eval/<step>_capture_<folder name>).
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
from nerfdet_jax import export
from nerfdet_jax import files
from nerfdet_jax import metrics
from nerfdet_jax import sharding
from nerfdet_jax import train_lib

_CKPT = flags.DEFINE_string('ckpt', None, 'A training workdir, its best/ folder, one checkpoint step folder, or '
                            'a weights file of nerfdet-export (.safetensors).', required=True)
_CONFIG = cli.define_config_file('config', None, 'Config (default: the one saved with the run).',
                                          lock_config=True)
_SPLIT = flags.DEFINE_string('split', None, 'Split to evaluate (default: config.data.val_split).')
_OUT = flags.DEFINE_string('out', None, 'Output folder (default: <workdir>/eval/<step>).')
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
  config = _CONFIG.value
  if export.is_weights_file(_CKPT.value):
    # One weights file (nerfdet-export): its config inside; outputs beside it.
    saved_config, restored, step = export.read_weights(_CKPT.value, config)
    state_dir = os.path.abspath(os.path.expanduser(_CKPT.value))
    workdir = os.path.dirname(state_dir)
    config = saved_config if config is None else config
    checkpoint_path = state_dir
  else:
    workdir, state_dir = ckpt_lib.resolve_checkpoint(_CKPT.value)
    if config is None:
      config = ckpt_lib.load_run_config(workdir)
    else:
      ckpt_lib.check_same_model(ckpt_lib.read_config_dict(workdir), config, workdir)
    restored = None
    checkpoint_path = os.path.dirname(state_dir)
  config = ckpt_lib.with_defaults(config)
  if _CENTER_GRID.value is not None:
    with config.unlocked():
      config.eval.center_grid = _CENTER_GRID.value
  sharding.start_runtime(config.runtime)
  if restored is None:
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
        _OUT.value or eval_lib.eval_dir(workdir, step, f'capture_{os.path.basename(folder)}'), 'The output folder',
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
  split = _SPLIT.value or config.data.val_split
  out_dir = files.ensure_writable_dir(_OUT.value or eval_lib.eval_dir(workdir, step, split, config.data.val_split),
                                      'The output folder', 'pass --out=<a writable folder>.')
  visualize = config.eval.visualize if _VISUALIZE.value is None else _VISUALIZE.value
  results, _ = eval_lib.Evaluator(config, model, mesh)(variables, split=split, max_scenes=_MAX_SCENES.value,
                                                       out_dir=out_dir, nvs=nvs, step=step, visualize=visualize,
                                                       log_table=False, checkpoint=checkpoint_path)
  print(metrics.format_ap_table(results, tuple(config.data.class_names), tuple(config.eval.iou_thresholds)))
  if 'nvs_psnr' in results:
    print('NVS: ' + ', '.join(f'{k[4:]}={v:.4f}' for k, v in results.items() if k.startswith('nvs_')))
  print(f'Wrote {os.path.join(out_dir, "results.json")}')
  if visualize > 0:
    print(f'Wrote pictures of {visualize} scene(s) in {os.path.join(out_dir, "visualize")}')


def run() -> None:
  """The `nerfdet-eval` console script."""
  cli.run(main)


if __name__ == '__main__':
  run()
