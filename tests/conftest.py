"""Test set-up: 2 host CPU devices per test process, set before JAX is imported anywhere."""

import os

os.environ.setdefault('JAX_PLATFORMS', 'cpu')
_flag = '--xla_force_host_platform_device_count=2'
if _flag not in os.environ.get('XLA_FLAGS', ''):
  os.environ['XLA_FLAGS'] = (os.environ.get('XLA_FLAGS', '') + ' ' + _flag).strip()
# The suite is dominated by compiling small programs, which XLA's backend optimisation level 0 compiles in about
# 60 % of the time (the tiny config's training step on 2 cores: 20 s instead of 35-39 s) and runs a little slower;
# the values are the same programs' up to float rounding, which every tolerance here covers. The train.py / eval.py
# processes the tests start get it too (tests/helpers.subprocess_env). Set the level in XLA_FLAGS to override.
if '--xla_backend_optimization_level' not in os.environ['XLA_FLAGS']:
  os.environ['XLA_FLAGS'] += ' --xla_backend_optimization_level=0'

# A persistent XLA compilation cache (in .pytest_cache; `make clean` removes it): the pytest workers and every
# train.py / eval.py they start compile the same tiny programs again and again. The cache key is the program, the
# compile options and the jax version, so a changed program never reuses a stale executable; a clean checkout
# starts cold. Set JAX_COMPILATION_CACHE_DIR to use another folder.
os.environ.setdefault('JAX_COMPILATION_CACHE_DIR', os.path.join(os.path.dirname(os.path.dirname(
    os.path.abspath(__file__))), '.pytest_cache', 'jax_compilation_cache'))

import pathlib  # noqa: E402

import pytest  # noqa: E402

TESTS_DIR = pathlib.Path(__file__).parent
SCANNET_MINI = TESTS_DIR / 'data' / 'scannet_real_mini'


@pytest.fixture(scope='session')
def scannet_mini_root() -> pathlib.Path:
  """The real 3-frame ScanNet sample (scene0000_00) in the posed-images layout; see its SOURCE.md."""
  return SCANNET_MINI
