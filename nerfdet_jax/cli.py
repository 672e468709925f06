"""Small helpers shared by the command-line programs (train.py, eval.py, the data commands)."""

from collections.abc import Callable
import sys
from typing import Any

from absl import app
from absl import logging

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


def run(main: Callable[[list[str]], Any]) -> None:
  """`absl.app.run(main)`, with a `errors.UserError` printed as its message alone (no traceback) on stderr and
  exit status 2; every other exception keeps its traceback."""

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

  app.run(guarded)
