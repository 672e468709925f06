"""Training: the state, the optimiser of the original recipe, the sharded step and the loop.

`train_and_evaluate(config, workdir)` is what `train.py` runs; tests import the pieces.
"""

import json
import math
import os
import secrets
import time
from typing import Any

from absl import logging
import flax
import jax
import jax.numpy as jnp
import ml_collections
import numpy as np
import optax
import tqdm
from jax import lax
from jax.sharding import PartitionSpec as P

from nerfdet_jax import checkpoint as ckpt_lib
from nerfdet_jax import eval_lib
from nerfdet_jax import objective
from nerfdet_jax import pretrained
from nerfdet_jax import sharding
from nerfdet_jax.data import pipeline
from nerfdet_jax.data import transforms
from nerfdet_jax.models import nerfdet
from nerfdet_jax.models import resnet


@flax.struct.dataclass
class TrainState:
  step: jax.Array          # int32 scalar: number of optimiser steps taken
  params: Any
  batch_stats: Any         # 3D-neck BatchNorm running statistics (and the frozen backbone's)
  opt_state: Any
  rng: jax.Array           # uint32 key data of the run's base jax.random.key


class NonFiniteLossError(RuntimeError):
  pass


def create_model(config: ml_collections.ConfigDict) -> nerfdet.NeRFDet:
  return nerfdet.NeRFDet(ml_collections.FrozenConfigDict(config))


def example_batch(config: ml_collections.ConfigDict, num_scenes: int = 1, train: bool = True) -> dict:
  """A zero batch with the shapes of the batch contract (for initialisation and compilation)."""
  d = config.data
  n_images, n_targets = transforms.view_counts(config, train=train)
  views, h, w = n_images - n_targets, *d.image_size
  eye = np.broadcast_to(np.eye(4, dtype=np.float32), (num_scenes, views, 4, 4))
  intr = np.broadcast_to(np.array([[w, 0, w / 2], [0, w, h / 2], [0, 0, 1]], np.float32), (num_scenes, views, 3, 3))
  return {
      'images': np.zeros((num_scenes, views, h, w, 3), np.uint8),
      'intrinsics': np.array(intr), 'world2cam': np.array(eye),
      'target_images': np.zeros((num_scenes, n_targets, h, w, 3), np.uint8),
      'target_intrinsics': np.array(intr[:, :n_targets]), 'target_world2cam': np.array(eye[:, :n_targets]),
      'target_depth': np.zeros((num_scenes, n_targets, h, w), np.float32),
      'origin': np.zeros((num_scenes, 3), np.float32),
      'boxes': np.zeros((num_scenes, d.max_boxes, transforms.box_dim(config)), np.float32),
      'labels': np.zeros((num_scenes, d.max_boxes), np.int32),
      'box_mask': np.zeros((num_scenes, d.max_boxes), bool),
      'scene_valid': np.ones((num_scenes,), bool),
  }


# ----------------------------------------------------------------------------------------------- optimiser

def lr_schedule(config: ml_collections.ConfigDict, steps_per_epoch: int) -> optax.Schedule:
  """Step decay: lr until epoch decay_epochs[0], x decay_factor at each listed epoch; optional linear warmup."""
  o = config.optim
  boundaries = {int(e * steps_per_epoch): o.decay_factor for e in o.decay_epochs}
  schedule = optax.piecewise_constant_schedule(o.lr, boundaries)
  if o.warmup_steps > 0:
    warmup = optax.linear_schedule(0.0, o.lr, o.warmup_steps)
    schedule = optax.join_schedules([warmup, schedule], [o.warmup_steps])
  return schedule


# The NeRF branch's own parameters (the shared G-MLP, the feature mapping, the density's context CNN): their
# learning rate is optim.lr x optim.nerf_lr_mult.
NERF_PARAMS = ('gmlp', 'mapping', 'context')


def param_labels(params: Any, config: ml_collections.ConfigDict) -> Any:
  """'frozen' (by default: the stem, layer1 and every backbone BatchNorm), 'backbone' (lr x backbone_lr_mult),
  'nerf' (`NERF_PARAMS`, lr x nerf_lr_mult, only when that is not 1: the optimiser state of a run without it keeps
  its layout) or 'default'."""
  b = config.model.backbone
  frozen = resnet.frozen_param_mask(params['backbone'], b.frozen_stages, b.norm_eval)
  labels = jax.tree.map(lambda _: 'default', params)
  labels = dict(labels)
  labels['backbone'] = jax.tree.map(lambda f: 'frozen' if f else 'backbone', frozen)
  if config.optim.nerf_lr_mult != 1.0:
    for name in NERF_PARAMS:
      if name in labels:
        labels[name] = jax.tree.map(lambda _: 'nerf', labels[name])
  return labels


