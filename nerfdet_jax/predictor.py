"""Detection (and novel views) on arrays in memory: a trained model behind one call.

  predictor = Predictor.from_checkpoint('runs/synthetic')          # a run folder, best/, a step or an export
  found = predictor.predict(images, intrinsics, cam2world)          # uint8 [V, H, W, 3], [3, 3] or [V, 3, 3], [V, 4, 4]
  for box, score, name in zip(found.boxes, found.scores, found.names): ...
  view = predictor.render(images, intrinsics, cam2world, target_intrinsics, target_cam2world)

The frames go through what the dataset and capture paths do (keep-ratio resize to config.data.image_size, zero
padding at the bottom / right, intrinsics scaled with them) and the capture checks (intrinsics that belong to the
frames' size, poses in metres, camera-to-world, upright cameras). The programs are compiled once per number of views
and frame size and kept.
"""

from typing import Any, NamedTuple

import jax
import ml_collections
import numpy as np

from nerfdet_jax import capture
from nerfdet_jax import checkpoint as ckpt_lib
from nerfdet_jax import errors
from nerfdet_jax import eval_lib
from nerfdet_jax import novel_views
from nerfdet_jax import sharding
from nerfdet_jax import train_lib
from nerfdet_jax.data import transforms


class Detections(NamedTuple):
  """The detections of one scene, by decreasing score: boxes [K, 6] (centre, size; world metres, the frame of
  cam2world; [K, 7] with the yaw for a model with an oriented head), scores [K], labels [K] (indices into class_names), names [K] (their class names), origin [3] (the
  voxel grid's centre used)."""
  boxes: np.ndarray
  scores: np.ndarray
  labels: np.ndarray
  names: tuple[str, ...]
  origin: np.ndarray
  class_names: tuple[str, ...]


