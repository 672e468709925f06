"""Loading configs the way `--config=path.py:variant` does, for code outside absl apps (tests, eval, scripts)."""

import importlib.util
import os

import ml_collections

REPO_ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def load_config(spec: str) -> ml_collections.ConfigDict:
  """Loads `path/to/config.py[:variant,...]`; a relative path is tried from the cwd, then from the repo root."""
  path, _, arg = spec.partition(':')
  if not os.path.isabs(path) and not os.path.exists(path):
    path = os.path.join(REPO_ROOT, path)
  if not os.path.exists(path):
    raise FileNotFoundError(f'Config file {spec.partition(":")[0]!r} not found (tried the cwd and {REPO_ROOT}).')
  module_spec = importlib.util.spec_from_file_location('_nerfdet_config', path)
  module = importlib.util.module_from_spec(module_spec)
  module_spec.loader.exec_module(module)
  return module.get_config(arg or None)
