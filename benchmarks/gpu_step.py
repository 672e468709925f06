"""The full-config training step on one accelerator: step time, peak device memory, the most views that fit.

  python benchmarks/gpu_step.py [--config=configs/scannet.py] [--budget_s=400] [--out=FILE]

1. The step at the config's views (40 source + 10 target at 320x240 for configs/scannet.py): compile time, XLA's
   memory_analysis(), median of 5 timed steps after 1 warm-up, and the device's peak_bytes_in_use.
2. The number of source views doubled (then refined) while the compiled step's memory_analysis() stays within 90%
   of the device's bytes_limit; compile only, stopped when --budget_s is spent. The largest one that fits is run once
   to confirm. Prints JSON lines (benchmarks/common.py).
"""

import argparse
import os
import sys
import time

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))

import jax  # noqa: E402

import common  # noqa: E402
import components  # noqa: E402


def device_memory() -> dict:
  stats = jax.local_devices()[0].memory_stats() or {}
  return {k: stats.get(k) for k in ('bytes_limit', 'peak_bytes_in_use', 'bytes_in_use')}


def main():
  parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
  parser.add_argument('--config', default='configs/scannet.py')
  parser.add_argument('--budget_s', type=float, default=400.0)
  parser.add_argument('--out', default='')
  args = parser.parse_args()
  start = time.perf_counter()
  base = {'benchmark': 'gpu_step', 'config': args.config, 'machine': common.machine()}

  config = components._load_config(args.config, None, None, None)  # pylint: disable=protected-access
  views = config.data.train_n_images - config.data.train_target_views
  record = components.step_record(config, repeats=5, warmup=1)
  common.emit(dict(base, views=views, mode='step', **record, device_memory=device_memory()), args.out)

  limit = device_memory().get('bytes_limit') or common.available_memory_bytes()
  fits, too_big = views, None
  candidate = views * 2
  while time.perf_counter() - start < args.budget_s * 0.6:
    config = components._load_config(args.config, None, None, candidate)  # pylint: disable=protected-access
    try:
      analysis = components.step_record(config, repeats=0, warmup=0, analyse_only=True)
      needed = (analysis.get('memory_analysis') or {}).get('total_bytes')
      ok = needed is not None and needed <= 0.9 * limit
    except Exception as error:  # pylint: disable=broad-except  (an out-of-memory compile counts as not fitting)
      analysis, needed, ok = {'error': repr(error)[:500]}, None, False
    common.emit(dict(base, views=candidate, mode='analyse', fits=ok, limit_bytes=limit, **analysis), args.out)
    if ok:
      fits = candidate
    else:
      too_big = candidate
    if too_big is None:
      candidate *= 2
    elif too_big - fits <= max(4, fits // 8):
      break
    else:
      candidate = (fits + too_big) // 2
  if fits != views and time.perf_counter() - start < args.budget_s:
    config = components._load_config(args.config, None, None, fits)  # pylint: disable=protected-access
    record = components.step_record(config, repeats=1, warmup=0)
    common.emit(dict(base, views=fits, mode='step_most_views', **record, device_memory=device_memory()), args.out)
  common.emit(dict(base, mode='summary', most_views_that_fit=fits, first_that_did_not=too_big,
                   seconds=round(time.perf_counter() - start, 1)), args.out)


if __name__ == '__main__':
  main()
