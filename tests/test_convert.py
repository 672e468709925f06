"""The original's checkpoints, converted without PyTorch.

The fixture (tests/data/original_parity, written by tools/original_parity.py under PyTorch) holds the original's
state-dict keys and shapes, a seed from which every weight is rebuilt (`seeded_weights`), and what the
original's own modules (3D neck, head, NeRF MLP, mapping; backbone + FPN rebuilt with mmdet's names) computed with
those weights. Here the weights are written to a file, converted into a run folder, restored as `eval.py` restores
them, and our modules must compute the same outputs. The reader `torch_files` is tested on files written by
torch.save and on hand-made bad files.
"""

import functools
import json
import os
import pickle
import zipfile

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from safetensors.numpy import save_file

from nerfdet_jax import checkpoint as ckpt_lib
from nerfdet_jax import convert
from nerfdet_jax import seeded_weights
from nerfdet_jax import torch_files
from nerfdet_jax.models import fpn as fpn_lib
from nerfdet_jax.models import gmlp as gmlp_lib
from nerfdet_jax.models import head as head_lib
from nerfdet_jax.models import neck3d
from nerfdet_jax.models import resnet
from tests import helpers
from tests.conftest import TESTS_DIR

FIXTURE = TESTS_DIR / 'data' / 'original_parity'


def _scannet_config(variant: str = ''):
  from configs import scannet  # pylint: disable=import-outside-toplevel
  return scannet.get_config(variant)


def original_state_dict() -> dict[str, np.ndarray]:
  """The fixture's original-named state dict (a fresh dict; its arrays are shared, rebuilt once per process)."""
  return dict(_seeded_original_state())


@functools.lru_cache(maxsize=1)
def _seeded_original_state() -> dict[str, np.ndarray]:
  with open(FIXTURE / 'keys.json') as f:
    saved = json.load(f)
  parity = np.load(FIXTURE / 'parity.npz')
  state = {}
  for key, shape in saved['keys'].items():
    if key.endswith('num_batches_tracked'):
      state[key] = np.zeros(shape, np.int64)
    elif key.endswith('.scales'):
      state[key] = parity['buffer:' + key]
    else:
      state[key] = seeded_weights.seeded_tensor(key, tuple(shape), saved['seed'])
  return state


@pytest.fixture(scope='module')
def converted(tmp_path_factory):
  """The seeded original weights written as .safetensors, converted by `convert.convert` for the ScanNet config,
  and restored from the run folder as eval.py restores a checkpoint."""
  folder = tmp_path_factory.mktemp('convert')
  src = str(folder / 'nerfdet_r50.safetensors')
  save_file(original_state_dict(), src)
  config = _scannet_config()
  out = convert.convert(src, config, str(folder / 'run'))
  workdir, state_dir = ckpt_lib.resolve_checkpoint(out)
  restored = ckpt_lib.restore_variables(state_dir)
  return {'out': out, 'workdir': workdir, 'config': ckpt_lib.load_run_config(workdir), 'variables': restored,
          'parity': np.load(FIXTURE / 'parity.npz')}


def _close(ours, theirs, rtol=1e-4):
  ours, theirs = np.asarray(ours, np.float64), np.asarray(theirs, np.float64)
  assert ours.shape == theirs.shape
  scale = np.abs(theirs).max()
  assert scale > 0
  np.testing.assert_allclose(ours, theirs, rtol=rtol, atol=rtol * scale)


@pytest.mark.slow
def test_run_folder_is_what_eval_reads(converted):
  assert converted['workdir'] == converted['out']
  assert converted['variables']['step'] == 0
  assert converted['config'].model.backbone.depth == 50
  with open(os.path.join(converted['out'], convert.CONVERSION_FILE)) as f:
    record = json.load(f)
  assert record['scheme'] == 'nerfdet'
  unused = record['unused_keys']
  assert any(k.startswith('cov.') for k in unused) and 'mapping_2d.0.weight' in unused
  assert 'neck.fpn_convs.3.conv.weight' in unused and 'neck.fpn_convs.0.conv.weight' not in unused
  assert not [d for d in os.listdir(os.path.dirname(converted['out'])) if '.partial-' in d]


