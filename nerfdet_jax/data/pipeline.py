"""The grain pipeline: prepared scenes -> fixed-shape host batches (the batch contract, docs/conventions.md).

Per scene: draw the views (as the original, with a fixed number of sources), decode only those frames,
keep-ratio resize (bilinear) and zero-pad to config.data.image_size with the intrinsics scaled to match, shift
the grid origin at random in training, pad the boxes to max_boxes. A host batch stacks S scenes:

  images [S, V, H, W, 3] uint8 RGB            intrinsics [S, V, 3, 3] f32 (at H, W)   world2cam [S, V, 4, 4] f32
  target_images [S, Vt, H, W, 3] uint8        target_intrinsics [S, Vt, 3, 3]         target_world2cam [S, Vt, 4, 4]
  target_depth [S, Vt, H, W] f32 metres, 0 where missing
  origin [S, 3] f32     boxes [S, B, 6] f32 centre + size     labels [S, B] i32 (-1 padding)     box_mask [S, B] bool
  scene_valid [S] bool  scene_id [S] str (host only)

Randomness: training draws come from grain's per-record generator, seeded by (seed, global record index), hence
reproducible and restorable with the iterator state; evaluation views come from (config.data.eval_seed,
crc32(scene_id)), the same every run (the original's test views are random). No global numpy random state.

Nothing here imports TensorFlow (TFDS reads array_record without it), nor JAX except to count devices and
processes when the caller does not say: grain workers stay off the accelerator.
"""

import dataclasses
import logging
import math
import sys
import zlib
from collections.abc import Sequence

import cv2
import grain
import numpy as np

from nerfdet_jax.data import builders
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


