"""Scenes per second of the data pipeline; prints one JSON object per line.

  .venv/bin/python benchmarks/data_throughput.py                                   # the default synthetic rooms
  .venv/bin/python benchmarks/data_throughput.py --config=configs/synthetic.py:tiny --workers=0,2
  .venv/bin/python benchmarks/data_throughput.py --config=configs/scannet.py --config.data.data_dir=/data/tfds

For each worker count: the time to the first batch (worker start-up, first reads) and the steady rate over
--batches batches after it, for the training loader (random views, origin shift) and the evaluation loader
(fixed views, one pass, at most --batches batches). The 1-minute load average is recorded: the machine may be
shared. The dataset is prepared first if it is the synthetic one and is missing.
"""

import json
import os
import time

from absl import app
from absl import flags
from ml_collections import config_flags

from nerfdet_jax import cli  # noqa: E402
from nerfdet_jax import config_utils

_CONFIG = cli.define_config_file(
    'config', 'synthetic', 'A config by name or path[:variant,...].',
    lock_config=True)
_WORKERS = flags.DEFINE_list('workers', ['0', '2'], 'grain worker counts to time.')
_BATCHES = flags.DEFINE_integer('batches', 20, 'Timed batches per case (after the first).')
_BATCH_SIZE = flags.DEFINE_integer('batch_size', 2, 'Scenes per host batch.')
_MODES = flags.DEFINE_list('modes', ['train', 'eval'], 'Loaders to time: train, eval.')


def _time_loader(config, mode: str, batches: int, batch_size: int) -> dict:
  from nerfdet_jax.data import pipeline  # pylint: disable=import-outside-toplevel
  train = mode == 'train'
  split = config.data.train_split if train else config.data.val_split
  start = time.perf_counter()
  loader = pipeline.make_loader(config, split, train=train, batch_size=batch_size, process_index=0,
                                process_count=1)
  iterator = iter(loader)
  next(iterator)
  first = time.perf_counter() - start
  count = batches if train else min(batches, len(loader) - 1)
  start = time.perf_counter()
  for _ in range(count):
    next(iterator)
  elapsed = time.perf_counter() - start
  return {'mode': mode, 'split': split, 'first_batch_s': round(first, 3), 'timed_batches': count,
          'scenes_per_second': round(count * batch_size / elapsed, 3) if count else None}


def main(argv):
  if len(argv) > 1:
    raise app.UsageError(f'Unexpected arguments: {argv[1:]}')
  from nerfdet_jax.data import builders  # pylint: disable=import-outside-toplevel
  config = _CONFIG.value
  builders.ensure_prepared(config.data)
  spec = config_flags.get_config_filename(flags.FLAGS['config'])
  d = config.data
  for workers in (int(w) for w in _WORKERS.value):
    config.runtime.worker_count = workers
    for mode in _MODES.value:
      record = {'benchmark': 'data_throughput', 'config': os.path.relpath(spec, config_utils.REPO_ROOT)
                if os.path.isabs(spec) else spec, 'dataset': d.name, 'worker_count': workers,
                'batch_size': _BATCH_SIZE.value, 'image_size': list(d.image_size),
                'views': (d.train_n_images if mode == 'train' else d.eval_n_images),
                'load_avg_1m': round(os.getloadavg()[0], 2)}
      record.update(_time_loader(config, mode, _BATCHES.value, _BATCH_SIZE.value))
      print(json.dumps(record), flush=True)


if __name__ == '__main__':
  app.run(main)
