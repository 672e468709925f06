"""Devices, the ('data',) mesh, batch placement and multi-host start-up.

Data parallelism is one mesh axis, 'data': every device holds a full replica of the state and
`config.train.scenes_per_device` scenes of the global batch. The step is written per device and mapped with
`jax.shard_map` (what `jax.pmap` used to do), gradients and metrics `lax.pmean`-ed over 'data'.
"""

import os

from absl import logging
import jax
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec as P

from nerfdet_jax import errors

DATA_AXIS = 'data'


def initialize_distributed(coordinator_address: str = '', num_processes: int = 1, process_id: int = 0) -> None:
  """Starts multi-host JAX when a coordinator is named (argument or JAX_COORDINATOR_ADDRESS); else does nothing.

  On CPU the cross-process collectives use gloo. Safe to call twice.
  """
  address = coordinator_address or os.environ.get('JAX_COORDINATOR_ADDRESS', '')
  if not address:
    return
  if jax.distributed.is_initialized():
    return
  num_processes = int(os.environ.get('JAX_NUM_PROCESSES', num_processes))
  process_id = int(os.environ.get('JAX_PROCESS_ID', process_id))
  if num_processes < 1 or not 0 <= process_id < num_processes:
    raise errors.ConfigError(f'Bad multi-host settings: process_id={process_id}, num_processes={num_processes}.')
  jax.config.update('jax_cpu_collectives_implementation', 'gloo')
  logging.info('jax.distributed.initialize(%s, num_processes=%d, process_id=%d)', address, num_processes,
               process_id)
  jax.distributed.initialize(coordinator_address=address, num_processes=num_processes, process_id=process_id)


def start_runtime(runtime) -> None:
  """Devices and processes from `config.runtime`, before anything else touches JAX (train.py / eval.py mains):
  the host CPU split into `cpu_devices` devices, then multi-host start-up when a coordinator is named."""
  set_cpu_devices(int(runtime.cpu_devices))
  initialize_distributed(runtime.coordinator_address, int(runtime.num_processes), int(runtime.process_id))


def set_cpu_devices(count: int) -> None:
  """Splits the host CPU into `count` JAX devices (0: leave JAX's default). Only the CPU backend is affected.

  Must run before JAX creates its CPU backend; afterwards it is checked instead: a mismatch is an error naming
  the fix (XLA_FLAGS=--xla_force_host_platform_device_count=N also sets it).
  """
  if count <= 0:
    return
  try:
    jax.config.update('jax_num_cpu_devices', count)
  except RuntimeError:
    cpus = jax.devices('cpu')
    if len(cpus) != count and jax.default_backend() == 'cpu':
      raise errors.ConfigError(
          f'config.runtime.cpu_devices={count} but JAX already started with {len(cpus)} CPU devices; '
          'set it before JAX starts (or set config.runtime.cpu_devices=0).') from None


def make_mesh(devices=None) -> Mesh:
  """A 1-D ('data',) mesh over all (global) devices. Built directly so its axis is Auto (docs/conventions.md)."""
  devices = np.asarray(jax.devices() if devices is None else devices)
  return Mesh(devices.reshape(-1), (DATA_AXIS,))


def replicated(mesh: Mesh) -> NamedSharding:
  return NamedSharding(mesh, P())


def data_sharded(mesh: Mesh) -> NamedSharding:
  return NamedSharding(mesh, P(DATA_AXIS))


def device_batch(host_batch: dict, mesh: Mesh) -> dict:
  """This process's part of the global batch (numpy, leading scene axis) -> global arrays sharded over 'data'.

  Host-only entries (strings such as `scene_id`) are dropped. Each process passes its local scenes; the global
  batch is their concatenation in process order.
  """
  sharding = data_sharded(mesh)
  arrays = {k: v for k, v in host_batch.items() if isinstance(v, np.ndarray) and v.dtype.kind in 'biuf'}
  return jax.tree.map(lambda x: jax.make_array_from_process_local_data(sharding, x), arrays)


def global_batch_size(config) -> int:
  return jax.device_count() * config.train.scenes_per_device


def local_batch_size(config) -> int:
  return jax.local_device_count() * config.train.scenes_per_device
