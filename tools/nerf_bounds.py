"""The ceiling and the floor of novel-view synthesis on a dataset, from the view statistics alone (no model).

  .venv/bin/python tools/nerf_bounds.py [--config=configs/synthetic.py] [--split=validation] [--scenes=-1]
      [--sources=-1] [--out=bounds.json]

For each evaluation scene (the same views `eval.py --nvs` uses: config.data.eval_n_images drawn, the targets held
out), renders the held-out target view three ways that need no training (`nerfdet_jax.nerf_bounds`: the sources'
mean colour at the true surface, the lowest-variance sample of each ray, the image's mean colour), and prints one
JSON line per scene and the means over scenes. --sources=N keeps the first N source views (e.g. the training
draw's 10) instead of all of them; --samples=N samples the rays of the lowest-variance bound N times in [near, far].
The lowest-variance depth is also scored apart on the foreground (pixels more than 0.5 m in front of their row's
median depth: the furniture before the walls) and the background. With --config.nerf.patch_radius=R (and
--config.nerf.patch_step) it compares the sources' patches around each projection instead of single pixels.
"""

import json

from absl import app
from absl import flags

from nerfdet_jax import cli
from nerfdet_jax import files
from nerfdet_jax import metrics
from nerfdet_jax import nerf_bounds
from nerfdet_jax import novel_views
from nerfdet_jax.data import pipeline

_CONFIG = cli.define_config_file(
    'config', 'synthetic', 'A config by name or path[:variant,...].',
    lock_config=True)
_SPLIT = flags.DEFINE_string('split', None, 'Split (default: config.data.val_split).')
_SCENES = flags.DEFINE_integer('scenes', -1, 'Scenes to measure (-1: all).')
_SOURCES = flags.DEFINE_integer('sources', -1, 'Source views used (-1: all that the evaluation draws).')
_SAMPLES = flags.DEFINE_integer('samples', 0, 'Samples per ray of the lowest-variance bound (0: config.nerf.n_samples, '
                                'as the rendering).')
_OUT = flags.DEFINE_string('out', None, 'Also write the records and means as JSON here.')


def main(argv):
  del argv
  config = _CONFIG.value
  n = config.nerf
  loader = pipeline.make_loader(config, _SPLIT.value or config.data.val_split, train=False, batch_size=1,
                                process_index=0, process_count=1)
  records = []
  for batch in loader:
    if not batch['scene_valid'][0]:
      continue
    scene = {k: v[0] for k, v in batch.items()}
    keep = slice(None) if _SOURCES.value < 0 else slice(0, _SOURCES.value)
    for view in range(min(config.eval.nvs_views, scene['target_images'].shape[0])):
      record = nerf_bounds.view_bounds(
          scene['target_images'][view], scene['target_depth'][view], scene['target_intrinsics'][view],
          scene['target_world2cam'][view], scene['images'][keep], scene['world2cam'][keep],
          scene['intrinsics'][keep], near=n.near, far=n.far,
          n_samples=_SAMPLES.value or n.n_samples, margin=n.margin,
          min_views=n.min_views, color_sharpness=novel_views.render_color_sharpness(config),
          patch_radius=n.patch_radius, patch_step=n.patch_step)
      record = {'scene_id': str(scene['scene_id']), 'view': view, **{k: round(v, 4) for k, v in record.items()}}
      print(json.dumps(record), flush=True)
      records.append(record)
    if 0 < _SCENES.value <= len({r['scene_id'] for r in records}):
      break
  per_view = [{k: v for k, v in r.items() if k != 'view'} for r in records]
  means = {k: round(v, 4) for k, v in metrics.mean_records(per_view).items()}
  summary = {'data_root': str(config.data.root), 'split': _SPLIT.value or config.data.val_split,
             'scenes': len({r['scene_id'] for r in records}), 'sources': _SOURCES.value,
             'patch_radius': int(n.patch_radius), 'patch_step': int(n.patch_step), 'mean': means}
  print(json.dumps(summary))
  if _OUT.value:
    files.write_json_atomic(_OUT.value, {'records': records, **summary})


if __name__ == '__main__':
  app.run(main)
