"""Loading configs the way `--config=path.py:variant` does, for code outside absl apps (tests, eval, scripts)."""

import importlib.util
import os

import ml_collections

from nerfdet_jax import errors

REPO_ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def packaged_config_dir() -> str:
  """The folder of the configs that ship with the package (`nerfdet_jax.configs`, built from the checkout's
  configs/ folder); in a checkout without an install, that folder itself."""
  try:
    from nerfdet_jax import configs  # pylint: disable=import-outside-toplevel
    return os.path.dirname(os.path.abspath(configs.__file__))
  except ImportError:
    return os.path.join(REPO_ROOT, 'configs')


def packaged_configs() -> tuple[str, ...]:
  return tuple(sorted(os.path.splitext(name)[0] for name in os.listdir(packaged_config_dir())
                      if name.endswith('.py') and not name.startswith('_')))


def resolve_config_spec(spec: str) -> str:
  """`NAME[:variant,...]` (a packaged config: `scannet:depth`, `synthetic`) -> its file path with the variants;
  anything that names a file (a path, a .py name, an existing file) is returned as given."""
  path, sep, arg = str(spec).partition(':')
  if os.path.exists(path) or '/' in path or os.sep in path or path.endswith('.py'):
    return spec
  candidate = os.path.join(packaged_config_dir(), path + '.py')
  if not path or not os.path.exists(candidate):
    raise errors.MissingInputError(f'--config={spec}: {path!r} is neither a config file nor a packaged config '
                                   f'({", ".join(packaged_configs())}). Pass a path (configs/scannet.py) or a name '
                                   '(scannet, scannet:depth).')
  return candidate + sep + arg


def load_config(spec: str, overrides: dict | None = None) -> ml_collections.ConfigDict:
  """Loads `path/to/config.py[:variant,...]` or a packaged config by name (`synthetic:tiny`); a relative path is
  tried from the cwd, then from the repo root.

  overrides: {'data.root': '/tmp/rooms', ...}: dotted fields set after loading, as `--config.data.root=...` does
  (an unknown field is an error). The returned config is locked.
  """
  path, _, arg = resolve_config_spec(spec).partition(':')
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
