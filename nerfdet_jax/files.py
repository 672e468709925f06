"""Files written whole or not at all: to a temporary name beside the target, then renamed over it (a rename within
one filesystem is atomic), so a reader never sees half a file and a crash leaves the old one."""

import json
import os
from typing import Any


def write_text_atomic(path: str, text: str) -> None:
  """Writes `text` to `path` atomically."""
  tmp = f'{path}.tmp-{os.getpid()}'
  try:
    with open(tmp, 'w') as f:
      f.write(text)
    os.replace(tmp, path)
  finally:
    if os.path.exists(tmp):
      os.remove(tmp)


def write_json_atomic(path: str, payload: Any, **dump_kwargs) -> None:
  """Writes `payload` as JSON to `path` atomically; `dump_kwargs` go to json.dumps (default indent=1)."""
  dump_kwargs.setdefault('indent', 1)
  write_text_atomic(path, json.dumps(payload, **dump_kwargs))