@pytest.mark.slow
def test_backbone_and_fpn_match_the_original(converted):
  p, bs, data = converted['variables']['params'], converted['variables']['batch_stats'], converted['parity']
  image = jnp.asarray(data['image'].transpose(0, 2, 3, 1))
  @jax.jit
  def p2_of(image):
    stages = resnet.ResNet(depth=50).apply({'params': p['backbone'], 'batch_stats': bs['backbone']}, image,
                                           train=False)
    return fpn_lib.FPN(out_channels=256).apply({'params': p['fpn']}, stages)

  p2 = p2_of(image)
  _close(p2, data['p2'].transpose(0, 2, 3, 1))


@pytest.mark.slow
def test_neck_and_head_match_the_original_on_all_three_levels(converted):
  p, bs, data = converted['variables']['params'], converted['variables']['batch_stats'], converted['parity']
  volume = jnp.asarray(data['volume'].transpose(0, 2, 3, 4, 1))
  levels = neck3d.FastIndoorImVoxelNeck(out_channels=128, n_blocks=(1, 1, 1)).apply(
      {'params': p['neck'], 'batch_stats': bs['neck']}, volume, train=False)
  out = head_lib.ImVoxelHead(n_classes=18, n_levels=3).apply({'params': p['head']}, levels)
  for level in range(3):
    _close(out['ctr'][level], data[f'ctr_{level}'][:, 0])
    _close(out['reg'][level], data[f'reg_{level}'].transpose(0, 2, 3, 4, 1))
    _close(out['cls'][level], data[f'cls_{level}'].transpose(0, 2, 3, 4, 1))


@pytest.mark.slow
def test_mapping_and_gmlp_match_the_original(converted):
  p, data = converted['variables']['params'], converted['parity']
  mapped = data['map_in'] @ np.asarray(p['mapping']['kernel']) + np.asarray(p['mapping']['bias'])
  _close(mapped, data['map_out'])
  module = gmlp_lib.from_config(converted['config'].nerf)
  sigma, rgb = gmlp_lib.field_fn(module, p['gmlp'], jnp.asarray(data['points']), jnp.asarray(data['stats']),
                                 jnp.asarray(data['directions']))
  assert (data['sigma'] > 0).any() and (data['raw_sigma'] < 0).any()   # both sides of the ReLU are exercised
  _close(sigma, data['sigma'])
  _close(rgb, data['rgb'])


def test_names_of_both_schemes():
  state = {k: np.zeros(0) for k in json.load(open(FIXTURE / 'keys.json'))['keys']}
  assert convert.detect_scheme(state) == 'nerfdet'
  ported = {k.replace('bbox_head.cls_conv', 'bbox_head.conv_cls'): v for k, v in state.items()}
  assert convert.detect_scheme(ported) == 'mmdet3d_1x'
  names = resnet.torchvision_name_map(50)
  path = ('params', 'neck', 'down_layer_1', 'block_0', 'downsample_norm', 'scale')
  assert convert.source_name(path, 'nerfdet', names) == 'neck_3d.down_layer_1.0.downsample.1.weight'
  assert convert.source_name(path, 'mmdet3d_1x', names) == 'neck_3d.down_layer_1.0.downsample.bn.weight'
  path = ('batch_stats', 'neck', 'down_layer_0', 'block_0', 'norm1', 'var')
  assert convert.source_name(path, 'mmdet3d_1x', names) == 'neck_3d.down_layer_0.0.conv0.bn.running_var'
  assert convert.source_name(('params', 'head', 'centerness_conv', 'kernel'), 'mmdet3d_1x', names) == \
      'bbox_head.conv_center.weight'
  assert convert.source_name(('params', 'head', 'scale_2'), 'nerfdet', names) == 'bbox_head.scales.2.scale'
  assert convert.source_name(('params', 'neck', 'up_block_2', 'upsample', 'kernel'), 'nerfdet', names) == \
      'neck_3d.up_block_2.0.weight'


