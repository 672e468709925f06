"""Where the rendered depth of the held-out views is wrong: the error per pixel, split by kind of pixel.

  .venv/bin/python tools/depth_errors.py --eval_dir=RUN/eval [--figure=errors.png] [--figure_views=6]

Reads the `<view>_depth.png` files that `eval.py --nvs` (and every evaluation during training) writes into
`<eval folder>/nvs` (`novel_views.write_depth_pair`: uint16 millimetres, the rendered depth left of the true
one), from every such folder under --eval_dir, and prints one JSON line of the errors pooled over all their
pixels with a true depth:
  - rmse / mae / the median and the 90th percentile of |rendered - true| (metres), and `view_rmse`, the mean of
    the views' RMSEs (the evaluation's `nvs_depth_rmse`, up to the millimetre rounding of the files);
  - per kind of pixel (`foreground`: the furniture before the walls, `metrics.foreground_pixels`; `edges`: within
    EDGE_RADIUS pixels of a depth step of more than EDGE_STEP m; `rest`: neither, the walls and the floor away
    from the edges): its share of the pixels, its RMSE, its share of the summed squared error and the share of its
    pixels rendered too near;
  - for thresholds of |error|: the share of the pixels beyond it and their share of the squared error (whether a
    few far-off pixels or many near ones make the RMSE);
  - `rmse_clipped_0.5`: the RMSE with every error clipped to 0.5 m.
--figure draws, for the first --figure_views views, the true depth, the rendered depth and their difference
(needs matplotlib: `pip install -e .[plots]`).
"""

import glob
import json
import os

from absl import flags
import numpy as np

from nerfdet_jax import cli
from nerfdet_jax import errors
from nerfdet_jax import metrics
from nerfdet_jax import novel_views
from nerfdet_jax.files import save_figure_atomic

_EVAL_DIR = flags.DEFINE_string('eval_dir', None, 'an evaluation folder, or a folder above several (a run\'s eval/)',
                                required=True)
_FIGURE = flags.DEFINE_string('figure', None, 'write error maps of the first views to this PNG')
_FIGURE_VIEWS = flags.DEFINE_integer('figure_views', 6, 'views in --figure')
EDGE_STEP = 0.3         # metres of true depth between the nearest and the farthest pixel of a window ...
EDGE_RADIUS = 2         # ... of (2 r + 1) x (2 r + 1) pixels for its centre to count as an edge
THRESHOLDS = (0.25, 0.5, 1.0)


def edge_pixels(depth: np.ndarray, step: float = EDGE_STEP, radius: int = EDGE_RADIUS) -> np.ndarray:
  """[H, W] bool: pixels with depth within `radius` pixels (a square window) of a true depth step: the window's
  depths with a value span more than `step` metres. Windows are clipped at the image border."""
  known = depth > 0
  padded_hi = np.pad(np.where(known, depth, -np.inf), radius, constant_values=-np.inf)
  padded_lo = np.pad(np.where(known, depth, np.inf), radius, constant_values=np.inf)
  windows = 2 * radius + 1
  hi = np.lib.stride_tricks.sliding_window_view(padded_hi, (windows, windows)).max(axis=(-1, -2))
  lo = np.lib.stride_tricks.sliding_window_view(padded_lo, (windows, windows)).min(axis=(-1, -2))
  return known & (hi - lo > step)


def breakdown(pairs: list[tuple[np.ndarray, np.ndarray]]) -> dict:
  """The pooled errors of (rendered, true) depth pairs (metres, true <= 0 where unknown); see the module doc."""
  view_errors, kinds, view_rmse = [], [], []
  for pred, gt in pairs:
    known = gt > 0
    if not known.any():
      continue
    front, edge = metrics.foreground_pixels(gt), edge_pixels(gt)
    kind = np.where(front, 0, np.where(edge, 1, 2))
    view_errors.append((pred - gt)[known])
    kinds.append(kind[known])
    view_rmse.append(metrics.depth_metrics(pred, gt)['rmse'])
  if not view_errors:
    raise errors.InputError('No pixel with a true depth in the depth pairs: the evaluation had no depth to compare '
                            'with.')
  error, kind = np.concatenate(view_errors), np.concatenate(kinds)
  squared = error ** 2
  total = float(np.sum(squared))
  out = {'views': len(view_errors), 'pixels': int(error.size), 'rmse': float(np.sqrt(np.mean(squared))),
         'view_rmse': float(np.mean(view_rmse)), 'mae': float(np.mean(np.abs(error))),
         'median_abs': float(np.median(np.abs(error))), 'p90_abs': float(np.quantile(np.abs(error), 0.9))}
  for index, name in enumerate(('foreground', 'edges', 'rest')):
    mask = kind == index
    out[name] = ({'share': float(np.mean(mask)), 'rmse': float(np.sqrt(np.mean(squared[mask]))),
                  'share_of_squared_error': float(np.sum(squared[mask]) / total) if total else 0.0,
                  'too_near': float(np.mean(error[mask] < 0))} if mask.any() else None)
  for threshold in THRESHOLDS:
    beyond = np.abs(error) > threshold
    out[f'beyond_{threshold}'] = {'share': float(np.mean(beyond)),
                                  'share_of_squared_error': float(np.sum(squared[beyond]) / total) if total else 0.0}
  out['rmse_clipped_0.5'] = float(np.sqrt(np.mean(np.minimum(np.abs(error), 0.5) ** 2)))
  return out


def depth_files(eval_dir: str) -> list[str]:
  files = sorted(glob.glob(os.path.join(eval_dir, '**', 'nvs', '*_depth.png'), recursive=True))
  if not files:
    raise errors.MissingInputError(f'No nvs/*_depth.png under {eval_dir!r}: point --eval_dir at the folder eval.py '
                                   '--nvs wrote (eval.py --out, or a run\'s eval/<step>), or at a run\'s eval/.')
  return files


def draw(pairs, names, path: str) -> None:
  import matplotlib  # pylint: disable=g-import-not-at-top
  matplotlib.use('Agg')
  import matplotlib.pyplot as plt  # pylint: disable=g-import-not-at-top
  fig, axes = plt.subplots(len(pairs), 3, figsize=(11, 2.7 * len(pairs)), squeeze=False)
  known = np.concatenate([gt[gt > 0] for _, gt in pairs])
  low, high = np.quantile(known, [0.01, 0.99])
  for row, ((pred, gt), name) in enumerate(zip(pairs, names)):
    for column, (picture, title, cmap, limits) in enumerate((
        (gt, f'{name}: true depth (m)', 'viridis', (low, high)), (pred, 'rendered depth', 'viridis', (low, high)),
        (np.where(gt > 0, pred - gt, 0.0), 'rendered - true (m)', 'RdBu_r', (-0.8, 0.8)))):
      image = axes[row, column].imshow(picture, cmap=cmap, vmin=limits[0], vmax=limits[1])
      axes[row, column].set_title(title, fontsize=8)
      axes[row, column].axis('off')
      fig.colorbar(image, ax=axes[row, column], fraction=0.035)
  save_figure_atomic(fig, path, dpi=64)
  plt.close(fig)


def main(argv):
  del argv
  files = depth_files(_EVAL_DIR.value)
  pairs = [novel_views.read_depth_pair(f) for f in files]
  print(json.dumps({'eval_dir': _EVAL_DIR.value, **breakdown(pairs)}))
  if _FIGURE.value:
    count = max(1, _FIGURE_VIEWS.value)
    draw(pairs[:count], [os.path.basename(f)[:-len('_depth.png')] for f in files[:count]], _FIGURE.value)


if __name__ == '__main__':
  cli.run(main)
