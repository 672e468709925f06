"""Times one component of NeRF-Det (or the whole training step) at a config's real sizes; prints JSON lines.

  .venv/bin/python benchmarks/components.py --component=neck_head                  # ScanNet R50 sizes
  .venv/bin/python benchmarks/components.py --component=lifting --views=100
  .venv/bin/python benchmarks/components.py --component=nerf --config=configs/synthetic.py --dtype=bfloat16
  .venv/bin/python benchmarks/components.py --component=step --modes=fwd_bwd --repeats=3
  .venv/bin/python benchmarks/components.py --component=step --config=configs/synthetic.py --context_channels=16
  .venv/bin/python benchmarks/components.py --component=nerf --config=configs/synthetic.py --color_sharpness=1000
  .venv/bin/python benchmarks/components.py --component=step --config=configs/synthetic.py:depth --view_depth_scale=0.5
  .venv/bin/python benchmarks/components.py --component=lifting --config=configs/synthetic.py --view_visibility=1
  .venv/bin/python benchmarks/components.py --component=step --config=configs/synthetic.py:depth --patch_radius=1

Components (each forward 'fwd' and forward + gradients 'fwd_bwd', as the training step differentiates it):
  backbone   ResNet + FPN P2 on the source views (uint8 -> normalised -> P2); gradients w.r.t. every parameter
  lifting    lifting.lift_views: P2 back-projected into the grid, mean over the views that see each voxel;
             gradients w.r.t. the P2 maps (with model.view_visibility, the views weighted by their
             lifting.view_transmittance through a random opacity grid, included in the timing)
  opacity    lifting.voxel_opacity: view statistics at the voxels + G-MLP density -> alpha; gradients w.r.t. the
             G-MLP parameters and the mapped features
  nerf       the NeRF branch: rays drawn from the target views, stratified samples, view statistics from the
             sources, G-MLP + C-MLP, volume rendering, photometric loss; gradients w.r.t. the G-MLP parameters and
             the mapped features
  neck_head  3D neck (train-mode BatchNorm) + head + target assignment + head losses on one scene; gradients
             w.r.t. the neck and head parameters and the input volume (oriented with head.oriented)
  decode     eval_lib.detect_scene on one scene's head outputs: top nms_pre per level, decoding, class-aware NMS
             to head.max_outputs (axis-aligned, or oriented with head.oriented; head.multilabel_nms); 'fwd' only
  step       train_lib.make_train_step on one device (scenes_per_device = 1, state donated): mode 'step' only

Every record carries the median / min / max of --repeats timed runs after --warmup, the compile time, the compiled
memory_analysis(), XLA's flop count, the peak RSS of the runs and the load average (benchmarks/common.py).
"""

import argparse
import functools
import os
import sys
import time

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

import common  # noqa: E402
from nerfdet_jax import config_utils  # noqa: E402
from nerfdet_jax import geometry  # noqa: E402
from nerfdet_jax import lifting  # noqa: E402
from nerfdet_jax import losses  # noqa: E402
from nerfdet_jax import objective  # noqa: E402
from nerfdet_jax import rendering  # noqa: E402
from nerfdet_jax.models import fpn as fpn_lib  # noqa: E402
from nerfdet_jax.models import gmlp as gmlp_lib  # noqa: E402
from nerfdet_jax.models import head as head_lib  # noqa: E402
from nerfdet_jax.models import neck3d  # noqa: E402
from nerfdet_jax.models import nerfdet  # noqa: E402
from nerfdet_jax.models import resnet  # noqa: E402

COMPONENTS = ('backbone', 'lifting', 'opacity', 'nerf', 'neck_head', 'decode', 'step')


def _load_config(spec: str, dtype: str | None, conv_impl: str | None, views: int | None,
                 context_channels: int = -1, color_sharpness: float = -1.0, view_depth_scale: float = -1.0,
                 view_visibility: int = -1, patch_radius: int = -1):
  config = config_utils.load_config(spec)
  config.unlock()
  if patch_radius >= 0:
    config.nerf.patch_radius = patch_radius
  if view_visibility >= 0:
    config.model.view_visibility = bool(view_visibility)
  if view_depth_scale >= 0:
    config.nerf.view_depth_scale = view_depth_scale
  if context_channels >= 0:
    config.nerf.context_channels = context_channels
  if color_sharpness >= 0:
    config.nerf.color_sharpness = color_sharpness
  if dtype:
    config.model.dtype = dtype
  if conv_impl:
    config.model.conv3d_impl = conv_impl
  if views:
    config.data.train_n_images = views + config.data.train_target_views
  config.train.scenes_per_device = 1
  config.lock()
  return config


