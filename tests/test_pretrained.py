"""Pretrained ResNets from .safetensors: every torchvision-named array lands in its place with the right layout,
the first convolution computes what a direct numpy convolution of those weights computes, the errors name what
does not fit, and training's init_state starts from the file."""

import json
import struct

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from safetensors.numpy import save_file

from nerfdet_jax import config_utils
from nerfdet_jax import pretrained
from nerfdet_jax import sharding
from nerfdet_jax import train_lib
from nerfdet_jax.models import resnet


def _torch_shapes(depth):
  """{torchvision key: shape} written by hand from the architecture (independent of our name map)."""
  kind, blocks = resnet.RESNET_LAYERS[depth]
  expansion = 4 if kind == 'bottleneck' else 1
  shapes = {'conv1.weight': (64, 3, 7, 7)}

  def bn(name, channels):
    for suffix in ('weight', 'bias', 'running_mean', 'running_var'):
      shapes[f'{name}.{suffix}'] = (channels,)
    shapes[f'{name}.num_batches_tracked'] = ()

  bn('bn1', 64)
  in_channels = 64
  for stage, (width, count) in enumerate(zip((64, 128, 256, 512), blocks), start=1):
    for index in range(count):
      name = f'layer{stage}.{index}'
      if kind == 'basic':
        convs = [(width, in_channels, 3), (width, width, 3)]
      else:
        convs = [(width, in_channels, 1), (width, width, 3), (width * expansion, width, 1)]
      for number, (cout, cin, k) in enumerate(convs, start=1):
        shapes[f'{name}.conv{number}.weight'] = (cout, cin, k, k)
        bn(f'{name}.bn{number}', cout)
      if index == 0 and (stage > 1 or in_channels != width * expansion):
        shapes[f'{name}.downsample.0.weight'] = (width * expansion, in_channels, 1, 1)
        bn(f'{name}.downsample.1', width * expansion)
      in_channels = width * expansion
  shapes['fc.weight'] = (1000, 512 * expansion)
  shapes['fc.bias'] = (1000,)
  return shapes


def _random_state_dict(depth, seed=0):
  rng = np.random.default_rng(seed)
  state = {}
  for key, shape in _torch_shapes(depth).items():
    if key.endswith('num_batches_tracked'):
      state[key] = np.array(1234, np.int64)
    elif key.endswith('running_var'):
      state[key] = rng.uniform(0.5, 2.0, shape).astype(np.float32)
    else:
      state[key] = rng.normal(size=shape).astype(np.float32)
  return state


@pytest.fixture(scope='module')
def r18(tmp_path_factory):
  state = _random_state_dict(18)
  path = tmp_path_factory.mktemp('pretrained') / 'resnet18.safetensors'
  save_file(state, str(path))
  return str(path), state


def _leaf(tree, path):
  for key in path:
    tree = tree[key]
  return tree


def test_every_parameter_arrives_where_it_belongs(r18):
  path, state = r18
  loaded = pretrained.load_resnet(path, 18)
  init = resnet.ResNet(depth=18).init(jax.random.key(0), jnp.zeros((1, 32, 32, 3)))
  # The same tree as the model's own variables, leaf for leaf, float32.
  assert jax.tree.structure(loaded) == jax.tree.structure({'params': init['params'],
                                                           'batch_stats': init['batch_stats']})
  for leaf, want in zip(jax.tree.leaves(loaded), jax.tree.leaves(init)):
    assert leaf.shape == want.shape and leaf.dtype == np.float32
  # Spot checks written out by hand: kernels OIHW -> HWIO, BatchNorm weight -> scale, running stats -> batch_stats.
  np.testing.assert_array_equal(loaded['params']['conv1']['kernel'][2, 5, 1, 17], state['conv1.weight'][17, 1, 2, 5])
  np.testing.assert_array_equal(loaded['params']['layer2_0']['downsample_conv']['kernel'][0, 0, 40, 100],
                                state['layer2.0.downsample.0.weight'][100, 40, 0, 0])
  np.testing.assert_array_equal(loaded['params']['layer3_1']['bn2']['scale'], state['layer3.1.bn2.weight'])
  np.testing.assert_array_equal(loaded['params']['layer4_0']['downsample_bn']['bias'],
                                state['layer4.0.downsample.1.bias'])
  np.testing.assert_array_equal(loaded['batch_stats']['bn1']['mean'], state['bn1.running_mean'])
  np.testing.assert_array_equal(loaded['batch_stats']['layer1_1']['bn1']['var'], state['layer1.1.bn1.running_var'])
  # And all of them: 20 convs + 20 BNs x 4 = 100 arrays, each equal to its source.
  names = resnet.torchvision_name_map(18)
  assert len(names) == 100
  for ours, theirs in names.items():
    want = state[theirs].transpose(2, 3, 1, 0) if ours[-1] == 'kernel' else state[theirs]
    np.testing.assert_array_equal(_leaf(loaded, ours), want, err_msg=str(ours))


