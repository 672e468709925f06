"""Loading configs the way `--config=path.py:variant` does, for code outside absl apps (tests, eval, scripts)."""

import importlib.util
import os

import ml_collections

from nerfdet_jax import errors

REPO_ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def load_config(spec: str, overrides: dict | None = None) -> ml_collections.ConfigDict:
  """Loads `path/to/config.py[:variant,...]`; a relative path is tried from the cwd, then from the repo root.

  overrides: {'data.root': '/tmp/rooms', ...}: dotted fields set after loading, as `--config.data.root=...` does
  (an unknown field is an error). The returned config is locked.
  """
  path, _, arg = spec.partition(':')
  if not os.path.isabs(path) and not os.path.exists(path):
    path = os.path.join(REPO_ROOT, path)
  if not os.path.exists(path):
    raise errors.MissingInputError(f'Config file {spec.partition(":")[0]!r} not found (tried the cwd and {REPO_ROOT}).')
  module_spec = importlib.util.spec_from_file_location('_nerfdet_config', path)
  module = importlib.util.module_from_spec(module_spec)
  module_spec.loader.exec_module(module)
  config = module.get_config(arg or None)
  with config.unlocked():
    for key, value in (overrides or {}).items():
      *sections, field = key.split('.')
      node = config
      for section in sections:
        node = node[section]
      if field not in node:
        raise KeyError(f'Unknown config field {key!r} in {spec!r}.')
      node[field] = value
  config.lock()
  return config
