"""Training runs compared over seeds: their logged series, the mean and spread per config, and paired differences.

A run directory holds `metrics.jsonl` (one JSON record per logged step: `step` and `train/...`, `val/...` keys) and
`config.json` (its `seed`). Runs of two configs at the same seed start from the same initial weights and see the
same batches, so the difference at a seed is a paired comparison; its mean and spread over the seeds is what a
claim that one config beats another rests on (tools/compare_runs.py prints it).
"""

import json
import math
import os
from typing import Any, Sequence

import numpy as np

from nerfdet_jax import errors

METRICS_FILE = 'metrics.jsonl'
DEFAULT_KEYS = ('val/mAP_0.25', 'val/mAP_0.50', 'val/nvs_psnr', 'val/nvs_ssim', 'val/nvs_depth_rmse',
                'val/nvs_depth_delta_1_25')


def _metrics_path(run_dir: str) -> str:
  path = os.path.join(os.path.expanduser(run_dir), METRICS_FILE)
  if not os.path.isfile(path):
    raise errors.MissingInputError(f'{path} does not exist: pass a training workdir (the folder train.py '
                                   'wrote checkpoints/ and metrics.jsonl into).')
  return path


def read_metrics(run_dir: str) -> dict[str, tuple[list[int], list[float]]]:
  """Every key of a run's metrics.jsonl (`step` aside): key -> (steps, values), sorted by step, the last value
  logged at a step winning; a None value counts as not logged. The file is read once."""
  series: dict[str, dict[int, float]] = {}
  path = _metrics_path(run_dir)
  with open(path) as f:
    for number, line in enumerate(f, 1):
      if not line.strip():
        continue
      try:
        record = json.loads(line)
      except json.JSONDecodeError as error:
        raise errors.InputError(f'{path}, line {number}: not JSON ({error.msg}); the file is damaged (a '
                                'training killed mid-write leaves at most its last line so: delete that line).')
      step = int(record['step'])
      for key, value in record.items():
        if key != 'step' and value is not None:
          series.setdefault(key, {})[step] = float(value)
  return {key: (sorted(by_step), [by_step[s] for s in sorted(by_step)]) for key, by_step in series.items()}


def read_series(run_dir: str, key: str) -> tuple[list[int], list[float]]:
  """(steps, values) of one key in a run's metrics.jsonl (`read_metrics`); empty lists if never logged."""
  return read_metrics(run_dir).get(key, ([], []))


def _last(series: tuple[list[int], list[float]] | None) -> tuple[int, float] | None:
  return (series[0][-1], series[1][-1]) if series and series[0] else None


def last_value(run_dir: str, key: str) -> tuple[int, float] | None:
  """(step, value) of `key` at the last step it was logged at, or None if never."""
  return _last(read_metrics(run_dir).get(key))


def run_seed(run_dir: str) -> int:
  """The `seed` of a run's saved config.json."""
  path = os.path.join(os.path.expanduser(run_dir), 'config.json')
  try:
    with open(path) as f:
      return int(json.load(f)['seed'])
  except FileNotFoundError:
    raise errors.MissingInputError(f'{path} does not exist: pass a training workdir (train.py saves its config '
                                   'there when it starts).') from None
  except (KeyError, TypeError, ValueError, json.JSONDecodeError):
    raise errors.InputError(f'{path} has no integer "seed": it is not a config saved by train.py.') from None


def mean_std(values: Sequence[float]) -> tuple[float, float]:
  """The mean and the sample standard deviation (n - 1 in the denominator; nan below two values)."""
  values = np.asarray(values, np.float64)
  mean = float(np.mean(values)) if values.size else math.nan
  return mean, float(np.std(values, ddof=1)) if values.size > 1 else math.nan


