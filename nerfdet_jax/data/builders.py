"""TFDS builders `scannet_multiview` and `synthetic_rooms`: one array_record example per scene, no TensorFlow.

An example holds a scene as stored: the encoded jpg bytes of every usable frame (not re-encoded), the png depth
bytes (b'' where missing), the aligned cam2world poses, the intrinsics and every box with its NYU40 id; the class
mapping (config.data.nyu40_ids) is applied by the pipeline, so one prepared dataset serves any class subset.
Frames are decoded only when the pipeline draws them.

Examples keep the order of the split list (`disable_shuffling`), and the dataset metadata (`metadata.json`) lists,
per split, each scene's id, usable frame count and box NYU40 ids, so the pipeline can drop box-less scenes and
check frame counts without reading any frame.

TFDS writes into an `incomplete.*` folder and renames it when every split is written, so an interrupted
preparation leaves nothing that looks prepared; a preparation holds a lock per dataset name, and under it removes
the `incomplete.*` folders of killed ones (their writers are gone: nobody else can hold the lock). Reading uses
`tfds.builder_from_directory(...).as_data_source`, which needs neither TensorFlow nor this module's classes.

  python -m nerfdet_jax.data.prepare scannet --src=/data/scannet --data_dir=~/tensorflow_datasets
  python -m nerfdet_jax.data.prepare synthetic --config=configs/synthetic.py
"""

import contextlib
import fcntl
import glob
import logging
import os
import shutil

import numpy as np
import tensorflow_datasets as tfds
from etils import epath

from nerfdet_jax import errors
from nerfdet_jax import files
from nerfdet_jax.data import arkitscenes
from nerfdet_jax.data import scannet
from nerfdet_jax.data import synthetic

log = logging.getLogger(__name__)

DATASET_VERSION = '1.0.0'
NAMES = ('scannet_multiview', 'synthetic_rooms', 'arkitscenes_3dod')


def scene_features() -> tfds.features.FeaturesDict:
  """Features of one scene example (F frames, K boxes)."""
  return tfds.features.FeaturesDict({
      'scene_id': tfds.features.Text(),
      'frame_names': tfds.features.Sequence(tfds.features.Text()),
      'frames': tfds.features.Sequence(tfds.features.Tensor(shape=(), dtype=np.object_)),  # jpg bytes
      'depth': tfds.features.Sequence(tfds.features.Tensor(shape=(), dtype=np.object_)),   # png bytes or b''
      # Raw bytes: tf.train.Example float lists would round poses to float32.
      'cam2world': tfds.features.Tensor(shape=(None, 4, 4), dtype=np.float64, encoding=tfds.features.Encoding.BYTES),
      'intrinsics': tfds.features.Tensor(shape=(3, 3), dtype=np.float64, encoding=tfds.features.Encoding.BYTES),
      'boxes': tfds.features.Tensor(shape=(None, 6), dtype=np.float32),
      'box_nyu40_ids': tfds.features.Tensor(shape=(None,), dtype=np.int32),
      # The boxes' yaws (zeros for axis-aligned data); datasets prepared before it existed lack it: read as zeros.
      'box_yaws': tfds.features.Tensor(shape=(None,), dtype=np.float32),
  })


class _LocalInfo(tfds.core.DatasetInfo):
  """A DatasetInfo that never looks for a published copy of itself.

  TFDS's builder, when the dataset is not prepared yet, calls `initialize_from_bucket`, which makes a temporary
  folder for files from its public bucket before it finds that there are none, and never removes it: one empty
  folder left in the system's temporary directory per builder made. These datasets are never published there.
  """

  def initialize_from_bucket(self) -> None:
    return None


