"""train.py and eval.py through the command line, as a user runs them, on the tiny synthetic config: a run, its
checkpoints, resumption (also after SIGKILL, bitwise), refusal of an incompatible config, evaluation files, and
2 processes (gloo) against 1 process with 2 devices."""

import json
import os
import shutil
import signal
import socket
import subprocess
import sys
import time

import jax
import numpy as np
import pytest

from nerfdet_jax import checkpoint as ckpt_lib
from nerfdet_jax import config_utils
from tests import helpers

REPO = config_utils.REPO_ROOT
pytestmark = pytest.mark.slow


@pytest.fixture(scope='module')
def data_flags(tmp_path_factory):
  base = tmp_path_factory.mktemp('cli_data')
  return [f'--config.data.root={base / "rooms"}', f'--config.data.data_dir={base / "tfds"}']


def _env(devices: int = 2, **extra) -> dict:
  return helpers.subprocess_env(devices, PYTHONUNBUFFERED='1', **extra)


def _train(workdir, data_flags, *flags, env=None, check=True):
  cmd = [sys.executable, os.path.join(REPO, 'train.py'), '--config=configs/synthetic.py:tiny',
         f'--workdir={workdir}', *data_flags, *flags]
  result = subprocess.run(cmd, cwd=REPO, env=env or _env(), capture_output=True, text=True, timeout=900)
  if check and result.returncode != 0:
    raise AssertionError(f'train.py failed ({result.returncode}):\n{result.stderr[-4000:]}')
  return result


def _params(workdir, step):
  restored = ckpt_lib.restore_variables(os.path.join(workdir, 'checkpoints', str(step), 'state'))
  assert restored['step'] == step
  return restored


def _assert_trees_equal(a, b, exact=True, **tol):
  leaves_a, leaves_b = jax.tree.leaves(a), jax.tree.leaves(b)
  assert len(leaves_a) == len(leaves_b) > 0
  for x, y in zip(leaves_a, leaves_b):
    if exact:
      np.testing.assert_array_equal(np.asarray(x), np.asarray(y))
    else:
      np.testing.assert_allclose(np.asarray(x), np.asarray(y), **tol)


RESUME_FLAGS = ('--config.runtime.checkpoint_every=2', '--config.runtime.log_every=2')


@pytest.fixture(scope='module')
def resumed_run(tmp_path_factory, data_flags):
  """A run stopped cleanly after 3 steps (evaluating at its end), then resumed by the same command with 6 steps
  (without the final evaluation, which eval.py then runs). Also returns the parameters and the loss of its step 2,
  the one-process reference of the two-process test (the checkpoint of step 2 is gone once the run has resumed)."""
  workdir = tmp_path_factory.mktemp('cli_run') / 'run'
  # The lock file of a run that was killed (no process holds it): stale, so the run takes it over.
  workdir.mkdir()
  (workdir / ckpt_lib.LOCK_FILE).write_text('host elsewhere, pid 999999, since 2026-01-01 00:00:00\n')
  first = _train(workdir, data_flags, '--config.train.num_steps=3', *RESUME_FLAGS)
  listing = sorted(os.listdir(workdir / 'checkpoints'), key=int)
  step2 = dict(_params(workdir, 2), losses=_logged_losses(workdir))
  second = _train(workdir, data_flags, '--config.train.num_steps=6', '--config.train.eval_at_end=False',
                  *RESUME_FLAGS)
  return workdir, first, second, listing, step2


def _logged_losses(workdir, last_step=2) -> list[float]:
  lines = [json.loads(l) for l in (workdir / 'metrics.jsonl').read_text().splitlines()]
  return [l['train/total'] for l in lines if 'train/total' in l and l['step'] <= last_step]


