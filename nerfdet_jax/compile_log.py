"""Counting XLA compilations: how a test or benchmark tells that a program was compiled once.

  with compile_log.backend_compilations() as compiles:
    ...                      # len(compiles) compilations so far, sum(compiles) seconds spent in the backend
"""

from collections.abc import Iterator
import contextlib

from jax import monitoring

COMPILE_EVENT = '/jax/core/compile/backend_compile_duration'


@contextlib.contextmanager
def backend_compilations() -> Iterator[list[float]]:
  """Yields a list that receives the duration (seconds) of each XLA backend compilation while the block runs.

  Cache hits of jax's in-memory executable cache compile nothing and add nothing; a hit of the persistent
  compilation cache is not a backend compilation either.
  """
  durations: list[float] = []

  def on_event(event: str, duration: float, **kwargs) -> None:
    del kwargs
    if event == COMPILE_EVENT:
      durations.append(duration)

  monitoring.register_event_duration_secs_listener(on_event)
  try:
    yield durations
  finally:
    monitoring.unregister_event_duration_listener(on_event)
