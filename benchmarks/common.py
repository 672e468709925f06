"""What every benchmark shares: compile and time a jitted function, memory figures, the machine, JSON records.

A measurement compiles ahead of time (lowering + XLA compile, timed apart), reads the compiled
`memory_analysis()` and `cost_analysis()`, runs `warmup` untimed calls and then `repeats` timed ones, each waited
for with `jax.block_until_ready`. The peak resident set size (Linux VmHWM) is reset after compilation, so
`peak_rss_bytes` is the high-water mark of the runs alone (inputs included, compiler excluded), and
`run_rss_delta_bytes` is that peak minus the resident size just before the first run. The 1-minute load average is
recorded before and after, since the machine may be shared; medians are the figure to quote. `cpu_median_s` is the
median CPU time of the process (all threads) per run: on a loaded machine it moves far less than wall time, and
cpu / cores is what the wall time would approach on a quiet one.
"""

from collections.abc import Callable, Sequence
import json
import math
import os
import platform
import resource
import statistics
import sys
import time
from typing import Any

import jax
import numpy as np

from nerfdet_jax import geometry

MIB = 1 << 20
GIB = 1 << 30


# ------------------------------------------------------------------------------------------------ memory

def _status_kib(field: str) -> int | None:
  try:
    with open('/proc/self/status') as status:
      for line in status:
        if line.startswith(field + ':'):
          return int(line.split()[1])
  except OSError:
    pass
  return None


def rss_bytes() -> int | None:
  """Current resident set size of this process (Linux), or None."""
  kib = _status_kib('VmRSS')
  return None if kib is None else kib * 1024


def peak_rss_bytes() -> int:
  """High-water resident set size since the last `reset_peak_rss` (Linux VmHWM; else the process lifetime peak)."""
  kib = _status_kib('VmHWM')
  if kib is None:
    kib = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
  return kib * 1024


def reset_peak_rss() -> bool:
  """Resets VmHWM to the current RSS (Linux >= 4.0: writing 5 to /proc/self/clear_refs). False if unsupported."""
  try:
    with open('/proc/self/clear_refs', 'w') as refs:
      refs.write('5')
    return True
  except OSError:
    return False


def available_memory_bytes() -> int | None:
  """MemAvailable of /proc/meminfo (what can be allocated without swapping), or None."""
  try:
    with open('/proc/meminfo') as meminfo:
      for line in meminfo:
        if line.startswith('MemAvailable:'):
          return int(line.split()[1]) * 1024
  except OSError:
    pass
  return None


def memory_analysis(compiled) -> dict[str, int] | None:
  """The compiled executable's buffer sizes in bytes; `total_bytes` = arguments + outputs - aliased + temporaries
  (what the executable needs resident at once, on top of nothing else)."""
  try:
    stats = compiled.memory_analysis()
  except Exception:  # pylint: disable=broad-except
    return None
  if stats is None:
    return None
  fields = ('argument_size_in_bytes', 'output_size_in_bytes', 'alias_size_in_bytes', 'temp_size_in_bytes',
            'generated_code_size_in_bytes', 'peak_memory_in_bytes')
  out = {name.replace('_size_in_bytes', '_bytes').replace('_in_bytes', '_bytes'): int(getattr(stats, name))
         for name in fields if getattr(stats, name, None) is not None}
  out['total_bytes'] = (out.get('argument_bytes', 0) + out.get('output_bytes', 0) - out.get('alias_bytes', 0)
                        + out.get('temp_bytes', 0))
  return out


def cost_flops(compiled) -> float | None:
  """XLA's flop count of the executable (convolutions and dots included), or None."""
  try:
    cost = compiled.cost_analysis()
  except Exception:  # pylint: disable=broad-except
    return None
  if isinstance(cost, (list, tuple)):
    cost = cost[0] if cost else None
  if not cost or 'flops' not in cost:
    return None
  return float(cost['flops'])


# ------------------------------------------------------------------------------------------------ machine

def machine() -> dict[str, Any]:
  """A description of the machine and the software, for the RESULTS.md header and every record."""
  cpu = platform.processor() or platform.machine()
  try:
    with open('/proc/cpuinfo') as cpuinfo:
      for line in cpuinfo:
        if line.startswith('model name'):
          cpu = line.split(':', 1)[1].strip()
          break
  except OSError:
    pass
  try:
    total = os.sysconf('SC_PAGE_SIZE') * os.sysconf('SC_PHYS_PAGES')
  except (ValueError, OSError):
    total = None
  import flax  # pylint: disable=import-outside-toplevel
  import jaxlib  # pylint: disable=import-outside-toplevel
  devices = jax.local_devices()
  return {'cpu': cpu, 'logical_cores': os.cpu_count(), 'usable_cores': len(os.sched_getaffinity(0)),
          'memory_gib': round(total / GIB, 1) if total else None, 'python': platform.python_version(),
          'jax': jax.__version__, 'jaxlib': jaxlib.__version__, 'flax': flax.__version__,
          'backend': jax.default_backend(), 'device': devices[0].device_kind, 'device_count': len(devices),
          'xla_flags': os.environ.get('XLA_FLAGS', '')}


