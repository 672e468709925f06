"""How far each mode of the model is from the original, output by output, on the parity fixture.

  python tools/parity_table.py            # markdown table on stdout (README, "Differences from the original")

The original's outputs and seeded weights are those of tests/data/original_parity (tools/original_parity.py); the
weights are converted with `nerfdet_jax.convert` and the model runs on the fixture's real ScanNet frames with
`configs/scannet.py:original`, with each of its switches turned back to this project's way one at a time, and with
the default config. Each cell is the largest absolute difference over the output divided by the output's largest
magnitude (0 = identical; the tests require < 1e-4 for `:original`); counts and ray masks are numbers of
voxels / rays that differ. The rays are rendered with the fixture's directions (built with the original's +0.5),
so `ray_pixel_offset` is not part of the table (the test checks the directions themselves).
"""

import os
import sys
import tempfile

from absl import app
import jax.numpy as jnp
import numpy as np
from safetensors.numpy import save_file

from configs import scannet
from nerfdet_jax import checkpoint as ckpt_lib
from nerfdet_jax import convert
from nerfdet_jax import rendering
from nerfdet_jax.models import gmlp as gmlp_lib
from nerfdet_jax.models import nerfdet
from tests import test_convert


def _rays(config, fields, data):
  """The fixture's rays rendered from the model's fields (as eval.py --nvs renders them)."""
  n = config.nerf
  field_fn = gmlp_lib.scene_field_fn(n, fields)
  t = rendering.stratified_samples(None, n.n_samples, n.near, n.far)
  return rendering.render_rays(field_fn, jnp.asarray(data['ray_origins']), jnp.asarray(data['ray_directions']), t,
                               fields['images'][0], fields['features'][0], fields['world2cam'][0],
                               fields['intrinsics'][0], config.model.feature_stride, min_views=n.min_views,
                               min_observed_samples=n.min_observed_samples, variance_scale=gmlp_lib.variance_scales(n),
                               spacing=n.alpha_spacing, original_hw=nerfdet.ray_options(config)['original_hw'])


def _gaps(out, data, rays) -> dict[str, float]:
  index = data['scene_index']
  seen = data['scene_count'] > 0
  rel = lambda a, b: float(np.abs(np.asarray(a, np.float64) - b).max() / np.abs(b).max())
  gaps = {'count': float(np.abs(np.asarray(out['count'][0]) - data['scene_count']).max()),
          'alpha (seen voxels)': rel(np.asarray(out['alpha'][0])[seen], data['scene_alpha'][seen]),
          'lifted volume': rel(np.asarray(out['volume'][0]).reshape(-1, 256)[index], data['scene_volume'].T)}
  for level in range(3):
    for name, width in (('ctr', 1), ('reg', 6), ('cls', 18)):
      ours = np.asarray(out[name][level][0]).reshape(-1, width)
      theirs = data[f'scene_{name}_{level}'].reshape(width, -1).T
      gaps[f'{name} level {level}'] = rel(ours[index] if level == 0 else ours, theirs)
  gaps['ray rgb'] = rel(rays['rgb'], data['ray_rgb'])
  gaps['ray depth'] = rel(rays['depth'], data['ray_depth'])
  gaps['ray mask (rays that differ)'] = float((np.asarray(rays['valid']) != data['ray_mask']).sum())
  return gaps


def main(argv):
  del argv
  data = np.load(test_convert.FIXTURE / 'parity.npz')
  with tempfile.TemporaryDirectory() as folder:
    src = os.path.join(folder, 'original.safetensors')
    save_file(test_convert.original_state_dict(), src)
    out = convert.convert(src, scannet.get_config(), os.path.join(folder, 'run'))
    restored = ckpt_lib.restore_variables(ckpt_lib.resolve_checkpoint(out)[1])
  variables = {k: restored[k] for k in ('params', 'batch_stats')}
  batch = test_convert.scene_batch(data)
  rows = {':original': scannet.get_config('original')}
  for switch in ('zero_padding', 'bgr_colors', 'unpadded_lifting', 'voxel_statistics', 'ray_statistics'):
    config = scannet.get_config('original')
    with config.unlocked():
      config.model.original[switch] = False
    rows[f':original, {switch}=False'] = config
  rows['default (configs/scannet.py)'] = scannet.get_config()
  table = {}
  for name, config in rows.items():
    out = test_convert.model_outputs(config, variables, batch)
    table[name] = _gaps(out, data, _rays(config, out['fields'], data))
  columns = list(next(iter(table.values())))
  print('| mode | ' + ' | '.join(columns) + ' |')
  print('|---|' + '---|' * len(columns))
  for name, gaps in table.items():
    print(f'| {name} | ' + ' | '.join(f'{g:.0f}' if c in ('count', 'ray mask (rays that differ)') else f'{g:.1e}' for c, g in gaps.items()) + ' |')
  sys.stdout.flush()


if __name__ == '__main__':
  app.run(main)
