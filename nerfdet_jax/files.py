"""Files written whole or not at all: to a temporary name beside the target, then renamed over it (a rename within
one filesystem is atomic), so a reader never sees half a file and a crash leaves the old one. Also: folder checks
and process liveness for the clean-up of interrupted writers."""

import json
import os
import tempfile
from typing import Any, Callable

from nerfdet_jax import errors


def _replace_atomic(path: str, write: Callable[[str], None]) -> None:
  """Calls write(tmp) on a temporary name beside `path` that keeps its extension (writers that pick the format
  by it), then renames tmp over `path`; a failed write removes tmp and leaves `path` as it was."""
  root, extension = os.path.splitext(path)
  tmp = f'{root}.tmp-{os.getpid()}{extension}'
  try:
    write(tmp)
    os.replace(tmp, path)
  finally:
    if os.path.exists(tmp):
      os.remove(tmp)


def write_text_atomic(path: str, text: str) -> None:
  """Writes `text` to `path` atomically."""

  def write(tmp):
    with open(tmp, 'w') as f:
      f.write(text)

  _replace_atomic(path, write)


def write_json_atomic(path: str, payload: Any, **dump_kwargs) -> None:
  """Writes `payload` as JSON to `path` atomically; `dump_kwargs` go to json.dumps (default indent=1)."""
  dump_kwargs.setdefault('indent', 1)
  write_text_atomic(path, json.dumps(payload, **dump_kwargs))


def save_figure_atomic(figure: Any, path: str, dpi: int = 90) -> None:
  """Lays out a matplotlib figure and writes it to `path` atomically (its folder created if needed); the format
  follows the extension of `path`, as `figure.savefig` reads it."""
  figure.tight_layout()
  path = os.path.abspath(path)
  os.makedirs(os.path.dirname(path), exist_ok=True)
  _replace_atomic(path, lambda tmp: figure.savefig(tmp, dpi=dpi))


def ensure_writable_dir(path: str, what: str, fix: str) -> str:
  """Creates the folder `path` if needed and checks that files can be written into it; an errors.InputError names
  `what` (e.g. '--workdir') and `fix` otherwise. Returns the absolute path."""
  path = os.path.abspath(os.path.expanduser(str(path)))
  try:
    os.makedirs(path, exist_ok=True)
    with tempfile.NamedTemporaryFile(dir=path, prefix='.write_check.'):
      pass
  except OSError as error:
    raise errors.InputError(f'{what} {path} cannot be written ({error.strerror or error}): {fix}') from None
  return path


def process_alive(pid: int) -> bool:
  """Whether a process with this pid runs on this host (a zombie counts as running until it is reaped)."""
  try:
    os.kill(pid, 0)
  except ProcessLookupError:
    return False
  except PermissionError:       # it exists, under another user
    return True
  return True