def test_first_conv_matches_a_direct_numpy_convolution(r18):
  path, state = r18
  loaded = pretrained.load_resnet(path, 18)
  images = np.random.default_rng(1).normal(size=(2, 21, 26, 3)).astype(np.float32)
  forward = lambda v, x: resnet.ResNet(depth=18).apply(v, x, capture_intermediates=True, mutable=['intermediates'])
  _, inter = jax.jit(forward)(loaded, jnp.asarray(images))
  got = np.asarray(inter['intermediates']['conv1']['__call__'][0])
  # torch Conv2d(3, 64, 7, stride 2, padding 3, no bias) with OIHW weights, by explicit sums.
  weight = state['conv1.weight'].astype(np.float64)
  padded = np.pad(images.astype(np.float64), ((0, 0), (3, 3), (3, 3), (0, 0)))
  out_h, out_w = (21 + 6 - 7) // 2 + 1, (26 + 6 - 7) // 2 + 1
  want = np.zeros((2, out_h, out_w, 64))
  for i in range(7):
    for j in range(7):
      patch = padded[:, i:i + 2 * out_h:2, j:j + 2 * out_w:2, :]
      want += np.einsum('nhwc,oc->nhwo', patch, weight[:, :, i, j])
  assert got.shape == (2, 11, 13, 64)
  np.testing.assert_allclose(got, want, rtol=1e-4, atol=1e-4)


def test_resnet50_bottlenecks_and_every_name(tmp_path):
  # One constant per key identifies where each array went; shapes come from the hand-written architecture.
  shapes = _torch_shapes(50)
  state = {k: np.full(shape, float(i), np.float32) for i, (k, shape) in enumerate(shapes.items())}
  index = {k: float(i) for i, k in enumerate(shapes)}
  path = tmp_path / 'resnet50.safetensors'
  save_file(state, str(path))
  loaded = pretrained.load_resnet(str(path), 50)
  names = resnet.torchvision_name_map(50)
  assert len(names) == 53 + 53 * 4
  for ours, theirs in names.items():
    leaf = _leaf(loaded, ours)
    shape = shapes[theirs]
    assert leaf.shape == ((shape[2], shape[3], shape[1], shape[0]) if ours[-1] == 'kernel' else shape), ours
    assert np.all(leaf == index[theirs]), (ours, theirs)
  assert loaded['params']['layer3_5']['conv3']['kernel'].shape == (1, 1, 256, 1024)


def _error(state, depth):
  with pytest.raises(pretrained.PretrainedWeightsError) as error:
    pretrained.convert_state_dict(state, depth, source='weights.safetensors')
  return str(error.value)


