"""Run directories: orbax checkpoints (train state + data-iterator state), the best checkpoint by mAP@0.25, and
the config saved as JSON beside them.

Layout of a workdir:
  config.json                 the run's full config (written once, by process 0, atomically)
  checkpoints/<step>/state    params, batch statistics, optimiser state, step, rng (orbax, atomic)
  checkpoints/<step>/data     the grain iterator state of every process
  best/<step>/state           the checkpoint with the highest validation mAP@0.25 so far
  metrics.jsonl, events.*     logs (train_lib)
"""

import contextlib
import fcntl
import hashlib
import json
import os
import socket
import sys
import tempfile
import time
from typing import Any

from absl import logging
import grain
import jax
from jax.experimental import multihost_utils
import ml_collections
import orbax.checkpoint as ocp

from nerfdet_jax import config_defaults
from nerfdet_jax import errors
from nerfdet_jax import files

CONFIG_FILE = 'config.json'
CHECKPOINT_DIR = 'checkpoints'
BEST_DIR = 'best'
BEST_METRIC = 'mAP_0.25'

# Fields that may differ between a run and its resumption: the whole `runtime` section (devices, processes,
# workers, logging and checkpoint cadence), the evaluation settings, where the data and the pretrained weights
# live, and how long to train and how often to evaluate. Any other difference (model, data, optimiser, schedule)
# makes the checkpoint incompatible.
RESUMABLE_PREFIXES = ('runtime.', 'eval.', 'data.root', 'data.data_dir', 'model.backbone.pretrained',
                      'train.num_steps', 'train.eval_every_epochs', 'train.eval_max_scenes', 'train.eval_at_end')
# Fields that change the parameter tree or what a parameter means: eval refuses a --config that differs here.
MODEL_PREFIXES = ('model.', 'nerf.', 'data.class_names', 'data.image_size')
# Fields under MODEL_PREFIXES that only weigh or shape the training loss: the weights compute the same outputs
# whatever they are, so a --config given to evaluate or export a run may differ there.
LOSS_ONLY_FIELDS = tuple(f'nerf.{name}' for name in (
    'depth_supervision', 'photometric_weight', 'photometric_loss', 'depth_weight', 'depth_loss', 'depth_error',
    'distortion_weight', 'coarse_weight', 'feature_grad_scale', 'opacity_grad_scale', 'n_rays', 'view_depth_weight'))
# Saved configs of older runs: fields that moved (old name -> new name) and fields now derived from others.
_MOVED_FIELDS = {f'{section}.{name}': f'runtime.{name}' for section, names in (
    ('train', ('cpu_devices', 'coordinator_address', 'num_processes', 'process_id', 'log_every', 'checkpoint_every',
               'keep_checkpoints')),
    ('data', ('worker_count', 'worker_buffer_size'))) for name in names}


class IncompatibleCheckpointError(errors.UserError, ValueError):
  pass


class CorruptCheckpointError(errors.UserError, ValueError):
  """Checkpoint files that cannot be read back (truncated, deleted, another format)."""


class WorkdirBusyError(errors.UserError, RuntimeError):
  """Another training holds the workdir's lock."""


def _first_line(error: BaseException) -> str:
  """The error's type and the start of its first line (TensorStore appends a many-line spec: dropped)."""
  text = str(error).split(' See full TensorStore details')[0].strip().splitlines()
  return f'{type(error).__name__}: {text[0][:200]}' if text else type(error).__name__


LOCK_FILE = 'train.lock'


