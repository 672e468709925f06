"""Configs compared over seeds: mean +- std of each run group's last logged metrics, and paired differences.

  .venv/bin/python tools/compare_runs.py --reference=:baseline default=runs/s0 default=runs/s1 default=runs/s2 \
      :baseline=runs/b0 :baseline=runs/b1 :baseline=runs/b2 [--keys=val/mAP_0.25,val/mAP_0.50] [--json=OUT]

Each positional argument is LABEL=RUN_DIR (a training workdir; one run per seed and label). For each label it
prints the mean +- sample std (and count) of the last logged value of each key; with --reference=LABEL also every
other label minus the reference, paired by seed (the seed of each run's config.json; only runs whose key was last
logged at the same step are paired). mAP is printed in points. --json writes the whole comparison
(nerfdet_jax.run_stats.compare) too.
"""

import os

from absl import app
from absl import flags

from nerfdet_jax import cli
from nerfdet_jax import files
from nerfdet_jax import run_stats

_KEYS = flags.DEFINE_list('keys', list(run_stats.DEFAULT_KEYS), 'metrics.jsonl keys to compare.')
_REFERENCE = flags.DEFINE_string('reference', None, 'The label the others are compared with, paired by seed.')
_JSON = flags.DEFINE_string('json', None, 'Also write the comparison as JSON here.')


def main(argv):
  runs = [arg.split('=', 1) for arg in argv[1:]]
  if not runs or any(len(r) != 2 or not all(r) for r in runs):
    raise app.UsageError('Pass runs as LABEL=RUN_DIR.')
  result = run_stats.compare([tuple(r) for r in runs], _KEYS.value, _REFERENCE.value)
  print(run_stats.format_markdown(result, _KEYS.value), end='')
  if _JSON.value:
    files.ensure_writable_dir(os.path.dirname(os.path.abspath(_JSON.value)), 'The --json folder',
                              'pass --json=<a file in a writable folder>.')
    files.write_json_atomic(_JSON.value, result)
    print(f'Wrote {_JSON.value}')


if __name__ == '__main__':
  cli.run(main)
