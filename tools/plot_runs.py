"""Curves of training runs against steps, from their metrics.jsonl: one PNG with a panel per quantity.

  .venv/bin/python tools/plot_runs.py --out=docs/nerf_curves.png default=runs/a baseline=runs/b depth=runs/c
      [--panels=train/nerf_psnr,train/nerf_depth_mae,val/nvs_psnr,val/mAP_0.25]

Each positional argument is LABEL=RUN_DIR (several runs with the same label, e.g. seeds, are drawn in one colour).
With --scatter=X,Y it draws one point per run instead: the last logged value of X against that of Y, labelled
(configs compared at their end, e.g. --scatter=val/nvs_depth_rmse,val/nvs_psnr).
Needs matplotlib (`pip install -e '.[plots]'`).
"""

from absl import app
from absl import flags

from nerfdet_jax import cli
from nerfdet_jax import files
from nerfdet_jax.run_stats import read_metrics

_OUT = flags.DEFINE_string('out', None, 'PNG to write.', required=True)
_PANELS = flags.DEFINE_list('panels', ['train/nerf_psnr', 'train/nerf_depth_mae', 'val/nvs_psnr',
                                       'val/nvs_depth_rmse', 'val/mAP_0.25', 'val/mAP_0.50'],
                            'metrics.jsonl keys, one panel each.')
_SCATTER = flags.DEFINE_list('scatter', [], 'X,Y: one point per run, its last X against its last Y.')
_SMOOTH = flags.DEFINE_integer('smooth', 5, 'moving average over this many logged points for train/ keys')

TITLES = {'train/nerf_psnr': 'NeRF PSNR on the training rays (dB)',
          'train/nerf_depth_mae': 'rendered depth error on the training rays (m)',
          'val/nvs_psnr': 'novel views, validation rooms: PSNR (dB)',
          'val/nvs_depth_rmse': 'novel views, validation rooms: depth RMSE (m)',
          'train/alpha_q50': 'median opacity of the observed voxels (training)',
          'train/view_depth': "sources' depth maps at the training rays' surfaces: error (m)",
          'train/photometric': 'photometric loss (training)',
          'val/mAP_0.25': 'validation mAP@0.25', 'val/mAP_0.50': 'validation mAP@0.50',
          'val/nvs_ssim': 'novel views, validation rooms: SSIM',
          'probe/psnr': 'field probe, validation rooms: PSNR (dB)', 'probe/ssim': 'field probe: SSIM',
          'probe/depth_rmse': 'field probe: depth RMSE (m)', 'probe/delta_1_25': 'field probe: delta < 1.25'}


def _scatter(plt, runs: list[list[str]], x_key: str, y_key: str) -> None:
  figure, axis = plt.subplots(figsize=(7, 4.5))
  for index, (label, run_dir) in enumerate(runs):
    series = read_metrics(run_dir)
    if x_key not in series or y_key not in series:
      raise app.UsageError(f'{run_dir}/metrics.jsonl has no {x_key if x_key not in series else y_key}.')
    x, y = series[x_key][1][-1], series[y_key][1][-1]
    axis.plot([x], [y], 'o', color=f'C{index}')
    axis.annotate(label, (x, y), textcoords='offset points', xytext=(5, 4), fontsize=8)
  axis.set_xlabel(TITLES.get(x_key, x_key), fontsize=9)
  axis.set_ylabel(TITLES.get(y_key, y_key), fontsize=9)
  axis.grid(alpha=0.3)
  files.save_figure_atomic(figure, _OUT.value)
  print(f'Wrote {_OUT.value}')


def _smooth(values: list[float], window: int) -> list[float]:
  out = []
  for i in range(len(values)):
    part = values[max(0, i - window + 1):i + 1]
    out.append(sum(part) / len(part))
  return out


def main(argv):
  import matplotlib  # pylint: disable=import-outside-toplevel
  matplotlib.use('Agg')
  import matplotlib.pyplot as plt  # pylint: disable=import-outside-toplevel
  runs = [arg.split('=', 1) for arg in argv[1:]]
  if not runs or any(len(r) != 2 for r in runs):
    raise app.UsageError('Pass runs as LABEL=RUN_DIR.')
  if _SCATTER.value:
    if len(_SCATTER.value) != 2:
      raise app.UsageError(f'--scatter takes two keys X,Y, got {_SCATTER.value}.')
    _scatter(plt, runs, *_SCATTER.value)
    return
  labels = list(dict.fromkeys(label for label, _ in runs))
  colours = {label: f'C{i}' for i, label in enumerate(labels)}
  panels = _PANELS.value
  columns = 2
  rows = (len(panels) + columns - 1) // columns
  figure, axes = plt.subplots(rows, columns, figsize=(6 * columns, 3.2 * rows), squeeze=False)
  metrics = {run_dir: read_metrics(run_dir) for _, run_dir in runs}     # each file read once
  for axis, key in zip(axes.flat, panels):
    drawn = set()
    for label, run_dir in runs:
      steps, values = metrics[run_dir].get(key, ([], []))
      if not steps:
        continue
      if key.startswith('train/'):
        values = _smooth(values, _SMOOTH.value)
      axis.plot(steps, values, color=colours[label], marker=None if key.startswith('train/') else 'o',
                label=label if label not in drawn else None, alpha=0.85)
      drawn.add(label)
    axis.set_title(TITLES.get(key, key), fontsize=10)
    axis.set_xlabel('step')
    axis.grid(alpha=0.3)
    if drawn:
      axis.legend(fontsize=8)
  for axis in list(axes.flat)[len(panels):]:
    axis.axis('off')
  files.save_figure_atomic(figure, _OUT.value)
  print(f'Wrote {_OUT.value}')


if __name__ == '__main__':
  cli.run(main)
