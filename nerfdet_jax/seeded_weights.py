"""Deterministic weights for a state dict from a seed and the parameter names alone (numpy only, no JAX).

A parity fixture stores a seed instead of tens of millions of weights: the tool that records the original's
outputs (`tools/original_parity.py`, under PyTorch) and the test that checks ours against them both rebuild
every weight with `seeded_state_dict`. Each tensor gets its own generator, seeded by (seed, CRC-32 of its name),
so a value depends only on its name and shape:

  weights with >= 2 dimensions  N(0, 1) / sqrt(prod(shape[1:]))   (unit-variance outputs)
  1-D '.weight' (normalisation)  1 + 0.1 N(0, 1)
  '.bias'                        0.1 N(0, 1)
  'running_mean'                 0.1 N(0, 1)
  'running_var'                  U(0.5, 1.5)
  0-d (e.g. a Scale)             1 + 0.1 N(0, 1)

This module imports nothing of the package, so the PyTorch tool can use it without JAX installed.
"""

import zlib
from collections.abc import Mapping

import numpy as np


def seeded_tensor(name: str, shape: tuple[int, ...], seed: int) -> np.ndarray:
  """The float32 value of parameter `name` (see the module docstring)."""
  rng = np.random.default_rng([seed, zlib.crc32(name.encode())])
  shape = tuple(int(s) for s in shape)
  if name.endswith('running_var'):
    value = rng.uniform(0.5, 1.5, shape)
  else:
    normal = rng.standard_normal(shape)
    if name.endswith('running_mean') or name.endswith('.bias'):
      value = 0.1 * normal
    elif len(shape) >= 2:
      value = normal / np.sqrt(np.prod(shape[1:]))
    else:
      value = 1.0 + 0.1 * normal
  return np.asarray(value, np.float32)


def seeded_state_dict(shapes: Mapping[str, tuple[int, ...]], seed: int) -> dict[str, np.ndarray]:
  """{name: seeded_tensor(name, shape, seed)} for every entry of `shapes`."""
  return {name: seeded_tensor(name, shape, seed) for name, shape in shapes.items()}
