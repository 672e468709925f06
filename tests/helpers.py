"""Small helpers shared by several test files."""

import os

import numpy as np

from nerfdet_jax import geometry


def subprocess_env(devices: int = 2, **extra: str) -> dict[str, str]:
  """The environment of a command a test starts (train.py, eval.py, ...): this one, on the CPU, with `devices` host
  devices and the suite's other XLA flags (tests/conftest.py), updated with `extra`."""
  count = '--xla_force_host_platform_device_count'
  flags = [f for f in os.environ.get('XLA_FLAGS', '').split() if not f.startswith(count)]
  env = dict(os.environ, XLA_FLAGS=' '.join([f'{count}={devices}', *flags]), JAX_PLATFORMS='cpu')
  env.update(extra)
  return env


def look_at(eye, target, dtype=np.float64) -> np.ndarray:
  """world2cam [4, 4] of an OpenCV camera at `eye` looking at `target`, world z up."""
  return np.linalg.inv(geometry.look_at(eye, target)).astype(dtype)


def rotation_3d_in_axis_z_old(points, angles):
  """mmdetection3d 0.x `rotation_3d_in_axis(points [B, N, 3], angles [B], axis=2)`, line by line (numpy): the
  rotation of the original's oriented head (clockwise for a positive angle)."""
  rot_sin, rot_cos = np.sin(angles), np.cos(angles)
  ones, zeros = np.ones_like(rot_cos), np.zeros_like(rot_cos)
  rot_mat_t = np.stack([np.stack([rot_cos, -rot_sin, zeros]), np.stack([rot_sin, rot_cos, zeros]),
                        np.stack([zeros, zeros, ones])])
  return np.einsum('aij,jka->aik', points, rot_mat_t)


def write_run(workdir, config, variables, step=0):
  """A run folder as training leaves it: config.json and one checkpoint of `variables` at `step`."""
  import orbax.checkpoint as ocp  # pylint: disable=import-outside-toplevel
  from nerfdet_jax import checkpoint as ckpt_lib  # pylint: disable=import-outside-toplevel
  ckpt_lib.write_config(str(workdir), config)
  checkpointer = ocp.StandardCheckpointer()
  checkpointer.save(str(workdir / 'checkpoints' / str(step) / 'state'), dict(variables, step=step))
  checkpointer.wait_until_finished()
  checkpointer.close()
