"""tools/depth_errors.py: the error breakdown of rendered depth on a hand-made view (a box before a wall, every
kind of pixel with its own error), read back from the files eval.py writes, and bad input refused."""

import functools
import importlib.util
import json
import os
import subprocess
import sys

import cv2
import numpy as np
import pytest

from nerfdet_jax import config_utils
from nerfdet_jax import errors
from nerfdet_jax import novel_views

TOOL = os.path.join(config_utils.REPO_ROOT, 'tools', 'depth_errors.py')


@functools.cache
def _tool():
  # Loaded once: its absl flags may be defined only once per process.
  spec = importlib.util.spec_from_file_location('depth_errors', TOOL)
  module = importlib.util.module_from_spec(spec)
  spec.loader.exec_module(module)
  return module


def _view():
  """A 3 m wall, a box at 1.5 m (rows 6-13, columns 10-19), row 0 without depth; rendered with the box 1 m too far,
  the wall pixels within 2 of the box 0.2 m too near, the rest of the wall 0.1 m too far."""
  gt = np.full((20, 30), 3.0)
  gt[0] = 0.0
  box = np.zeros_like(gt, bool)
  box[6:14, 10:20] = True
  gt[box] = 1.5
  near_box = np.zeros_like(box)
  near_box[4:16, 8:22] = True
  edges = near_box & ~box
  rest = (gt > 0) & ~near_box
  pred = gt + np.where(box, 1.0, np.where(edges, -0.2, 0.1))
  pred[0] = 2.0
  return pred, gt, box, edges, rest


def test_breakdown_closed_forms():
  tool = _tool()
  pred, gt, box, edges, rest = _view()
  # Edges: the wall within 2 pixels of the box and the box's own pixels within 2 of its border (its interior, 2 in
  # from each side, is rows 8-11 x columns 12-17); the row without depth is neither.
  interior = np.zeros_like(box)
  interior[8:12, 12:18] = True
  np.testing.assert_array_equal(tool.edge_pixels(gt), edges | (box & ~interior))
  out = tool.breakdown([(pred, gt)])
  pixels = 19 * 30
  squared = box.sum() * 1.0 + edges.sum() * 0.04 + rest.sum() * 0.01
  assert out['views'] == 1 and out['pixels'] == pixels
  np.testing.assert_allclose(out['rmse'], np.sqrt(squared / pixels))
  np.testing.assert_allclose(out['view_rmse'], out['rmse'])
  np.testing.assert_allclose(out['mae'], (box.sum() * 1.0 + edges.sum() * 0.2 + rest.sum() * 0.1) / pixels)
  # The box is foreground (1.5 m against its rows' median 3 m) even where it is an edge too.
  assert out['foreground']['share'] == pytest.approx(box.sum() / pixels)
  assert out['foreground']['rmse'] == pytest.approx(1.0) and out['foreground']['too_near'] == 0.0
  assert out['foreground']['share_of_squared_error'] == pytest.approx(box.sum() / squared)
  assert out['edges']['share'] == pytest.approx(edges.sum() / pixels)
  assert out['edges']['rmse'] == pytest.approx(0.2) and out['edges']['too_near'] == 1.0
  assert out['rest']['rmse'] == pytest.approx(0.1) and out['rest']['share'] == pytest.approx(rest.sum() / pixels)
  assert out['beyond_0.25'] == pytest.approx({'share': box.sum() / pixels,
                                              'share_of_squared_error': box.sum() / squared})
  assert out['beyond_1.0'] == {'share': 0.0, 'share_of_squared_error': 0.0}
  np.testing.assert_allclose(out['rmse_clipped_0.5'],
                             np.sqrt((box.sum() * 0.25 + edges.sum() * 0.04 + rest.sum() * 0.01) / pixels))
  # Two views pool their pixels; view_rmse is the mean of the views' own.
  both = tool.breakdown([(pred, gt), (gt + 0.5 * (gt > 0), gt)])
  assert both['views'] == 2 and both['pixels'] == 2 * pixels
  np.testing.assert_allclose(both['view_rmse'], (out['rmse'] + 0.5) / 2)
  np.testing.assert_allclose(both['rmse'], np.sqrt((squared + 0.25 * pixels) / (2 * pixels)))
  with pytest.raises(errors.InputError, match='No pixel with a true depth'):
    tool.breakdown([(pred, np.zeros_like(gt))])


def test_the_cli_reads_the_evaluation_files(tmp_path):
  pred, gt, _, _, _ = _view()
  folder = tmp_path / 'eval' / '000672' / 'nvs'
  folder.mkdir(parents=True)
  # As novel_views.render_novel_views writes them; read back to the millimetre.
  novel_views.write_depth_pair(str(folder / 'val_0000_view0_depth.png'), pred, gt)
  back = novel_views.read_depth_pair(str(folder / 'val_0000_view0_depth.png'))
  np.testing.assert_allclose(back[0], pred, atol=5e-4)
  np.testing.assert_allclose(back[1], gt, atol=5e-4)
  result = subprocess.run([sys.executable, TOOL, f'--eval_dir={tmp_path / "eval"}'], capture_output=True, text=True,
                          check=True, cwd=config_utils.REPO_ROOT)
  out = json.loads(result.stdout.strip().splitlines()[-1])
  want = _tool().breakdown([(pred, gt)])
  assert out['views'] == 1 and out['pixels'] == want['pixels']
  np.testing.assert_allclose(out['rmse'], want['rmse'], atol=1e-3)
  # A colour picture where a depth pair should be: one error naming the file.
  cv2.imwrite(str(folder / 'val_0001_view0_depth.png'), np.zeros((4, 8, 3), np.uint8))
  bad = subprocess.run([sys.executable, TOOL, f'--eval_dir={tmp_path / "eval"}'], capture_output=True, text=True,
                       cwd=config_utils.REPO_ROOT)
  assert bad.returncode == 2 and 'val_0001_view0_depth.png: not a depth pair' in bad.stderr
  assert 'Traceback' not in bad.stderr
  empty = subprocess.run([sys.executable, TOOL, f'--eval_dir={tmp_path}/nothing'], capture_output=True, text=True,
                         cwd=config_utils.REPO_ROOT)
  assert empty.returncode == 2 and 'No nvs/*_depth.png under' in empty.stderr and 'Traceback' not in empty.stderr