class ScannetMultiview(tfds.core.GeneratorBasedBuilder):
  """ScanNet v2 posed images (the ImVoxelNet / mmdetection3d export), read from `manual_dir`."""

  name = 'scannet_multiview'
  VERSION = tfds.core.Version(DATASET_VERSION)
  RELEASE_NOTES = {DATASET_VERSION: 'One example per scene: encoded frames, aligned poses, intrinsics, boxes.'}
  BUILDER_CONFIGS = [tfds.core.BuilderConfig(name='default')]
  MANUAL_DOWNLOAD_INSTRUCTIONS = f'Put ScanNet in {scannet.LAYOUT_HELP}\nand pass that folder as manual_dir.'
  HOMEPAGE: str | None = 'http://www.scan-net.org/'

  @tfds.core.utils.classproperty
  @classmethod
  def code_path(cls) -> epath.Path:
    # TFDS infers this through importlib_resources, which it does not install; our builders have no checksums.
    return epath.Path(__file__)

  def _info(self) -> tfds.core.DatasetInfo:
    return _LocalInfo(
        builder=self, description=self.__doc__, features=scene_features(), disable_shuffling=True,
        metadata=tfds.core.MetadataDict(), homepage=self.HOMEPAGE)

  def _split_generators(self, dl_manager):
    root = scannet.check_root(dl_manager.manual_dir)
    splits = scannet.available_splits(root)
    if 'validation' not in splits:
      log.warning('%s has no %s: the prepared dataset will have no validation split.',
                  os.path.join(root, 'meta_data'), scannet.SPLIT_FILES['validation'])
    self.info.metadata['source'] = root
    if type(self) is ScannetMultiview:   # the synthetic rooms are a function of their settings (the config name)
      self.info.metadata['source_fingerprint'] = scannet.source_fingerprint(root)
    self.info.metadata['scenes'] = {}
    scannet.check_splits(root)
    return {split: self._generate_examples(root, split) for split in splits}

  def _generate_examples(self, root: str, split: str):
    # Filled while generating (metadata is written after every split): scene order = example order.
    scenes = self.info.metadata['scenes'].setdefault(split, [])
    records = (scannet.read_scene(root, scene_id, nyu40_ids=None) for scene_id in scannet.list_scenes(root, split))
    yield from _examples(records, scenes)


class SyntheticRooms(ScannetMultiview):
  """The procedural rooms of `data/synthetic.py`, prepared from their generated folder (`manual_dir`).

  The builder config is named after the generator settings, so rooms of other settings never share a folder.
  """

  name = 'synthetic_rooms'
  BUILDER_CONFIGS = []
  MANUAL_DOWNLOAD_INSTRUCTIONS = 'Generated by nerfdet_jax.data.synthetic.ensure_dataset(config.data).'
  HOMEPAGE = None


class ArkitScenes3dod(ScannetMultiview):
  """ARKitScenes 3DOD videos (`data/arkitscenes.py`), read from `manual_dir` (the folder holding Training/ and
  Validation/): lowres_wide PNG frames as stored, lowres_depth PNGs, poses in a floor-at-zero frame, oriented boxes
  with the taxonomy's class ids."""

  name = 'arkitscenes_3dod'
  MANUAL_DOWNLOAD_INSTRUCTIONS = f'Put ARKitScenes 3DOD in {arkitscenes.LAYOUT_HELP}'
  HOMEPAGE = 'https://github.com/apple/ARKitScenes'

  def _split_generators(self, dl_manager):
    root = arkitscenes.check_root(dl_manager.manual_dir)
    videos = arkitscenes.list_videos(root)
    self.info.metadata['source'] = root
    self.info.metadata['source_fingerprint'] = arkitscenes.source_fingerprint(root)
    self.info.metadata['scenes'] = {}
    return {split: self._generate_videos(split, items) for split, items in videos.items()}

  def _generate_videos(self, split: str, items):
    scenes = self.info.metadata['scenes'].setdefault(split, [])
    yield from _examples((arkitscenes.read_video(folder, video_id) for video_id, folder in items), scenes)


