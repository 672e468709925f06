"""The package as a user installs it: the wheel built from this checkout (not an editable install) in a fresh
virtual environment, its console scripts run from a folder outside the checkout on the tiny config by name.

The fresh environment gets the dependencies of the test environment through a path file (no download: the suite
runs offline); the package itself comes only from the wheel, which the test checks (`nerfdet_jax.__file__`)."""

import json
import os
import pathlib
import shutil
import subprocess
import sys
import sysconfig

import pytest

from nerfdet_jax import config_utils
from tests import helpers

REPO = pathlib.Path(config_utils.REPO_ROOT)


def _run(args, cwd, env, timeout=900):
  result = subprocess.run([str(a) for a in args], cwd=cwd, env=env, capture_output=True, text=True,
                          timeout=timeout)
  assert result.returncode == 0, f'{args}\n{result.stdout[-2000:]}\n{result.stderr[-4000:]}'
  return result


@pytest.fixture(scope='module')
def venv(tmp_path_factory):
  base = tmp_path_factory.mktemp('install')
  env = helpers.subprocess_env(PYTHONNOUSERSITE='1')
  env.pop('PYTHONPATH', None)
  # Built from a copy of the checkout, so that setuptools' build/ folder lands there and not in the checkout.
  source = base / 'source'
  shutil.copytree(REPO, source, ignore=shutil.ignore_patterns(
      '.git', '.venv', '.pytest_cache', 'runs', 'build', '*.egg-info', '__pycache__'))
  _run([sys.executable, '-m', 'pip', 'wheel', '-q', '--no-deps', '--no-build-isolation', '-w', base / 'dist',
        source], base, env)
  wheels = list((base / 'dist').glob('nerfdet_jax-*.whl'))
  assert len(wheels) == 1, wheels
  _run([sys.executable, '-m', 'venv', '--without-pip', base / 'venv'], base, env)
  python = base / 'venv' / 'bin' / 'python'
  purelib = _run([python, '-c', 'import sysconfig; print(sysconfig.get_paths()["purelib"])'], base, env).stdout.strip()
  # The test environment's packages (jax, flax, ...) are visible through a path file; its editable install of
  # nerfdet_jax is not (a path file only adds the folder: the editable finder's own .pth is not processed).
  pathlib.Path(purelib, '_test_dependencies.pth').write_text(sysconfig.get_paths()['purelib'] + '\n')
  _run([sys.executable, '-m', 'pip', '--python', python, 'install', '-q', '--no-deps', '--no-index', wheels[0]],
       base, env)
  return dict(base=base, env=env, python=python, bin=base / 'venv' / 'bin', purelib=purelib)


def test_the_installed_package_is_the_wheel(venv):
  where = _run([venv['python'], '-c', 'import nerfdet_jax, nerfdet_jax.configs as c; print(nerfdet_jax.__file__); '
                'print(c.__file__)'], venv['base'], venv['env']).stdout.split()
  assert all(path.startswith(venv['purelib']) for path in where), where
  assert where[1].endswith(os.path.join('nerfdet_jax', 'configs', '__init__.py'))


def test_console_scripts_train_evaluate_and_export_by_config_name(venv):
  base, env, bin_dir = venv['base'], venv['env'], venv['bin']
  data = [f'--config.data.root={base / "rooms"}', f'--config.data.data_dir={base / "tfds"}']
  prepared = _run([bin_dir / 'nerfdet-prepare', 'synthetic', '--config=synthetic:tiny', *data], base, env)
  assert 'Prepared:' in prepared.stdout
  workdir = base / 'run'
  # nerfdet-eval evaluates the run below; its training leaves out its own final evaluation.
  _run([bin_dir / 'nerfdet-train', '--config=synthetic:tiny', f'--workdir={workdir}', '--config.train.num_steps=2',
        '--config.runtime.checkpoint_every=2', '--config.train.eval_at_end=False', *data], base, env)
  assert (workdir / 'checkpoints' / '2').is_dir()
  saved = json.loads((workdir / 'config.json').read_text())
  assert saved['model']['n_voxels'] == [16, 16, 8]                   # the tiny variant, found by name
  evaluated = _run([bin_dir / 'nerfdet-eval', f'--ckpt={workdir}', '--max_scenes=1'], base, env)
  assert 'Overall' in evaluated.stdout
  results = json.loads((workdir / 'eval' / '2' / 'results.json').read_text())
  assert results['num_scenes'] == 1 and results['provenance']['max_scenes'] == 1
  exported = _run([bin_dir / 'nerfdet-export', f'--ckpt={workdir}', f'--out={base / "model.safetensors"}'], base, env)
  assert 'step 2' in exported.stdout and (base / 'model.safetensors').is_file()
  unknown = subprocess.run([str(bin_dir / 'nerfdet-train'), '--config=scanet'], cwd=base, env=env,
                           capture_output=True, text=True, timeout=300)
  assert unknown.returncode == 2
  assert "'scanet' is neither a config file nor a packaged config (arkitscenes, scannet, synthetic)" in unknown.stderr