def make_optimizer(config: ml_collections.ConfigDict, params: Any, steps_per_epoch: int
                   ) -> optax.GradientTransformation:
  """AdamW (decoupled decay on every trained parameter, as torch's AdamW), backbone lr x0.1 (backbone_lr_mult), the
  NeRF branch's lr x nerf_lr_mult, frozen parameters
  neither updated nor counted in the gradient norm, global-norm clipping, step decay."""
  o = config.optim
  schedule = lr_schedule(config, steps_per_epoch)
  labels = param_labels(params, config)
  frozen = jax.tree.map(lambda l: l == 'frozen', labels)

  def adamw(scale):
    return optax.adamw(lambda step: schedule(step) * scale, b1=o.b1, b2=o.b2, eps=o.eps,
                       weight_decay=o.weight_decay)

  return optax.chain(
      optax.masked(optax.set_to_zero(), frozen),  # before clipping: frozen grads are not in the norm
      optax.clip_by_global_norm(o.grad_clip_norm),
      optax.multi_transform({'default': adamw(1.0), 'backbone': adamw(o.backbone_lr_mult),
                             'frozen': optax.set_to_zero(),
                             **({'nerf': adamw(o.nerf_lr_mult)} if o.nerf_lr_mult != 1.0 else {})}, labels))


# ----------------------------------------------------------------------------------------------- state

def _state_from_variables(variables: dict, tx: optax.GradientTransformation, run_key: jax.Array) -> TrainState:
  """A fresh train state (step 0, a new optimiser state) around the model's variables."""
  params = variables['params']
  return TrainState(step=jnp.zeros((), jnp.int32), params=params, batch_stats=variables.get('batch_stats', {}),
                    opt_state=tx.init(params), rng=jax.random.key_data(run_key))


def _state_init_fn(config: ml_collections.ConfigDict, model: nerfdet.NeRFDet, tx: optax.GradientTransformation):
  batch = jax.tree.map(jnp.asarray, example_batch(config, 1, train=True))

  def init_fn(key, backbone):
    param_key, nerf_key, run_key = jax.random.split(key, 3)
    variables = model.init({'params': param_key, 'nerf': nerf_key}, batch, train=True)
    if backbone is not None:
      variables = pretrained.replace_backbone(variables, backbone)
    return _state_from_variables(variables, tx, run_key)

  return init_fn


def abstract_state(config: ml_collections.ConfigDict, model: nerfdet.NeRFDet, tx: optax.GradientTransformation,
                   mesh, variables: dict | None = None) -> TrainState:
  """The train state's shapes, dtypes and (replicated) shardings, computed without running anything: the target
  of a checkpoint restore. `variables`: the model's abstract variables when already at hand
  (`init_variables(..., abstract=True)`), so that the model is not traced again for them."""
  key = jax.random.key(config.seed, impl=config.rng_impl)
  if variables is None:
    shapes = jax.eval_shape(_state_init_fn(config, model, tx), key, None)
  else:
    shapes = jax.eval_shape(lambda v, k: _state_from_variables(v, tx, k), variables, key)
  return jax.tree.map(lambda x: jax.ShapeDtypeStruct(x.shape, x.dtype, sharding=sharding.replicated(mesh)), shapes)


def init_state(config: ml_collections.ConfigDict, model: nerfdet.NeRFDet, tx: optax.GradientTransformation,
               mesh, seed: int | None = None) -> TrainState:
  """Creates the replicated train state directly with its sharding.

  With config.model.backbone.pretrained, the file's backbone parameters and BatchNorm statistics replace the
  initialised ones before the optimiser state is created.
  """
  seed = config.seed if seed is None else seed
  backbone = pretrained.load_backbone(config)   # None without a pretrained file
  init_fn = _state_init_fn(config, model, tx)
  key = jax.random.key(seed, impl=config.rng_impl)
  # One sharding for every leaf (a prefix of the output tree): the model is traced once, not again for its shapes.
  return jax.jit(init_fn, out_shardings=sharding.replicated(mesh))(key, backbone)


def init_variables(config: ml_collections.ConfigDict, model: nerfdet.NeRFDet | None = None, seed: int = 0,
                   abstract: bool = False) -> dict:
  """Freshly initialised variables {'params', 'batch_stats'} of the model (no optimiser), e.g. for research use;
  with `abstract`, only their shapes (jax.eval_shape, nothing computed)."""
  model = create_model(config) if model is None else model
  batch = jax.tree.map(jnp.asarray, example_batch(config, 1, train=True))
  init = lambda k: model.init({'params': k, 'nerf': k}, batch, train=True)
  key = jax.random.key(seed, impl=config.rng_impl)
  return jax.eval_shape(init, key) if abstract else jax.jit(init)(key)