def _examples(records, scenes: list):
  """TFDS examples of scene records, in order, each listed in `scenes` (the split's metadata, filled while
  generating: metadata is written after every split, and scene order = example order)."""
  for index, record in enumerate(records):
    scenes.append({'scene_id': record.scene_id, 'num_frames': len(record.frames),
                   'box_nyu40_ids': [int(n) for n in record.box_nyu40_ids]})
    yield f'{index:06d}', {
        'scene_id': record.scene_id, 'frame_names': record.frame_names, 'frames': record.frames,
        'depth': record.depth, 'cam2world': record.cam2world, 'intrinsics': record.intrinsics,
        'boxes': record.boxes, 'box_nyu40_ids': record.box_nyu40_ids, 'box_yaws': record.box_yaws}


def synthetic_config_name(data_config) -> str:
  """The builder config name of the synthetic rooms: the generator settings, spelled out."""
  s = synthetic.generator_settings(data_config)
  height, width = s['render_size']
  return (f'v{s["version"]}_n{s["num_train_scenes"]}-{s["num_val_scenes"]}_f{s["frames_per_scene"]}_'
          f'{height}x{width}_o{s["min_objects"]}-{s["max_objects"]}_s{s["seed"]}' + ('_yaw' if s.get('oriented') else ''))


def _config_name(data_config) -> str:
  if data_config.name == 'synthetic_rooms':
    return synthetic_config_name(data_config)
  if data_config.name in ('scannet_multiview', 'arkitscenes_3dod'):
    return 'default'
  raise errors.ConfigError(f'config.data.name is {data_config.name!r}; known datasets: {", ".join(NAMES)}.')


def dataset_dir(data_config) -> str:
  """The folder of the prepared dataset: <data_dir>/<name>/<config>/<version>."""
  data_dir = os.path.abspath(os.path.expanduser(str(data_config.data_dir)))
  return os.path.join(data_dir, data_config.name, _config_name(data_config), DATASET_VERSION)


def is_prepared(path: str) -> bool:
  return os.path.exists(os.path.join(path, 'dataset_info.json'))


_HELD_LOCKS: set[str] = set()


