"""Small helpers shared by several test files."""

import os

import jax
import jax.numpy as jnp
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


def apply_with_neck_input(model, variables, batch, **kwargs):
  """model.apply(variables, batch, **kwargs) and the volume the 3D neck is called with: (outputs, volume). Pure,
  so it runs op by op or under jax.jit alike."""
  import flax.linen as nn  # pylint: disable=import-outside-toplevel
  captured = {}

  def interceptor(next_fun, args, call_kwargs, context):
    if context.module.name == 'neck' and context.method_name == '__call__':
      captured['volume'] = args[0]
    return next_fun(*args, **call_kwargs)

  with nn.intercept_methods(interceptor):
    outputs = model.apply(variables, batch, **kwargs)
  return outputs, captured['volume']


def window_min(values, radius):
  """Minimum over the +-radius box around each position of an array of any rank, clipped at the borders (a plain
  loop: the reference for `lifting.variance_contrast`)."""
  values = np.asarray(values)
  out = np.empty_like(values)
  for index in np.ndindex(values.shape):
    box = tuple(slice(max(0, i - radius), i + radius + 1) for i in index)
    out[index] = values[box].min()
  return out


def reference_context(params, grid, layers):
  """The context CNN written with lax.conv_general_dilated ('SAME' zero padding), independently of layers.conv3d."""
  x = jnp.asarray(grid)[None]
  for index in range(layers):
    conv = params[f'conv_{index}']
    x = jax.lax.conv_general_dilated(x, conv['kernel'], (1, 1, 1), 'SAME',
                                     dimension_numbers=('NDHWC', 'DHWIO', 'NDHWC')) + conv['bias']
    if index < layers - 1:
      x = jax.nn.relu(x)
  return np.asarray(x[0])
