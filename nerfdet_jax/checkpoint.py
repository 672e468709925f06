"""Run directories: orbax checkpoints (train state + data-iterator state), the best checkpoint by mAP@0.25, and
the config saved as JSON beside them.

Layout of a workdir:
  config.json                 the run's full config (written once, by process 0, atomically)
  checkpoints/<step>/state    params, batch statistics, optimiser state, step, rng (orbax, atomic)
  checkpoints/<step>/data     the grain iterator state of every process
  best/<step>/state           the checkpoint with the highest validation mAP@0.25 so far
  metrics.jsonl, events.*     logs (train_lib)
"""

import json
import os
from typing import Any

import grain
import jax
import ml_collections
import orbax.checkpoint as ocp

from nerfdet_jax import config_defaults
from nerfdet_jax import files

CONFIG_FILE = 'config.json'
CHECKPOINT_DIR = 'checkpoints'
BEST_DIR = 'best'
BEST_METRIC = 'mAP_0.25'

# Fields that may differ between a run and its resumption: where things live, how often to log or save, how to
# evaluate. Any other difference (model, data, optimiser, schedule) makes the checkpoint incompatible.
RESUMABLE_PREFIXES = (
    'data.root', 'data.data_dir', 'data.worker_count', 'data.worker_buffer_size', 'train.log_every',
    'train.checkpoint_every', 'train.keep_checkpoints', 'train.eval_every_epochs', 'train.eval_max_scenes',
    'train.coordinator_address', 'train.num_processes', 'train.process_id', 'train.num_steps', 'train.cpu_devices',
    'eval.', 'model.backbone.pretrained')
# Fields that change the parameter tree or what a parameter means: eval refuses a --config that differs here.
MODEL_PREFIXES = ('model.', 'nerf.', 'head.n_classes', 'data.class_names', 'data.image_size')


class IncompatibleCheckpointError(ValueError):
  pass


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
  path = os.path.join(workdir, CONFIG_FILE)
  if not os.path.exists(path):
    return None
  with open(path) as f:
    return json.load(f)


def load_run_config(workdir: str) -> ml_collections.ConfigDict:
  """The config a run was trained with, as a locked ConfigDict (lists restored to tuples)."""
  saved = read_config_dict(workdir)
  if saved is None:
    raise FileNotFoundError(f'{os.path.join(workdir, CONFIG_FILE)} not found: is {workdir!r} a training workdir? '
                            'Pass --config to evaluate a checkpoint without its config.')
  config = ml_collections.ConfigDict(_tuples(saved))
  config.lock()
  return config


# Sections whose fields a run saved before they existed gets from `base_config` (the original's values, which is
# what those runs computed: every later model / NeRF field defaults to the original's behaviour).
_BACKFILLED_SECTIONS = ('eval', 'model', 'nerf')


def with_defaults(config: ml_collections.ConfigDict) -> ml_collections.ConfigDict:
  """`config` with any config.eval / model / nerf field it lacks (a run saved before the field existed) set to
  its `base_config` value."""
  defaults = config_defaults.base_config()
  missing = [(section, key) for section in _BACKFILLED_SECTIONS for key in defaults[section]
             if key not in config[section]]
  if not missing:
    return config
  config = ml_collections.ConfigDict(config.to_dict())
  for section, key in missing:
    config[section][key] = defaults[section][key]
  config.lock()
  return config


def check_resumable(workdir: str, config: ml_collections.ConfigDict) -> None:
  """Refuses to resume a run whose saved config differs from `config` in anything but RESUMABLE_PREFIXES."""
  saved = read_config_dict(workdir)
  if saved is None:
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


def resolve_checkpoint(ckpt: str) -> tuple[str, str]:
  """`--ckpt` (a workdir, its checkpoints/ or best/ folder, or one step folder) -> (workdir, state directory)."""
  ckpt = os.path.abspath(os.path.expanduser(ckpt))
  if not os.path.exists(ckpt):
    raise FileNotFoundError(f'--ckpt={ckpt!r} does not exist. Pass a training workdir (runs/NAME) or one '
                            'of its checkpoint step folders (runs/NAME/checkpoints/STEP).')
  if os.path.isdir(os.path.join(ckpt, 'state')):
    return os.path.dirname(os.path.dirname(ckpt)), os.path.join(ckpt, 'state')
  folder = ckpt
  if os.path.isdir(os.path.join(ckpt, CHECKPOINT_DIR)):
    folder = os.path.join(ckpt, CHECKPOINT_DIR)
  steps = sorted(int(name) for name in os.listdir(folder) if name.isdigit()
                 and os.path.isdir(os.path.join(folder, name, 'state')))
  if not steps:
    raise FileNotFoundError(f'No checkpoint found under {folder!r} (expected <step>/state folders).')
  workdir = ckpt if folder != ckpt else os.path.dirname(folder)
  return workdir, os.path.join(folder, str(steps[-1]), 'state')


def restore_variables(state_dir: str) -> dict:
  """Restores {'params', 'batch_stats', 'step'} from a saved train state onto this process's first device,
  whatever the device layout it was saved from (a 4-GPU run evaluates on one CPU)."""
  state_dir = os.path.abspath(os.path.expanduser(state_dir))
  checkpointer = ocp.StandardCheckpointer()
  metadata = checkpointer.metadata(state_dir)
  tree = getattr(metadata, 'item_metadata', metadata)
  tree = getattr(tree, 'tree', tree)
  device = jax.sharding.SingleDeviceSharding(jax.local_devices()[0])
  target = jax.tree.map(lambda m: jax.ShapeDtypeStruct(tuple(m.shape), m.dtype, sharding=device), tree)
  restored = checkpointer.restore(state_dir, target)
  return {'params': restored['params'], 'batch_stats': restored.get('batch_stats', {}),
          'step': int(restored['step'])}
