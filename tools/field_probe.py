"""Trains the shared field ALONE on a dataset's colour statistics: a minute-long probe of the NeRF branch's choices.

  .venv/bin/python tools/field_probe.py [--config=configs/synthetic.py] [--steps=600] [--scenes=4]
      [--config.nerf.color_mode=mlp] [--config.nerf.density_activation=relu] ...

No backbone: the "features" are the source images average-pooled to the feature stride (3 channels), so the
G-MLP sees [mean RGB, mean pooled RGB, exp(-k var) of both] and the PE of the point (with config.nerf.patch_radius
> 0 the sources' patches in the place of their RGB; the features stay the pooled RGB). The field (GeometryMLP with
config.nerf's width, encodings, density activation / bias and colour mode, and with config.nerf.context_channels
> 0 the context CNN over the same statistics on the lattice of config.model's grid) is trained with Adam
(config.optim.lr) on the photometric loss (config.nerf.photometric_loss) of config.nerf.n_rays rays per training
scene drawn as the training pipeline draws them, and every 100 steps renders the held-out view of the first
--scenes evaluation scenes (all their sources) and prints one JSON line: training loss, PSNR, SSIM, depth RMSE and
delta < 1.25 (over all the pixels with depth, and apart on the foreground and the rest, `metrics.foreground_pixels`,
with the foreground's share of the pixels with depth). It separates what the field's parametrisation can learn
from the whole model's dynamics (backbone, detector): the README's "What the NeRF branch learns" quotes it.
"""

import functools
import json
import os
import time

from absl import app
from absl import flags
import jax
import jax.numpy as jnp
import numpy as np
import optax

from nerfdet_jax import cli
from nerfdet_jax import losses
from nerfdet_jax import metrics
from nerfdet_jax import novel_views
from nerfdet_jax import rendering
from nerfdet_jax import train_lib
from nerfdet_jax.data import pipeline
from nerfdet_jax.models import gmlp as gmlp_lib

_CONFIG = cli.define_config_file(
    'config', 'synthetic', 'A config by name or path[:variant,...].',
    lock_config=True)
_STEPS = flags.DEFINE_integer('steps', 600, 'training steps (one scene each)')
_SCENES = flags.DEFINE_integer('scenes', 4, 'evaluation scenes rendered every 100 steps')
_SEED = flags.DEFINE_integer('seed', 0, 'initialisation and ray seed')
_WORKDIR = flags.DEFINE_string('workdir', None, 'Also append each line to <workdir>/metrics.jsonl, its keys as '
                               'probe/<key> (curves: tools/plot_runs.py --panels=probe/psnr,...).')