def load1() -> float:
  return round(os.getloadavg()[0], 2)


# ------------------------------------------------------------------------------------------------ timing

def compile_ahead(fn: Callable, args: Sequence[Any], donate_argnums: tuple[int, ...] = ()):
  """jax.jit(fn).lower(*args).compile(): (compiled, seconds, memory_analysis dict, XLA flops)."""
  start = time.perf_counter()
  compiled = jax.jit(fn, donate_argnums=donate_argnums).lower(*args).compile()
  seconds = time.perf_counter() - start
  return compiled, seconds, memory_analysis(compiled), cost_flops(compiled)


def time_calls(call: Callable[[], Any], repeats: int = 5, warmup: int = 1) -> dict[str, Any]:
  """Runs `call` (which must wait for its result) `warmup` times untimed, then `repeats` times timed.

  Returns median / min / max / every time in seconds, the load before and after, and the peak RSS of the runs.
  """
  reset = reset_peak_rss()
  rss_before = rss_bytes()
  load_before = load1()
  for _ in range(warmup):
    call()
  times, cpu_times = [], []
  for _ in range(repeats):
    start, cpu_start = time.perf_counter(), time.process_time()
    call()
    times.append(time.perf_counter() - start)
    cpu_times.append(time.process_time() - cpu_start)
  peak = peak_rss_bytes()
  return {'median_s': round(statistics.median(times), 4), 'min_s': round(min(times), 4),
          'max_s': round(max(times), 4), 'times_s': [round(t, 4) for t in times],
          'cpu_median_s': round(statistics.median(cpu_times), 4), 'repeats': repeats,
          'warmup': warmup, 'load1_before': load_before, 'load1_after': load1(),
          'peak_rss_bytes': peak if reset else None, 'rss_before_run_bytes': rss_before,
          'run_rss_delta_bytes': (peak - rss_before) if reset and rss_before is not None else None,
          'process_peak_rss_bytes': resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024}


def io_bytes(fn: Callable, args: Sequence[Any]) -> int:
  """Bytes of the arguments and of the outputs themselves (what any implementation must hold)."""
  def nbytes(x):
    try:
      return math.prod(x.shape) * np.dtype(x.dtype).itemsize
    except (AttributeError, TypeError):   # not an array, or a PRNG key array: negligible here
      return 0

  def size(leaves):
    return sum(nbytes(x) for x in leaves)
  return int(size(jax.tree.leaves(args)) + size(jax.tree.leaves(jax.eval_shape(fn, *args))))


def measure(fn: Callable, args: Sequence[Any], repeats: int = 5, warmup: int = 1,
            donate_argnums: tuple[int, ...] = (), thread: Callable | None = None) -> dict[str, Any]:
  """Compiles `fn` for `args`, then times it (see `time_calls`); returns one record's measurement fields.

  thread: for a function that donates its first argument (a train step), `thread(output) -> next first argument`
  feeds each call's output back in, so no call reads a donated buffer.
  """
  compiled, compile_s, memory, flops = compile_ahead(fn, args, donate_argnums)
  args = list(args)

  def call():
    out = jax.block_until_ready(compiled(*args))
    if thread is not None:
      args[0] = thread(out)

  record = {'compile_s': round(compile_s, 3), 'memory_analysis': memory, 'xla_flops': flops,
            'io_bytes': io_bytes(fn, args)}
  record.update(time_calls(call, repeats, warmup))
  if flops:
    record['gflops_per_s'] = round(flops / record['median_s'] / 1e9, 1)
  return record


def emit(record: dict[str, Any], path: str | None = None) -> None:
  """Prints one JSON line (and appends it to `path` when given)."""
  line = json.dumps(record, default=_json_default)
  print(line, flush=True)
  if path:
    with open(path, 'a') as out:
      out.write(line + '\n')


def _json_default(value):
  if isinstance(value, (np.integer,)):
    return int(value)
  if isinstance(value, (np.floating,)):
    return float(value)
  if isinstance(value, np.ndarray):
    return value.tolist()
  raise TypeError(f'not JSON serialisable: {type(value)}')


