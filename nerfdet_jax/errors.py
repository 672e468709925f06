"""Errors of the user's input, which the command-line programs report as one message without a traceback.

A `UserError` says what is wrong with a file, a folder or a config field, and what to change; `train.py`,
`eval.py`, `python -m nerfdet_jax.data.prepare` / `overview` and `python -m nerfdet_jax.convert` print its message
alone and exit with status 2 (`cli.run`). Anything else is a programming error and keeps its traceback. Each class
also derives from the built-in exception a caller would expect (ValueError, FileNotFoundError, ...).
"""


class UserError(Exception):
  """Bad input, with a message that names it and the fix."""


class ConfigError(UserError, ValueError):
  """A config field (or a combination of them) that cannot work."""


class InputError(UserError, ValueError):
  """A file or folder whose content cannot be used as it is."""


class MissingInputError(UserError, FileNotFoundError):
  """A file or folder that is not there."""


class OutputExistsError(UserError, FileExistsError):
  """An output that would overwrite something that exists."""