def _sizes(config):
  d, m = config.data, config.model
  height, width = d.image_size
  stride = m.feature_stride
  return dict(views=d.train_n_images - d.train_target_views, targets=d.train_target_views, height=height,
              width=width, feat_h=-(-height // stride), feat_w=-(-width // stride), stride=stride)


def _random(rng, shape, scale=1.0):
  return jnp.asarray(rng.standard_normal(shape, np.float32) * np.float32(scale))   # float32: no float64 temporary


def _scene(config, seed=0):
  batch = common.scene_batch(config, seed)
  return {k: v[0] for k, v in batch.items()}


def _gmlp(config):
  return gmlp_lib.from_config(config.nerf)


def _gmlp_params(config):
  width = gmlp_lib.input_width(config.nerf, config.nerf.feature_channels)
  return jax.jit(lambda k: gmlp_lib.init_params(_gmlp(config), k, width, True))(jax.random.key(0))


def _source_views(config, scene, rng):
  """The colours the statistics read ([V, H, W, 3], or nerf.patch_radius's patches), mapped features [V, h, w,
  Cf], world2cam, image intrinsics."""
  s = _sizes(config)
  rgb01 = gmlp_lib.statistics_images(config.nerf, jnp.asarray(scene['images'], jnp.float32) / 255.0)
  mapped = _random(rng, (s['views'], s['feat_h'], s['feat_w'], config.nerf.feature_channels))
  return rgb01, mapped, jnp.asarray(scene['world2cam']), jnp.asarray(scene['intrinsics'])


def backbone_case(config, rng):
  m = config.model
  s = _sizes(config)
  dtype = nerfdet.compute_dtype(config)
  images = jnp.asarray(rng.integers(0, 256, (s['views'], s['height'], s['width'], 3), np.uint8))
  net = resnet.ResNet(depth=m.backbone.depth, frozen_stages=m.backbone.frozen_stages,
                      norm_eval=m.backbone.norm_eval, dtype=dtype)
  fpn = fpn_lib.FPN(out_channels=m.fpn_channels, dtype=dtype)
  mutable = False if m.backbone.norm_eval else ['batch_stats']

  def init(key):
    variables = net.init(key, images[:1].astype(jnp.float32), train=False)
    stages = net.apply(variables, images[:1].astype(jnp.float32), train=False)
    return variables, fpn.init(key, stages)['params']

  variables, fpn_params = jax.jit(init)(jax.random.key(0))
  cotangent = _random(rng, (s['views'], s['feat_h'], s['feat_w'], m.fpn_channels))

  def forward(params, images):
    stages = net.apply({'params': params['backbone'], 'batch_stats': variables['batch_stats']},
                       nerfdet.normalize_images(images), train=True, mutable=mutable)
    stages = stages[0] if mutable else stages
    return fpn.apply({'params': params['fpn']}, stages).astype(jnp.float32)

  def forward_backward(params, images, cotangent):
    return jax.grad(lambda p: jnp.sum(forward(p, images) * cotangent))(params)

  params = {'backbone': variables['params'], 'fpn': fpn_params}
  return (forward, (params, images)), (forward_backward, (params, images, cotangent))


def lifting_case(config, rng):
  m = config.model
  s = _sizes(config)
  scene = _scene(config)
  features = _random(rng, (s['views'], s['feat_h'], s['feat_w'], m.fpn_channels))
  world2cam = jnp.asarray(scene['world2cam'])
  intrinsics = geometry.scale_intrinsics(jnp.asarray(scene['intrinsics']), 1.0 / s['stride'])
  points = geometry.voxel_points(jnp.asarray(scene['origin']), m.n_voxels, m.voxel_size)
  cotangent = _random(rng, tuple(m.n_voxels) + (m.fpn_channels,))
  # An opacity grid for the views' transmittance (its values do not change the work done).
  alpha = jnp.asarray(rng.uniform(0.0, 0.5, tuple(m.n_voxels)), jnp.float32)

  def forward(features, world2cam, intrinsics, points):
    weights = None
    if m.view_visibility:
      weights = lifting.visibility_weights(alpha, points, m.voxel_size, world2cam, m.visibility_floor,
                                           n_steps=m.visibility_steps, remat=m.lift_remat)
    return lifting.lift_views(features, world2cam, intrinsics, points, view_weights=weights, remat=m.lift_remat)

  def forward_backward(features, world2cam, intrinsics, points, cotangent):
    return jax.grad(lambda f: jnp.sum(forward(f, world2cam, intrinsics, points)[0] * cotangent))(features)

  args = (features, world2cam, intrinsics, points)
  return (forward, args), (forward_backward, args + (cotangent,))


def opacity_case(config, rng):
  m = config.model
  s = _sizes(config)
  scene = _scene(config)
  rgb01, mapped, world2cam, intrinsics = _source_views(config, scene, rng)
  points = geometry.voxel_points(jnp.asarray(scene['origin']), m.n_voxels, m.voxel_size)
  params = _gmlp_params(config)
  gmlp = _gmlp(config)
  cotangent = _random(rng, tuple(m.n_voxels))

  def forward(params, mapped, rgb01, world2cam, intrinsics, points):
    density = functools.partial(gmlp_lib.density_fn, gmlp, params)
    return lifting.voxel_opacity(density, points, rgb01, mapped, world2cam, intrinsics, s['stride'],
                                 remat=m.lift_remat)[0]

  def forward_backward(params, mapped, rgb01, world2cam, intrinsics, points, cotangent):
    loss = lambda p, f: jnp.sum(forward(p, f, rgb01, world2cam, intrinsics, points) * cotangent)
    return jax.grad(loss, argnums=(0, 1))(params, mapped)

  args = (params, mapped, rgb01, world2cam, intrinsics, points)
  return (forward, args), (forward_backward, args + (cotangent,))


def nerf_case(config, rng):
  n = config.nerf
  if n.context_channels > 0:
    raise SystemExit(f'--component=nerf times the per-point field; the config has '
                     f'nerf.context_channels={n.context_channels}: pass --context_channels=0.')
  s = _sizes(config)
  scene = _scene(config)
  rgb01, mapped, world2cam, intrinsics = _source_views(config, scene, rng)
  targets = {k: jnp.asarray(scene[k]) for k in ('target_images', 'target_intrinsics', 'target_world2cam',
                                                   'target_depth')}
  params = _gmlp_params(config)
  gmlp = _gmlp(config)
  key = jax.random.key(0, impl=config.rng_impl)

  def forward(params, mapped, rgb01, world2cam, intrinsics, targets, key):
    # As NeRFDet._render_targets in training: random rays, stratified samples, photometric loss.
    ray_key, sample_key = jax.random.split(key)
    depth = targets['target_depth'] if n.depth_supervision else None
    rays = rendering.draw_rays(ray_key, targets['target_images'], targets['target_intrinsics'],
                               targets['target_world2cam'], n.n_rays, n.margin, depth)
    t = jax.vmap(lambda k: rendering.stratified_samples(k, n.n_samples, n.near, n.far))(
        jax.random.split(sample_key, n.n_rays))
    field = functools.partial(gmlp_lib.field_fn, gmlp, params)
    out = rendering.render_rays(field, rays['origins'], rays['directions'], t, rgb01, mapped, world2cam,
                                intrinsics, s['stride'], min_views=n.min_views,
                                min_observed_samples=n.min_observed_samples,
                                color_sharpness=gmlp_lib.color_sharpness(n),
                                remat=config.model.lift_remat)
    loss = losses.photometric_loss(out['rgb'], rays['rgb'], out['valid'])
    if n.depth_supervision:
      loss = loss + losses.depth_loss(out['depth'], rays['depth'], out['valid'] & rays['valid'])
    return loss

  def forward_backward(params, mapped, *rest):
    return jax.grad(forward, argnums=(0, 1))(params, mapped, *rest)

  args = (params, mapped, rgb01, world2cam, intrinsics, targets, key)
  return (forward, args), (forward_backward, args)


def neck_head_case(config, rng):
  m = config.model
  dtype = nerfdet.compute_dtype(config)
  scene = _scene(config)
  neck = neck3d.FastIndoorImVoxelNeck(out_channels=m.neck_channels, n_blocks=tuple(m.neck_blocks),
                                      conv_impl=m.conv3d_impl, dtype=dtype)
  head = head_lib.ImVoxelHead(n_classes=len(config.data.class_names), n_levels=len(m.neck_blocks),
                              oriented=bool(config.head.oriented), conv_impl=m.conv3d_impl, dtype=dtype)
  volume = _random(rng, (1,) + tuple(m.n_voxels) + (m.fpn_channels,))
  # Every voxel seen (the count only masks locations in the losses).
  count = jnp.full((1,) + tuple(m.n_voxels), 3.0)
  batch = {k: jnp.asarray(scene[k])[None] for k in ('origin', 'boxes', 'labels', 'box_mask')}

  def init(key):
    neck_vars = neck.init(key, volume, train=False)
    levels = neck.apply(neck_vars, volume, train=False)
    return neck_vars, head.init(key, levels)['params']

  neck_vars, head_params = jax.jit(init)(jax.random.key(0))
  params = {'neck': neck_vars['params'], 'head': head_params}
  batch_stats = neck_vars['batch_stats']

  def forward(params, volume, batch):
    levels, _ = neck.apply({'params': params['neck'], 'batch_stats': batch_stats}, volume.astype(dtype),
                           train=True, mutable=['batch_stats'])
    outputs = head.apply({'params': params['head']}, levels)
    outputs['count'] = count
    return objective.compute_losses(outputs, batch, config)['total']

  def forward_backward(params, volume, batch):
    return jax.grad(forward, argnums=(0, 1))(params, volume, batch)

  args = (params, volume, batch)
  return (forward, args), (forward_backward, args)


def decode_case(config, rng):
  """Head outputs with scores spread over (0.001, 0.5) at every location, so NMS has work at every step."""
  from nerfdet_jax import eval_lib  # pylint: disable=import-outside-toplevel
  m, h = config.model, config.head
  n_classes, n_reg = len(config.data.class_names), 7 if h.oriented else 6
  shapes = [tuple(v // 2 ** level for v in m.n_voxels) for level in range(len(m.neck_blocks))]
  outputs = {'cls': [_random(rng, s + (n_classes,), 1.5) - 3.0 for s in shapes],
             'ctr': [_random(rng, s) for s in shapes],
             'reg': [jnp.concatenate([jnp.exp(_random(rng, s + (6,), 0.3)) * 0.4]
                                     + ([_random(rng, s + (1,), 2.0)] if h.oriented else []), axis=-1)
                     for s in shapes],
             'count': jnp.full(tuple(m.n_voxels), 3.0)}
  assert outputs['reg'][0].shape[-1] == n_reg
  origin = jnp.asarray(config.data.origin, jnp.float32)

  def forward(outputs, origin):
    return eval_lib.detect_scene(outputs, origin, config)

  return (forward, (outputs, origin)), None


CASES = {'backbone': backbone_case, 'lifting': lifting_case, 'opacity': opacity_case, 'nerf': nerf_case,
         'neck_head': neck_head_case, 'decode': decode_case}


def step_record(config, repeats, warmup, analyse_only=False):
  """The whole train step on one device: memory_analysis() first; refuses to run what would not fit."""
  from nerfdet_jax import sharding  # pylint: disable=import-outside-toplevel
  from nerfdet_jax import train_lib  # pylint: disable=import-outside-toplevel
  mesh = sharding.make_mesh(jax.devices()[:1])
  model = train_lib.create_model(config)
  tx = train_lib.make_optimizer(config, train_lib.init_variables(config, model, abstract=True)['params'],
                                steps_per_epoch=1000)
  state = train_lib.init_state(config, model, tx, mesh)
  step = train_lib.make_train_step(config, model, tx, mesh, donate=True)
  batch = sharding.device_batch(common.scene_batch(config, 0), mesh)
  start = time.perf_counter()
  compiled = step.lower(state, batch).compile()   # keeps the step's own donation of the state
  compile_s = time.perf_counter() - start
  memory, flops = common.memory_analysis(compiled), common.cost_flops(compiled)
  record = {'compile_s': round(compile_s, 3), 'memory_analysis': memory, 'xla_flops': flops}
  available = common.available_memory_bytes()
  record['available_memory_bytes'] = available
  needed = memory['total_bytes'] if memory else None
  if analyse_only:
    return record
  if needed is not None and available is not None and needed > 0.9 * available:
    record['skipped'] = (f'compiled step needs {needed / common.GIB:.1f} GiB, only {available / common.GIB:.1f} '
                         'GiB available')
    return record
  holder = [state]

  def call():
    new_state, metrics = compiled(holder[0], batch)
    jax.block_until_ready(metrics)
    holder[0] = new_state

  record.update(common.time_calls(call, repeats, warmup))
  if flops:
    record['gflops_per_s'] = round(flops / record['median_s'] / 1e9, 1)
  _, metrics = compiled(holder[0], batch)
  record['loss'] = float(metrics['total'])
  return record


def main():
  parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
  parser.add_argument('--component', required=True, choices=COMPONENTS)
  parser.add_argument('--config', default='configs/scannet.py', help='config file[:variant,...]')
  parser.add_argument('--views', type=int, default=0, help='source views (0: the config\'s training views)')
  parser.add_argument('--dtype', default='', choices=('', 'float32', 'bfloat16'), help='override model.dtype')
  parser.add_argument('--conv_impl', default='', help='override model.conv3d_impl')
  parser.add_argument('--modes', default='fwd,fwd_bwd', help='comma-separated: fwd, fwd_bwd (step: ignored)')
  parser.add_argument('--repeats', type=int, default=5)
  parser.add_argument('--warmup', type=int, default=1)
  parser.add_argument('--analyse_only', action='store_true', help='compile and report memory, do not run')
  parser.add_argument('--out', default='', help='also append the JSON lines to this file')
  parser.add_argument('--tag', default='', help='free text stored in the records')
  parser.add_argument('--context_channels', type=int, default=-1,
                      help="override nerf.context_channels, the density's spatial context (-1: the config's)")
  parser.add_argument('--color_sharpness', type=float, default=-1.0,
                      help='override nerf.color_sharpness, the rays\' direction-weighted colour (< 0: the config\'s)')
  parser.add_argument('--view_depth_scale', type=float, default=-1.0,
                      help="override nerf.view_depth_scale, the sources' depth maps (< 0: the config's)")
  parser.add_argument('--view_visibility', type=int, default=-1, choices=(-1, 0, 1),
                      help="override model.view_visibility, the views weighted by transmittance (-1: the config's)")
  parser.add_argument('--patch_radius', type=int, default=-1,
                      help="override nerf.patch_radius, the source patches the statistics read (-1: the config's)")
  args = parser.parse_args()

  config = _load_config(args.config, args.dtype, args.conv_impl, args.views, args.context_channels,
                        args.color_sharpness, args.view_depth_scale, args.view_visibility, args.patch_radius)
  base = {'benchmark': 'components', 'component': args.component, 'config': args.config,
          'dtype': config.model.dtype, 'conv3d_impl': config.model.conv3d_impl, **_sizes(config),
          'context_channels': int(config.nerf.context_channels),
          'color_sharpness': float(config.nerf.color_sharpness),
          'view_depth_scale': float(config.nerf.view_depth_scale),
          'view_visibility': bool(config.model.view_visibility),
          'patch_radius': int(config.nerf.patch_radius),
          'tag': args.tag, 'machine': common.machine()}
  if args.component == 'step':
    record = dict(base, mode='step', **step_record(config, args.repeats, args.warmup, args.analyse_only))
    common.emit(record, args.out)
    return
  rng = np.random.default_rng(0)
  cases = dict(zip(('fwd', 'fwd_bwd'), CASES[args.component](config, rng)))
  for mode in [m for m in args.modes.split(',') if m and cases.get(m) is not None]:
    fn, fn_args = cases[mode]
    if args.analyse_only:
      _, compile_s, memory, flops = common.compile_ahead(fn, fn_args)
      result = {'compile_s': round(compile_s, 3), 'memory_analysis': memory, 'xla_flops': flops}
    else:
      result = common.measure(fn, fn_args, args.repeats, args.warmup)
    common.emit(dict(base, mode=mode, **result), args.out)


if __name__ == '__main__':
  main()
