"""The grain pipeline on the tiny synthetic rooms: the batch contract checked against the files on disk, determinism,
iterator restore (in-process and with worker processes), evaluation padding and
sharding, and the error paths."""

import json
import logging
import os
import pathlib
import shutil
import socket
import subprocess
import sys
import tempfile
import textwrap

import cv2
import numpy as np
import pytest

from nerfdet_jax import config_utils
from nerfdet_jax import geometry
from nerfdet_jax.data import builders
from nerfdet_jax.data import pipeline
from nerfdet_jax.data import transforms

REPO = config_utils.REPO_ROOT


def _config(root, data_dir, **data):
  config = config_utils.load_config('configs/synthetic.py:tiny')
  config.unlock()
  config.data.root = str(root)
  config.data.data_dir = str(data_dir)
  config.lock()
  for key, value in data.items():
    setattr(config.data, key, value)
  return config


@pytest.fixture(scope='module')
def dirs(tmp_path_factory):
  base = tmp_path_factory.mktemp('pipeline')
  config = _config(base / 'rooms', base / 'tfds')
  builders.ensure_prepared(config.data, progress=False)
  return base / 'rooms', base / 'tfds'


def _loader(config, split='train', train=True, **kwargs):
  kwargs.setdefault('batch_size', 2)
  kwargs.setdefault('process_index', 0)
  kwargs.setdefault('process_count', 1)
  return pipeline.make_loader(config, split, train=train, **kwargs)


def _take(loader, count):
  return [next(loader) for _ in range(count)]


def _assert_batches_equal(first, second):
  assert len(first) == len(second)
  for a, b in zip(first, second):
    assert a.keys() == b.keys()
    for key in a:
      np.testing.assert_array_equal(a[key], b[key], err_msg=key)


def _frame_of(world2cam, scene_dir, num_frames):
  """The frame whose pose file inverts to world2cam."""
  poses = [np.loadtxt(os.path.join(scene_dir, f'{i:05d}.txt')) for i in range(num_frames)]
  errors = [np.abs(np.linalg.inv(p) - world2cam).max() for p in poses]
  assert min(errors) < 1e-5
  return int(np.argmin(errors)), poses[int(np.argmin(errors))]


