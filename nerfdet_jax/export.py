"""One-file weights: a checkpoint's parameters and BatchNorm statistics with its config, in a .safetensors file.

  python -m nerfdet_jax.export --ckpt=runs/synthetic --out=model.safetensors     (or: nerfdet-export ...)

The file holds every array of {'params', 'batch_stats'} under its path joined by '/' (e.g.
`params/backbone/conv1/kernel`), float32 as trained, and as string metadata: `format` (WEIGHTS_FORMAT), `config`
(the run's config as JSON), `step`, `config_sha256`, `version` and `scalars` (the names of 0-d arrays, which
safetensors stores with shape (1,)). No optimiser or data-iterator state. `eval.py
--ckpt=model.safetensors` and `Predictor.from_checkpoint('model.safetensors')` read it; a file whose arrays do not
fit the model of its config (another version, a hand-edited config) is refused with the differences.
"""

import json
import os
from typing import Any

from absl import app
from absl import flags
from flax import traverse_util
import jax
import ml_collections
import numpy as np

import nerfdet_jax
from nerfdet_jax import checkpoint as ckpt_lib
from nerfdet_jax import cli
from nerfdet_jax import errors

WEIGHTS_FORMAT = 'nerfdet_jax.weights/1'
SUFFIX = '.safetensors'
_COLLECTIONS = ('params', 'batch_stats')


def is_weights_file(path: str | None) -> bool:
  """Whether `--ckpt` / `from_checkpoint` names a weights file (by its suffix) rather than a run folder."""
  return bool(path) and str(path).endswith(SUFFIX)


def _flatten(tree: Any) -> dict[str, Any]:
  """{'params': {'backbone': {...}}} -> {'params/backbone/...': leaf} (flax's flatten_dict with '/')."""
  flat = traverse_util.flatten_dict(tree, sep='/')
  if len(flat) != len(traverse_util.flatten_dict(tree)):
    raise ValueError('a parameter name contains "/"')
  return flat


def _unflatten(flat: dict[str, Any]) -> dict:
  return traverse_util.unflatten_dict(flat, sep='/')


def write_weights(path: str, config: ml_collections.ConfigDict, variables: dict, step: int,
                  overwrite: bool = False) -> str:
  """Writes {'params', 'batch_stats'} of `variables` with `config` and `step` into `path` (atomically: a temporary
  name in the same folder, then a rename). Refuses an existing file unless `overwrite`. Returns the path."""
  from safetensors.numpy import save_file  # pylint: disable=import-outside-toplevel
  path = os.path.abspath(os.path.expanduser(path))
  if not path.endswith(SUFFIX):
    raise errors.ConfigError(f'--out={path}: a weights file ends with {SUFFIX}.')
  if os.path.exists(path) and not overwrite:
    raise errors.OutputExistsError(f'{path} exists: pass --overwrite to replace it, or another --out.')
  host = jax.device_get({k: variables[k] for k in _COLLECTIONS if k in variables})
  # np.require keeps 0-d arrays 0-d (np.ascontiguousarray would make them 1-d).
  flat = {name: np.require(np.asarray(value), requirements='C') for name, value in _flatten(host).items()}
  # safetensors stores a 0-d array as shape (1,): the names of the scalars are kept to restore their shape.
  scalars = sorted(name for name, value in flat.items() if value.ndim == 0)
  flat = {name: value.reshape(1) if value.ndim == 0 else value for name, value in flat.items()}
  metadata = {'format': WEIGHTS_FORMAT, 'config': json.dumps(ckpt_lib.config_dict(config), sort_keys=True),
              'scalars': json.dumps(scalars),
              'step': str(int(step)), 'config_sha256': ckpt_lib.config_hash(config),
              'version': nerfdet_jax.__version__}
  folder = os.path.dirname(path)
  os.makedirs(folder, exist_ok=True)
  temporary = os.path.join(folder, f'.{os.path.basename(path)}.{os.getpid()}.tmp')
  try:
    save_file(flat, temporary, metadata=metadata)
    umask = os.umask(0)
    os.umask(umask)
    os.chmod(temporary, 0o666 & ~umask)       # safetensors creates its files readable by their owner alone
    os.replace(temporary, path)
  finally:
    if os.path.exists(temporary):
      os.remove(temporary)
  return path


def _shape_differences(expected: dict[str, tuple], found: dict[str, tuple], limit: int = 8) -> list[str]:
  lines = []
  for name in sorted(set(expected) | set(found)):
    if name not in found:
      lines.append(f'  {name}: missing from the file (the model has {expected[name]})')
    elif name not in expected:
      lines.append(f'  {name}: in the file {found[name]}, not in the model')
    elif tuple(expected[name]) != tuple(found[name]):
      lines.append(f'  {name}: {found[name]} in the file, {expected[name]} in the model')
  return lines[:limit] + ([f'  ... and {len(lines) - limit} more'] if len(lines) > limit else [])


