"""Per-scene transforms of the data pipeline: a prepared scene record -> one example of the batch contract.

Pure numpy + OpenCV (no grain, no JAX), so the loader's workers, the capture path (`eval.py --scene`) and the
nearest-sources protocol share them:
  `sample_views`        which frames are the sources and which the NeRF targets;
  `resize_and_pad`      keep-ratio bilinear resize + zero padding to config.data.image_size, intrinsics scaled;
  `resize_depth`, `decode_jpeg`, `decode_depth_png`;
  `make_scene_example`  decode only the drawn frames, shift the grid origin in training, pad the boxes;
  `nearest_sources`     the frames nearest to a novel view (camera distance plus viewing angle).
The loader itself (sources, samplers, grain operations, batching) is `data/pipeline.py`.
"""

import dataclasses
import logging
import zlib
from collections.abc import Sequence

import cv2
import numpy as np

from nerfdet_jax import errors
from nerfdet_jax.data import scannet

log = logging.getLogger(__name__)

# Warn once per scene and process, not once per draw.
_warned: set[tuple[str, str]] = set()


def _warn_once(scene_id: str, kind: str, message: str, *args) -> None:
  if (scene_id, kind) not in _warned:
    _warned.add((scene_id, kind))
    log.warning(message, *args)


@dataclasses.dataclass(frozen=True)
class SceneOptions:
  """What the per-scene transform needs from the config (picklable, for grain workers)."""
  n_images: int                      # frames drawn per scene (sources + targets)
  n_targets: int                     # NeRF target views among them
  image_size: tuple[int, int]        # (H, W)
  use_depth: bool
  origin: tuple[float, float, float]
  origin_shift_std: tuple[float, float, float]   # zeros at evaluation
  max_boxes: int
  nyu40_ids: tuple[int, ...]
  eval_seed: int
  train: bool
  height_ratio_intrinsics: bool = False  # config.model.original.height_ratio_intrinsics
  unpadded_hw: tuple[int, int] | None = None  # config.model.original.image_hw when set: every frame must resize to it
  box_dim: int = 6                   # 7 with config.head.oriented: the boxes carry their yaw


def view_counts(config, *, train: bool) -> tuple[int, int]:
  """(frames drawn, of which held-out targets) of a training or evaluation scene, checked: at least one source."""
  d = config.data
  n_images, n_targets = ((d.train_n_images, d.train_target_views) if train else
                         (d.eval_n_images, d.eval_target_views))
  if not 0 <= n_targets < n_images:
    which = 'train' if train else 'eval'
    raise errors.ConfigError(f'config.data.{which}_n_images ({n_images}) must exceed config.data.{which}_target_views '
                             f'({n_targets}) >= 0: the sources are the drawn frames that are not targets.')
  return int(n_images), int(n_targets)


def scene_options(config, *, train: bool) -> SceneOptions:
  d = config.data
  n_images, n_targets = view_counts(config, train=train)
  return SceneOptions(
      n_images=int(n_images), n_targets=int(n_targets), image_size=tuple(int(v) for v in d.image_size),
      use_depth=bool(d.use_depth), origin=tuple(float(v) for v in d.origin),
      origin_shift_std=tuple(float(v) for v in d.origin_shift_std) if train else (0.0, 0.0, 0.0),
      max_boxes=int(d.max_boxes), nyu40_ids=tuple(int(v) for v in d.nyu40_ids), eval_seed=int(d.eval_seed),
      train=train, height_ratio_intrinsics=bool(config.model.original.height_ratio_intrinsics),
      unpadded_hw=(tuple(int(v) for v in config.model.original.image_hw)
                   if tuple(config.model.original.image_hw) != (0, 0) else None),
      box_dim=box_dim(config))


def box_dim(config) -> int:
  """Columns of the batch's boxes: 6 (centre, size), 7 with the yaw for an oriented head."""
  return 7 if bool(config.head.oriented) else 6


# ----------------------------------------------------------------------------------------------------------------
# Pure per-scene pieces