def test_batch_contract_matches_the_files(dirs):
  root, data_dir = dirs
  config = _config(root, data_dir)
  batch = next(_loader(config))
  s, v, vt, h, w, b = 2, 4, 1, 48, 64, 12
  expected = {'images': ((s, v, h, w, 3), np.uint8), 'intrinsics': ((s, v, 3, 3), np.float32),
              'world2cam': ((s, v, 4, 4), np.float32), 'target_images': ((s, vt, h, w, 3), np.uint8),
              'target_intrinsics': ((s, vt, 3, 3), np.float32), 'target_world2cam': ((s, vt, 4, 4), np.float32),
              'target_depth': ((s, vt, h, w), np.float32), 'origin': ((s, 3), np.float32),
              'boxes': ((s, b, 6), np.float32), 'labels': ((s, b), np.int32), 'box_mask': ((s, b), np.bool_),
              'scene_valid': ((s,), np.bool_)}
  assert set(batch) == set(expected) | {'scene_id'}
  for key, (shape, dtype) in expected.items():
    assert batch[key].shape == shape and batch[key].dtype == dtype, key
  assert batch['scene_id'].dtype.kind == 'U' and batch['scene_valid'].all()
  # Training shift: N(0, 0.7) in x and y, none in z.
  assert np.all(batch['origin'][:, 2] == np.float32(0.5)) and np.all(batch['origin'][:, :2] != 0)

  file_k = np.loadtxt(os.path.join(root, 'posed_images', 'train_0000', 'intrinsic.txt'))[:3, :3]
  for i, scene in enumerate(batch['scene_id']):
    scene_dir = os.path.join(root, 'posed_images', str(scene))
    bbox = np.load(os.path.join(root, 'scannet_instance_data', f'{scene}_aligned_bbox.npy'))
    mask = batch['box_mask'][i]
    assert mask.sum() == len(bbox) and mask[:len(bbox)].all()
    np.testing.assert_allclose(batch['boxes'][i][mask], bbox[:, :6], rtol=1e-6)
    np.testing.assert_array_equal(batch['labels'][i][mask],
                                  [config.data.nyu40_ids.index(int(n)) for n in bbox[:, 6]])
    assert np.all(batch['labels'][i][~mask] == -1) and np.all(batch['boxes'][i][~mask] == 0)
    frames = []
    for view in range(v):
      frame, pose = _frame_of(batch['world2cam'][i, view], scene_dir, 8)
      frames.append(frame)
      np.testing.assert_allclose(batch['world2cam'][i, view], np.linalg.inv(pose).astype(np.float32), atol=1e-6)
      # 96 x 128 -> 48 x 64: intrinsics halved per axis; pixels = bilinear cv2 resize of the decoded jpg.
      np.testing.assert_allclose(batch['intrinsics'][i, view], np.asarray(
          geometry.scale_intrinsics(file_k, 0.5, 0.5)), rtol=1e-6)
      jpg = cv2.imread(os.path.join(scene_dir, f'{frame:05d}.jpg'))[..., ::-1]
      np.testing.assert_array_equal(batch['images'][i, view], cv2.resize(jpg, (64, 48),
                                                                         interpolation=cv2.INTER_LINEAR))
    target, _ = _frame_of(batch['target_world2cam'][i, 0], scene_dir, 8)
    assert len(set(frames)) == v and frames == sorted(frames) and target not in frames
    png = cv2.imread(os.path.join(scene_dir, f'{target:05d}.png'), cv2.IMREAD_UNCHANGED)
    np.testing.assert_allclose(batch['target_depth'][i, 0],
                               cv2.resize(png, (64, 48), interpolation=cv2.INTER_NEAREST) / 1000.0, rtol=1e-6)
  # Evaluation: no shift; depth zeros when not asked for.
  eval_batch = next(_loader(_config(root, data_dir, use_depth=False), 'validation', train=False))
  np.testing.assert_array_equal(eval_batch['origin'], [[0, 0, 0.5]] * 2)
  assert not eval_batch['target_depth'].any()


def test_same_seed_same_batches_and_restore(dirs):
  config = _config(*dirs)
  first = _take(_loader(config), 5)
  _assert_batches_equal(first, _take(_loader(config), 5))
  other = next(_loader(config, seed=7))
  assert not all(np.array_equal(other[k], first[0][k]) for k in ('origin', 'world2cam'))
  # 4 training scenes in batches of 2: 5 batches cross two epoch boundaries, each epoch a permutation.
  epochs = [sorted(str(s) for b in first[e * 2:e * 2 + 2] for s in b['scene_id']) for e in range(2)]
  assert epochs == [['train_0000', 'train_0001', 'train_0002', 'train_0003']] * 2
  loader = _loader(config)
  _take(loader, 3)
  state = loader.get_state()
  json.loads(state)                      # JSON bytes: what orbax / grain's checkpoint handler writes
  after = _take(loader, 2)
  restored = _loader(config)
  restored.set_state(state)
  _assert_batches_equal(after, _take(restored, 2))
  _assert_batches_equal(after, first[3:5])
  with pytest.raises(ValueError, match='does not fit this loader'):
    _loader(config, seed=9, num_epochs=1).set_state(state)