def compare(runs: Sequence[tuple[str, str]], keys: Sequence[str] = DEFAULT_KEYS,
            reference: str | None = None) -> dict[str, Any]:
  """Each label's runs (LABEL, RUN_DIR pairs; several runs per label = seeds), the last logged value of each key.

  Returns {'labels': {label: {'runs': [{'run', 'seed', key: [step, value] or None}], 'mean': {key}, 'std': {key},
  'n': {key}, 'left_out': {key: seeds}}}, 'reference', 'paired': {label: {key: {'mean', 'std', 'n', 'seeds'}}}}:
  a label's mean and std of a key are over its runs that logged it at the latest step any of them did (`left_out`:
  the seeds of the others, e.g. a run still training); `paired` (only with `reference`) holds,
  for every other label, label minus reference over the seeds both have, where both logged the key at the same
  last step (a run stopped early is not paired with a finished one).
  """
  labels: dict[str, dict[str, Any]] = {}
  for label, run_dir in runs:
    entry = labels.setdefault(label, {'runs': []})
    seed = run_seed(run_dir)
    if any(r['seed'] == seed for r in entry['runs']):
      raise errors.InputError(f'Two runs labelled {label!r} have seed {seed} ({run_dir} and an earlier one): give '
                              'each label one run per seed.')
    record: dict[str, Any] = {'run': run_dir, 'seed': seed}
    series = read_metrics(run_dir)
    for key in keys:
      found = _last(series.get(key))
      record[key] = list(found) if found else None
    entry['runs'].append(record)
  for entry in labels.values():
    entry['mean'], entry['std'], entry['n'], entry['left_out'] = {}, {}, {}, {}
    for key in keys:
      logged = [r for r in entry['runs'] if r[key] is not None]
      # Only the runs that logged the key as late as the label's furthest run: one still training (or stopped
      # early) would mix an earlier step into the mean.
      last = max((r[key][0] for r in logged), default=None)
      values = [r[key][1] for r in logged if r[key][0] == last]
      entry['mean'][key], entry['std'][key] = mean_std(values)
      entry['n'][key] = len(values)
      entry['left_out'][key] = [r['seed'] for r in logged if r[key][0] != last]
  out: dict[str, Any] = {'labels': labels}
  if reference is not None:
    if reference not in labels:
      raise errors.InputError(f'--reference={reference!r} is none of the labels {sorted(labels)}.')
    base = {r['seed']: r for r in labels[reference]['runs']}
    out['reference'], out['paired'] = reference, {}
    for label, entry in labels.items():
      if label == reference:
        continue
      out['paired'][label] = {}
      for key in keys:
        seeds, deltas = [], []
        for r in entry['runs']:
          other = base.get(r['seed'])
          if other is None or r[key] is None or other[key] is None or r[key][0] != other[key][0]:
            continue
          seeds.append(r['seed'])
          deltas.append(r[key][1] - other[key][1])
        mean, std = mean_std(deltas)
        out['paired'][label][key] = {'mean': mean, 'std': std, 'n': len(deltas), 'seeds': seeds}
  return out


def _cell(mean: float, std: float, n: int, scale: float, digits: int) -> str:
  if n == 0:
    return ''
  text = f'{mean * scale:.{digits}f}'
  return text + (f' +- {std * scale:.{digits}f}' if n > 1 else '') + f' ({n})'


def format_markdown(result: dict[str, Any], keys: Sequence[str], points: bool = True) -> str:
  """A markdown table: per label mean +- std (count) of each key; then label - reference, paired by seed.
  With `points`, mAP keys are written in points (x 100)."""
  digits = lambda key: 1 if points and 'mAP' in key else 3
  scale = lambda key: 100.0 if points and 'mAP' in key else 1.0
  head = '| | seeds | ' + ' | '.join(keys) + ' |\n|' + '---|' * (len(keys) + 2) + '\n'
  lines = []
  for label, entry in result['labels'].items():
    seeds = ', '.join(str(r['seed']) for r in entry['runs'])
    cells = [_cell(entry['mean'][k], entry['std'][k], entry['n'][k], scale(k), digits(k)) for k in keys]
    lines.append(f'| {label} | {seeds} | ' + ' | '.join(cells) + ' |')
  for label, paired in result.get('paired', {}).items():
    seeds = sorted({s for k in keys for s in paired[k]['seeds']})
    cells = [_cell(paired[k]['mean'], paired[k]['std'], paired[k]['n'], scale(k), digits(k)) for k in keys]
    name = f'{label} - {result["reference"]}, paired'
    lines.append(f'| {name} | {", ".join(map(str, seeds))} | ' + ' | '.join(cells) + ' |')
  notes = [f'{label}, seed {seed}: {key} last logged at an earlier step than the label\'s other runs, left out'
           for label, entry in result['labels'].items() for key in keys for seed in entry['left_out'][key]]
  return head + '\n'.join(lines) + '\n' + ''.join(f'\n{note}' for note in notes) + ('\n' if notes else '')
