"""Novel-view synthesis of the NeRF branch: a held-out target view rendered whole from its sources
(`make_render_fn`), the views of an evaluation batch with their PSNR / SSIM / depth metrics and pictures
(`render_novel_views`), and the paper's protocol of novel views rendered from their nearest sources
(`evaluate_novel_views`)."""

import os
from typing import Any

import jax
import jax.numpy as jnp
import ml_collections
import numpy as np

from nerfdet_jax import errors
from nerfdet_jax import metrics
from nerfdet_jax import rendering
from nerfdet_jax import visualize as vis
from nerfdet_jax.data import pipeline
from nerfdet_jax.data import transforms
from nerfdet_jax.models import gmlp as gmlp_lib
from nerfdet_jax.models import nerfdet


NVS_PROTOCOLS = ('heldout', 'nearest')


def make_render_fn(config: ml_collections.ConfigDict, model):
  """Jitted `(variables, scene_batch, target_index) -> dict(rgb [H, W, 3], depth [H, W], median_depth, opacity,
  valid)` that renders one held-out target view of ONE scene (batch with a leading axis of 1) with deterministic
  samples (config.eval.nvs_samples per ray, or config.nerf.n_samples when 0) and the colour sharpness of
  `render_color_sharpness`, in chunks of config.nerf.render_chunk rays."""
  n = config.nerf
  n_samples = int(config.eval.nvs_samples) or n.n_samples
  if n_samples < 2:
    raise errors.ConfigError(f'config.eval.nvs_samples must be 0 (nerf.n_samples) or >= 2, got {n_samples}.')
  sharpness = render_color_sharpness(config)

  def render(variables, batch, target_index):
    outputs = model.apply(variables, batch, train=False, render=False, return_fields=True)
    fields = outputs['fields']
    field_fn = gmlp_lib.scene_field_fn(n, fields)
    intr = batch['target_intrinsics'][0, target_index].astype(jnp.float32)
    w2c = batch['target_world2cam'][0, target_index].astype(jnp.float32)
    return rendering.render_image(
        field_fn, intr, w2c, batch['target_images'].shape[2:4], n.near, n.far, n_samples,
        fields['images'][0], fields['features'][0], fields['world2cam'][0], fields['intrinsics'][0],
        config.model.feature_stride, chunk=n.render_chunk, margin=n.margin, min_views=n.min_views,
        min_observed_samples=n.min_observed_samples, variance_scale=gmlp_lib.variance_scales(n),
        spacing=n.alpha_spacing, n_importance=n.n_importance, contrast_radius=n.contrast_radius,
        color_sharpness=sharpness, **nerfdet.ray_options(config))

  return jax.jit(render)


def render_color_sharpness(config: ml_collections.ConfigDict) -> float:
  """The colour sharpness whole views are rendered with: config.eval.nvs_color_sharpness, or
  config.nerf.color_sharpness (training's) when it is < 0; checked as `models.gmlp.color_sharpness`."""
  value = float(config.eval.nvs_color_sharpness)
  if value < 0:
    return gmlp_lib.color_sharpness(config.nerf)
  return gmlp_lib.color_sharpness(config.nerf, value, 'config.eval.nvs_color_sharpness')