def argv_summary() -> str:
  return ' '.join(os.path.basename(a) if i == 0 else a for i, a in enumerate(sys.argv))


# ------------------------------------------------------------------------------------------------ inputs

def look_at_world2cam(positions: np.ndarray, targets: np.ndarray) -> np.ndarray:
  """world2cam [V, 4, 4] float32 of OpenCV cameras at `positions` [V, 3] looking at `targets` [V, 3], no roll."""
  return np.stack([np.linalg.inv(geometry.look_at(p, t)) for p, t in zip(positions, targets)]).astype(np.float32)


def scan_cameras(rng: np.random.Generator, num_views: int, image_hw: Sequence[int], center: Sequence[float],
                 radius: float = 2.2) -> tuple[np.ndarray, np.ndarray]:
  """A hand-held-scan-like camera loop around `center` (world metres): (world2cam [V, 4, 4], intrinsics [V, 3, 3]
  at image resolution, ScanNet-like focal length 577 px at 640 x 480)."""
  height, width = image_hw
  angles = np.linspace(0.0, 2 * np.pi, num_views, endpoint=False) + rng.uniform(-0.1, 0.1, num_views)
  center = np.asarray(center, np.float64)
  positions = np.stack([center[0] + radius * np.cos(angles), center[1] + radius * np.sin(angles),
                        rng.uniform(1.2, 1.8, num_views)], axis=-1)
  targets = np.stack([center[0] - 0.5 * radius * np.cos(angles), center[1] - 0.5 * radius * np.sin(angles),
                      np.full(num_views, 0.6)], axis=-1) + rng.normal(0.0, 0.2, (num_views, 3))
  focal = 577.0 * width / 640.0
  intrinsics = np.array([[focal, 0.0, (width - 1) / 2], [0.0, focal, (height - 1) / 2], [0.0, 0.0, 1.0]],
                        np.float32)
  return look_at_world2cam(positions, targets), np.broadcast_to(intrinsics, (num_views, 3, 3)).copy()


def scene_batch(config, seed: int = 0, num_scenes: int = 1, source_views: int | None = None) -> dict:
  """A training batch of the batch contract with the shapes of `config` and plausible content: random images,
  a camera loop around the grid, a few boxes inside it (the timing does not depend on the pixels' values, but
  the cameras decide which voxels are seen, so they must look at the grid)."""
  from nerfdet_jax import train_lib  # pylint: disable=import-outside-toplevel
  d, m = config.data, config.model
  rng = np.random.default_rng(seed)
  batch = train_lib.example_batch(config, num_scenes, train=True)
  sources = batch['images'].shape[1] if source_views is None else source_views
  targets = batch['target_images'].shape[1]
  height, width = d.image_size
  center = np.asarray(d.origin, np.float64)
  batch['images'] = rng.integers(0, 256, (num_scenes, sources, height, width, 3), np.uint8)
  batch['target_images'] = rng.integers(0, 256, (num_scenes, targets, height, width, 3), np.uint8)
  batch['target_depth'] = rng.uniform(0.5, 4.0, (num_scenes, targets, height, width)).astype(np.float32)
  for key, views in (('', sources), ('target_', targets)):
    poses = [scan_cameras(rng, views, (height, width), center) for _ in range(num_scenes)]
    batch[key + 'world2cam'] = np.stack([p[0] for p in poses])
    batch[key + 'intrinsics'] = np.stack([p[1] for p in poses])
  batch['origin'] = np.broadcast_to(center.astype(np.float32), (num_scenes, 3)).copy()
  extent = np.asarray(m.n_voxels, np.float64) * np.asarray(m.voxel_size, np.float64)
  n_boxes = min(8, d.max_boxes)
  sizes = rng.uniform(0.4, 1.6, (num_scenes, n_boxes, 3))
  centers = center + rng.uniform(-0.3, 0.3, (num_scenes, n_boxes, 3)) * extent
  boxes = np.concatenate([centers, sizes], axis=-1)
  if batch['boxes'].shape[-1] == 7:                  # an oriented head: turned boxes
    boxes = np.concatenate([boxes, rng.uniform(-np.pi, np.pi, (num_scenes, n_boxes, 1))], axis=-1)
  batch['boxes'][:, :n_boxes] = boxes
  batch['labels'][:, :n_boxes] = rng.integers(0, len(config.data.class_names), (num_scenes, n_boxes))
  batch['box_mask'][:, :n_boxes] = True
  return batch