def scene_options(config, *, train: bool) -> SceneOptions:
  d = config.data
  n_images, n_targets = ((d.train_n_images, d.train_target_views) if train else
                         (d.eval_n_images, d.eval_target_views))
  if not 0 <= n_targets < n_images:
    which = 'train' if train else 'eval'
    raise ValueError(f'config.data.{which}_n_images ({n_images}) must exceed config.data.{which}_target_views '
                     f'({n_targets}) >= 0: the sources are the drawn frames that are not targets.')
  return SceneOptions(
      n_images=int(n_images), n_targets=int(n_targets), image_size=tuple(int(v) for v in d.image_size),
      use_depth=bool(d.use_depth), origin=tuple(float(v) for v in d.origin),
      origin_shift_std=tuple(float(v) for v in d.origin_shift_std) if train else (0.0, 0.0, 0.0),
      max_boxes=int(d.max_boxes), nyu40_ids=tuple(int(v) for v in d.nyu40_ids), eval_seed=int(d.eval_seed),
      train=train, height_ratio_intrinsics=bool(config.model.original.height_ratio_intrinsics),
      unpadded_hw=(tuple(int(v) for v in config.model.original.image_hw)
                   if tuple(config.model.original.image_hw) != (0, 0) else None))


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
    raise ValueError(f'Scene {scene_id} has {num_frames} usable frames; it needs at least {n_targets + 1} '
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


def _text(value) -> str:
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
  scene_id = _text(record['scene_id'])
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
          raise ValueError(f'{scene_id}: frame {index} does not decode as a JPEG; prepare the dataset again.')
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
        raise ValueError(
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
  boxes = np.asarray(record['boxes'], np.float32).reshape(-1, 6)[keep]
  labels = labels[keep]
  if len(boxes) > options.max_boxes:
    raise ValueError(f'Scene {scene_id} has {len(boxes)} boxes, more than config.data.max_boxes = '
                     f'{options.max_boxes}; raise max_boxes.')
  padded_boxes = np.zeros((options.max_boxes, 6), np.float32)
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


def novel_view_examples(config, split: str, n_views: int, n_sources: int, max_scenes: int = -1):
  """The novel-view protocol of IBRNet (and of NeRF-Det's paper): per scene, `n_views` novel views evenly spread
  over its frames, each with the `n_sources` frames nearest to it (`nearest_sources`) as sources.

  Yields per-scene lists of examples (each the batch contract with one target view and no leading axis), in the
  split's order, in this process; no origin shift.
  """
  path, scenes = _split_scenes(config.data, split)
  options = dataclasses.replace(scene_options(config, train=False), n_images=n_sources + 1, n_targets=1)
  source = SceneSource(path, split, list(range(len(scenes))), [True] * len(scenes),
                       [s['scene_id'] for s in scenes])
  for position in range(len(source) if max_scenes < 0 else min(max_scenes, len(source))):
    record = source[position]
    cam2world = np.asarray(record['cam2world'], np.float64).reshape(-1, 4, 4)
    num_frames = len(cam2world)
    targets = np.unique(np.linspace(0, num_frames - 1, min(n_views, num_frames)).round().astype(np.int64))
    rng = eval_rng(options.eval_seed, _text(record['scene_id']))
    yield [make_scene_example(record, options, rng, views=(np.sort(nearest_sources(cam2world, int(t), n_sources)),
                                                           [int(t)]))
           for t in targets]


# ----------------------------------------------------------------------------------------------------------------
# grain plumbing


class SceneSource:
  """Random access to prepared scenes, through a list of record positions (filtered / padded / sharded).

  Opens the TFDS data source lazily, in whichever process (main or grain worker) reads first.
  """

  def __init__(self, path: str, split: str, positions: Sequence[int], valid: Sequence[bool],
               scene_ids: Sequence[str]):
    self.path, self.split = path, split
    self.positions, self.valid, self.scene_ids = list(positions), list(valid), list(scene_ids)
    self._source = None

  def __len__(self) -> int:
    return len(self.positions)

  def __getitem__(self, index: int) -> dict:
    if self._source is None:
      import tensorflow_datasets as tfds  # pylint: disable=import-outside-toplevel
      self._source = tfds.builder_from_directory(self.path).as_data_source(self.split)
    record = dict(self._source[self.positions[index]])
    scene_id = _text(record['scene_id'])
    if scene_id != self.scene_ids[index]:
      raise RuntimeError(f'{self.path}: record {self.positions[index]} of split {self.split!r} is {scene_id!r} '
                         f'but the metadata says {self.scene_ids[index]!r}; delete the folder and prepare again.')
    record['scene_valid'] = self.valid[index]
    return record

  def __getstate__(self):
    state = dict(self.__dict__)
    state['_source'] = None
    return state

  def __repr__(self) -> str:
    # grain checks repr(data_source) when restoring an iterator state: it must name the same scene list.
    digest = zlib.crc32(repr((self.positions, self.valid)).encode())
    return f'SceneSource(path={self.path!r}, split={self.split!r}, records={len(self)}, digest={digest:08x})'


class GlobalOrderSampler:
  """Endless training order defined on GLOBAL element indices, the same whatever the number of processes.

  grain's DataLoader asks process p of P for global indices p, p + P, p + 2P, ...; element g is scene
  perm_e[g mod N] of epoch e = g // N (a fresh permutation of the N scenes per epoch, from (seed, e)), and its
  augmentation rng comes from (seed, g). So with at most one worker per process, global batch t is elements
  [t G, (t + 1) G) whatever the process layout, and 2 processes x 1 device see the same batches as 1 process x 2
  devices. (With several workers per process, each worker batches its own interleaved elements: still a valid
  random order, but one that depends on the layout.)
  """

  def __init__(self, num_records: int, *, seed: int, shuffle: bool, num_epochs: int | None = None):
    if num_records < 1:
      raise ValueError('A training split needs at least one scene.')
    self._num_records, self._seed, self._shuffle = num_records, seed, shuffle
    self._max_index = None if num_epochs is None else num_epochs * num_records
    self._orders: dict[int, np.ndarray] = {}   # epoch -> permutation; read by grain's reader threads

  def __len__(self) -> int:
    return sys.maxsize if self._max_index is None else self._max_index

  def __repr__(self) -> str:
    return (f'GlobalOrderSampler(num_records={self._num_records}, seed={self._seed}, shuffle={self._shuffle}, '
            f'max_index={self._max_index})')

  def __getitem__(self, index: int) -> grain.RecordMetadata:
    if index < 0 or (self._max_index is not None and index >= self._max_index):
      raise IndexError(f'Sampler index {index} out of range.')
    epoch, position = divmod(index, self._num_records)
    order = self._orders.get(epoch)
    if order is None:
      if len(self._orders) > 4:
        self._orders.clear()
      permute = np.random.Generator(np.random.Philox(key=[self._seed, epoch])).permutation
      order = permute(self._num_records) if self._shuffle else np.arange(self._num_records)
      self._orders[epoch] = order
    rng = np.random.Generator(np.random.Philox(key=[self._seed + 1, index]))
    return grain.RecordMetadata(index=index, record_key=int(order[position]), rng=rng)


class _TrainScene(grain.transforms.RandomMap):

  def __init__(self, options: SceneOptions):
    self.options = options

  def random_map(self, element: dict, rng: np.random.Generator) -> dict:
    return make_scene_example(element, self.options, rng)


class _EvalScene(grain.transforms.Map):

  def __init__(self, options: SceneOptions):
    self.options = options

  def map(self, element: dict) -> dict:
    return make_scene_example(element, self.options, eval_rng(self.options.eval_seed, _text(element['scene_id'])))


class SceneLoader:
  """An iterator of host batches with a checkpointable position (grain's iterator state, JSON bytes).

  Training loaders are endless; evaluation loaders make `len(loader)` batches and stop.
  """

  def __init__(self, data_loader: grain.DataLoader, *, num_batches: int | None, scene_ids: list[str],
               worker_count: int):
    self._loader = data_loader
    self._iterator = None
    self.num_batches = num_batches
    self.scene_ids = scene_ids       # the scenes this process reads, in sampler order (evaluation: with padding)
    self.worker_count = worker_count

  def _iter(self):
    if self._iterator is None:
      self._iterator = iter(self._loader)
    return self._iterator

  def __iter__(self):
    return self

  def __next__(self) -> dict:
    batch = next(self._iter())
    # Copy out of grain's shared memory, so that batches outlive the worker buffers.
    return {k: v if type(v) is np.ndarray else np.array(v) for k, v in batch.items()}  # pylint: disable=unidiomatic-typecheck

  def __len__(self) -> int:
    if self.num_batches is None:
      raise TypeError('A training loader is endless and has no length.')
    return self.num_batches

  def get_state(self) -> bytes:
    return self._iter().get_state()

  def set_state(self, state: bytes | str) -> None:
    if isinstance(state, str):
      state = state.encode()
    try:
      self._iter().set_state(state)
    except ValueError as error:
      raise ValueError(f'The data-iterator state does not fit this loader: {error} The state is only valid for the '
                       f'same dataset, split, seed, process count and config.data.worker_count (this loader has '
                       f'{self.worker_count}).') from error

  def start_prefetch(self) -> None:
    start = getattr(self._iter(), 'start_prefetch', None)
    if start is not None:
      start()


def _split_scenes(data_config, split: str) -> tuple[str, list[dict]]:
  path = builders.ensure_prepared(data_config)
  scenes = builders.load_metadata(path)['scenes']
  if split not in scenes:
    hint = ''
    if split == 'validation':
      hint = (f' Its source had no meta_data/{scannet.SPLIT_FILES["validation"]}: add the list, delete {path} and '
              'prepare again.')
    raise ValueError(f'The prepared dataset {path} has no {split!r} split (it has: {", ".join(sorted(scenes))}).'
                     + hint)
  return path, scenes[split]


def _num_boxes(scene: dict, nyu40_ids: Sequence[int]) -> int:
  keep, _ = scannet.map_labels(np.asarray(scene['box_nyu40_ids'], np.int64), nyu40_ids)
  return int(keep.sum())


def _check_scenes(scenes: list[dict], options: SceneOptions, split: str, path: str) -> None:
  too_few = [s['scene_id'] for s in scenes if s['num_frames'] < options.n_targets + 1]
  if too_few:
    raise ValueError(f'Split {split!r} of {path}: scene(s) {", ".join(too_few[:10])} have fewer than '
                     f'{options.n_targets + 1} usable frames ({options.n_targets} NeRF targets + 1 source). Remove '
                     'them from the split list and prepare again, or lower the target views in config.data.')
  crowded = [(s['scene_id'], n) for s in scenes if (n := _num_boxes(s, options.nyu40_ids)) > options.max_boxes]
  if crowded:
    raise ValueError(f'Split {split!r} of {path}: scene(s) {", ".join(f"{s} ({n} boxes)" for s, n in crowded[:10])}'
                     f' have more boxes than config.data.max_boxes = {options.max_boxes}; raise max_boxes.')


def num_scenes(config, split: str, *, train: bool) -> int:
  """Scenes a loader of this split serves over all processes: training drops scenes without boxes."""
  _, scenes = _split_scenes(config.data, split)
  if not train:
    return len(scenes)
  return sum(_num_boxes(s, config.data.nyu40_ids) > 0 for s in scenes)


def make_loader(config, split: str, *, train: bool, batch_size: int | None = None,
                process_index: int | None = None, process_count: int | None = None, seed: int | None = None,
                num_epochs: int | None = None) -> SceneLoader:
  """Host batches of one split (prepared on first use for the synthetic rooms).

  Args:
    config: the full config (uses config.data, config.seed, config.train.scenes_per_device).
    split: a prepared split name ('train' / 'validation').
    train: training (random views and origin shift, shuffled, endless unless num_epochs, scenes without boxes
      dropped, sharded by process) or evaluation (one pass over every scene in a fixed order, fixed views per
      scene, no shift, the last batch padded by repeating scenes with scene_valid=False).
    batch_size: scenes per host batch; default jax.local_device_count() * config.train.scenes_per_device.
    process_index, process_count: this process and how many read the data; default from JAX.
    seed: data seed (training); default config.seed.
    num_epochs: training epochs before the iterator stops; None = endless.

  Returns:
    A SceneLoader (iterator of host batches with get_state / set_state).
  """
  data = config.data
  if batch_size is None or process_index is None or process_count is None:
    import jax  # pylint: disable=import-outside-toplevel
    batch_size = batch_size or jax.local_device_count() * config.train.scenes_per_device
    process_index = jax.process_index() if process_index is None else process_index
    process_count = jax.process_count() if process_count is None else process_count
  if batch_size < 1 or not 0 <= process_index < process_count:
    raise ValueError(f'Bad loader layout: batch_size={batch_size}, process {process_index} of {process_count}.')
  seed = int(config.seed if seed is None else seed)
  options = scene_options(config, train=train)
  path, scenes = _split_scenes(data, split)
  worker_count = int(data.worker_count)
  if worker_count > 0:
    from absl import flags  # pylint: disable=import-outside-toplevel
    if not flags.FLAGS.is_parsed():
      flags.FLAGS.mark_as_parsed()   # grain workers read absl flags; plain scripts and tests never parse them
  read_options = grain.ReadOptions(num_threads=max(1, min(4, batch_size)), prefetch_buffer_size=2 * batch_size)

  if train:
    positions = [i for i, s in enumerate(scenes) if _num_boxes(s, options.nyu40_ids) > 0]
    _check_scenes([scenes[i] for i in positions], options, split, path)
    if len(positions) < process_count:
      raise ValueError(f'Split {split!r} of {path} has {len(positions)} scenes with boxes of config.data.nyu40_ids, '
                       f'fewer than the {process_count} processes that read it.')
    source = SceneSource(path, split, positions, [True] * len(positions), [scenes[i]['scene_id'] for i in positions])
    sampler = GlobalOrderSampler(len(source), seed=seed, shuffle=bool(data.shuffle), num_epochs=num_epochs)
    shard_options = grain.sharding.ShardOptions(process_index, process_count, drop_remainder=True)
    operations = [_TrainScene(options), grain.transforms.Batch(batch_size, drop_remainder=True)]
    num_batches, local_ids = None, source.scene_ids
  else:
    if not scenes:
      raise ValueError(f'Split {split!r} of {path} has no scenes.')
    _check_scenes(scenes, options, split, path)
    # Every process gets the same number of full batches (and every grain worker a whole number of them).
    step = batch_size * process_count * max(1, worker_count)
    total = math.ceil(len(scenes) / step) * step
    per_process = total // process_count
    span = range(process_index * per_process, (process_index + 1) * per_process)
    positions = [i % len(scenes) for i in span]
    source = SceneSource(path, split, positions, [i < len(scenes) for i in span],
                         [scenes[i]['scene_id'] for i in positions])
    sampler = grain.samplers.IndexSampler(num_records=len(source), shuffle=False, num_epochs=1, seed=seed,
                                          shard_options=grain.sharding.NoSharding())
    shard_options = grain.sharding.NoSharding()
    operations = [_EvalScene(options), grain.transforms.Batch(batch_size, drop_remainder=False)]
    num_batches, local_ids = per_process // batch_size, source.scene_ids
  loader = grain.DataLoader(data_source=source, sampler=sampler, operations=operations, worker_count=worker_count,
                            worker_buffer_size=int(data.worker_buffer_size), read_options=read_options,
                            shard_options=shard_options)
  return SceneLoader(loader, num_batches=num_batches, scene_ids=local_ids, worker_count=worker_count)