def render_novel_views(config, model, variables, host_batch, out_dir, render=None) -> list[dict]:
  """Renders the first config.eval.nvs_views target views of each valid scene of a host batch; returns per-view
  metric records and writes into out_dir/nvs, per view, `<scene>_view<v>.png` (rendered colour | ground truth |
  rendered depth [| ground-truth depth] | depth scale in metres, `visualize.nvs_comparison`) and
  `<scene>_view<v>_depth.png` (`write_depth_pair`: uint16 millimetres, rendered | ground truth). `render`: a
  `make_render_fn` to reuse (built here if None)."""
  import cv2  # pylint: disable=g-import-not-at-top
  render = make_render_fn(config, model) if render is None else render
  margin = config.nerf.margin
  records = []
  arrays = {k: v for k, v in host_batch.items() if isinstance(v, np.ndarray) and v.dtype.kind in 'biuf'}
  for s in range(host_batch['images'].shape[0]):
    if not host_batch['scene_valid'][s]:
      continue
    scene = jax.tree.map(lambda x: jnp.asarray(x[s:s + 1]), arrays)
    for v in range(min(config.eval.nvs_views, host_batch['target_images'].shape[1])):
      out = jax.device_get(render(variables, scene, v))
      gt = host_batch['target_images'][s, v].astype(np.float32) / 255.0
      gt = gt[margin:gt.shape[0] - margin, margin:gt.shape[1] - margin] if margin else gt
      pred = np.clip(np.asarray(out['rgb']), 0.0, 1.0)
      record = {'scene_id': str(host_batch['scene_id'][s]), 'psnr': metrics.psnr(pred, gt),
                'ssim': metrics.ssim(pred, gt)}
      gt_depth = host_batch['target_depth'][s, v]
      gt_depth = gt_depth[margin:gt_depth.shape[0] - margin, margin:gt_depth.shape[1] - margin] if margin else gt_depth
      if np.any(gt_depth > 0):
        record.update({f'depth_{k}': val for k, val in metrics.depth_metrics(np.asarray(out['depth']),
                                                                            gt_depth).items()})
        record.update({f'median_depth_{k}': val for k, val in metrics.depth_metrics(
            np.asarray(out['median_depth']), gt_depth).items()})
        # Apart on the furniture before the walls (`metrics.foreground_pixels`) and on the rest; a side without
        # pixels is nan (depth_metrics), which the means over views leave out.
        record.update({f'depth_{key}': value for key, value in metrics.depth_metrics_by_side(
            np.asarray(out['depth']), gt_depth).items()})
      records.append(record)
      if out_dir and jax.process_index() == 0:
        folder = os.path.join(out_dir, 'nvs')
        os.makedirs(folder, exist_ok=True)
        name = f'{record["scene_id"]}_view{v}'
        title = f'{name}  PSNR {record["psnr"]:.2f} dB  SSIM {record["ssim"]:.3f}'
        picture = vis.nvs_comparison(pred, gt, np.asarray(out['depth']), gt_depth, title=title)
        cv2.imwrite(os.path.join(folder, f'{name}.png'), picture[..., ::-1])
        write_depth_pair(os.path.join(folder, f'{name}_depth.png'), np.asarray(out['depth']), gt_depth)
  return records


def write_depth_pair(path: str, rendered: np.ndarray, true: np.ndarray) -> None:
  """One view's rendered and true depth (metres, [H, W] each) side by side as a uint16 PNG of millimetres (0 where
  the truth is unknown, clipped at 65.535 m): the `<view>_depth.png` of `render_novel_views`."""
  import cv2  # pylint: disable=g-import-not-at-top
  depth_mm = np.concatenate([rendered, true], axis=1) * 1000.0
  cv2.imwrite(path, np.clip(depth_mm, 0, 65535).astype(np.uint16))


def read_depth_pair(path: str) -> tuple[np.ndarray, np.ndarray]:
  """(rendered, true) depth in metres from a `write_depth_pair` file; one error naming the file otherwise."""
  with open(path, 'rb') as f:
    pair = transforms.decode_depth_png(f.read())
  if pair is None or pair.shape[1] % 2:
    raise errors.InputError(f'{path}: not a depth pair written by eval.py --nvs (a 16-bit single-channel PNG, the '
                            'rendered and the true depth side by side); point at an evaluation folder.')
  depth = pair.astype(np.float64) / 1000.0
  width = pair.shape[1] // 2
  return depth[:, :width], depth[:, width:]


def evaluate_novel_views(config: ml_collections.ConfigDict, model, variables: dict, *, split: str | None = None,
                         max_scenes: int = -1, out_dir: str | None = None, render=None) -> dict[str, Any]:
  """The paper's novel-view protocol (IBRNet's), `config.eval.nvs_protocol = 'nearest'`: per scene,
  config.eval.nvs_novel_views novel views evenly spread over its frames, each rendered from the
  config.eval.nvs_nearest_sources frames nearest to it (`data.transforms.nearest_sources`); the metrics are averaged per
  scene, then over scenes. Runs on this process's first device; the model must have been built for that many
  source views (it is: the view count is only a shape). Returns {'nvs_nearest_<metric>': mean, 'nvs_nearest_scenes'}
  and writes the pictures into out_dir/nvs as `<scene>_novel<k>_view0.png` (`render_novel_views`).
  """
  e = config.eval
  render = make_render_fn(config, model) if render is None else render
  folder = out_dir if jax.process_index() == 0 else None
  per_scene = []
  examples = pipeline.novel_view_examples(config, split or config.data.val_split, int(e.nvs_novel_views),
                                          int(e.nvs_nearest_sources), max_scenes)
  for scene_examples in examples:
    records = []
    for k, example in enumerate(scene_examples):
      host_batch = {key: np.asarray(value)[None] for key, value in example.items()}
      host_batch['scene_id'] = np.asarray([f'{example["scene_id"]}_novel{k}'])
      records.extend(render_novel_views(config, model, variables, host_batch, folder, render=render))
    per_scene.append(metrics.mean_records(records))
  results = {f'nvs_nearest_{key}': value for key, value in metrics.mean_records(per_scene).items()}
  results['nvs_nearest_scenes'] = len(per_scene)
  return results