def test_evaluation_is_fixed_padded_and_sharded(dirs):
  config = _config(*dirs)
  one = list(_loader(config, 'validation', train=False, batch_size=1))
  again = list(_loader(config, 'validation', train=False, batch_size=1))
  _assert_batches_equal(one, again)
  assert [str(b['scene_id'][0]) for b in one] == ['val_0000', 'val_0001']
  # Batch of 3 over 2 scenes: the last slot repeats a scene, marked invalid; the views do not depend on batching.
  loader = _loader(config, 'validation', train=False, batch_size=3)
  padded = list(loader)
  assert len(loader) == 1 and len(padded) == 1
  np.testing.assert_array_equal(padded[0]['scene_valid'], [True, True, False])
  np.testing.assert_array_equal(padded[0]['images'][:2], np.concatenate([b['images'] for b in one]))
  np.testing.assert_array_equal(padded[0]['images'][2], one[0]['images'][0])
  # The views of a scene come from (eval_seed, scene id) only.
  reseeded = next(_loader(_config(*dirs, eval_seed=5), 'validation', train=False, batch_size=1))
  assert not np.array_equal(reseeded['world2cam'], one[0]['world2cam'])
  # Three processes, one scene each: everyone gets one full batch; each scene is valid exactly once overall.
  valid = []
  for process in range(3):
    batches = list(_loader(config, 'validation', train=False, batch_size=1, process_index=process, process_count=3))
    assert len(batches) == 1
    valid += [str(s) for b in batches for s, ok in zip(b['scene_id'], b['scene_valid']) if ok]
  assert sorted(valid) == ['val_0000', 'val_0001']
  assert pipeline.num_scenes(config, 'validation', train=False) == 2


def _with_boxless_scene(dirs, tmp_path):
  """A copy of the tiny rooms, prepared as ScanNet, in which train_0002 has no boxes."""
  root = tmp_path / 'copy'
  shutil.copytree(dirs[0], root)
  np.save(root / 'scannet_instance_data' / 'train_0002_aligned_bbox.npy', np.zeros((0, 7)))
  builders.prepare_scannet(str(root), str(tmp_path / 'tfds'))
  config = _config(root, tmp_path / 'tfds')
  config.data.name = 'scannet_multiview'
  return config


def test_preparing_leaves_nothing_in_the_temporary_directory(dirs, tmp_path, monkeypatch):
  # TFDS's builder of a dataset not prepared yet makes (and leaves) an empty folder for its public bucket's files.
  system_tmp = tmp_path / 'system_tmp'
  system_tmp.mkdir()
  monkeypatch.setattr(tempfile, 'tempdir', str(system_tmp))
  assert builders.is_prepared(builders.prepare_scannet(str(dirs[0]), str(tmp_path / 'tfds')))
  assert sorted(os.listdir(system_tmp)) == []