class WorkdirLock:
  """An exclusive lock on a workdir for one training (process 0 takes it; a context manager).

  The lock is an `fcntl.flock` on <workdir>/train.lock, which the kernel releases when its holder dies, so a lock
  file left by a killed run is stale by construction: the next run takes it (and says whose it was). The file
  holds the holder's host, pid and start time for the message a second run prints."""

  def __init__(self, workdir: str):
    self.path = os.path.join(workdir, LOCK_FILE)
    self._file = None

  def __enter__(self) -> 'WorkdirLock':
    if jax.process_index() != 0:
      return self
    files.ensure_writable_dir(os.path.dirname(self.path), 'The workdir', 'choose another --workdir.')
    handle = open(self.path, 'a+')  # pylint: disable=consider-using-with
    try:
      fcntl.flock(handle, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
      handle.seek(0)
      holder = handle.read().strip() or 'unknown'
      handle.close()
      raise WorkdirBusyError(f'{os.path.dirname(self.path)} is in use by another training ({holder}); wait for '
                             'it to finish, or train into another --workdir.') from None
    handle.seek(0)
    previous = handle.read().strip()
    if previous:
      logging.info('%s: a lock of a run that has ended (%s) was left; taking it.', self.path, previous)
    handle.seek(0)
    handle.truncate()
    handle.write(f'host {socket.gethostname()}, pid {os.getpid()}, since {time.strftime("%Y-%m-%d %H:%M:%S")}\n')
    handle.flush()
    self._file = handle
    return self

  def __exit__(self, *exc) -> None:
    if self._file is not None:
      self._file.seek(0)
      self._file.truncate()
      fcntl.flock(self._file, fcntl.LOCK_UN)
      self._file.close()
      self._file = None


def _plain(value: Any) -> Any:
  """JSON-normal form: tuples -> lists, recursively."""
  if isinstance(value, dict):
    return {k: _plain(v) for k, v in value.items()}
  if isinstance(value, (list, tuple)):
    return [_plain(v) for v in value]
  return value


def _tuples(value: Any) -> Any:
  if isinstance(value, dict):
    return {k: _tuples(v) for k, v in value.items()}
  if isinstance(value, list):
    return tuple(_tuples(v) for v in value)
  return value


def flatten(tree: dict, prefix: str = '') -> dict[str, Any]:
  flat = {}
  for key, value in tree.items():
    name = f'{prefix}{key}'
    if isinstance(value, dict):
      flat.update(flatten(value, name + '.'))
    else:
      flat[name] = value
  return flat


def config_dict(config: ml_collections.ConfigDict) -> dict:
  return _plain(config.to_dict())


def config_hash(config: ml_collections.ConfigDict | dict) -> str:
  """SHA-256 (hex) of the config without its `runtime` section (devices, processes, logging cadence: nothing
  that changes a result), over the JSON with sorted keys: equal for equal settings in any order."""
  plain = config_dict(config) if isinstance(config, ml_collections.ConfigDict) else _plain(config)
  plain = {k: v for k, v in plain.items() if k != 'runtime'}
  return hashlib.sha256(json.dumps(plain, sort_keys=True).encode()).hexdigest()


def diff_configs(saved: dict, current: dict, ignore: tuple[str, ...] = RESUMABLE_PREFIXES,
                 only: tuple[str, ...] | None = None) -> list[tuple[str, Any, Any]]:
  """Differences [(field, saved, current)] between two config dicts: fields that start with `only` (all when None),
  except those that start with `ignore`."""
  a, b = flatten(_plain(saved)), flatten(_plain(current))
  out = []
  for key in sorted(set(a) | set(b)):
    if only is not None and not key.startswith(only):
      continue
    if key.startswith(ignore):
      continue
    if a.get(key, '<missing>') != b.get(key, '<missing>'):
      out.append((key, a.get(key, '<missing>'), b.get(key, '<missing>')))
  return out


def format_diff(diff: list[tuple[str, Any, Any]]) -> str:
  return '\n'.join(f'  {key}: checkpoint has {old!r}, this run has {new!r}' for key, old, new in diff)


def write_config(workdir: str, config: ml_collections.ConfigDict) -> None:
  """Writes config.json atomically (process 0 only)."""
  if jax.process_index() != 0:
    return
  os.makedirs(workdir, exist_ok=True)
  path = os.path.join(workdir, CONFIG_FILE)
  files.write_json_atomic(path, config_dict(config), indent=2, sort_keys=True)


def read_config_dict(workdir: str) -> dict | None:
  """The saved config.json of `workdir` in today's layout (`migrate_config_dict`), or None when there is none."""
  path = os.path.join(workdir, CONFIG_FILE)
  if not os.path.exists(path):
    return None
  with open(path) as f:
    return migrate_config_dict(json.load(f), path)


def migrate_config_dict(saved: dict, source: str = 'the saved config') -> dict:
  """A config dict saved by an older version in today's layout: the runtime fields moved from `train` / `data` to
  `runtime`; `head.n_classes` dropped (the class count is len(data.class_names)) after checking it agrees; the
  eval / model / nerf / optim / runtime fields added since filled with their `base_config` values (`with_defaults`), so
  that a config given for such a run compares with what the run computed, not with '<missing>'."""
  saved = json.loads(json.dumps(saved))        # a deep copy
  for old, new in _MOVED_FIELDS.items():
    section, name = old.split('.')
    if name in saved.get(section, {}):
      saved.setdefault('runtime', {}).setdefault(new.split('.')[1], saved[section].pop(name))
  head = saved.get('head', {})
  if 'n_classes' in head:
    n_classes, names = head.pop('n_classes'), saved.get('data', {}).get('class_names')
    if names is not None and n_classes != len(names):
      raise IncompatibleCheckpointError(
          f'{source}: head.n_classes is {n_classes} but data.class_names has {len(names)} names; the file is '
          'inconsistent (edited by hand?): make the two agree.')
  for section, key, value in _missing_fields(saved):
    saved.setdefault(section, {})[key] = _plain(value.to_dict() if isinstance(value, ml_collections.ConfigDict)
                                                else value)
  return saved


def load_run_config(workdir: str) -> ml_collections.ConfigDict:
  """The config a run was trained with, as a locked ConfigDict (lists restored to tuples)."""
  saved = read_config_dict(workdir)
  if saved is None:
    raise errors.MissingInputError(
        f'{os.path.join(workdir, CONFIG_FILE)} not found: is {workdir!r} a training workdir? '
        'Pass --config to evaluate a checkpoint without its config.')
  return config_from_dict(saved)


def config_from_dict(saved: dict) -> ml_collections.ConfigDict:
  """A saved config dict (JSON: lists for tuples) as a locked ConfigDict."""
  config = ml_collections.ConfigDict(_tuples(saved))
  config.lock()
  return config


def check_same_model(saved: dict | None, config: ml_collections.ConfigDict, where: str) -> None:
  """Refuses a `config` whose model fields (MODEL_PREFIXES, the pretrained path and LOSS_ONLY_FIELDS aside) differ
  from the `saved` config dict of the weights in `where` (nothing to check when None), listing the differences."""
  if saved is None:
    return
  diff = diff_configs(saved, config_dict(config), only=MODEL_PREFIXES,
                      ignore=('model.backbone.pretrained',) + LOSS_ONLY_FIELDS)
  if diff:
    raise IncompatibleCheckpointError(f'The config does not match the model of {where!r}:\n{format_diff(diff)}')


# Sections whose fields a run saved before they existed gets from `base_config` (the original's values, which is
# what those runs computed: every later model / NeRF / optimiser field defaults to the original's behaviour;
# runtime fields change nothing a run computes).
_BACKFILLED_SECTIONS = ('eval', 'model', 'nerf', 'optim', 'runtime')


def _missing_fields(config: ml_collections.ConfigDict | dict) -> list[tuple[str, str, Any]]:
  """(section, field, base_config value) of each config.eval / model / nerf / optim / runtime field that `config` (a
  ConfigDict or a saved dict) lacks: a run saved before the field existed."""
  defaults = config_defaults.base_config()
  return [(section, key, defaults[section][key]) for section in _BACKFILLED_SECTIONS for key in defaults[section]
          if key not in config.get(section, {})]


def with_defaults(config: ml_collections.ConfigDict) -> ml_collections.ConfigDict:
  """`config` with any config.eval / model / nerf / optim / runtime field it lacks (a run saved before the field
  existed) set to its `base_config` value."""
  missing = _missing_fields(config)
  if not missing:
    return config
  config = ml_collections.ConfigDict(config.to_dict())
  for section, key, value in missing:
    config[section][key] = value
  config.lock()
  return config


def step_folders(folder: str, with_state: bool = False) -> list[int]:
  """The steps of the `<step>/` folders in `folder` (checkpoints/ or best/), ascending; with `with_state` only
  those that hold a `state/` folder."""
  if not os.path.isdir(folder):
    return []
  return sorted(int(name) for name in os.listdir(folder) if name.isdigit()
                and (not with_state or os.path.isdir(os.path.join(folder, name, 'state'))))


def checkpoint_steps(workdir: str) -> list[int]:
  """The steps of the checkpoint folders under <workdir>/checkpoints (complete or not), ascending."""
  return step_folders(os.path.join(workdir, CHECKPOINT_DIR))


def check_resumable(workdir: str, config: ml_collections.ConfigDict) -> None:
  """Refuses to resume a run whose saved config differs from `config` in anything but RESUMABLE_PREFIXES.

  Only a run that has checkpointed is compared: the config.json of a run that stopped before its first checkpoint
  describes nothing that could be resumed, and the new run replaces it."""
  saved = read_config_dict(workdir)
  if saved is None or not checkpoint_steps(workdir):
    return
  diff = diff_configs(saved, config_dict(config))
  if diff:
    raise IncompatibleCheckpointError(
        f'The workdir {workdir!r} holds a run with a different config; resuming it with this one is refused.\n'
        f'Fields that differ:\n{format_diff(diff)}\n'
        'Use a new --workdir, or run with the saved config (the fields above).')


def _manager(directory: str, max_to_keep: int | None, items: tuple[str, ...], best: bool = False,
             read_only: bool = False) -> ocp.CheckpointManager:
  options = ocp.CheckpointManagerOptions(
      max_to_keep=max_to_keep, create=not read_only, read_only=read_only,
      # Synchronous saves: a checkpoint is complete (and renamed into place) when save() returns.
      enable_async_checkpointing=False,
      best_fn=(lambda metrics: metrics[BEST_METRIC]) if best else None, best_mode='max',
      keep_checkpoints_without_metrics=not best)
  return ocp.CheckpointManager(os.path.abspath(directory), options=options, item_names=items)


class RunCheckpoints:
  """The latest-K checkpoints (state + data iterator) and the best one of a workdir."""

  def __init__(self, workdir: str, keep: int = 3):
    self.workdir = workdir
    self.latest = _manager(os.path.join(workdir, CHECKPOINT_DIR), keep, ('state', 'data'))
    self.best = _manager(os.path.join(workdir, BEST_DIR), 1, ('state',), best=True)

  def latest_step(self) -> int | None:
    return self.latest.latest_step()

  def path(self, step: int) -> str:
    return os.path.join(self.workdir, CHECKPOINT_DIR, str(step))

  def save(self, step: int, state: Any, data_iterator: Any) -> None:
    self.latest.save(step, args=ocp.args.Composite(
        state=ocp.args.StandardSave(state), data=grain.checkpoint.CheckpointSave(data_iterator)))
    self.latest.wait_until_finished()

  def restore(self, step: int, abstract_state: Any, data_iterator: Any) -> Any:
    restored = self.latest.restore(step, args=ocp.args.Composite(
        state=ocp.args.StandardRestore(abstract_state), data=grain.checkpoint.CheckpointRestore(data_iterator)))
    return restored['state']

  def restore_latest_intact(self, abstract_state: Any, data_iterator: Any) -> tuple[int | None, Any]:
    """(step, state) of the newest checkpoint that restores, the data iterator set to its position; (None, None)
    when there is none. An unreadable checkpoint (a truncated or deleted file) is named in a warning and moved to
    <workdir>/corrupt_checkpoints/<step> (so a later save of that step does not collide), and the one before it
    is tried. Raises CorruptCheckpointError when checkpoints exist and none restores."""
    steps = sorted(self.latest.all_steps(), reverse=True)
    failures = []
    for step in steps:
      try:
        with _library_stderr_held():
          return step, self.restore(step, abstract_state, data_iterator)
      except Exception as error:  # pylint: disable=broad-except   # orbax / TensorStore raise many kinds
        if not _is_unreadable(error):
          raise          # e.g. a parameter tree of another code version: the files are fine, do not move them
        reason = _first_line(error)
        failures.append(f'step {step}: {reason}')
        logging.warning('Checkpoint %s cannot be restored (%s); trying an older one.', self.path(step), reason)
        # Every process has given up on this step before process 0 moves it (a slower one would otherwise read a
        # folder that is vanishing, and fail for a reason that is not the file's), and none lists the steps again
        # before the move is done (it would still see the corrupt step as the newest).
        _sync_processes(f'nerfdet_jax corrupt checkpoint {step}: read')
        if jax.process_index() == 0:
          aside = os.path.join(self.workdir, 'corrupt_checkpoints')
          os.makedirs(aside, exist_ok=True)
          os.rename(self.path(step), os.path.join(aside, f'{step}.{int(time.time())}'))
        _sync_processes(f'nerfdet_jax corrupt checkpoint {step}: moved')
        self.latest.reload()
    if failures:
      raise CorruptCheckpointError(
          f'No checkpoint of {self.workdir} can be restored ({"; ".join(failures)}); they were moved to '
          f'{os.path.join(self.workdir, "corrupt_checkpoints")}. Start again in a new --workdir.')
    return None, None

  def save_best(self, step: int, state: Any, metrics: dict[str, float]) -> bool:
    """Saves `state` under best/ if metrics[BEST_METRIC] beats the best so far; returns whether it did."""
    previous = self.best_metric()
    if previous is not None and not metrics[BEST_METRIC] > previous:
      return False
    self.best.save(step, args=ocp.args.Composite(state=ocp.args.StandardSave(state)),
                   metrics={BEST_METRIC: float(metrics[BEST_METRIC])}, force=True)
    self.best.wait_until_finished()
    return True

  def best_metric(self) -> float | None:
    step = self.best.best_step()
    if step is None:
      return None
    metrics = self.best.metrics(step)
    return float(metrics[BEST_METRIC]) if metrics and BEST_METRIC in metrics else None

  def close(self) -> None:
    self.latest.close()
    self.best.close()


def _sync_processes(name: str) -> None:
  """A barrier of all processes (nothing with one)."""
  if jax.process_count() > 1:
    multihost_utils.sync_global_devices(name)


def resolve_checkpoint(ckpt: str) -> tuple[str, str]:
  """`--ckpt` (a workdir, its checkpoints/ or best/ folder, or one step folder) -> (workdir, state directory)."""
  ckpt = os.path.abspath(os.path.expanduser(ckpt))
  if not os.path.exists(ckpt):
    raise errors.MissingInputError(f'--ckpt={ckpt!r} does not exist. Pass a training workdir (runs/NAME) or one '
                                   'of its checkpoint step folders (runs/NAME/checkpoints/STEP).')
  if os.path.isdir(os.path.join(ckpt, 'state')):
    return os.path.dirname(os.path.dirname(ckpt)), os.path.join(ckpt, 'state')
  folder = ckpt
  if os.path.isdir(os.path.join(ckpt, CHECKPOINT_DIR)):
    folder = os.path.join(ckpt, CHECKPOINT_DIR)
  steps = step_folders(folder, with_state=True)
  if not steps:
    raise errors.MissingInputError(f'No checkpoint found under {folder!r} (expected <step>/state folders).')
  workdir = ckpt if folder != ckpt else os.path.dirname(folder)
  return workdir, os.path.join(folder, str(steps[-1]), 'state')


def _is_unreadable(error: BaseException) -> bool:
  """Whether a restore failed on the files themselves (missing, truncated, undecodable), not on what they hold."""
  while error is not None:                 # orbax wraps TensorStore's error: look along the cause chain
    if isinstance(error, FileNotFoundError) or any(
        mark in str(error) for mark in ('Error reading', 'error while reading', 'OUT_OF_RANGE', 'DATA_LOSS',
                                        'NOT_FOUND', 'No such file')):
      return True
    error = error.__cause__ or error.__context__
  return False


@contextlib.contextmanager
def _library_stderr_held(drain_s: float = 1.0):
  """Holds what is written to the process's stderr (file descriptor 2, where TensorStore's and asyncio's threads
  print) while the block runs and passes it on afterwards; when the block raises, it is dropped instead, after
  `drain_s` seconds in which the threads of a failed orbax read print their "Event loop is closed" tracebacks into
  the hold rather than after the one-line error that follows."""
  keep = True
  sys.stderr.flush()
  saved = os.dup(2)
  with tempfile.TemporaryFile(mode='w+b') as capture:
    os.dup2(capture.fileno(), 2)
    try:
      yield
    except BaseException:
      keep = False
      time.sleep(drain_s)
      raise
    finally:
      sys.stderr.flush()
      os.dup2(saved, 2)
      os.close(saved)
      if keep:
        capture.seek(0)
        text = capture.read()
        if text:
          sys.stderr.write(text.decode(errors='replace'))
          sys.stderr.flush()


def restore_variables(state_dir: str) -> dict:
  """Restores {'params', 'batch_stats', 'step'} from a saved train state onto this process's first device,
  whatever the device layout it was saved from (a 4-GPU run evaluates on one CPU). A state that cannot be read
  back is a CorruptCheckpointError naming it and the run's other steps."""
  state_dir = os.path.abspath(os.path.expanduser(state_dir))
  checkpointer = ocp.StandardCheckpointer()
  try:
    with _library_stderr_held():
      metadata = checkpointer.metadata(state_dir)
      tree = getattr(metadata, 'item_metadata', metadata)
      tree = getattr(tree, 'tree', tree)
      device = jax.sharding.SingleDeviceSharding(jax.local_devices()[0])
      target = jax.tree.map(lambda m: jax.ShapeDtypeStruct(tuple(m.shape), m.dtype, sharding=device), tree)
      restored = checkpointer.restore(state_dir, target)
  except Exception as error:  # pylint: disable=broad-except   # orbax / TensorStore raise many kinds
    step_dir = os.path.dirname(state_dir)
    run_dir = os.path.dirname(step_dir)
    others = [str(step) for step in checkpoint_steps(os.path.dirname(run_dir))
              if os.path.join(run_dir, str(step)) != step_dir] if os.path.basename(run_dir) == CHECKPOINT_DIR else []
    where = (f'Other checkpoints of this run: steps {", ".join(others)} (--ckpt={run_dir}/STEP).' if others
             else 'The run has no other checkpoint.')
    raise CorruptCheckpointError(f'{state_dir} cannot be restored ({_first_line(error)}). {where}') from None
  return {'params': restored['params'], 'batch_stats': restored.get('batch_stats', {}),
          'step': int(restored['step'])}