def read_weights(path: str, config: ml_collections.ConfigDict | None = None
                 ) -> tuple[ml_collections.ConfigDict, dict, int]:
  """(the saved config, {'params', 'batch_stats'} as numpy arrays, step) of a weights file. With `config`, its
  model fields must equal the saved ones. The arrays must fit the model that the config builds (names and shapes),
  else an IncompatibleCheckpointError lists the differences."""
  from safetensors import SafetensorError  # pylint: disable=import-outside-toplevel
  from safetensors import safe_open  # pylint: disable=import-outside-toplevel
  from nerfdet_jax import train_lib  # pylint: disable=import-outside-toplevel
  path = os.path.abspath(os.path.expanduser(path))
  if not os.path.isfile(path):
    raise errors.MissingInputError(f'{path} does not exist: pass a file written by nerfdet-export, or a training '
                                   'workdir.')
  try:
    with safe_open(path, 'np') as f:
      metadata = f.metadata() or {}
      flat = {name: f.get_tensor(name) for name in f.keys()}
    for name in json.loads((metadata or {}).get('scalars', '[]')):
      if name in flat:
        flat[name] = flat[name].reshape(())
  except (SafetensorError, OSError) as error:
    raise ckpt_lib.CorruptCheckpointError(f'{path} is not a readable .safetensors file ({error}); export it again.'
                                          ) from None
  if metadata.get('format') != WEIGHTS_FORMAT:
    raise ckpt_lib.IncompatibleCheckpointError(
        f'{path} is a .safetensors file but not nerfdet_jax weights (format {metadata.get("format")!r}, expected '
        f'{WEIGHTS_FORMAT!r}). A pretrained ResNet goes into config.model.backbone.pretrained; the original\'s '
        'PyTorch checkpoints are converted with `python -m nerfdet_jax.convert`.')
  saved_dict = ckpt_lib.migrate_config_dict(json.loads(metadata['config']), path)
  saved = ckpt_lib.config_from_dict(saved_dict)
  ckpt_lib.check_same_model(saved_dict if config is not None else None, config, path)
  model_config = ckpt_lib.with_defaults(config if config is not None else saved)
  model = train_lib.create_model(model_config)
  abstract = train_lib.init_variables(model_config, model, abstract=True)
  expected = {name: tuple(v.shape) for name, v in _flatten(
      {k: abstract[k] for k in _COLLECTIONS if k in abstract}).items()}
  found = {name: tuple(v.shape) for name, v in flat.items()}
  differences = _shape_differences(expected, found)
  if differences:
    raise ckpt_lib.IncompatibleCheckpointError(
        f'The arrays of {path} do not fit the model of its config (written by version '
        f'{metadata.get("version", "?")}, this is {nerfdet_jax.__version__}):\n' + '\n'.join(differences))
  return saved, _unflatten(flat), int(metadata.get('step', 0))


def export_checkpoint(ckpt: str, out: str, overwrite: bool = False) -> tuple[str, int]:
  """A run folder / best/ / step folder -> one weights file. Returns (path, step)."""
  workdir, state_dir = ckpt_lib.resolve_checkpoint(ckpt)
  config = ckpt_lib.load_run_config(workdir)
  restored = ckpt_lib.restore_variables(state_dir)
  step = int(restored.pop('step'))
  return write_weights(out, config, restored, step, overwrite=overwrite), step


def run() -> None:
  """The `nerfdet-export` console script (`python -m nerfdet_jax.export`). Its flags are defined here, not at
  import, so that eval.py and the predictor import this module without its --ckpt / --out."""
  ckpt = flags.DEFINE_string('ckpt', None, 'A training workdir, its best/ folder or one checkpoint step folder.')
  out = flags.DEFINE_string('out', None, 'The weights file to write (ends with .safetensors).')
  overwrite = flags.DEFINE_bool('overwrite', False, 'Replace an existing --out.')

  def main(argv):
    if len(argv) > 1:
      raise app.UsageError(f'Unexpected arguments: {argv[1:]}')
    if not ckpt.value or not out.value:
      raise app.UsageError('Pass --ckpt=<run folder or checkpoint> and --out=<file>.safetensors.')
    path, step = export_checkpoint(ckpt.value, out.value, overwrite.value)
    print(f'Wrote {path} (step {step}, {os.path.getsize(path) / 2 ** 20:.1f} MiB)')

  cli.run(main)


if __name__ == '__main__':
  run()
