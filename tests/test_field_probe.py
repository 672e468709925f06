"""tools/field_probe.py end to end on the tiny synthetic config: it trains the field alone, renders the held-out
view and writes one line per evaluation (stdout and <workdir>/metrics.jsonl), the foreground / background depth
consistent with the whole view's. It runs with the density's context on (the probe's one optional branch: the
context CNN's parameters trained beside the G-MLP's) and with the sources' patches (`nerf.patch_radius`), which
widen both the context's and the G-MLP's inputs."""

import json
import os
import subprocess
import sys

import numpy as np
import pytest

from nerfdet_jax import config_utils
from tests import helpers

pytestmark = pytest.mark.slow


def test_probe_trains_renders_and_splits_the_depth(tmp_path):
  tool = os.path.join(config_utils.REPO_ROOT, 'tools', 'field_probe.py')
  workdir = tmp_path / 'probe'
  done = subprocess.run(
      [sys.executable, tool, '--config=configs/synthetic.py:tiny', '--steps=3', '--scenes=1', '--seed=0',
       f'--workdir={workdir}', f'--config.data.root={tmp_path / "rooms"}',
       f'--config.data.data_dir={tmp_path / "tfds"}', '--config.nerf.context_channels=4',
       '--config.nerf.patch_radius=1'],
      cwd=config_utils.REPO_ROOT, capture_output=True, text=True, env=helpers.subprocess_env(1), timeout=900,
      check=False)
  assert done.returncode == 0, done.stderr[-4000:]
  lines = [json.loads(line) for line in done.stdout.splitlines() if line.startswith('{')]
  assert [line['step'] for line in lines] == [3]            # --steps=3 < 100: one line, at the last step
  line = lines[0]
  assert np.isfinite(line['loss']) and line['loss'] > 0
  assert 5 < line['psnr'] < 60 and 0 < line['ssim'] <= 1 and line['depth_rmse'] > 0
  # One view: its squared depth error and its delta1 are the pixel-weighted means of the two sides'.
  share = line['foreground_share']
  assert 0 < share < 1, 'the tiny room\'s held-out view should have furniture before its walls'
  np.testing.assert_allclose(line['depth_rmse'] ** 2, share * line['foreground_rmse'] ** 2
                             + (1 - share) * line['background_rmse'] ** 2, rtol=0.02, atol=2e-3)
  np.testing.assert_allclose(line['delta_1_25'], share * line['foreground_delta_1_25']
                             + (1 - share) * line['background_delta_1_25'], atol=2e-3)
  # The same line in the workdir's metrics.jsonl, its keys under probe/.
  logged = [json.loads(row) for row in (workdir / 'metrics.jsonl').read_text().splitlines()]
  assert len(logged) == 1 and logged[0]['step'] == 3
  assert logged[0]['probe/psnr'] == line['psnr'] and logged[0]['probe/foreground_rmse'] == line['foreground_rmse']
