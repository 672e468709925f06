"""Runs compared over seeds (nerfdet_jax.run_stats, tools/compare_runs.py): hand-written metrics.jsonl and
config.json files, the means, sample deviations and paired differences computed by hand."""

import json
import math
import os
import subprocess
import sys

import pytest

from nerfdet_jax import config_utils
from nerfdet_jax import errors
from nerfdet_jax import run_stats
from tests import helpers


def _run(tmp_path, name, seed, records):
  run = tmp_path / name
  run.mkdir()
  (run / 'config.json').write_text(json.dumps({'seed': seed, 'train': {}}))
  (run / 'metrics.jsonl').write_text(''.join(json.dumps(r) + '\n' for r in records))
  return str(run)


def _finished(tmp_path, name, seed, map25, psnr=None, last_step=576):
  records = [{'step': 20, 'train/loss': 2.0}, {'step': 192, 'val/mAP_0.25': 0.1}]
  final = {'step': last_step, 'val/mAP_0.25': map25}
  if psnr is not None:
    final['val/nvs_psnr'] = psnr
  return _run(tmp_path, name, seed, records + [final])


def test_read_series_sorts_steps_and_the_last_record_at_a_step_wins(tmp_path):
  run = _run(tmp_path, 'r', 0, [{'step': 40, 'a': 3.0}, {'step': 20, 'a': 1.0, 'b': None}, {'step': 40, 'a': 4.0},
                                {'step': 60, 'b': 7.0}])
  assert run_stats.read_series(run, 'a') == ([20, 40], [1.0, 4.0])
  assert run_stats.read_series(run, 'b') == ([60], [7.0])             # None is "not logged"
  assert run_stats.last_value(run, 'a') == (40, 4.0)
  assert run_stats.last_value(run, 'missing') is None


def test_mean_std_is_the_sample_deviation():
  mean, std = run_stats.mean_std([1.0, 2.0, 6.0])
  assert mean == 3.0
  assert std == pytest.approx(math.sqrt(((1 - 3) ** 2 + (2 - 3) ** 2 + (6 - 3) ** 2) / 2))
  assert run_stats.mean_std([5.0])[0] == 5.0 and math.isnan(run_stats.mean_std([5.0])[1])
  assert all(math.isnan(v) for v in run_stats.mean_std([]))


def test_compare_pairs_by_seed_and_only_runs_that_ended_at_the_same_step(tmp_path):
  a = [_finished(tmp_path, f'a{s}', s, m, psnr=p) for s, m, p in ((0, 0.50, 27.0), (1, 0.60, 28.0), (2, 0.58, 27.5))]
  # The baseline's seeds in another order, and one more seed the other label lacks.
  b = [_finished(tmp_path, f'b{s}', s, m) for s, m in ((2, 0.55, ), (0, 0.47), (3, 0.40))]
  b.append(_finished(tmp_path, 'b1', 1, 0.30, last_step=400))      # stopped early: not paired
  keys = ('val/mAP_0.25', 'val/nvs_psnr')
  result = run_stats.compare([('a', r) for r in a] + [('base', r) for r in b], keys, reference='base')
  la, lb = result['labels']['a'], result['labels']['base']
  assert [r['seed'] for r in la['runs']] == [0, 1, 2]
  assert la['runs'][1]['val/mAP_0.25'] == [576, 0.60]
  assert la['mean']['val/mAP_0.25'] == pytest.approx(0.56)
  assert la['std']['val/mAP_0.25'] == pytest.approx(math.sqrt((0.06 ** 2 + 0.04 ** 2 + 0.02 ** 2) / 2))
  assert la['mean']['val/nvs_psnr'] == pytest.approx(27.5) and la['n']['val/nvs_psnr'] == 3
  # The baseline's seed 1 stopped at step 400: out of its label's mean, named in the table.
  assert lb['n']['val/mAP_0.25'] == 3 and lb['left_out']['val/mAP_0.25'] == [1] and lb['n']['val/nvs_psnr'] == 0
  assert lb['mean']['val/mAP_0.25'] == pytest.approx((0.55 + 0.47 + 0.40) / 3)
  paired = result['paired']['a']['val/mAP_0.25']
  assert sorted(paired['seeds']) == [0, 2]                          # seed 1's baseline ended at step 400
  assert paired['mean'] == pytest.approx(((0.50 - 0.47) + (0.58 - 0.55)) / 2)
  assert paired['std'] == pytest.approx(0.0, abs=1e-12)
  assert result['paired']['a']['val/nvs_psnr']['n'] == 0            # the baseline never rendered
  assert 'base' not in result['paired']
  table = run_stats.format_markdown(result, keys)
  assert '| a | 0, 1, 2 | 56.0 +- 5.3 (3) | 27.500 +- 0.500 (3) |' in table
  assert '| a - base, paired | 0, 2 | 3.0 +- 0.0 (2) |  |' in table
  assert 'base, seed 1: val/mAP_0.25 last logged at an earlier step' in table