def test_train_resume_refuse_and_evaluate(resumed_run, data_flags, tmp_path):
  workdir, first, second, listing, _ = resumed_run
  assert listing == ['2', '3'] and 'Resumed' not in first.stderr
  assert 'a lock of a run that has ended (host elsewhere, pid 999999' in first.stderr
  assert (workdir / ckpt_lib.LOCK_FILE).read_text() == ''             # released at the end
  saved = json.loads((workdir / 'config.json').read_text())
  assert saved['data']['name'] == 'synthetic_rooms' and saved['train']['num_steps'] == 6
  assert any(name.startswith('events.out.tfevents.') for name in os.listdir(workdir))
  assert (workdir / 'best').is_dir() and (workdir / 'eval' / '3' / 'results.json').exists()

  # The same command with more steps resumed from step 3 and went on to 6, logging every second step.
  assert 'Resumed from' in second.stderr and str(workdir / 'checkpoints' / '3') in second.stderr
  assert sorted(os.listdir(workdir / 'checkpoints'), key=int)[-1] == '6'
  lines = [json.loads(l) for l in (workdir / 'metrics.jsonl').read_text().splitlines()]
  train_lines = [l for l in lines if 'train/total' in l]
  assert [l['step'] for l in train_lines] == [2, 3, 4, 6]
  assert all(np.isfinite(l['train/total']) for l in train_lines)

  # A different model or recipe is refused, naming the fields.
  refused = _train(workdir, data_flags, '--config.train.num_steps=7', '--config.optim.lr=0.5',
                   '--config.model.neck_channels=8', check=False)
  assert refused.returncode != 0
  assert 'optim.lr' in refused.stderr and 'model.neck_channels' in refused.stderr
  # A mistyped override fails before anything runs.
  typo = _train(tmp_path / 'typo', data_flags, '--config.optim.learning_rate=0.1', check=False)
  assert typo.returncode != 0 and 'learning_rate' in typo.stderr and not (tmp_path / 'typo').exists()

  # eval.py on the workdir: its own config, the latest checkpoint.
  result = subprocess.run([sys.executable, os.path.join(REPO, 'eval.py'), f'--ckpt={workdir}'], cwd=REPO,
                          env=_env(), capture_output=True, text=True, timeout=600)
  assert result.returncode == 0, result.stderr[-4000:]
  assert 'Overall' in result.stdout and 'AP_0.25' in result.stdout
  out = workdir / 'eval' / '6'           # the folder of step 6's evaluations (training's own would write there too)
  results = json.loads((out / 'results.json').read_text())
  for key in ('mAP_0.25', 'mAP_0.50', 'mAR_0.25', 'mAR_0.50', 'table_AP_0.25', 'chair_rec_0.50'):
    assert key in results, key
  assert results['num_scenes'] == 2 and results['step'] == 6
  config = json.loads((workdir / 'config.json').read_text())
  record = results['provenance']
  assert record['checkpoint'] == str(workdir / 'checkpoints' / '6') and record['step'] == 6
  assert (record['split'], record['num_scenes'], record['max_scenes']) == ('validation', 2, -1)
  assert record['source_views'] == config['data']['eval_n_images'] - config['data']['eval_target_views']
  assert record['eval_seed'] == config['data']['eval_seed'] and len(record['config_sha256']) == 64
  predictions = json.loads((out / 'predictions.json').read_text())
  assert [p['scene_id'] for p in predictions] == ['val_0000', 'val_0001']
  for p in predictions:
    assert len(p['boxes']) == len(p['scores']) == len(p['labels']) == len(p['classes'])
    assert all(len(b) == 6 for b in p['boxes']) and p['scores'] == sorted(p['scores'], reverse=True)
  # Evaluation views are seeded per scene: a second run gives the same numbers.
  again = subprocess.run([sys.executable, os.path.join(REPO, 'eval.py'), f'--ckpt={workdir}',
                          f'--out={tmp_path / "again"}'], cwd=REPO, env=_env(), capture_output=True, text=True,
                         timeout=600)
  assert again.returncode == 0, again.stderr[-4000:]
  assert json.loads((tmp_path / 'again' / 'results.json').read_text()) == results