def sample_views(num_frames: int, n_images: int, n_targets: int, rng: np.random.Generator,
                 scene_id: str = '?') -> tuple[np.ndarray, np.ndarray]:
  """Draws source and target frame indices for one scene.

  With enough frames: n_images distinct frames, of which a random n_targets are targets and the rest (ascending)
  the sources. With fewer than n_images frames: the targets are drawn first (distinct), the sources with
  replacement from the remaining frames, as the original's `np.random.choice(..., replace=True)`.

  Returns sources [n_images - n_targets] and targets [n_targets], int64 frame indices, each ascending.
  """
  if num_frames < n_targets + 1:
    raise errors.InputError(f'Scene {scene_id} has {num_frames} usable frames; it needs at least {n_targets + 1} '
                     f'({n_targets} NeRF targets + 1 source). Remove it from the split list or lower the target '
                     'views in config.data.')
  if num_frames >= n_images:
    drawn = rng.choice(num_frames, n_images, replace=False)
    picked = rng.choice(n_images, n_targets, replace=False)
    return np.sort(np.delete(drawn, picked)), np.sort(drawn[picked])
  targets = rng.choice(num_frames, n_targets, replace=False)
  rest = np.setdiff1d(np.arange(num_frames), targets)
  sources = rng.choice(rest, n_images - n_targets, replace=True)
  return np.sort(sources), np.sort(targets)


def resize_shape(height: int, width: int, out_hw: Sequence[int]) -> tuple[int, int]:
  """Keep-ratio size that fits out_hw: scale = min(W / w, H / h), each side rounded half up (as mmcv)."""
  scale = min(out_hw[1] / width, out_hw[0] / height)
  return (min(int(height * scale + 0.5), out_hw[0]), min(int(width * scale + 0.5), out_hw[1]))


def resize_and_pad(image: np.ndarray, intrinsics: np.ndarray, out_hw: Sequence[int],
                   interpolation: int = cv2.INTER_LINEAR, height_ratio: bool = False) -> tuple[np.ndarray, np.ndarray]:
  """Keep-ratio resize then zero pad at the bottom / right.

  Args:
    image: [h, w, ...] any dtype.
    intrinsics: [3, 3] at (h, w).
    out_hw: (H, W).
    interpolation: cv2 flag (bilinear for colour, nearest for depth).
    height_ratio: scale both rows by new_h / h, as the original does (one ratio from the heights; 968 -> 239 rows
      gives 0.246901 against 320 / 1296 = 0.246914 for the columns).

  Returns:
    padded [H, W, ...] and the intrinsics at the new size: row 0 times new_w / w, row 1 times new_h / h, as
    `geometry.scale_intrinsics` (in numpy here: the pipeline stays off the accelerator).
  """
  height, width = image.shape[:2]
  new_h, new_w = resize_shape(height, width, out_hw)
  resized = image if (new_h, new_w) == (height, width) else cv2.resize(image, (new_w, new_h),
                                                                       interpolation=interpolation)
  padded = np.zeros(tuple(out_hw) + image.shape[2:], image.dtype)
  padded[:new_h, :new_w] = resized
  column_scale = new_h / height if height_ratio else new_w / width
  scaled = np.asarray(intrinsics, np.float64) * np.array([column_scale, new_h / height, 1.0])[:, None]
  return padded, scaled


def resize_depth(depth_mm: np.ndarray, color_hw: Sequence[int], out_hw: Sequence[int]) -> np.ndarray:
  """Depth [h', w'] uint16 mm (any resolution, same field of view as the colour frame) -> [H, W] f32 metres.

  Resized to the colour frame's resized size with nearest neighbour (bilinear would blend foreground and
  background at depth edges), zero padded like the colour frame; 0 stays 'missing'.
  """
  new_h, new_w = resize_shape(color_hw[0], color_hw[1], out_hw)
  resized = depth_mm if depth_mm.shape[:2] == (new_h, new_w) else cv2.resize(
      depth_mm, (new_w, new_h), interpolation=cv2.INTER_NEAREST)
  out = np.zeros(tuple(out_hw), np.float32)
  out[:new_h, :new_w] = resized.astype(np.float32) / 1000.0
  return out


def decode_jpeg(data: bytes) -> np.ndarray | None:
  """jpg bytes -> [h, w, 3] uint8 RGB, or None if OpenCV cannot decode them. EXIF orientation is ignored: the
  intrinsics describe the stored pixel grid."""
  if not data:
    return None
  image = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR | cv2.IMREAD_IGNORE_ORIENTATION)
  return None if image is None else cv2.cvtColor(image, cv2.COLOR_BGR2RGB)