def test_errors_name_what_does_not_fit(r18, tmp_path):
  _, state = r18
  broken = dict(state)
  del broken['layer2.1.bn1.running_var'], broken['layer4.0.conv2.weight']
  broken['layer1.0.se.fc1.weight'] = np.zeros((4, 64, 1, 1), np.float32)
  broken['head.weight'] = np.zeros(3, np.float32)
  message = _error(broken, 18)
  assert 'missing keys (2): layer2.1.bn1.running_var, layer4.0.conv2.weight' in message
  assert 'unexpected keys (2): head.weight, layer1.0.se.fc1.weight' in message

  wrong = dict(state, **{'layer3.0.conv1.weight': np.zeros((256, 128, 5, 5), np.float32)})
  assert 'layer3.0.conv1.weight has shape (256, 128, 5, 5), expected (256, 128, 3, 3)' in _error(wrong, 18)

  message = _error(state, 34)
  assert 'holds a ResNet-18' in message and 'depth is 34' in message and 'depth=18' in message
  assert 'holds a ResNet-18' in _error(state, 50)

  # A prefix shared by every key (DataParallel's 'module.') is removed; one that not all keys share is not.
  prefixed = {f'module.{k}': v for k, v in state.items()}
  converted = pretrained.convert_state_dict(prefixed, 18)
  np.testing.assert_array_equal(converted['params']['bn1']['scale'], state['bn1.weight'])
  assert 'unexpected keys (1): extra.bias' in _error(dict(prefixed, **{'extra.bias': np.zeros(1)}), 18)

  deep_stem = {k: v for k, v in state.items() if not k.startswith('conv1.')}
  deep_stem['conv1.0.weight'] = np.zeros((32, 3, 3, 3), np.float32)
  assert 'deep-stem' in _error(deep_stem, 18)



def test_file_errors(tmp_path):
  with pytest.raises(FileNotFoundError, match='does not exist'):
    pretrained.load_resnet(str(tmp_path / 'nope.safetensors'), 18)
  garbage = tmp_path / 'garbage.safetensors'
  garbage.write_bytes(b'not a safetensors file at all')
  with pytest.raises(pretrained.PretrainedWeightsError, match='not a readable .safetensors file'):
    pretrained.load_resnet(str(garbage), 18)
  # A hand-made file whose one tensor is bfloat16: the check reads the header, not the data.
  header = json.dumps({'conv1.weight': {'dtype': 'BF16', 'shape': [64, 3, 7, 7], 'data_offsets': [0, 18816]}})
  header = header.encode() + b' ' * (-len(header) % 8)
  path = tmp_path / 'bf16.safetensors'
  path.write_bytes(struct.pack('<Q', len(header)) + header + bytes(18816))
  with pytest.raises(pretrained.PretrainedWeightsError, match='conv1.weight is BF16'):
    pretrained.load_resnet(str(path), 18)


def test_init_state_starts_from_the_file(r18, tmp_path):
  path, state = r18
  config = config_utils.load_config('configs/synthetic.py:tiny')
  config.unlock()
  config.model.backbone.pretrained = path
  config.lock()
  mesh = sharding.make_mesh()
  model = train_lib.create_model(config)
  tx = train_lib.make_optimizer(config, train_lib.init_variables(config, model, abstract=True)['params'], 10)
  train_state = train_lib.init_state(config, model, tx, mesh)
  backbone = jax.device_get(train_state.params['backbone'])
  stats = jax.device_get(train_state.batch_stats['backbone'])
  np.testing.assert_array_equal(backbone['conv1']['kernel'], state['conv1.weight'].transpose(2, 3, 1, 0))
  np.testing.assert_array_equal(backbone['layer4_1']['bn2']['bias'], state['layer4.1.bn2.bias'])
  np.testing.assert_array_equal(stats['layer3_0']['downsample_bn']['var'], state['layer3.0.downsample.1.running_var'])
  for ours, theirs in resnet.torchvision_name_map(18).items():
    collection = backbone if ours[0] == 'params' else stats
    want = state[theirs].transpose(2, 3, 1, 0) if ours[-1] == 'kernel' else state[theirs]
    np.testing.assert_array_equal(_leaf(collection, ours[1:]), want, err_msg=str(ours))
  # The rest of the model is initialised as usual.
  assert np.any(np.asarray(jax.device_get(train_state.params['fpn']['lateral_convs_0']['kernel'])) != 0)

  # A file of another depth is refused before anything is compiled, naming both depths.
  other = tmp_path / 'resnet34_as_18.safetensors'
  save_file({k: np.zeros(s, np.float32) for k, s in _torch_shapes(34).items()}, str(other))
  config.unlock()
  config.model.backbone.pretrained = str(other)
  config.lock()
  with pytest.raises(pretrained.PretrainedWeightsError, match='holds a ResNet-34.*depth is 18'):
    train_lib.init_state(config, model, tx, mesh)
