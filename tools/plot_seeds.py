"""Per-seed results of several configs at one or more schedules, from a JSON table: one PNG, a panel per metric.

  .venv/bin/python tools/plot_seeds.py --results=docs/epochs28_results.json --out=docs/epochs28_seeds.png
      [--metrics=mAP_0.25,mAP_0.50,nvs_depth_rmse]

The table is a JSON list of records {"config": ..., "schedule": ..., "seed": ..., "command": ..., METRIC: value,
...}: the final evaluation of each run, as the README's tables give it (runs whose directories are gone stay
plotted; `tools/plot_runs.py` draws runs that are still on disk). In each panel a config gets one column per
schedule, one dot per seed, and a bar at the mean with the sample standard deviation; a record without the metric
(e.g. the depth of a config without the NeRF branch) is left out of that panel. Needs matplotlib (`pip install -e
'.[plots]'`).
"""

import json
import os

from absl import app
from absl import flags

from nerfdet_jax import cli
from nerfdet_jax import errors
from nerfdet_jax import files
from nerfdet_jax.run_stats import mean_std

_RESULTS = flags.DEFINE_string('results', None, 'JSON list of per-run records.', required=True)
_OUT = flags.DEFINE_string('out', None, 'PNG to write.', required=True)
_METRICS = flags.DEFINE_list('metrics', ['mAP_0.25', 'mAP_0.50', 'nvs_depth_rmse'], 'Record keys, one panel each.')

TITLES = {'mAP_0.25': 'validation mAP@0.25', 'mAP_0.50': 'validation mAP@0.50',
          'nvs_psnr': 'novel views: PSNR (dB)', 'nvs_ssim': 'novel views: SSIM',
          'nvs_depth_rmse': 'novel views: depth RMSE (m)'}


def read_results(path: str, metrics: list[str]) -> list[dict]:
  """The records of `path`, each checked for a config, a schedule and a seed, and for a number at each of
  `metrics` it has."""
  if not os.path.isfile(path):
    raise errors.MissingInputError(f'{path} does not exist: pass the JSON table of results as --results.')
  try:
    with open(path) as f:
      records = json.load(f)
  except (OSError, json.JSONDecodeError) as e:
    raise errors.InputError(f'{path}: cannot read a JSON list of records ({e}).') from e
  if not isinstance(records, list):
    raise errors.InputError(f'{path}: expected a JSON list of records, got {type(records).__name__}.')
  for index, record in enumerate(records):
    if not isinstance(record, dict):
      raise errors.InputError(f'{path}: record {index} is a {type(record).__name__}, not an object.')
    missing = [k for k in ('config', 'schedule', 'seed') if k not in record]
    if missing:
      raise errors.InputError(f'{path}: record {index} has no {", ".join(missing)}.')
    for key in metrics:
      if key in record and (isinstance(record[key], bool) or not isinstance(record[key], (int, float))):
        raise errors.InputError(f'{path}: record {index} ({record["config"]}, {record["schedule"]}, seed '
                                f'{record["seed"]}) has {key} = {record[key]!r}, not a number.')
  return records


def main(argv):
  if len(argv) > 1:
    raise app.UsageError(f'Unexpected arguments: {argv[1:]}.')
  records = read_results(_RESULTS.value, _METRICS.value)
  import matplotlib  # pylint: disable=import-outside-toplevel
  matplotlib.use('Agg')
  import matplotlib.pyplot as plt  # pylint: disable=import-outside-toplevel
  configs = list(dict.fromkeys(r['config'] for r in records))
  schedules = list(dict.fromkeys(r['schedule'] for r in records))
  width = 0.8 / len(schedules)
  figure, axes = plt.subplots(1, len(_METRICS.value), figsize=(4.2 * len(_METRICS.value), 3.8), squeeze=False)
  for axis, key in zip(axes.flat, _METRICS.value):
    labelled = set()
    for s_index, schedule in enumerate(schedules):
      for c_index, config in enumerate(configs):
        values = [r[key] for r in records if r['config'] == config and r['schedule'] == schedule and key in r]
        if not values:
          continue
        x = c_index + (s_index - (len(schedules) - 1) / 2) * width
        mean, std = mean_std(values)
        axis.plot([x] * len(values), values, 'o', color=f'C{s_index}', alpha=0.6, markersize=5,
                  label=schedule if schedule not in labelled else None)
        labelled.add(schedule)
        axis.errorbar([x], [mean], yerr=[0.0 if len(values) < 2 else std], fmt='_', color=f'C{s_index}',
                      markersize=16, capsize=4)
    axis.set_xticks(range(len(configs)))
    axis.set_xticklabels(configs, fontsize=9)
    axis.set_title(TITLES.get(key, key), fontsize=10)
    axis.grid(alpha=0.3, axis='y')
    axis.legend(fontsize=8)
  files.save_figure_atomic(figure, _OUT.value)
  print(f'Wrote {_OUT.value}')


if __name__ == '__main__':
  cli.run(main)