# ----------------------------------------------------------------------------------------------- the step

def step_key(state: TrainState, config: ml_collections.ConfigDict, device_index) -> jax.Array:
  """The step's rng on one device: fold_in(fold_in(run key, step), device index)."""
  key = jax.random.wrap_key_data(state.rng, impl=config.rng_impl)
  return jax.random.fold_in(jax.random.fold_in(key, state.step), device_index)


def loss_and_grads(config: ml_collections.ConfigDict, model: nerfdet.NeRFDet, params: Any, batch_stats: Any,
                   batch: dict, key: jax.Array, axis_name: str | None = None) -> tuple[dict, Any, Any]:
  """Loss terms, gradients and updated BatchNorm statistics for one device's scenes (no cross-device averaging
  except the positive count, which the head losses average over `axis_name`)."""

  def loss_fn(p):
    outputs, mutated = model.apply({'params': p, 'batch_stats': batch_stats}, batch, train=True,
                                   rngs={'nerf': key}, mutable=['batch_stats'])
    terms = objective.compute_losses(outputs, batch, config, axis_name=axis_name)
    return terms['total'], (terms, mutated['batch_stats'])

  grads, (terms, new_batch_stats) = jax.grad(loss_fn, has_aux=True)(params)
  return terms, grads, new_batch_stats


def apply_gradients(state: TrainState, tx: optax.GradientTransformation, grads: Any, batch_stats: Any,
                    finite: jax.Array) -> TrainState:
  """One optimiser step; where `finite` is False everything but `step` keeps its old value."""
  updates, opt_state = tx.update(grads, state.opt_state, state.params)
  params = optax.apply_updates(state.params, updates)
  keep = lambda new, old: jnp.where(finite, new, old)
  return TrainState(step=state.step + 1, params=jax.tree.map(keep, params, state.params),
                    batch_stats=jax.tree.map(keep, batch_stats, state.batch_stats),
                    opt_state=jax.tree.map(keep, opt_state, state.opt_state), rng=state.rng)


def make_train_step(config: ml_collections.ConfigDict, model: nerfdet.NeRFDet, tx: optax.GradientTransformation,
                    mesh, donate: bool = True):
  """The jitted data-parallel step `(state, batch) -> (state, metrics)`.

  The inner function is the per-device step (one device's scenes); jax.shard_map maps it over the ('data',) mesh:
  gradients, BatchNorm running statistics and metrics are averaged over 'data'. A step whose loss is not finite
  leaves params, statistics and optimiser state as they were (only `step` advances), so the loop can stop with
  the last good state intact.
  """
  axis = sharding.DATA_AXIS

  def per_device_step(state: TrainState, batch: dict) -> tuple[TrainState, dict]:
    key = step_key(state, config, lax.axis_index(axis))
    terms, grads, batch_stats = loss_and_grads(config, model, state.params, state.batch_stats, batch, key, axis)
    grads = lax.pmean(grads, axis)
    batch_stats = lax.pmean(batch_stats, axis)
    metrics = lax.pmean(terms, axis)
    metrics['grad_norm'] = optax.tree.norm(grads)
    new_state = apply_gradients(state, tx, grads, batch_stats, jnp.isfinite(metrics['total']))
    return new_state, metrics

  # check_vma=False: the pure functions (lax.scan carries started from zeros) need not track varying-ness;
  # every output is made replicated explicitly with lax.pmean.
  mapped = jax.shard_map(per_device_step, mesh=mesh, in_specs=(P(), P(axis)), out_specs=(P(), P()),
                         check_vma=False)
  return jax.jit(mapped, donate_argnums=(0,) if donate else ())


# ----------------------------------------------------------------------------------------------- logging

