"""Small helpers shared by the command-line programs (train.py, eval.py, the data commands)."""

from absl import logging


class _QuietLibraries(logging.logging.Filter):
  """Drops the INFO chatter of orbax (several lines per checkpoint); its warnings and errors pass."""

  def filter(self, record):
    return record.levelno >= logging.logging.WARNING or 'orbax' not in record.pathname


def quiet_library_logs() -> None:
  logging.get_absl_handler().addFilter(_QuietLibraries())
