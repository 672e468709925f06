"""Small helpers shared by the command-line programs (train.py, eval.py, the data commands)."""

from collections.abc import Callable
import sys
from typing import Any

from absl import app
from absl import flags
from absl import logging

from nerfdet_jax import config_utils
from nerfdet_jax import errors


class _QuietLibraries(logging.logging.Filter):
  """Drops the INFO chatter of orbax (several lines per checkpoint) and its warning that a step folder's
  metadata file is missing when one item of the step (its `state`) is restored on its own, as eval.py does; its
  other warnings and errors pass."""

  def filter(self, record):
    if 'orbax' not in record.pathname:
      return True
    return record.levelno >= logging.logging.WARNING and not str(record.msg).startswith('Metadata file does not exist')


def quiet_library_logs() -> None:
  logging.get_absl_handler().addFilter(_QuietLibraries())


def _without_traceback(text: str) -> str:
  """A flag or config-file error's message without the traceback that ml_collections puts into it: the text
  before the traceback, then its last line (the exception itself, without its module path)."""
  text = str(text).strip()
  if 'Traceback (most recent call last)' not in text:
    return text
  head = text.split('Traceback (most recent call last)')[0].strip().rstrip(':').strip()
  last = [line.strip() for line in text.splitlines() if line.strip()][-1]
  exception, _, message = last.partition(': ')
  last = message if message and '.' in exception else last
  return f'{head}: {last}' if head else last


def define_config_file(name: str, default: str | None, help_string: str, **kwargs):
  """`config_flags.DEFINE_config_file`, with an override that does not fit the default config (a mistyped field,
  `--config.optim.learning_rat=1`) reported as one message and exit status 2: ml_collections applies the overrides
  to the default config when the flag is defined, before `run` could catch anything."""
  from ml_collections import config_flags  # pylint: disable=import-outside-toplevel
  # A packaged config by name (--config=scannet:depth) becomes its file path before absl reads the flag.
  try:
    for i, arg in enumerate(sys.argv[1:], start=1):
      if arg.startswith(f'--{name}='):
        sys.argv[i] = f'--{name}=' + config_utils.resolve_config_spec(arg.partition('=')[2])
      elif arg == f'--{name}' and i + 1 < len(sys.argv):
        sys.argv[i + 1] = config_utils.resolve_config_spec(sys.argv[i + 1])
    default = None if default is None else config_utils.resolve_config_spec(default)
  except errors.UserError as error:
    sys.stderr.write(f'Error: {error}\n')
    sys.exit(2)
  try:
    return config_flags.DEFINE_config_file(name, default, help_string, **kwargs)
  except (AttributeError, KeyError, TypeError, ValueError) as error:
    bad = [arg for arg in sys.argv[1:] if arg.startswith(f'--{name}.')]
    sys.stderr.write(f'Error: the override(s) {" ".join(bad) or "given"} do not fit the config '
                     f'({_without_traceback(error)}): check the field names in nerfdet_jax/config_defaults.py.\n')
    sys.exit(2)


def _parse_flags(argv: list[str]) -> list[str]:
  """absl's flag parsing, with a bad flag or config override reported as one message and exit status 2."""
  try:
    return flags.FLAGS(argv)
  except flags.Error as error:
    sys.stderr.write(f'Error: {_without_traceback(error)}\n')
    sys.exit(2)


def run(main: Callable[[list[str]], Any]) -> None:
  """`absl.app.run(main)`, with a `errors.UserError` (and a bad flag, config override or config file) printed as
  its message alone (no traceback) on stderr and exit status 2; every other exception keeps its traceback."""

  def guarded(argv):
    try:
      return main(argv)
    except errors.UserError as error:
      sys.stdout.flush()
      sys.stderr.write(f'Error: {error}\n')
      # Libraries may leave failed coroutines behind (orbax's reads of a corrupt checkpoint): at exit Python and
      # asyncio would print their tracebacks ("Exception ignored in ...", "Task exception was never retrieved")
      # after the message. Nothing is left to report.
      sys.unraisablehook = lambda unraisable: None
      logging.logging.getLogger('asyncio').disabled = True
      sys.exit(2)
    except OSError as error:
      if 'Failed loading config file' not in str(error):     # ml_collections: a --config that does not load
        raise
      last = [line.strip() for line in str(error).splitlines() if line.strip()][-1]
      sys.stderr.write(f'Error: the --config file does not load: {last}\n')
      sys.exit(2)

  app.run(guarded, flags_parser=_parse_flags)