class MetricLogger:
  """JSONL (`metrics.jsonl`) + TensorBoard event files (tensorboardX: no TensorFlow) on process 0; nothing
  elsewhere. Scalars go to both; images, histograms and text to TensorBoard alone."""

  def __init__(self, workdir: str):
    self.active = jax.process_index() == 0
    if not self.active:
      return
    import tensorboardX  # pylint: disable=g-import-not-at-top
    self.jsonl = open(os.path.join(workdir, 'metrics.jsonl'), 'a')
    # tensorboardX names files by the second and the host: the pid and a random token keep two writers opened in
    # the same second (a quick restart) apart.
    self.tb = tensorboardX.SummaryWriter(workdir, flush_secs=30,
                                         filename_suffix=f'.{os.getpid()}.{secrets.token_hex(3)}')

  def write(self, step: int, metrics: dict[str, float], prefix: str = 'train') -> None:
    if not self.active:
      return
    # numpy scalars and 0-d arrays as Python numbers (JSON has no float32).
    metrics = {k: (v.item() if isinstance(v, (np.generic, np.ndarray)) and np.ndim(v) == 0 else v)
               for k, v in metrics.items()}
    record = {'step': step, **{f'{prefix}/{k}': v for k, v in metrics.items()}}
    self.jsonl.write(json.dumps(record) + '\n')
    self.jsonl.flush()
    for k, v in metrics.items():
      if isinstance(v, (int, float)) and not isinstance(v, bool):
        self.tb.add_scalar(f'{prefix}/{k}', float(v), int(step))
    self.tb.flush()

  def image(self, tag: str, image: np.ndarray, step: int) -> None:
    """One RGB uint8 image [H, W, 3]."""
    if self.active:
      image = np.asarray(image)
      if image.dtype != np.uint8 or image.ndim != 3 or image.shape[2] != 3:
        raise ValueError(f'MetricLogger.image({tag!r}): expected RGB uint8 [H, W, 3], got {image.dtype} '
                         f'{image.shape}.')
      self.tb.add_image(tag, image, int(step), dataformats='HWC')
      self.tb.flush()

  def histogram(self, tag: str, counts, edges, step: int) -> None:
    """A histogram from bin counts [B] over `edges` [B + 1] (the bins' centres stand for their values in the
    sums TensorBoard shows)."""
    if not self.active:
      return
    counts, edges = np.asarray(counts, np.float64), np.asarray(edges, np.float64)
    if counts.shape != (len(edges) - 1,):
      raise ValueError(f'MetricLogger.histogram({tag!r}): {counts.shape} counts for {len(edges)} edges.')
    if counts.sum() <= 0:
      return
    centres = 0.5 * (edges[1:] + edges[:-1])
    filled = np.flatnonzero(counts)
    self.tb.add_histogram_raw(tag, min=float(edges[filled[0]]), max=float(edges[filled[-1] + 1]),
                              num=int(counts.sum()), sum=float(np.sum(counts * centres)),
                              sum_squares=float(np.sum(counts * centres ** 2)),
                              bucket_limits=edges[1:].tolist(), bucket_counts=counts.tolist(),
                              global_step=int(step))
    self.tb.flush()

  def text(self, tag: str, text: str, step: int) -> None:
    if self.active:
      self.tb.add_text(tag, text, int(step))
      self.tb.flush()

  def close(self) -> None:
    if self.active:
      self.jsonl.close()
      self.tb.close()


def _host_metrics(pending: list[tuple[int, dict]]) -> list[tuple[int, dict[str, float]]]:
  fetched = jax.device_get([m for _, m in pending])
  return [(step, {k: float(v) for k, v in m.items()}) for (step, _), m in zip(pending, fetched)]


# ----------------------------------------------------------------------------------------------- the loop

def steps_per_epoch(config: ml_collections.ConfigDict, num_train_scenes: int) -> int:
  """One epoch = data.repeat passes over the training scenes (RepeatDataset), in global batches."""
  return max(1, math.ceil(num_train_scenes * config.data.repeat / sharding.global_batch_size(config)))


def train_and_evaluate(config: ml_collections.ConfigDict, workdir: str) -> dict[str, Any]:
  """Trains (resuming from the latest checkpoint in `workdir`), evaluates as configured; returns the final
  evaluation results. Devices and processes are set up before (`sharding.start_runtime`, train.py's main).
  One training per workdir: a second is refused while the first holds `checkpoint.WorkdirLock`."""
  workdir = os.path.abspath(os.path.expanduser(workdir))
  with ckpt_lib.WorkdirLock(workdir):
    return _train_and_evaluate(config, workdir)