class Predictor:
  """A model and its variables on the first local device, with its programs compiled once per input shape."""

  def __init__(self, config: ml_collections.ConfigDict, variables: dict, *, step: int | None = None,
               source: str | None = None):
    self.config = ckpt_lib.with_defaults(config)
    self.step, self.source = step, source
    self.model = train_lib.create_model(self.config)
    self.class_names = tuple(self.config.data.class_names)
    self._mesh = sharding.make_mesh(jax.local_devices()[:1])
    self._variables = jax.device_put({k: variables[k] for k in ('params', 'batch_stats') if k in variables},
                                     sharding.replicated(self._mesh))
    self._predict = eval_lib.make_predict_fn(self.config, self.model, self._mesh) if self.config.model.detector \
        else None
    self._render = novel_views.make_render_fn(self.config, self.model) if self.config.nerf.enabled else None

  @classmethod
  def from_checkpoint(cls, path: str, config: ml_collections.ConfigDict | None = None) -> 'Predictor':
    """From a training workdir (its latest checkpoint), its best/ folder, one step folder, or a weights file of
    `nerfdet-export` (.safetensors). `config` replaces the saved one (its model fields must match)."""
    from nerfdet_jax import export  # pylint: disable=import-outside-toplevel
    if export.is_weights_file(path):
      saved, variables, step = export.read_weights(path)
      return cls(config if config is not None else saved, variables, step=step, source=path)
    workdir, state_dir = ckpt_lib.resolve_checkpoint(path)
    saved = ckpt_lib.load_run_config(workdir)
    if config is not None:
      ckpt_lib.check_same_model(saved, config, workdir)
    variables = ckpt_lib.restore_variables(state_dir)
    step = int(variables.pop('step'))
    return cls(config if config is not None else saved, variables, step=step, source=state_dir)

  # ------------------------------------------------------------------------------------------- inputs

  def _views(self, images, intrinsics, cam2world, what: str) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Checked, resized and padded views: uint8 [V, H, W, 3], intrinsics [V, 3, 3], world2cam [V, 4, 4]."""
    images = np.asarray(images)
    if images.ndim == 3:
      images = images[None]
    if images.ndim != 4 or images.shape[-1] != 3 or images.shape[0] == 0:
      raise errors.InputError(f'{what}: images of shape {images.shape}; pass uint8 RGB frames [V, H, W, 3].')
    if images.dtype != np.uint8:
      raise errors.InputError(f'{what}: images of dtype {images.dtype}; pass uint8 RGB frames (0-255), e.g. '
                              '(np.clip(x, 0, 1) * 255).round().astype(np.uint8) for floats in [0, 1].')
    num_views, height, width = images.shape[:3]
    intrinsics = np.asarray(intrinsics, np.float64)
    if intrinsics.shape == (3, 3):
      intrinsics = np.broadcast_to(intrinsics, (num_views, 3, 3))
    if intrinsics.shape != (num_views, 3, 3):
      raise errors.InputError(f'{what}: intrinsics of shape {intrinsics.shape} for {num_views} frames; pass [3, 3] '
                              f'(shared) or [{num_views}, 3, 3].')
    cam2world = np.asarray(cam2world, np.float64)
    if cam2world.shape != (num_views, 4, 4):
      raise errors.InputError(f'{what}: cam2world of shape {cam2world.shape} for {num_views} frames; pass '
                              f'[{num_views}, 4, 4] camera-to-world matrices (OpenCV axes: x right, y down, z '
                              'forward; metres).')
    for v in range(num_views):
      capture.check_intrinsics(intrinsics[v], (height, width), f'{what}: intrinsics[{v}]')
    capture.check_poses(cam2world, f'{what}: cam2world')
    out_hw = tuple(self.config.data.image_size)
    height_ratio = bool(self.config.model.original.height_ratio_intrinsics)
    resized = [transforms.resize_and_pad(images[v], intrinsics[v], out_hw, height_ratio=height_ratio)
               for v in range(num_views)]
    return (np.stack([r[0] for r in resized]), np.stack([r[1] for r in resized]).astype(np.float32),
            np.linalg.inv(cam2world).astype(np.float32))

  def grid_center(self, cam2world: np.ndarray, grid_center=None) -> np.ndarray:
    """The voxel grid's centre: `grid_center` when given, else by config.eval.center_grid ('none': the config's
    data.origin; 'cameras': x, y of the mean camera centre, z of data.origin; 'depth' needs depth, which arrays
    in memory do not carry: pass grid_center)."""
    if grid_center is not None:
      centre = np.asarray(grid_center, np.float64).reshape(-1)
      if centre.shape != (3,) or not np.all(np.isfinite(centre)):
        raise errors.InputError(f'grid_center={grid_center!r}: pass three finite world coordinates (metres).')
      return centre
    rule = str(self.config.eval.center_grid)
    if rule == 'depth':
      raise errors.ConfigError('config.eval.center_grid="depth" needs depth frames, which Predictor.predict does not '
                               'take: pass grid_center=(x, y, z), or use center_grid "cameras" or "none".')
    return capture.grid_origin(rule, self.config.data.origin, np.asarray(cam2world, np.float64).reshape(-1, 4, 4))

  def _batch(self, images, intrinsics, world2cam, origin, target_intrinsics=None, target_world2cam=None) -> dict:
    """The batch contract of one scene: the zero batch of `train_lib.example_batch` (no boxes) with these views,
    and no target view or the one to render (its pixels unused)."""
    height, width = self.config.data.image_size
    num_targets = 0 if target_intrinsics is None else 1
    batch = {k: v[0] for k, v in train_lib.example_batch(self.config, 1, train=False).items()}
    batch.update(
        images=images, intrinsics=intrinsics, world2cam=world2cam, origin=np.asarray(origin, np.float32),
        target_images=np.zeros((num_targets, height, width, 3), np.uint8),
        target_intrinsics=np.zeros((0, 3, 3)) if target_intrinsics is None else target_intrinsics,
        target_world2cam=np.zeros((0, 4, 4)) if target_world2cam is None else target_world2cam,
        target_depth=np.zeros((num_targets, height, width), np.float32))
    batch['target_intrinsics'] = batch['target_intrinsics'].astype(np.float32)
    batch['target_world2cam'] = batch['target_world2cam'].astype(np.float32)
    return sharding.device_batch({k: np.asarray(v)[None] for k, v in batch.items()}, self._mesh)

  # ------------------------------------------------------------------------------------------- calls

  def predict(self, images, intrinsics, cam2world, grid_center=None) -> Detections:
    """Detections in one scene seen by V posed frames.

    Args:
      images: uint8 [V, H, W, 3] RGB (one [H, W, 3] frame is V = 1).
      intrinsics: [3, 3] shared by the frames, or [V, 3, 3]; pixels at H x W.
      cam2world: [V, 4, 4] camera-to-world (OpenCV camera axes, metres, z up in the world).
      grid_center: the voxel grid's centre [3] in world metres (default: `grid_center`'s rule).

    Returns:
      Detections (valid ones only, by decreasing score).
    """
    if self._predict is None:
      raise errors.ConfigError('This model has no detector (config.model.detector=False): use render().')
    views = self._views(images, intrinsics, cam2world, 'Predictor.predict')
    origin = self.grid_center(cam2world, grid_center)
    dets = jax.device_get(self._predict(self._variables, self._batch(*views, origin)))
    keep = np.asarray(dets['valid'][0], bool)
    boxes, scores, labels = (np.asarray(dets[k][0])[keep] for k in ('boxes', 'scores', 'labels'))
    order = np.argsort(-scores, kind='stable')
    boxes, scores, labels = boxes[order], scores[order], labels[order].astype(np.int32)
    return Detections(boxes, scores, labels, tuple(self.class_names[int(l)] for l in labels),
                      origin.astype(np.float32), self.class_names)

  def render(self, images, intrinsics, cam2world, target_intrinsics, target_cam2world, grid_center=None
             ) -> dict[str, Any]:
    """A novel view rendered by the NeRF branch from V posed frames.

    Args:
      images, intrinsics, cam2world: the source frames, as for `predict`.
      target_intrinsics: [3, 3] of the view to render, in pixels of the sources' H x W (it is scaled with them).
      target_cam2world: [4, 4] its pose.
      grid_center: as for `predict` (the voxel grid also feeds the opacity the model computes).

    Returns:
      rgb [h, w, 3] in [0, 1], depth [h, w] (metres), opacity [h, w] and valid [h, w] (rays with enough observed
      samples): the target view at the model's frame size config.data.image_size less config.nerf.margin pixels
      on each side (the border the training rays keep off), h = H' - 2 margin, w = W' - 2 margin.
    """
    if self._render is None:
      raise errors.ConfigError('This model has no NeRF branch (config.nerf.enabled=False): nothing to render.')
    images_np = np.asarray(images)
    if images_np.ndim == 3:
      images_np = images_np[None]
    views = self._views(images_np, intrinsics, cam2world, 'Predictor.render')
    target_intrinsics = np.asarray(target_intrinsics, np.float64)
    target_cam2world = np.asarray(target_cam2world, np.float64)
    if target_intrinsics.shape != (3, 3) or target_cam2world.shape != (4, 4):
      raise errors.InputError(f'Predictor.render: target_intrinsics {target_intrinsics.shape} and target_cam2world '
                              f'{target_cam2world.shape}; pass one [3, 3] and one [4, 4].')
    source_hw = images_np.shape[1:3]
    capture.check_intrinsics(target_intrinsics, source_hw, 'Predictor.render: target_intrinsics')
    capture.check_poses(target_cam2world[None], 'Predictor.render: target_cam2world')
    blank = np.zeros(tuple(source_hw) + (3,), np.uint8)
    _, scaled = transforms.resize_and_pad(blank, target_intrinsics, tuple(self.config.data.image_size),
                                          height_ratio=bool(self.config.model.original.height_ratio_intrinsics))
    origin = self.grid_center(cam2world, grid_center)
    batch = self._batch(*views, origin, scaled[None], np.linalg.inv(target_cam2world)[None])
    out = jax.device_get(self._render(self._variables, batch, 0))
    return {k: np.asarray(v) for k, v in out.items()}
