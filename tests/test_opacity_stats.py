"""tools/opacity_stats.py: the views' transmittance shares (metrics.hidden_view_shares) by hand, and the tool on
a freshly initialised tiny model."""

import json
import os
import subprocess
import sys

import numpy as np

from nerfdet_jax import config_utils
from nerfdet_jax import metrics
from tests import helpers

TOOL = os.path.join(config_utils.REPO_ROOT, 'tools', 'opacity_stats.py')


def test_hidden_shares_by_hand():
  # Three views, four voxels. Voxel 0: seen by all, T 1 / 0.2 / 0.6; voxel 1: by views 0 and 2, T 0.1 / 0.9;
  # voxel 2: by none; voxel 3: by view 1 only, T 0.4. Voxels 0 and 3 are near a surface, voxel 1 free.
  transmittance = np.array([[1.0, 0.1, 0.7, 0.5],
                            [0.2, 0.3, 0.0, 0.4],
                            [0.6, 0.9, 0.5, 0.2]])
  seen = np.array([[True, True, False, False],
                   [True, False, False, True],
                   [True, True, False, False]])
  near = np.array([True, False, False, True])
  free = np.array([False, True, False, False])
  shares = metrics.hidden_view_shares(transmittance, seen, near, free)
  # Pairs read: (0,0) 1.0, (0,1) 0.1, (1,0) 0.2, (1,3) 0.4, (2,0) 0.6, (2,1) 0.9 -> hidden 0.1, 0.2, 0.4.
  assert sorted(shares['all'].tolist()) == [False, False, False, True, True, True]
  assert sorted(shares['near'].tolist()) == [False, False, True, True]       # (0,0), (1,0), (1,3), (2,0)
  assert sorted(shares['free'].tolist()) == [False, True]                    # (0,1), (2,1)
  np.testing.assert_allclose(np.sort(shares['reach']), np.sort([1.8 / 3, 1.0 / 2, 0.4]))
  assert 'near' not in metrics.hidden_view_shares(transmittance, seen, None, None)


def test_the_tool_reports_the_views_transmittance(tmp_path):
  args = [sys.executable, TOOL, '--init', '--scenes=1', '--config=configs/synthetic.py:tiny',
          f'--config.data.root={tmp_path / "rooms"}', f'--config.data.data_dir={tmp_path / "tfds"}']
  result = subprocess.run(args, capture_output=True, text=True, cwd=config_utils.REPO_ROOT,
                          env=helpers.subprocess_env(devices=1))
  assert result.returncode == 0, result.stderr[-2000:]
  record = json.loads(result.stdout.strip().splitlines()[-1])
  for key in ('hidden_views', 'surface_hidden_views', 'free_hidden_views', 'views_reaching'):
    assert 0.0 <= record[key] <= 1.0, (key, record)
  # At initialisation the tiny model's opacity hides some of the views the lifting reads, not all.
  assert 0.0 < record['hidden_views'] < 1.0