def _renamed_for_the_port(state: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
  """The original's keys as the mmdetection3d 1.x port names them (its head and its 3D residual blocks)."""
  table = {'bbox_head.cls_conv.': 'bbox_head.conv_cls.', 'bbox_head.centerness_conv.': 'bbox_head.conv_center.',
           'bbox_head.reg_conv.': 'bbox_head.conv_reg.', '.conv1.': '.conv0.conv.', '.norm1.': '.conv0.bn.',
           '.conv2.': '.conv1.conv.', '.norm2.': '.conv1.bn.', '.downsample.0.': '.downsample.conv.',
           '.downsample.1.': '.downsample.bn.'}
  out = {}
  for key, value in state.items():
    new = key
    if key.startswith('neck_3d.down_layer') or key.startswith('bbox_head.'):
      for old, replacement in table.items():
        if old in new:
          new = new.replace(old, replacement)
          break
    out[new] = value
  return out


@pytest.mark.slow
def test_the_ported_names_convert_to_the_same_variables(converted):
  state = original_state_dict()
  ported = _renamed_for_the_port(state)
  assert 'neck_3d.down_layer_1.0.conv0.conv.weight' in ported and 'bbox_head.conv_reg.weight' in ported
  variables, report = convert.convert_state_dict(ported, _scannet_config())
  assert report['scheme'] == 'mmdet3d_1x'
  expected = jax.tree.map(np.asarray, {k: converted['variables'][k] for k in ('params', 'batch_stats')})
  jax.tree.map(np.testing.assert_array_equal, variables, expected)


def test_every_problem_is_listed_at_once():
  state = original_state_dict()
  del state['bbox_head.cls_conv.bias']
  state['bbox_head.extra.weight'] = np.zeros(3, np.float32)
  state['mapping.0.weight'] = np.zeros((16, 256), np.float32)
  state['nerf_mlp.mlp.sigma_layer.output_layer.bias'] = np.zeros(1, np.int64)
  with pytest.raises(convert.ConversionError) as info:
    convert.convert_state_dict(state, _scannet_config(), source='bad.pth')
  text = str(info.value)
  assert 'bad.pth' in text
  assert 'missing keys (1): bbox_head.cls_conv.bias' in text
  assert 'unexpected keys (1): bbox_head.extra.weight' in text
  assert 'mapping.0.weight has shape (16, 256), expected (32, 256)' in text
  assert 'nerf_mlp.mlp.sigma_layer.output_layer.bias is int64' in text


def test_another_backbone_depth_names_the_config_to_use():
  state = original_state_dict()
  state.update({f'backbone.layer3.{i}.conv1.weight': np.zeros((256, 1024, 1, 1), np.float32) for i in range(6, 23)})
  with pytest.raises(convert.ConversionError, match='ResNet-101 backbone.*r101'):
    convert.convert_state_dict(state, _scannet_config())


def test_the_r101_model_converts_with_the_r101_config():
  with open(FIXTURE / 'keys.json') as f:
    saved = json.load(f)
  state = {k: v for k, v in original_state_dict().items() if not k.startswith('backbone.')}
  state.update({k: np.zeros(shape, np.int64) if k.endswith('num_batches_tracked') else
                np.zeros(shape, np.float32) for k, shape in saved['backbone_r101'].items()})
  variables, report = convert.convert_state_dict(state, _scannet_config('r101,depth,original'))
  assert 'layer3_22' in variables['params']['backbone'] and 'layer3_23' not in variables['params']['backbone']
  assert report['scheme'] == 'nerfdet'
  with pytest.raises(convert.ConversionError, match='ResNet-101 backbone'):
    convert.convert_state_dict(state, _scannet_config('original'))


def test_an_existing_out_folder_is_refused(tmp_path):
  (tmp_path / 'run').mkdir()
  with pytest.raises(FileExistsError, match='never overwritten'):
    convert.write_run(str(tmp_path / 'run'), _scannet_config(), {'params': {}, 'batch_stats': {}}, {})


# ------------------------------------------------------------------------------------------- the .pth reader

def test_files_written_by_torch_save_read_back_exactly():
  expected = np.load(FIXTURE / 'torch_files.npz')
  for name in ('bare.pth', 'mmcv.pth'):
    state = torch_files.read_state_dict(str(FIXTURE / name))
    assert sorted(state) == sorted(expected.files)
    for key in expected.files:
      assert state[key].shape == expected[key].shape, key
      np.testing.assert_array_equal(state[key].astype(expected[key].dtype), expected[key])
    assert state['b.bfloat16'].dtype.name == 'bfloat16' and state['b.half'].dtype == np.float16
    np.testing.assert_array_equal(state['a.transposed'], np.arange(24, dtype=np.float32).reshape(4, 6).T)
    np.testing.assert_array_equal(state['a.slice'], np.arange(24, dtype=np.float32).reshape(4, 6)[1:, 2:])


def _archive(path, payload: bytes):
  with zipfile.ZipFile(path, 'w') as archive:
    archive.writestr('archive/data.pkl', payload)
    archive.writestr('archive/byteorder', 'little')


class _Shell:
  """Pickles as a call of os.system (what a malicious checkpoint would hold)."""

  def __init__(self, command):
    self.command = command

  def __reduce__(self):
    return os.system, (self.command,)


def test_a_forbidden_global_is_refused_without_running_it(tmp_path):
  marker = tmp_path / 'ran'
  path = tmp_path / 'evil.pth'
  _archive(path, pickle.dumps({'state_dict': {'w': _Shell(f'touch {marker}')}}, protocol=2))
  with pytest.raises(torch_files.CheckpointFileError, match=r'evil\.pth refers to the Python global (posix|os)'
                     r'\.system'):
    torch_files.read_state_dict(str(path))
  assert not marker.exists()


def test_a_truncated_file_names_the_file(tmp_path):
  data = (FIXTURE / 'mmcv.pth').read_bytes()
  path = tmp_path / 'cut.pth'
  path.write_bytes(data[:len(data) // 2])
  with pytest.raises(torch_files.CheckpointFileError, match=r'cut\.pth .*truncated'):
    torch_files.read_state_dict(str(path))


def test_a_file_without_tensors_or_not_a_dict_is_refused(tmp_path):
  path = tmp_path / 'list.pth'
  _archive(path, pickle.dumps([1, 2], protocol=2))
  with pytest.raises(torch_files.CheckpointFileError, match=r'list\.pth holds a list, not a state dict'):
    torch_files.read_state_dict(str(path))
  path = tmp_path / 'legacy.pth'
  path.write_bytes(pickle.dumps({'a': 1}, protocol=2))
  with pytest.raises(torch_files.CheckpointFileError, match='legacy'):
    torch_files.read_state_dict(str(path))


# ------------------------------------------------------------------------------- the composed model, :original

def scene_batch(data) -> dict:
  """The fixture's real frames as this project's batch: padded uint8 RGB, intrinsics at image resolution scaled as
  the original scales them (both rows by the height ratio 968 / 239), world2cam, the grid origin."""
  images = data['scene_images']
  padded = np.zeros((1, len(images), 240, 320, 3), np.uint8)
  padded[0, :, :239] = images
  intrinsics = data['scene_intrinsic'][:3, :3].astype(np.float64).copy()
  intrinsics[:2] /= 968 / 239
  views = len(images)
  return {'images': jnp.asarray(padded),
          'intrinsics': jnp.asarray(np.broadcast_to(intrinsics, (1, views, 3, 3)), jnp.float32),
          'world2cam': jnp.asarray(data['scene_world2cam'][None]),
          'origin': jnp.asarray(data['scene_origin'][None])}


def model_outputs(config, variables, batch) -> dict:
  """The model's evaluation outputs (with the fields) and 'volume', the 3D neck's input, captured in the call.

  Run op by op, not under jax.jit: XLA's fused projection arithmetic rounds differently from the original's, which
  moves one of the 9468 seen voxels across a nearest-pixel boundary (alpha 0.073 against 0.068 measured); eagerly
  every voxel matches."""
  from nerfdet_jax import train_lib  # pylint: disable=import-outside-toplevel
  outputs, volume = helpers.apply_with_neck_input(train_lib.create_model(config), variables, batch, train=False,
                                                  return_fields=True)
  return dict(outputs, volume=volume)


@pytest.fixture(scope='module')
def original_outputs(converted):
  config = _scannet_config('original')
  variables = {k: converted['variables'][k] for k in ('params', 'batch_stats')}
  outputs = model_outputs(config, variables, scene_batch(converted['parity']))
  outputs['config'] = config
  return outputs


@pytest.mark.slow
def test_original_mode_lifts_what_the_original_lifts(original_outputs, converted):
  data = converted['parity']
  count = np.asarray(original_outputs['count'][0])
  np.testing.assert_array_equal(count, data['scene_count'])
  assert {0, 1, 2, 3} <= set(np.unique(count).astype(int))           # views that see nothing included
  alpha = np.asarray(original_outputs['alpha'][0])
  seen = data['scene_count'] > 0
  _close(alpha[seen], data['scene_alpha'][seen])
  assert ((alpha[seen] > 0.01) & (alpha[seen] < 0.99)).any()
  volume = np.asarray(original_outputs['volume'][0]).reshape(-1, 256)[data['scene_index']]
  _close(volume, data['scene_volume'].T)


@pytest.mark.slow
def test_original_mode_detects_what_the_original_detects(original_outputs, converted):
  data = converted['parity']
  index = data['scene_index']
  for level in range(3):
    ctr = np.asarray(original_outputs['ctr'][level][0])
    reg = np.asarray(original_outputs['reg'][level][0])
    cls = np.asarray(original_outputs['cls'][level][0])
    if level == 0:
      ctr, reg, cls = ctr.reshape(-1)[index], reg.reshape(-1, 6)[index], cls.reshape(-1, 18)[index]
      _close(ctr, data['scene_ctr_0'][0])
      _close(reg, data['scene_reg_0'].T)
      _close(cls, data['scene_cls_0'].T)
    else:
      _close(ctr, data[f'scene_ctr_{level}'][0])
      _close(reg, data[f'scene_reg_{level}'].transpose(1, 2, 3, 0))
      _close(cls, data[f'scene_cls_{level}'].transpose(1, 2, 3, 0))


@pytest.mark.slow
def test_original_mode_renders_what_the_original_renders(original_outputs, converted):
  from nerfdet_jax import geometry  # pylint: disable=import-outside-toplevel
  from nerfdet_jax import rendering  # pylint: disable=import-outside-toplevel
  from nerfdet_jax.models import nerfdet  # pylint: disable=import-outside-toplevel
  data, config = converted['parity'], original_outputs['config']
  fields = original_outputs['fields']
  options = nerfdet.ray_options(config)
  assert options == {'original_hw': (239, 320), 'pixel_offset': 0.5}
  # The rays: the original's directions go through (u + 0.5, v + 0.5) of the integer pixels.
  intrinsics = data['scene_intrinsic'][:3, :3].astype(np.float64).copy()
  intrinsics[:2] /= 968 / 239
  origins, directions = geometry.pixel_rays(jnp.asarray(data['ray_pixels']) + options['pixel_offset'],
                                            jnp.asarray(intrinsics, jnp.float32),
                                            jnp.asarray(data['ray_target_cam2world']))
  _close(directions, data['ray_directions'], rtol=1e-5)
  _close(origins, data['ray_origins'], rtol=1e-6)
  field_fn = functools.partial(gmlp_lib.field_fn, gmlp_lib.from_config(config.nerf), fields['gmlp'])
  t = rendering.stratified_samples(None, config.nerf.n_samples, config.nerf.near, config.nerf.far)
  out = rendering.render_rays(field_fn, jnp.asarray(data['ray_origins']), jnp.asarray(data['ray_directions']), t,
                              fields['images'][0], fields['features'][0], fields['world2cam'][0],
                              fields['intrinsics'][0], config.model.feature_stride,
                              min_views=config.nerf.min_views, min_observed_samples=config.nerf.min_observed_samples,
                              original_hw=options['original_hw'])
  np.testing.assert_array_equal(np.asarray(out['valid']), data['ray_mask'])
  assert 0 < data['ray_mask'].sum() < len(data['ray_mask'])            # rays in and out of the loss
  _close(out['rgb'], data['ray_rgb'])
  _close(out['depth'], data['ray_depth'])
  # The loss terms on those rays, as the original's nvs_loss_func / depth_loss_func compute them.
  from nerfdet_jax import losses  # pylint: disable=import-outside-toplevel
  _close(losses.photometric_loss(out['rgb'], jnp.asarray(data['ray_target_rgb']), out['valid']), data['loss_nvs'])
  _close(losses.depth_loss(out['depth'], jnp.asarray(data['ray_target_depth']), out['valid']), data['loss_depth'])
  # The target colours are what the model's own round trip makes of the frame at the ray pixels.
  pixels = data['ray_pixels'].astype(int)
  targets = nerfdet.bgr_round_trip(jnp.asarray(data['scene_images'][1][pixels[:, 1], pixels[:, 0]]))
  np.testing.assert_array_equal(np.round(np.asarray(targets) * 255), np.round(data['ray_target_rgb'] * 255))


def test_the_command_line_refuses_a_bad_file_in_one_line(tmp_path):
  import subprocess  # pylint: disable=import-outside-toplevel
  import sys  # pylint: disable=import-outside-toplevel
  marker = tmp_path / 'ran'
  src = tmp_path / 'evil.pth'
  _archive(src, pickle.dumps({'state_dict': {'w': _Shell(f'touch {marker}')}}, protocol=2))
  repo = TESTS_DIR.parent
  result = subprocess.run([sys.executable, '-m', 'nerfdet_jax.convert', f'--src={src}',
                           f'--config={repo / "configs" / "scannet.py"}', f'--out={tmp_path / "run"}'],
                          cwd=repo, capture_output=True, text=True, timeout=300,
                          env={**os.environ, 'JAX_PLATFORMS': 'cpu'})
  assert result.returncode != 0
  last = result.stderr.strip().splitlines()[-1]
  assert last.startswith('nerfdet_jax.convert: ') and 'evil.pth refers to the Python global' in last
  assert 'Traceback' not in result.stderr
  assert not marker.exists() and not (tmp_path / 'run').exists()


@pytest.mark.slow
def test_original_mode_detection_losses_match_the_original(original_outputs, converted):
  """The head's loss terms on the real boxes of scene0000_00: our targets (level choice, top-k centerness, the
  valid masks from the view counts) and losses against the original's head.loss with mmdet's loss formulas."""
  from nerfdet_jax import objective  # pylint: disable=import-outside-toplevel
  data = converted['parity']
  n_boxes = len(data['boxes'])
  batch = {'origin': jnp.asarray(data['scene_origin'][None]), 'boxes': jnp.asarray(data['boxes'][None]),
           'labels': jnp.asarray(data['box_labels'][None]), 'box_mask': jnp.ones((1, n_boxes), bool)}
  outputs = {k: original_outputs[k] for k in ('cls', 'ctr', 'reg', 'count')}
  terms = objective.compute_losses(outputs, batch, original_outputs['config'])
  assert float(terms['n_pos']) > 0
  _close(terms['cls'], data['loss_cls'])
  _close(terms['centerness'], data['loss_centerness'])
  _close(terms['bbox'], data['loss_bbox'])