def _train_and_evaluate(config: ml_collections.ConfigDict, workdir: str) -> dict[str, Any]:
  t, r = config.train, config.runtime
  ckpt_lib.check_resumable(workdir, config)
  ckpt_lib.write_config(workdir, config)
  mesh = sharding.make_mesh()

  num_scenes = pipeline.num_scenes(config, 'train', train=True)
  spe = steps_per_epoch(config, num_scenes)
  total_steps = t.num_steps if t.num_steps > 0 else config.optim.epochs * spe
  eval_every = t.eval_every_epochs * spe if t.eval_every_epochs > 0 else 0
  logging.info('%d training scenes, %d steps per epoch, %d steps, global batch %d on %d devices', num_scenes, spe,
               total_steps, sharding.global_batch_size(config), jax.device_count())

  model = create_model(config)
  shapes = init_variables(config, model, abstract=True)
  tx = make_optimizer(config, shapes['params'], spe)
  train_step = make_train_step(config, model, tx, mesh)
  evaluator = eval_lib.Evaluator(config, model, mesh)   # compiled at the first evaluation, reused by the others

  loader = pipeline.make_loader(config, 'train', train=True)
  data_iter = iter(loader)
  checkpoints = ckpt_lib.RunCheckpoints(workdir, keep=r.keep_checkpoints)
  start, state = checkpoints.restore_latest_intact(abstract_state(config, model, tx, mesh, shapes), data_iter)
  if start is None:
    state = init_state(config, model, tx, mesh)
  else:
    logging.info('Resumed from %s', checkpoints.path(start))
  step = int(jax.device_get(state.step))

  logger = MetricLogger(workdir)
  # The config beside the curves (TensorBoard's text tab), at the step the run (re)starts from.
  logger.text('config', '    ' + json.dumps(ckpt_lib.config_dict(config), indent=2, sort_keys=True).replace(
      '\n', '\n    '), step)
  progress = tqdm.tqdm(total=total_steps, initial=step, desc='train', dynamic_ncols=True,
                       disable=jax.process_index() != 0)
  pending: list[tuple[int, dict]] = []
  last_good = checkpoints.path(start) if start is not None else None
  results: dict[str, Any] = {}
  tick, tick_step = time.time(), step
  try:
    while step < total_steps:
      batch = sharding.device_batch(next(data_iter), mesh)
      state, metrics = train_step(state, batch)
      step += 1
      pending.append((step, metrics))
      at_checkpoint = step % r.checkpoint_every == 0 or step == total_steps
      if step % r.log_every == 0 or at_checkpoint:
        host = _host_metrics(pending)
        pending = []
        for s, m in host:
          if not math.isfinite(m['total']):
            terms = ', '.join(f'{k}={v:.4g}' for k, v in m.items())
            raise NonFiniteLossError(
                f'The loss is not finite at step {s} ({terms}). The state was not updated by that step. '
                f'Last good checkpoint: {last_good or "none yet"}.')
        now = time.time()
        rate = (step - tick_step) / max(now - tick, 1e-9)
        tick, tick_step = now, step
        last = dict(host[-1][1], steps_per_second=rate, lr=float(lr_schedule(config, spe)(step - 1)))
        logger.write(step, last)
        progress.set_postfix(loss=f'{last["total"]:.4f}', steps_per_s=f'{rate:.3g}')
      if len(pending) > 2:
        # At most ~2 steps in flight: keeps the progress bar honest and bounds queued device memory (a wait,
        # not a transfer).
        pending[-3][1]['total'].block_until_ready()
      progress.update(1)
      if at_checkpoint:
        checkpoints.save(step, state, data_iter)
        last_good = checkpoints.path(step)
      if (eval_every and step % eval_every == 0) or (step == total_steps and t.eval_at_end):
        results = _evaluate_and_keep_best(config, evaluator, state, workdir, step, checkpoints, logger)
  finally:
    progress.close()
    logger.close()
    checkpoints.close()
    loader.close()
  return results


def _evaluate_and_keep_best(config, evaluator, state, workdir, step, checkpoints, logger) -> dict:
  variables = {'params': state.params, 'batch_stats': state.batch_stats}
  out_dir = eval_lib.eval_dir(workdir, step)
  started = time.time()
  results, _ = evaluator(variables, max_scenes=config.train.eval_max_scenes, out_dir=out_dir, logger=logger,
                         step=step, nvs=bool(config.eval.nvs and config.nerf.enabled),
                         # the parameters evaluated are those of this step's checkpoint when one was written
                         checkpoint=checkpoints.path(step) if os.path.isdir(checkpoints.path(step)) else None)
  logging.info('Evaluation at step %d took %.1f s', step, time.time() - started)
  scalar = {k: v for k, v in results.items() if isinstance(v, float) and k.startswith(('mAP', 'mAR', 'nvs_'))}
  logger.write(step, scalar, prefix='val')
  if ckpt_lib.BEST_METRIC in results and checkpoints.save_best(step, state, results):
    logging.info('New best %s = %.4f at step %d', ckpt_lib.BEST_METRIC, results[ckpt_lib.BEST_METRIC], step)
  return results