def decode_depth_png(data: bytes) -> np.ndarray | None:
  """png bytes -> [h, w] uint16 millimetres, or None if missing / not a single-channel 16-bit png."""
  if not data:
    return None
  depth = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_UNCHANGED)
  if depth is None or depth.ndim != 2 or depth.dtype != np.uint16:
    return None
  return depth


def eval_rng(eval_seed: int, scene_id: str) -> np.random.Generator:
  """The evaluation view generator of a scene: the same for every run, process and worker."""
  return np.random.default_rng([int(eval_seed), zlib.crc32(scene_id.encode())])


def record_text(value) -> str:
  return value.decode() if isinstance(value, bytes) else str(value)


def make_scene_example(record: dict, options: SceneOptions, rng: np.random.Generator,
                       views: tuple[Sequence[int], Sequence[int]] | None = None) -> dict:
  """One scene of the batch contract from a prepared record (a dict as the TFDS data source returns it).

  Args:
    record: scene_id, frames (jpg bytes) [F], depth (png bytes or b'') [F], cam2world [F, 4, 4] aligned,
      intrinsics [3, 3] at the jpg resolution, boxes [K, 6], box_nyu40_ids [K]; optional scene_valid.
    options: see SceneOptions.
    rng: the draw's generator (views, origin shift).
    views: (source frame indices, target frame indices) to use instead of a random draw (their counts must be
      options.n_images - n_targets and n_targets); a frame that does not decode is then an error.

  Returns:
    The per-scene arrays of the module docstring (no leading S axis).
  """
  scene_id = record_text(record['scene_id'])
  frames = list(record['frames'])
  depth_bytes = list(record['depth']) if len(record['depth']) else [b''] * len(frames)
  cam2world = np.asarray(record['cam2world'], np.float64).reshape(-1, 4, 4)
  base_intrinsics = np.asarray(record['intrinsics'], np.float64)
  height, width = options.image_size
  n_sources = options.n_images - options.n_targets

  usable = list(range(len(frames)))
  decoded: dict[int, np.ndarray] = {}
  bad: list[int] = []
  while views is not None:
    chosen = [int(i) for i in list(views[0]) + list(views[1])]
    if len(views[0]) != n_sources or len(views[1]) != options.n_targets:
      raise ValueError(f'{scene_id}: {len(views[0])} sources and {len(views[1])} targets given, the options ask '
                       f'for {n_sources} and {options.n_targets}.')
    for index in chosen:
      if index not in decoded:
        image = decode_jpeg(frames[index])
        if image is None:
          raise errors.InputError(f'{scene_id}: frame {index} does not decode as a JPEG; prepare the dataset again.')
        decoded[index] = image
    break
  while views is None:
    if len(usable) < options.n_images:
      _warn_once(scene_id, 'few-frames', '%s has %d usable frames, fewer than the %d drawn: sources are sampled '
                 'with replacement.', scene_id, len(usable), options.n_images)
    sources, targets = sample_views(len(usable), options.n_images, options.n_targets, rng, scene_id)
    chosen = [usable[i] for i in np.concatenate([sources, targets])]
    for index in chosen:
      if index not in decoded and index not in bad:
        image = decode_jpeg(frames[index])
        if image is None:
          bad.append(index)
        else:
          decoded[index] = image
    failed = [i for i in chosen if i in bad]
    if not failed:
      break
    # A frame that does not decode is dropped for this draw and the views are drawn again from the rest.
    usable = [i for i in usable if i not in bad]
    log.warning('%s: skipped %d frame(s) that do not decode (%d so far in this draw).', scene_id,
                len(set(failed)), len(bad))

  def load_views(indices):
    images, intrinsics, world2cam = [], [], []
    for index in indices:
      resized = resize_shape(*decoded[index].shape[:2], (height, width))
      if options.unpadded_hw is not None and resized != options.unpadded_hw:
        raise errors.InputError(
            f'{scene_id}: a {decoded[index].shape[1]} x {decoded[index].shape[0]} frame resizes to {resized[1]} x '
            f'{resized[0]}, but config.model.original.image_hw is {options.unpadded_hw} (the unpadded size the '
            "original's computation refers to): set --config.model.original.image_hw="
            f'{resized[0]},{resized[1]} for these frames.')
      image, scaled = resize_and_pad(decoded[index], base_intrinsics, (height, width),
                                     height_ratio=options.height_ratio_intrinsics)
      images.append(image)
      intrinsics.append(scaled)
      world2cam.append(np.linalg.inv(cam2world[index]))
    count = len(indices)
    return (np.stack(images) if count else np.zeros((0, height, width, 3), np.uint8),
            np.asarray(intrinsics, np.float32).reshape(count, 3, 3),
            np.asarray(world2cam, np.float32).reshape(count, 4, 4))

  source_ids, target_ids = chosen[:n_sources], chosen[n_sources:]
  images, intrinsics, world2cam = load_views(source_ids)
  target_images, target_intrinsics, target_world2cam = load_views(target_ids)

  target_depth = np.zeros((len(target_ids), height, width), np.float32)
  if options.use_depth:
    if not any(depth_bytes):
      _warn_once(scene_id, 'no-depth', '%s has no depth frames: its target_depth is all zeros.', scene_id)
    for slot, index in enumerate(target_ids):
      if depth_bytes[index]:
        depth = decode_depth_png(depth_bytes[index])
        if depth is None:
          log.warning('%s: depth of frame %d does not decode as a 16-bit png; using zeros.', scene_id, index)
        else:
          target_depth[slot] = resize_depth(depth, decoded[index].shape[:2], (height, width))

  shift = rng.normal(size=3) * np.asarray(options.origin_shift_std)
  origin = (np.asarray(options.origin) + shift).astype(np.float32)

  keep, labels = scannet.map_labels(np.asarray(record['box_nyu40_ids']), options.nyu40_ids)
  boxes = np.asarray(record['boxes'], np.float32).reshape(-1, 6)
  if options.box_dim == 7:
    yaws = record.get('box_yaws')
    yaws = np.zeros(len(boxes), np.float32) if yaws is None else np.asarray(yaws, np.float32).reshape(-1)
    boxes = np.concatenate([boxes, yaws[:, None]], axis=1)
  boxes = boxes[keep]
  labels = labels[keep]
  if len(boxes) > options.max_boxes:
    raise errors.ConfigError(f'Scene {scene_id} has {len(boxes)} boxes, more than config.data.max_boxes = '
                     f'{options.max_boxes}; raise max_boxes.')
  padded_boxes = np.zeros((options.max_boxes, options.box_dim), np.float32)
  padded_labels = np.full((options.max_boxes,), -1, np.int32)
  box_mask = np.zeros((options.max_boxes,), bool)
  padded_boxes[:len(boxes)], padded_labels[:len(boxes)], box_mask[:len(boxes)] = boxes, labels, True
  return {
      'images': images, 'intrinsics': intrinsics, 'world2cam': world2cam,
      'target_images': target_images, 'target_intrinsics': target_intrinsics, 'target_world2cam': target_world2cam,
      'target_depth': target_depth, 'origin': origin,
      'boxes': padded_boxes, 'labels': padded_labels, 'box_mask': box_mask,
      'scene_valid': np.bool_(record.get('scene_valid', True)), 'scene_id': np.str_(scene_id),
  }