def test_bad_runs_are_refused_naming_the_file(tmp_path):
  good = _finished(tmp_path, 'g', 0, 0.5)
  with pytest.raises(errors.MissingInputError, match='nowhere/metrics.jsonl does not exist'):
    run_stats.read_series(str(tmp_path / 'nowhere'), 'val/mAP_0.25')
  with pytest.raises(errors.InputError, match="Two runs labelled 'a' have seed 0"):
    run_stats.compare([('a', good), ('a', good)])
  with pytest.raises(errors.InputError, match="--reference='c' is none of the labels"):
    run_stats.compare([('a', good)], reference='c')
  damaged = _finished(tmp_path, 'd', 1, 0.5)
  with open(f'{damaged}/metrics.jsonl', 'a') as f:
    f.write('{"step": 600, "val/mAP')
  with pytest.raises(errors.InputError, match=r'd/metrics.jsonl, line 4: not JSON'):
    run_stats.read_series(damaged, 'val/mAP_0.25')
  no_seed = tmp_path / 'n'
  no_seed.mkdir()
  (no_seed / 'config.json').write_text('{"train": {}}')
  with pytest.raises(errors.InputError, match='has no integer "seed"'):
    run_stats.run_seed(str(no_seed))


def test_compare_runs_tool_prints_the_table_and_writes_json(tmp_path):
  runs = [f'x={_finished(tmp_path, "x0", 0, 0.5)}', f'x={_finished(tmp_path, "x1", 1, 0.7)}',
          f'y={_finished(tmp_path, "y0", 0, 0.4)}', f'y={_finished(tmp_path, "y1", 1, 0.4)}']
  tool = os.path.join(config_utils.REPO_ROOT, 'tools', 'compare_runs.py')
  out = tmp_path / 'cmp' / 'c.json'
  done = subprocess.run([sys.executable, tool, '--reference=y', '--keys=val/mAP_0.25', f'--json={out}', *runs],
                        capture_output=True, text=True, env=helpers.subprocess_env(1), check=False)
  assert done.returncode == 0, done.stderr
  assert '| x - y, paired | 0, 1 | 20.0 +- 14.1 (2) |' in done.stdout
  assert json.loads(out.read_text())['paired']['x']['val/mAP_0.25']['seeds'] == [0, 1]
  missing = subprocess.run([sys.executable, tool, f'z={tmp_path / "none"}'], capture_output=True, text=True,
                           env=helpers.subprocess_env(1), check=False)
  assert missing.returncode == 2 and 'none/config.json does not exist' in missing.stderr


def test_plot_seeds_tool_refuses_a_record_without_its_seed(tmp_path):
  """tools/plot_seeds.py checks its table before drawing: a record without a seed, or a file that is not a list,
  is refused with the file and the record named (exit 2), and nothing is written."""
  tool = os.path.join(config_utils.REPO_ROOT, 'tools', 'plot_seeds.py')
  table = tmp_path / 'results.json'
  table.write_text(json.dumps([{'config': 'a', 'schedule': '14 epochs', 'seed': 0, 'mAP_0.25': 0.5},
                               {'config': 'a', 'schedule': '14 epochs', 'mAP_0.25': 0.6}]))
  out = tmp_path / 'seeds.png'
  done = subprocess.run([sys.executable, tool, f'--results={table}', f'--out={out}'], capture_output=True,
                        text=True, env=helpers.subprocess_env(1), check=False)
  assert done.returncode == 2 and f'{table}: record 1 has no seed' in done.stderr, done.stderr
  table.write_text(json.dumps({'config': 'a'}))
  done = subprocess.run([sys.executable, tool, f'--results={table}', f'--out={out}'], capture_output=True,
                        text=True, env=helpers.subprocess_env(1), check=False)
  assert done.returncode == 2 and 'expected a JSON list of records, got dict' in done.stderr, done.stderr
  assert not out.exists()
