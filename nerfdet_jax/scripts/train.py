"""Trains NeRF-Det (`nerfdet-train`, or `python train.py` in a checkout).

  nerfdet-train                                                     # the built-in synthetic rooms (runs/synthetic)
  nerfdet-train --config=scannet --workdir=runs/scannet_r50         # a packaged config by name
  python train.py --config=configs/scannet.py:depth --config.runtime.log_every=10   # or by path

Re-running the same command resumes from the latest checkpoint in --workdir. Any config field can be overridden
with --config.<section>.<field>=value; a mistyped field is an error.
"""

import os

from absl import app
from absl import flags
from absl import logging
from ml_collections import config_flags

from nerfdet_jax import cli
from nerfdet_jax import sharding
from nerfdet_jax import train_lib

_CONFIG = cli.define_config_file(
    'config', 'synthetic', 'A config: a packaged one by name[:variant,...] (synthetic, scannet:depth) or a file '
    'path[:variant,...].', lock_config=True)
_WORKDIR = flags.DEFINE_string('workdir', None, 'Run directory (checkpoints, logs). Default: runs/<config>[_<variants>].')


def default_workdir(config_spec: str) -> str:
  path, _, variants = config_spec.partition(':')
  name = os.path.splitext(os.path.basename(path))[0]
  if variants:
    name += '_' + variants.replace(',', '_')
  return os.path.join('runs', name)


def main(argv):
  cli.quiet_library_logs()
  if len(argv) > 1:
    raise app.UsageError(f'Unexpected arguments: {argv[1:]}')
  workdir = _WORKDIR.value or default_workdir(config_flags.get_config_filename(flags.FLAGS['config']))
  logging.info('workdir: %s', os.path.abspath(workdir))
  sharding.start_runtime(_CONFIG.value.runtime)
  train_lib.train_and_evaluate(_CONFIG.value, workdir)


def run() -> None:
  """The `nerfdet-train` console script."""
  cli.run(main)


if __name__ == '__main__':
  run()