def test_sigkill_and_restart_ends_bitwise_equal(resumed_run, tmp_path, data_flags):
  """Killed (SIGKILL) after its step-4 checkpoint and restarted, a run ends with the parameters of the run that
  was stopped cleanly at step 3 and resumed: bit for bit (same data order, same per-step rng)."""
  reference = _params(resumed_run[0], 6)
  killed = tmp_path / 'killed'
  # Parameters are compared, so neither process evaluates at the end (`train.eval_at_end`).
  flags = ('--config.train.num_steps=6', '--config.train.eval_at_end=False', *RESUME_FLAGS)
  cmd = [sys.executable, os.path.join(REPO, 'train.py'), '--config=configs/synthetic.py:tiny',
         f'--workdir={killed}', *data_flags, *flags]
  proc = subprocess.Popen(cmd, cwd=REPO, env=_env(), stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
  deadline = time.time() + 600
  while not (killed / 'checkpoints' / '4' / 'state').is_dir():
    assert proc.poll() is None, 'the run ended before its step-4 checkpoint'
    assert time.time() < deadline
    time.sleep(0.2)
  proc.send_signal(signal.SIGKILL)
  proc.wait()
  assert not (killed / 'checkpoints' / '6').exists()
  resumed = _train(killed, data_flags, *flags)
  assert 'Resumed from' in resumed.stderr
  final = _params(killed, 6)
  _assert_trees_equal(final['params'], reference['params'])
  _assert_trees_equal(final['batch_stats'], reference['batch_stats'])


def _free_port() -> int:
  with socket.socket() as s:
    s.bind(('127.0.0.1', 0))
    return s.getsockname()[1]


def test_two_processes_match_one_process_with_two_devices(resumed_run, tmp_path, data_flags):
  """2 processes x 1 device (gloo) end step 2 where 1 process with 2 devices does: the resumed run's first
  command (the same flags but its step count, which changes nothing up to step 2: the schedule follows epochs).
  No evaluation at the end (`train.eval_at_end`): parameters and losses are compared."""
  flags = ('--config.train.num_steps=2', '--config.train.eval_at_end=False', *RESUME_FLAGS)
  port = _free_port()
  procs = []
  for index in range(2):
    env = _env(devices=1, JAX_COORDINATOR_ADDRESS=f'127.0.0.1:{port}', JAX_NUM_PROCESSES='2',
               JAX_PROCESS_ID=str(index))
    cmd = [sys.executable, os.path.join(REPO, 'train.py'), '--config=configs/synthetic.py:tiny',
           f'--workdir={tmp_path / "two"}', *data_flags, *flags, '--config.runtime.cpu_devices=1']
    procs.append(subprocess.Popen(cmd, cwd=REPO, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                                  text=True))
  outputs = [p.communicate(timeout=900) for p in procs]
  for p, (_, err) in zip(procs, outputs):
    assert p.returncode == 0, err[-4000:]
  one, two = resumed_run[4], _params(tmp_path / 'two', 2)
  # Gloo's all-reduce sums in another order than the in-process one. Adam's first steps move every parameter by
  # ~lr * sign(gradient), so that rounding flips a few near-zero gradients: those entries differ by up to ~lr.
  # Measured: ~0.3% of the entries differ by more than 1e-5; other data or a missing average moves most of them.
  diffs = np.concatenate([np.abs(np.asarray(a) - np.asarray(b)).ravel()
                          for a, b in zip(jax.tree.leaves(one['params']), jax.tree.leaves(two['params']))])
  assert np.mean(diffs > 1e-5) < 0.01 and diffs.max() <= 2 * 2 * 1e-3
  _assert_trees_equal(two['batch_stats'], one['batch_stats'], exact=False, rtol=1e-4, atol=1e-5)
  # Both processes saved their data-iterator position; only process 0 wrote logs.
  data_dir = tmp_path / 'two' / 'checkpoints' / '2' / 'data'
  # (orbax may also leave its commit marker, commit_success.txt, beside them.)
  assert sorted(f for f in os.listdir(data_dir) if f.endswith('.json')) == ['process_0-of-2.json',
                                                                             'process_1-of-2.json']
  losses = _logged_losses(tmp_path / 'two')
  assert len(losses) == len(one['losses']) == 1               # step 2 (logged every second step)
  np.testing.assert_allclose(losses, one['losses'], rtol=1e-4)
  assert not (tmp_path / 'two' / 'eval').exists()
  assert not any('val/' in key for line in (tmp_path / 'two' / 'metrics.jsonl').read_text().splitlines()
                 for key in json.loads(line))


def _user_error(result) -> str:
  """The stderr of a command that stopped on a user error: exit status 2, one message, no traceback."""
  assert result.returncode == 2, (result.returncode, result.stderr[-3000:])
  assert 'Traceback' not in result.stderr, result.stderr[-3000:]
  return result.stderr


def test_one_training_per_workdir(data_flags, tmp_path):
  workdir = tmp_path / 'busy'
  with ckpt_lib.WorkdirLock(str(workdir)):
    stderr = _user_error(_train(workdir, data_flags, '--config.train.num_steps=1', check=False))
  assert 'is in use by another training' in stderr and f'pid {os.getpid()}' in stderr
  assert sorted(os.listdir(workdir)) == [ckpt_lib.LOCK_FILE]          # the refused run wrote nothing


def test_a_run_that_never_checkpointed_does_not_block_its_rerun(tmp_path):
  config = config_utils.load_config('configs/synthetic.py:tiny')
  ckpt_lib.write_config(str(tmp_path), config)                        # a run that failed before step 1
  other = config_utils.load_config('configs/synthetic.py:tiny', {'optim.lr': 0.5})
  ckpt_lib.check_resumable(str(tmp_path), other)                       # nothing to resume: allowed
  (tmp_path / 'checkpoints' / '2').mkdir(parents=True)
  with pytest.raises(ckpt_lib.IncompatibleCheckpointError, match='optim.lr'):
    ckpt_lib.check_resumable(str(tmp_path), other)


def test_a_corrupt_checkpoint_is_named_and_resuming_falls_back(resumed_run, tmp_path, monkeypatch):
  import shutil  # pylint: disable=import-outside-toplevel
  from nerfdet_jax import sharding  # pylint: disable=import-outside-toplevel
  from nerfdet_jax import train_lib  # pylint: disable=import-outside-toplevel
  from nerfdet_jax.data import pipeline  # pylint: disable=import-outside-toplevel
  workdir = tmp_path / 'run'
  shutil.copytree(resumed_run[0], workdir)
  steps = ckpt_lib.checkpoint_steps(str(workdir))
  newest = steps[-1]
  state_files = [p for p in (workdir / 'checkpoints' / str(newest) / 'state').rglob('*') if p.is_file()]
  biggest = max(state_files, key=lambda p: p.stat().st_size)
  biggest.write_bytes(biggest.read_bytes()[:biggest.stat().st_size // 2])          # truncated

  result = subprocess.run([sys.executable, os.path.join(REPO, 'eval.py'),
                           f'--ckpt={workdir / "checkpoints" / str(newest)}'], cwd=REPO, env=_env(),
                          capture_output=True, text=True, timeout=600)
  stderr = _user_error(result)
  assert f'checkpoints/{newest}/state cannot be restored' in stderr
  assert f'steps {", ".join(str(s) for s in steps[:-1])}' in stderr

  # Resuming restores the newest intact checkpoint, and moves the corrupt one out of the way.
  config = ckpt_lib.load_run_config(str(workdir))
  model = train_lib.create_model(config)
  spe = train_lib.steps_per_epoch(config, pipeline.num_scenes(config, 'train', train=True))
  tx = train_lib.make_optimizer(config, train_lib.init_variables(config, model, abstract=True)['params'], spe)
  mesh = sharding.make_mesh()
  checkpoints = ckpt_lib.RunCheckpoints(str(workdir), keep=config.runtime.keep_checkpoints)
  # With several processes, every one has given up on the step before process 0 moves it, and none lists the steps
  # again before the move is done: the order of the barriers and the move, recorded.
  events = []
  rename = os.rename
  monkeypatch.setattr(ckpt_lib, '_sync_processes', lambda name: events.append(name.rsplit(': ', 1)[-1]))
  monkeypatch.setattr(ckpt_lib.os, 'rename', lambda *a: (events.append('move'), rename(*a)))
  try:
    step, state = checkpoints.restore_latest_intact(train_lib.abstract_state(config, model, tx, mesh),
                                                    iter(pipeline.make_loader(config, 'train', train=True)))
  finally:
    checkpoints.close()
  assert step == steps[-2] and int(state.step) == steps[-2]
  assert events == ['read', 'move', 'moved']
  assert ckpt_lib.checkpoint_steps(str(workdir)) == steps[:-1]
  assert [name.split('.')[0] for name in os.listdir(workdir / 'corrupt_checkpoints')] == [str(newest)]


def test_user_errors_are_one_message_without_a_traceback(data_flags, tmp_path):
  # A misspelled override, a config file that does not exist, a variant that does not exist, a bad value.
  for flag, expected in (('--config.optim.learning_rat=1', 'learning_rat'), ('--config=configs/nope.py', 'nope.py'),
                         ('--config=configs/synthetic.py:tinny', "Unknown variant 'tinny'"),
                         ('--config.optim.lr=abc', "could not convert string to float: 'abc'")):
    result = subprocess.run([sys.executable, os.path.join(REPO, 'train.py'), flag, f'--workdir={tmp_path / "w"}'],
                            cwd=REPO, env=_env(), capture_output=True, text=True, timeout=600)
    stderr = _user_error(result)
    assert expected in stderr and 'Error: ' in stderr, (flag, stderr)
    assert not (tmp_path / 'w').exists()
  # A grid the 3D neck cannot halve twice: refused before the first step, naming the field.
  stderr = _user_error(_train(tmp_path / 'grid', data_flags, '--config.model.n_voxels=(18,16,8)', check=False))
  assert 'config.model.n_voxels' in stderr
  # eval.py on a folder that is not a run.
  result = subprocess.run([sys.executable, os.path.join(REPO, 'eval.py'), f'--ckpt={tmp_path / "nothing"}'],
                          cwd=REPO, env=_env(), capture_output=True, text=True, timeout=600)
  assert 'does not exist' in _user_error(result)
  # prepare scannet on a folder that is not a dataset.
  (tmp_path / 'not_a_dataset').mkdir()
  result = subprocess.run([sys.executable, '-m', 'nerfdet_jax.data.prepare', 'scannet',
                           f'--src={tmp_path / "not_a_dataset"}', f'--data_dir={tmp_path / "tfds"}'],
                          cwd=REPO, env=_env(), capture_output=True, text=True, timeout=600)
  assert 'posed_images' in _user_error(result) and not (tmp_path / 'tfds').exists()


def _prepare_scannet(src, data_dir):
  return subprocess.run([sys.executable, '-m', 'nerfdet_jax.data.prepare', 'scannet', f'--src={src}',
                         f'--data_dir={data_dir}'], cwd=REPO, env=_env(), capture_output=True, text=True, timeout=600)


def test_more_user_errors_name_the_file_or_field(data_flags, tmp_path, scannet_mini_root):
  """Split lists naming only absent scenes, an empty scene folder, a data_dir under a file, a run folder without a
  checkpoint, more targets than drawn views: one message each, and nothing half-written under data_dir."""
  absent = tmp_path / 'absent'
  shutil.copytree(scannet_mini_root, absent)
  (absent / 'meta_data' / 'scannetv2_train.txt').write_text('scene9999_00\n')
  stderr = _user_error(_prepare_scannet(absent, tmp_path / 'tfds_a'))
  assert 'scannetv2_train.txt lists (first: scene9999_00) has a folder in' in stderr
  assert not (tmp_path / 'tfds_a').exists()
  empty = tmp_path / 'empty'
  shutil.copytree(scannet_mini_root, empty)
  for name in os.listdir(empty / 'posed_images' / 'scene0000_00'):
    os.remove(empty / 'posed_images' / 'scene0000_00' / name)
  stderr = _user_error(_prepare_scannet(empty, tmp_path / 'tfds_e'))
  assert 'scene0000_00/intrinsic.txt is missing' in stderr
  # Only the (released) preparation lock remains: no TFDS skeleton, no temporary folder.
  assert sorted(str(p.relative_to(tmp_path / 'tfds_e')) for p in (tmp_path / 'tfds_e').rglob('*')) == [
      'scannet_multiview', os.path.join('scannet_multiview', '.prepare.lock')]
  (tmp_path / 'a_file').write_text('')
  stderr = _user_error(_prepare_scannet(scannet_mini_root, tmp_path / 'a_file' / 'tfds'))
  assert 'a_file/tfds/scannet_multiview cannot be written (Not a directory)' in stderr
  (tmp_path / 'no_checkpoint').mkdir()
  result = subprocess.run([sys.executable, os.path.join(REPO, 'eval.py'), f'--ckpt={tmp_path / "no_checkpoint"}'],
                          cwd=REPO, env=_env(), capture_output=True, text=True, timeout=600)
  assert 'No checkpoint found under' in _user_error(result)
  stderr = _user_error(_train(tmp_path / 'views', data_flags, '--config.data.train_target_views=5', check=False))
  assert 'config.data.train_n_images (5) must exceed config.data.train_target_views (5)' in stderr