def nearest_sources(cam2world: np.ndarray, target: int, count: int, metres_per_radian: float = 1.0) -> np.ndarray:
  """The `count` frames nearest to frame `target` (itself excluded), by camera distance plus viewing angle.

  distance_i = |c_i - c_t| + metres_per_radian * angle(z_i, z_t), with c the camera centres and z the viewing
  directions (the cameras' +z axes): IBRNet's choice of source views near a novel view, in one score. Ties keep
  frame order. With fewer than `count` other frames, all of them (nearest first) repeat to fill.

  Args:
    cam2world: [F, 4, 4] camera -> world.
    target: the novel view's frame index.
    count: source views wanted.

  Returns:
    [count] int64 frame indices, nearest first.
  """
  cam2world = np.asarray(cam2world, np.float64)
  centres, axes = cam2world[:, :3, 3], cam2world[:, :3, 2]
  axes = axes / np.linalg.norm(axes, axis=-1, keepdims=True)
  angle = np.arccos(np.clip(axes @ axes[target], -1.0, 1.0))
  score = np.linalg.norm(centres - centres[target], axis=-1) + metres_per_radian * angle
  order = [i for i in np.argsort(score, kind='stable') if i != target]
  if not order:
    raise ValueError('A novel view needs at least one other frame as its source.')
  return np.asarray([order[i % len(order)] for i in range(count)], np.int64)