def pooled(images01: jax.Array, stride: int) -> jax.Array:
  """[V, H, W, 3] -> [V, H / s, W / s, 3] average pool (the probe's stand-in for the feature maps)."""
  views, height, width, _ = images01.shape
  return images01.reshape(views, height // stride, stride, width // stride, stride, 3).mean((2, 4))


def main(argv):
  del argv
  config = _CONFIG.value
  with config.unlocked():
    config.runtime.worker_count = 0
  n, stride = config.nerf, int(config.model.feature_stride)
  m = config.model
  mlp = gmlp_lib.from_config(n)
  # The probe's 'features' are the pooled RGB (3 channels).
  init_key, context_key = jax.random.split(jax.random.key(_SEED.value))
  params = {'gmlp': gmlp_lib.init_params(mlp, init_key, gmlp_lib.input_width(n, 3), True)}
  context_net = gmlp_lib.context_from_config(n) if n.context_channels > 0 else None
  if context_net is not None:
    # The convolutions' parameters do not depend on the lattice's size: one point initialises them.
    params['context'] = context_net.init(
        context_key, jnp.zeros((1, 1, 1, gmlp_lib.context_input_width(3, gmlp_lib.color_channels(n))),
                               jnp.float32))['params']
  tx = optax.adam(config.optim.lr)
  opt_state = tx.init(params)

  def field(p, batch, images, features):
    """The field of one scene: the G-MLP and, with config.nerf.context_channels > 0, the scene's context."""
    fn = functools.partial(gmlp_lib.field_fn, mlp, p['gmlp'])
    if context_net is None:
      return fn
    points, lower, spacing = gmlp_lib.context_lattice(batch['origin'], m.n_voxels, m.voxel_size,
                                                      n.context_subdivision)
    grid = gmlp_lib.context_inputs(points, images, features, batch['world2cam'],
                                   batch['intrinsics'], stride, gmlp_lib.variance_scales(n))
    return gmlp_lib.with_context(fn, context_net.apply({'params': p['context']}, grid), lower, spacing)

  def source_inputs(batch):
    """(the colours the statistics read: RGB or nerf.patch_radius's patches, the pooled RGB 'features')."""
    rgb = batch['images'].astype(jnp.float32) / 255.0
    return gmlp_lib.statistics_images(n, rgb), pooled(rgb, stride)

  fine = lambda key, rays: (jnp.sort(jax.random.uniform(key, (rays, n.n_importance)), axis=-1)
                            if n.n_importance > 0 else None)

  @jax.jit
  def step(params, opt_state, batch, key):
    ray_key, sample_key, fine_key = jax.random.split(key, 3)
    images, features = source_inputs(batch)
    rays = rendering.draw_rays(ray_key, batch['target_images'], batch['target_intrinsics'],
                               batch['target_world2cam'], n.n_rays, n.margin)
    t = rendering.stratified_samples(sample_key, n.n_samples, n.near, n.far, batch_shape=(n.n_rays,))

    def loss_fn(p):
      out = rendering.render_rays(field(p, batch, images, features), rays['origins'], rays['directions'], t,
                                  images, features, batch['world2cam'], batch['intrinsics'], stride,
                                  n.min_views, n.min_observed_samples, variance_scale=gmlp_lib.variance_scales(n),
                                  spacing=n.alpha_spacing, fine_u=fine(fine_key, n.n_rays),
                                  contrast_radius=n.contrast_radius,
                                  color_sharpness=gmlp_lib.color_sharpness(n))
      return sum(losses.photometric_loss(out[key], rays['rgb'], out['valid'], n.photometric_loss)
                 for key in ('rgb', 'coarse_rgb') if key in out)

    loss, grads = jax.value_and_grad(loss_fn)(params)
    updates, opt_state = tx.update(grads, opt_state, params)
    return optax.apply_updates(params, updates), opt_state, loss

  @jax.jit
  def render(params, batch):
    images, features = source_inputs(batch)
    return rendering.render_image(
        field(params, batch, images, features), batch['target_intrinsics'][0], batch['target_world2cam'][0],
        config.data.image_size,
        n.near, n.far, n.n_samples, images, features, batch['world2cam'], batch['intrinsics'],
        stride, n.render_chunk, margin=n.margin, min_views=n.min_views,
        min_observed_samples=n.min_observed_samples, variance_scale=gmlp_lib.variance_scales(n),
        spacing=n.alpha_spacing, n_importance=n.n_importance, contrast_radius=n.contrast_radius,
        color_sharpness=novel_views.render_color_sharpness(config))

  def evaluate(params, scenes):
    records = []
    for batch in scenes:
      out = jax.device_get(render(params, batch))
      crop = (slice(n.margin, -n.margin or None),) * 2
      gt = np.asarray(batch['target_images'][0])[crop] / 255.0
      gt_depth = np.asarray(batch['target_depth'][0])[crop]
      depth = metrics.depth_metrics(np.asarray(out['depth']), gt_depth)
      rgb = np.clip(out['rgb'], 0, 1)
      record = {'psnr': metrics.psnr(rgb, gt), 'ssim': metrics.ssim(rgb, gt), 'depth_rmse': depth['rmse'],
                'delta_1_25': depth['delta_1_25']}
      front = metrics.foreground_pixels(gt_depth)        # furniture before the walls, as eval.py --nvs splits it
      record['foreground_share'] = float(np.mean(front[gt_depth > 0])) if np.any(gt_depth > 0) else float('nan')
      record.update(metrics.depth_metrics_by_side(np.asarray(out['depth']), gt_depth))
      records.append(record)
    return {key: round(value, 3) for key, value in metrics.mean_records(records).items()}

  loader = pipeline.make_loader(config, config.data.train_split, train=True, batch_size=1, process_index=0,
                                process_count=1)
  val_loader = pipeline.make_loader(config, config.data.val_split, train=False, batch_size=1, process_index=0,
                                    process_count=1)
  scenes = []
  for host_batch in val_loader:
    scenes.append({k: jnp.asarray(v[0]) for k, v in host_batch.items() if k != 'scene_id'})
    if len(scenes) == _SCENES.value:
      break
  logger = None
  if _WORKDIR.value:
    os.makedirs(_WORKDIR.value, exist_ok=True)
    logger = train_lib.MetricLogger(_WORKDIR.value)     # metrics.jsonl (probe/<key>) and TensorBoard, as training
  start, history = time.time(), []
  try:
    for index in range(_STEPS.value):
      batch = {k: jnp.asarray(v[0]) for k, v in next(loader).items() if k != 'scene_id'}
      params, opt_state, loss = step(params, opt_state, batch, jax.random.key(_SEED.value * 100003 + index))
      history.append(loss)                  # on the device: read back only when a line is printed
      if (index + 1) % 100 == 0 or index + 1 == _STEPS.value:
        recent = float(np.mean(jax.device_get(history[-50:])))
        del history[:-50]
        line = {'step': index + 1, 'loss': round(recent, 5), **evaluate(params, scenes),
                'seconds': round(time.time() - start)}
        print(json.dumps(line), flush=True)
        if logger is not None:
          logger.write(line.pop('step'), line, prefix='probe')
  finally:
    for each in (loader, val_loader):
      each.close()
    if logger is not None:
      logger.close()


if __name__ == '__main__':
  app.run(main)
