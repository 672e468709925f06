"""What compiling evaluation once saves: one JSON object per evaluation call.

  .venv/bin/python benchmarks/evaluation.py                          # the default synthetic config, 4 scenes
  .venv/bin/python benchmarks/evaluation.py --scenes=24 --calls=3    # a whole evaluation of `make train`, 3 times

Runs `--calls` evaluations (detection mAP, the held-out views and, with the config's protocol, the nearest-sources
views) of freshly initialised parameters two ways: through one `eval_lib.Evaluator` kept across the calls (what
the training loop and eval.py do) and through a new `Evaluator` per call (what rebuilding the jitted functions at
every evaluation costs). For each call: the wall time, and the number and total seconds of XLA backend compilations
seen by `compile_log.backend_compilations` (a `jax.monitoring` listener). The saving per evaluation after the first is the compile seconds of the
rebuilt calls. The dataset is prepared first if it is the synthetic one and is missing.
"""

import os
import sys
import time

from absl import app
from absl import flags
import jax

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))

import common  # noqa: E402
from nerfdet_jax import cli  # noqa: E402
from nerfdet_jax import compile_log  # noqa: E402

_CONFIG = cli.define_config_file(
    'config', 'synthetic', 'A config by name or path[:variant,...].',
    lock_config=False)
_SCENES = flags.DEFINE_integer('scenes', 4, 'Evaluation scenes per call (config.train.eval_max_scenes in training).')
_CALLS = flags.DEFINE_integer('calls', 2, 'Evaluations per way.')
_JSONL = flags.DEFINE_string('jsonl', None, 'Also append the records to this file.')


def main(argv):
  if len(argv) > 1:
    raise app.UsageError(f'Unexpected arguments: {argv[1:]}')
  from nerfdet_jax import eval_lib  # pylint: disable=import-outside-toplevel
  from nerfdet_jax import sharding  # pylint: disable=import-outside-toplevel
  from nerfdet_jax import train_lib  # pylint: disable=import-outside-toplevel
  from nerfdet_jax.data import builders  # pylint: disable=import-outside-toplevel
  config = _CONFIG.value
  config.runtime.worker_count = 0
  config.lock()
  builders.ensure_prepared(config.data)
  sharding.start_runtime(config.runtime)
  mesh = sharding.make_mesh()
  model = train_lib.create_model(config)
  variables = jax.device_put(train_lib.init_variables(config, model), sharding.replicated(mesh))
  machine = common.machine()
  kept = eval_lib.Evaluator(config, model, mesh)
  with compile_log.backend_compilations() as compiles:
    for way in ('kept', 'rebuilt'):
      for call in range(_CALLS.value):
        evaluator = kept if way == 'kept' else eval_lib.Evaluator(config, model, mesh)
        seen, start, load = len(compiles), time.perf_counter(), common.load1()
        results, _ = evaluator(variables, max_scenes=_SCENES.value, nvs=bool(config.nerf.enabled))
        wall = time.perf_counter() - start
        compiled = compiles[seen:]
        common.emit({'benchmark': 'evaluation', 'config': common.argv_summary(), 'way': way, 'call': call,
                     'scenes': results['num_scenes'], 'nvs_protocol': config.eval.nvs_protocol,
                     'wall_s': round(wall, 2), 'compilations': len(compiled),
                     'compile_s': round(sum(compiled), 2), 'load1_before': load, 'load1_after': common.load1(),
                     'machine': machine}, _JSONL.value)


if __name__ == '__main__':
  app.run(main)
