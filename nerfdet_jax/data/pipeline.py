"""The grain loader: prepared scenes -> fixed-shape host batches (the batch contract, docs/conventions.md).

The per-scene work is `data/transforms.py`; this file reads the prepared splits, orders and shards the scenes over
processes (`GlobalOrderSampler`), runs the transforms in grain workers and stacks the host batches.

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

import grain
import numpy as np

from nerfdet_jax import errors
from nerfdet_jax.data import builders
from nerfdet_jax.data import scannet
from nerfdet_jax.data import transforms

log = logging.getLogger(__name__)

def novel_view_examples(config, split: str, n_views: int, n_sources: int, max_scenes: int = -1):
  """The novel-view protocol of IBRNet (and of NeRF-Det's paper): per scene, `n_views` novel views evenly spread
  over its frames, each with the `n_sources` frames nearest to it (`transforms.nearest_sources`) as sources.

  Yields per-scene lists of examples (each the batch contract with one target view and no leading axis), in the
  split's order, in this process; no origin shift.
  """
  path, scenes = _split_scenes(config.data, split)
  options = dataclasses.replace(transforms.scene_options(config, train=False), n_images=n_sources + 1, n_targets=1)
  source = SceneSource(path, split, list(range(len(scenes))), [True] * len(scenes),
                       [s['scene_id'] for s in scenes])
  for position in range(len(source) if max_scenes < 0 else min(max_scenes, len(source))):
    record = source[position]
    cam2world = np.asarray(record['cam2world'], np.float64).reshape(-1, 4, 4)
    num_frames = len(cam2world)
    targets = np.unique(np.linspace(0, num_frames - 1, min(n_views, num_frames)).round().astype(np.int64))
    rng = transforms.eval_rng(options.eval_seed, transforms.record_text(record['scene_id']))
    yield [transforms.make_scene_example(
        record, options, rng, views=(np.sort(transforms.nearest_sources(cam2world, int(t), n_sources)), [int(t)]))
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
    scene_id = transforms.record_text(record['scene_id'])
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

  def __init__(self, options: transforms.SceneOptions):
    self.options = options

  def random_map(self, element: dict, rng: np.random.Generator) -> dict:
    return transforms.make_scene_example(element, self.options, rng)


class _EvalScene(grain.transforms.Map):

  def __init__(self, options: transforms.SceneOptions):
    self.options = options

  def map(self, element: dict) -> dict:
    rng = transforms.eval_rng(self.options.eval_seed, transforms.record_text(element['scene_id']))
    return transforms.make_scene_example(element, self.options, rng)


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
      raise errors.InputError(
          f'The data-iterator state does not fit this loader: {error} The state is only valid for the '
          f'same dataset, split, seed, process count and config.runtime.worker_count (this loader has '
          f'{self.worker_count}).') from error

  def start_prefetch(self) -> None:
    start = getattr(self._iter(), 'start_prefetch', None)
    if start is not None:
      start()

  def close(self) -> None:
    """Stops the worker processes and frees the shared memory of the batches they prefetched and nobody took
    (left alone, an abandoned iterator leaks them into /dev/shm at exit). Idempotent; a later `next` starts over."""
    if self._iterator is None:
      return
    # grain's DataLoaderIterator holds the dataset iterator chain, whose close() stops the workers recursively.
    chain = getattr(self._iterator, '_iterator', self._iterator)
    close = getattr(chain, 'close', None)
    if close is not None:
      close()
    self._iterator = None

  def __enter__(self) -> 'SceneLoader':
    return self

  def __exit__(self, *exc_info) -> None:
    self.close()


def _split_scenes(data_config, split: str) -> tuple[str, list[dict]]:
  path = builders.ensure_prepared(data_config)
  scenes = builders.load_metadata(path)['scenes']
  if split not in scenes:
    hint = ''
    if split == 'validation':
      hint = (f' Its source had no meta_data/{scannet.SPLIT_FILES["validation"]}: add the list, delete {path} and '
              'prepare again.')
    raise errors.InputError(f'The prepared dataset {path} has no {split!r} split (it has: {", ".join(sorted(scenes))}).'
                            + hint)
  return path, scenes[split]


def _num_boxes(scene: dict, nyu40_ids: Sequence[int]) -> int:
  keep, _ = scannet.map_labels(np.asarray(scene['box_nyu40_ids'], np.int64), nyu40_ids)
  return int(keep.sum())


def _check_scenes(scenes: list[dict], options: transforms.SceneOptions, split: str, path: str) -> None:
  too_few = [s['scene_id'] for s in scenes if s['num_frames'] < options.n_targets + 1]
  if too_few:
    raise errors.InputError(
        f'Split {split!r} of {path}: scene(s) {", ".join(too_few[:10])} have fewer than '
        f'{options.n_targets + 1} usable frames ({options.n_targets} NeRF targets + 1 source). Remove '
        'them from the split list and prepare again, or lower the target views in config.data.')
  crowded = [(s['scene_id'], n) for s in scenes if (n := _num_boxes(s, options.nyu40_ids)) > options.max_boxes]
  if crowded:
    raise errors.InputError(
        f'Split {split!r} of {path}: scene(s) {", ".join(f"{s} ({n} boxes)" for s, n in crowded[:10])}'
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
  options = transforms.scene_options(config, train=train)
  path, scenes = _split_scenes(data, split)
  worker_count = int(config.runtime.worker_count)
  if worker_count > 0:
    from absl import flags  # pylint: disable=import-outside-toplevel
    if not flags.FLAGS.is_parsed():
      flags.FLAGS.mark_as_parsed()   # grain workers read absl flags; plain scripts and tests never parse them
  read_options = grain.ReadOptions(num_threads=max(1, min(4, batch_size)), prefetch_buffer_size=2 * batch_size)

  if train:
    positions = [i for i, s in enumerate(scenes) if _num_boxes(s, options.nyu40_ids) > 0]
    _check_scenes([scenes[i] for i in positions], options, split, path)
    if len(positions) < process_count:
      raise errors.InputError(
          f'Split {split!r} of {path} has {len(positions)} scenes with boxes of config.data.nyu40_ids, '
          f'fewer than the {process_count} processes that read it.')
    source = SceneSource(path, split, positions, [True] * len(positions), [scenes[i]['scene_id'] for i in positions])
    sampler = GlobalOrderSampler(len(source), seed=seed, shuffle=bool(data.shuffle), num_epochs=num_epochs)
    shard_options = grain.sharding.ShardOptions(process_index, process_count, drop_remainder=True)
    operations = [_TrainScene(options), grain.transforms.Batch(batch_size, drop_remainder=True)]
    num_batches, local_ids = None, source.scene_ids
  else:
    if not scenes:
      raise errors.InputError(f'Split {split!r} of {path} has no scenes.')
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
                            worker_buffer_size=int(config.runtime.worker_buffer_size), read_options=read_options,
                            shard_options=shard_options)
  return SceneLoader(loader, num_batches=num_batches, scene_ids=local_ids, worker_count=worker_count)