def test_boxless_scenes_and_process_sharding(dirs, tmp_path):
  config = _with_boxless_scene(dirs, tmp_path)
  assert pipeline.num_scenes(config, 'train', train=True) == 3
  assert pipeline.num_scenes(config, 'train', train=False) == 4
  trained = {str(s) for b in _take(_loader(config, batch_size=1), 12) for s in b['scene_id']}
  assert trained == {'train_0000', 'train_0001', 'train_0003'}
  evaluated = {str(b['scene_id'][0]): b for b in _loader(config, train=False, batch_size=1)}
  assert set(evaluated) == {'train_0000', 'train_0001', 'train_0002', 'train_0003'}
  assert not evaluated['train_0002']['box_mask'].any() and evaluated['train_0001']['box_mask'].any()
  # Two processes read alternate elements of ONE global order: interleaved, their batches are exactly those of a
  # single process (scene, views and origin shift), so the global batch does not depend on the process layout.
  single = _take(_loader(config, batch_size=1), 6)
  shards = [_take(_loader(config, batch_size=1, process_index=p, process_count=2), 3) for p in range(2)]
  interleaved = [shards[i % 2][i // 2] for i in range(6)]
  for a, b in zip(single, interleaved):
    assert a['scene_id'][0] == b['scene_id'][0]
    np.testing.assert_array_equal(a['images'], b['images'])
    np.testing.assert_array_equal(a['origin'], b['origin'])
  # Each epoch (3 elements) visits every scene with boxes once.
  order = [str(b['scene_id'][0]) for b in single]
  assert set(order[:3]) == set(order[3:]) == {'train_0000', 'train_0001', 'train_0003'}


def test_bad_frames_in_a_draw_are_redrawn(dirs, caplog):
  import tensorflow_datasets as tfds  # pylint: disable=import-outside-toplevel
  config = _config(*dirs)
  path = builders.dataset_dir(config.data)
  record = dict(tfds.builder_from_directory(path).as_data_source('train')[0])
  record['frames'] = list(record['frames'])
  record['frames'][2] = b'\xff\xd8 not a jpeg \xff\xd9'
  options = transforms.scene_options(config, train=True)
  caplog.set_level(logging.WARNING)
  seen = set()
  for seed in range(6):
    example = transforms.make_scene_example(record, options, np.random.default_rng(seed))
    for w in list(example['world2cam']) + list(example['target_world2cam']):
      seen.add(int(np.argmin([np.abs(np.linalg.inv(c) - w).max() for c in record['cam2world']])))
  assert 2 not in seen and len(seen) >= 6
  assert any('do not decode' in r.getMessage() for r in caplog.records)
  # Too few usable frames: sampled with replacement, and said once per scene.
  caplog.clear()
  few = dict(record, frames=record['frames'][3:6], depth=record['depth'][3:6], cam2world=record['cam2world'][3:6],
             scene_id=b'few_frames_scene')
  for seed in range(3):
    example = transforms.make_scene_example(few, options, np.random.default_rng(seed))
    assert example['images'].shape[0] == 4
  assert sum('few_frames_scene' in r.getMessage() and 'with replacement' in r.getMessage()
             for r in caplog.records) == 1


def test_config_error_paths(dirs, tmp_path):
  root, data_dir = dirs
  with pytest.raises(ValueError, match=r'train_0000 \(\d+ boxes\).*max_boxes = 2'):
    _loader(_config(root, data_dir, max_boxes=2))
  with pytest.raises(ValueError, match='fewer than 9 usable frames'):
    _loader(_config(root, data_dir, train_n_images=12, train_target_views=8))
  with pytest.raises(ValueError, match='train_n_images \\(3\\) must exceed'):
    _loader(_config(root, data_dir, train_n_images=3, train_target_views=3))
  with pytest.raises(ValueError, match="no 'test' split"):
    _loader(_config(root, data_dir), 'test', train=False)
  assert 'tensorflow' not in sys.modules


_WORKER_SCRIPT = textwrap.dedent('''
    import json, sys
    import numpy as np
    from nerfdet_jax import config_utils
    from nerfdet_jax.data import pipeline

    def batches(loader, count):
      return [{k: v.tolist() for k, v in next(loader).items() if k in ('scene_id', 'origin', 'world2cam')}
              for _ in range(count)]

    if __name__ == '__main__':
      config = config_utils.load_config('configs/synthetic.py:tiny')
      config.unlock()
      config.data.root, config.data.data_dir = sys.argv[1], sys.argv[2]
      config.runtime.worker_count = 2
      config.lock()
      make = lambda: pipeline.make_loader(config, 'train', train=True, batch_size=2, process_index=0,
                                          process_count=1)
      loader = make()
      first = batches(loader, 3)
      state = loader.get_state()
      after = batches(loader, 2)
      restored = make()
      restored.set_state(state)
      evaluation = [b['scene_valid'].tolist() for b in pipeline.make_loader(
          config, 'validation', train=False, batch_size=1, process_index=0, process_count=1)]
      print(json.dumps({'first': first, 'after': after, 'restored': batches(restored, 2),
                        'evaluation': evaluation, 'tensorflow': 'tensorflow' in sys.modules}))
''')


def test_worker_processes_restore_the_same_position(dirs, tmp_path):
  script = tmp_path / 'workers.py'
  script.write_text(_WORKER_SCRIPT)
  env = dict(os.environ, PYTHONPATH=REPO, JAX_PLATFORMS='cpu')
  result = subprocess.run([sys.executable, str(script), str(dirs[0]), str(dirs[1])], cwd=REPO, env=env,
                          capture_output=True, text=True, timeout=240)
  assert result.returncode == 0, result.stderr[-3000:]
  out = json.loads(result.stdout.strip().splitlines()[-1])
  assert out['after'] == out['restored']
  scenes = [s for b in out['first'] + out['after'] for s in b['scene_id']]
  assert set(scenes) == {'train_0000', 'train_0001', 'train_0002', 'train_0003'}
  # Evaluation with 2 workers: 2 scenes padded to a whole batch per worker, nothing invalid left over.
  assert sorted(v for b in out['evaluation'] for v in b) == [True, True]
  assert out['tensorflow'] is False


def test_inspect_prepare_and_benchmark_commands(dirs, tmp_path):
  env = dict(os.environ, PYTHONPATH=REPO, JAX_PLATFORMS='cpu')
  overrides = [f'--config.data.root={dirs[0]}', f'--config.data.data_dir={dirs[1]}']
  run = lambda *args: subprocess.run([sys.executable, *args], cwd=REPO, env=env, capture_output=True, text=True,
                                     timeout=240)
  prepared = run('-m', 'nerfdet_jax.data.prepare', 'synthetic', '--config=configs/synthetic.py:tiny', *overrides)
  assert prepared.returncode == 0, prepared.stderr[-2000:]
  assert builders.dataset_dir(_config(*dirs).data) in prepared.stdout
  usage = run('-m', 'nerfdet_jax.data.prepare', 'scannet')
  assert usage.returncode != 0 and '--src' in usage.stderr
  out = tmp_path / 'views'
  shown = run('-m', 'nerfdet_jax.data.overview', '--config=configs/synthetic.py:tiny', *overrides, f'--out={out}',
              '--scenes=1', '--views=2')
  assert shown.returncode == 0, shown.stderr[-2000:]
  summary = json.loads(shown.stdout[:shown.stdout.index('\nwrote ')])
  assert summary['splits']['train']['scenes'] == 4 and summary['splits']['validation']['frames'] == 16
  boxes = sum(len(np.load(os.path.join(dirs[0], 'scannet_instance_data', f'train_{i:04d}_aligned_bbox.npy')))
              for i in range(4))
  assert sum(summary['splits']['train']['boxes_per_class'].values()) == boxes
  assert sorted(os.listdir(out)) == ['val_0000_source_0.png', 'val_0000_source_1.png', 'val_0000_target_0.png']
  image = cv2.imread(str(out / 'val_0000_source_0.png'))
  assert image.shape == (240, 320, 3)
  timed = run('benchmarks/data_throughput.py', '--config=configs/synthetic.py:tiny', *overrides, '--workers=0',
              '--batches=2', '--modes=train')
  assert timed.returncode == 0, timed.stderr[-2000:]
  record = json.loads(timed.stdout.strip().splitlines()[-1])
  assert record['benchmark'] == 'data_throughput' and record['scenes_per_second'] > 0


def test_concurrent_first_use_prepares_once(tmp_path):
  # Two processes of one run reach the missing synthetic dataset together: both get it, neither breaks it.
  code = textwrap.dedent('''
      import sys
      from nerfdet_jax import config_utils
      from nerfdet_jax.data import builders, pipeline
      config = config_utils.load_config('configs/synthetic.py:tiny')
      config.unlock()
      config.data.root, config.data.data_dir = sys.argv[1], sys.argv[2]
      config.lock()
      path = builders.ensure_prepared(config.data, progress=False)
      batch = next(pipeline.make_loader(config, 'train', train=True, batch_size=2, process_index=int(sys.argv[3]),
                                        process_count=2))
      print(path, sorted(batch['scene_id'].tolist()))
  ''')
  env = dict(os.environ, PYTHONPATH=REPO, JAX_PLATFORMS='cpu')
  args = [str(tmp_path / 'rooms'), str(tmp_path / 'tfds')]
  procs = [subprocess.Popen([sys.executable, '-c', code, *args, str(p)], cwd=REPO, env=env, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True) for p in range(2)]
  outputs = [p.communicate(timeout=240) for p in procs]
  for proc, (out, err) in zip(procs, outputs):
    assert proc.returncode == 0, err[-3000:]
  paths = {out.strip().splitlines()[-1].split()[0] for out, _ in outputs}
  assert len(paths) == 1 and builders.is_prepared(paths.pop())
  folders = [f for f in os.listdir(tmp_path / 'tfds' / 'synthetic_rooms') if not f.startswith('.')]
  assert folders == ['v1_n4-2_f8_96x128_o3-10_s0']
  assert os.listdir(tmp_path / 'tfds' / 'synthetic_rooms' / folders[0]) == ['1.0.0']   # no incomplete.* left


def test_frames_that_do_not_resize_to_the_original_image_hw_are_refused(dirs):
  import tensorflow_datasets as tfds  # pylint: disable=import-outside-toplevel
  config = _config(*dirs)
  record = dict(tfds.builder_from_directory(builders.dataset_dir(config.data)).as_data_source('train')[0])
  height, width = config.data.image_size
  with config.unlocked():
    config.model.original.image_hw = (height, width)           # what the tiny rooms' frames resize to
  transforms.make_scene_example(record, transforms.scene_options(config, train=False), np.random.default_rng(0))
  with config.unlocked():
    config.model.original.image_hw = (height - 1, width)
  with pytest.raises(ValueError, match=r'resizes to .* but config.model.original.image_hw is .*set '
                     r'--config.model.original.image_hw=' + f'{height},{width}'):
    transforms.make_scene_example(record, transforms.scene_options(config, train=False), np.random.default_rng(0))


def test_leftovers_of_killed_writers_are_removed_on_the_next_use(dirs, caplog):
  rooms, tfds_dir = dirs
  config = _config(rooms, tfds_dir)
  host = socket.gethostname()
  dead_pid = 2 ** 22 + 12345            # above the default pid_max: no process has it
  incomplete = rooms / '.incomplete'
  dead, alive, elsewhere = (incomplete / f'train_0000.{host}.{dead_pid}.0123abcd',
                            incomplete / f'train_0001.{host}.{os.getpid()}.0123abcd',
                            incomplete / f'train_0002.other-host.{dead_pid}.0123abcd')
  for folder in (dead, alive, elsewhere):
    (folder / 'frames').mkdir(parents=True)
  dataset = pathlib.Path(builders.dataset_dir(config.data))
  tfds_leftover = dataset.parent / f'incomplete.ABC123_{dataset.name}'
  (tfds_leftover / 'synthetic_rooms-train.array_record-00000-of-00001').mkdir(parents=True)
  caplog.set_level(logging.WARNING)
  assert builders.ensure_prepared(config.data, progress=False) == str(dataset)
  assert not dead.exists() and alive.exists() and elsewhere.exists()     # only a writer known to be gone
  assert not tfds_leftover.exists() and builders.is_prepared(str(dataset))
  messages = ' '.join(r.getMessage() for r in caplog.records)
  assert 'half-written scene folder' in messages and f'incomplete.ABC123_{dataset.name}' in messages
  shutil.rmtree(incomplete)


def test_closing_a_loader_stops_its_workers_and_a_new_pass_starts_over(dirs):
  """An evaluation that stops early (max_scenes) closes its loader: the grain worker processes end at once
  (their prefetched batches' shared memory freed with them), and iterating again starts from the first batch."""
  import multiprocessing  # pylint: disable=import-outside-toplevel
  config = _config(*dirs)
  with config.unlocked():
    config.runtime.worker_count = 1
  before = set(multiprocessing.active_children())
  loader = _loader(config, 'validation', train=False, batch_size=1)
  first = next(loader)
  assert set(multiprocessing.active_children()) - before          # a worker runs
  with loader:
    pass
  assert not set(multiprocessing.active_children()) - before      # and has ended
  again = next(loader)
  assert again['scene_id'][0] == first['scene_id'][0]
  np.testing.assert_array_equal(again['images'], first['images'])
  loader.close()
  loader.close()                                                  # idempotent
