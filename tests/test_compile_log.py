"""compile_log.backend_compilations counts XLA compilations: one for a new program, none for a cached one."""

import time

import jax
import jax.numpy as jnp
import numpy as np

from nerfdet_jax import compile_log


def test_counts_a_new_program_once():
  # A constant of this run in the program, so no persistent compilation cache can hold it already.
  offset = float(time.time_ns() % 1_000_003)
  fn = jax.jit(lambda x: jnp.sin(x) * 3.0 + offset)
  with compile_log.backend_compilations() as compiles:
    fn(np.ones(7, np.float32)).block_until_ready()
    assert len(compiles) == 1 and compiles[0] >= 0.0
    fn(np.zeros(7, np.float32)).block_until_ready()        # same shape: the cached executable
    assert len(compiles) == 1
    fn(np.zeros(9, np.float32)).block_until_ready()        # a new shape compiles again
    assert len(compiles) == 2
  fn(np.zeros(11, np.float32)).block_until_ready()          # outside the block: not counted
  assert len(compiles) == 2