@contextlib.contextmanager
def _preparation_lock(data_dir: str, name: str, wait: bool = True):
  """One preparation at a time per <data_dir>/<name> (an exclusive flock, re-entrant within a process), with the
  leftovers of killed preparations removed once it is held. Yields whether it is held: always when `wait`;
  without `wait`, False at once when another process holds it."""
  folder = os.path.join(os.path.abspath(os.path.expanduser(str(data_dir))), name)
  if folder in _HELD_LOCKS:
    yield True
    return
  files.ensure_writable_dir(folder, 'The dataset folder', 'choose another --data_dir (config.data.data_dir).')
  with open(os.path.join(folder, '.prepare.lock'), 'a') as lock:
    try:
      fcntl.flock(lock, fcntl.LOCK_EX if wait else fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
      yield False
      return
    _HELD_LOCKS.add(folder)
    try:
      _remove_leftovers(folder)
      yield True
    finally:
      _HELD_LOCKS.discard(folder)
      fcntl.flock(lock, fcntl.LOCK_UN)


def _remove_leftovers_if_idle(data_dir: str, name: str) -> None:
  """`_remove_leftovers` when no preparation of <data_dir>/<name> runs now (the lock is free); nothing when one
  runs, when the folder was never prepared here (no lock file) or cannot be written (a shared read-only copy)."""
  folder = os.path.join(os.path.abspath(os.path.expanduser(str(data_dir))), name)
  if (folder in _HELD_LOCKS or not os.path.exists(os.path.join(folder, '.prepare.lock'))
      or not os.access(folder, os.W_OK)):
    return
  with _preparation_lock(data_dir, name, wait=False):
    pass


def _remove_leftovers(folder: str) -> None:
  """Under the preparation lock: TFDS `incomplete.*` folders of killed preparations are removed; a dataset set
  aside by a killed `--overwrite` rebuild is put back when nothing replaced it, else removed."""
  for config_dir in sorted(glob.glob(os.path.join(folder, '*', ''))):
    for leftover in sorted(glob.glob(os.path.join(config_dir, 'incomplete.*'))):
      shutil.rmtree(leftover, ignore_errors=True)
      log.warning('Removed %s, left by an interrupted preparation.', leftover)
    for aside in sorted(glob.glob(os.path.join(config_dir, '*.replaced-*'))):
      original = aside.rsplit('.replaced-', 1)[0]
      if os.path.exists(original):
        shutil.rmtree(aside, ignore_errors=True)
        log.warning('Removed %s, the dataset an interrupted --overwrite had replaced.', aside)
      else:
        os.rename(aside, original)
        log.warning('Put back %s: the --overwrite that replaced it was interrupted.', original)


def _prepare(builder_class, config_name: str, source_root: str, data_dir: str) -> str:
  known = {c.name for c in builder_class.BUILDER_CONFIGS}
  config = config_name if config_name in known else tfds.core.BuilderConfig(name=config_name)
  root = os.path.abspath(os.path.expanduser(data_dir))
  # The folders TFDS makes before it reads the source: removed again when the preparation fails, unless they were
  # there before (TFDS's own temporary folder goes with it, and a dataset found complete is never touched).
  skeleton = [os.path.join(root, builder_class.name, config_name), os.path.join(root, builder_class.name, '.config'),
              os.path.join(root, 'downloads')]
  with _preparation_lock(data_dir, builder_class.name):
    existed = {path for path in skeleton if os.path.exists(path)}
    try:
      builder = builder_class(data_dir=root, config=config, file_format='array_record')
      builder.download_and_prepare(download_config=tfds.download.DownloadConfig(manual_dir=source_root))
    except BaseException:
      for path in skeleton:
        if path in existed or (path.endswith('downloads') and any(names for _, _, names in os.walk(path))):
          continue                   # there before, or TFDS downloads (none for these builders) in it
        shutil.rmtree(path, ignore_errors=True)
      raise
    return str(builder.data_dir)


class PreparedDatasetMismatch(errors.UserError, ValueError):
  """The data_dir holds a prepared dataset of another source (or of the same source before it changed)."""


def prepare_scannet(src: str, data_dir: str, *, overwrite: bool = False) -> str:
  """Prepares `scannet_multiview` from a ScanNet posed-images folder; returns the dataset folder.

  A dataset already prepared there from the same, unchanged source (`scannet.source_fingerprint`) is reused. One
  from another source, or from this one before its files changed, is rebuilt with `overwrite` (the new one is
  written first; the old one is removed only once it is complete) and refused without.
  """
  root = scannet.check_root(src)
  scannet.check_splits(root)         # before anything is written under data_dir
  return _prepare_from_source(ScannetMultiview, root, data_dir, overwrite, scannet.source_fingerprint)


def prepare_arkitscenes(src: str, data_dir: str, *, overwrite: bool = False) -> str:
  """Prepares `arkitscenes_3dod` from an ARKitScenes 3DOD folder (`data/arkitscenes.py`); returns the dataset
  folder. Reuse, refusal and `overwrite` as `prepare_scannet`."""
  root = arkitscenes.check_root(src)
  arkitscenes.list_videos(root)      # before anything is written under data_dir
  return _prepare_from_source(ArkitScenes3dod, root, data_dir, overwrite, arkitscenes.source_fingerprint)


def _prepare_from_source(builder_class, root: str, data_dir: str, overwrite: bool, fingerprint_fn) -> str:
  path = os.path.join(os.path.abspath(os.path.expanduser(data_dir)), builder_class.name, 'default', DATASET_VERSION)
  with _preparation_lock(data_dir, builder_class.name):
    return _prepare_locked(builder_class, root, path, data_dir, overwrite, fingerprint_fn)


def _prepare_locked(builder_class, root: str, path: str, data_dir: str, overwrite: bool, fingerprint_fn) -> str:
  if not is_prepared(path):
    return _prepare(builder_class, 'default', root, data_dir)
  metadata = dict(tfds.builder_from_directory(path).info.metadata or {})
  fingerprint = fingerprint_fn(root)
  old_source, old_fingerprint = metadata.get('source'), metadata.get('source_fingerprint')
  if old_source == root and old_fingerprint == fingerprint:
    log.info('%s is prepared from %s, which has not changed: reusing it.', path, root)
    return path
  if old_fingerprint is None:
    what = f'prepared from {old_source} by a version that recorded no fingerprint of its source'
  elif old_source != root:
    what = f'prepared from another source, {old_source}'
  else:
    what = (f'prepared from {root} when it had {old_fingerprint["files"]} files of {old_fingerprint["bytes"]} '
            f'bytes; it now has {fingerprint["files"]} of {fingerprint["bytes"]} (or the same count with other '
            'sizes or times)')
  if not overwrite:
    raise PreparedDatasetMismatch(
        f'{path} holds a dataset {what}. Pass --overwrite to prepare it again from {root}, or another --data_dir.')
  aside = f'{path}.replaced-{os.getpid()}'
  os.rename(path, aside)
  try:
    prepared = _prepare(builder_class, 'default', root, data_dir)
  except BaseException:
    shutil.rmtree(path, ignore_errors=True)
    os.rename(aside, path)
    raise
  shutil.rmtree(aside)
  log.warning('%s: replaced the dataset %s.', path, what)
  return prepared


def prepare_synthetic(data_config, *, progress: bool = True) -> str:
  """Generates the synthetic rooms into config.data.root if needed, then prepares them; returns the folder."""
  with _preparation_lock(str(data_config.data_dir), data_config.name):
    root = synthetic.ensure_dataset(data_config, progress=progress)
    return _prepare(SyntheticRooms, synthetic_config_name(data_config), root, str(data_config.data_dir))


def ensure_prepared(data_config, *, progress: bool = True) -> str:
  """The prepared dataset folder of `config.data`; the synthetic rooms are generated and prepared on first use.

  A missing ScanNet preparation raises FileNotFoundError with the command that prepares it.
  """
  path = dataset_dir(data_config)
  if is_prepared(path):
    _remove_leftovers_if_idle(str(data_config.data_dir), data_config.name)
    if data_config.name == 'synthetic_rooms' and str(data_config.root):
      synthetic.remove_dead_writers_leftovers(os.path.abspath(os.path.expanduser(str(data_config.root))))
    return path
  if data_config.name == 'synthetic_rooms':
    # Several processes of one run may get here at once: the first prepares, the others wait and reuse it.
    with _preparation_lock(str(data_config.data_dir), data_config.name):
      return path if is_prepared(path) else prepare_synthetic(data_config, progress=progress)
  command, default_src, layout = {
      'arkitscenes_3dod': ('arkitscenes', '<download_dir>/3dod', arkitscenes.LAYOUT_HELP),
  }.get(data_config.name, ('scannet', '<folder in the ScanNet posed-images layout>', scannet.LAYOUT_HELP))
  raise errors.MissingInputError(
      f'No prepared {data_config.name} dataset in {path}. Prepare it once with\n'
      f'  python -m nerfdet_jax.data.prepare {command} --src={str(data_config.root) or default_src} '
      f'--data_dir={data_config.data_dir}\nwhere the source folder is in {layout}')


def load_metadata(path: str) -> dict:
  """The metadata of a prepared dataset folder: {'scenes': {split: [{scene_id, num_frames, box_nyu40_ids}]}}."""
  builder = tfds.builder_from_directory(path)
  metadata = dict(builder.info.metadata or {})
  if 'scenes' not in metadata:
    raise errors.InputError(f'{path} was not prepared by nerfdet_jax.data.builders (no scene list in its metadata); '
                            'delete it and prepare it again.')
  return metadata
