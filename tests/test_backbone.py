"""ResNet + FPN (P2): parameter counts, shapes and strides, frozen BatchNorm, masks, name map, block values."""

import itertools

import flax
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from nerfdet_jax.models import fpn as fpn_lib
from nerfdet_jax.models import resnet

# torchvision's published totals (with the 1000-class fc) minus the fc: in_features * 1000 + 1000.
TORCHVISION_TOTALS = {18: 11_689_512, 34: 21_797_672, 50: 25_557_032, 101: 44_549_160}
FC_IN = {18: 512, 34: 512, 50: 2048, 101: 2048}
LAYERS = {18: ('basic', [2, 2, 2, 2]), 34: ('basic', [3, 4, 6, 3]), 50: ('bottleneck', [3, 4, 6, 3]),
          101: ('bottleneck', [3, 4, 23, 3])}


def _count_from_layer_list(depth):
  """conv weights + BN (weight, bias) of a torchvision ResNet without fc, from its block list."""
  kind, blocks = LAYERS[depth]
  conv = lambda cin, cout, k: cin * cout * k * k
  bn = lambda c: 2 * c
  total = conv(3, 64, 7) + bn(64)
  inplanes = 64
  for planes, count in zip([64, 128, 256, 512], blocks):
    for index in range(count):
      if kind == 'basic':
        out = planes
        total += conv(inplanes, planes, 3) + bn(planes) + conv(planes, planes, 3) + bn(planes)
      else:
        out = planes * 4
        total += (conv(inplanes, planes, 1) + bn(planes) + conv(planes, planes, 3) + bn(planes)
                  + conv(planes, out, 1) + bn(out))
      if index == 0 and (planes != 64 or inplanes != out):
        total += conv(inplanes, out, 1) + bn(out)
      inplanes = out
  return total


def _shapes(module, *args, **kwargs):
  return jax.eval_shape(lambda *args: module.init(jax.random.key(0), *args, **kwargs), *args)


def _count(tree):
  return sum(int(np.prod(leaf.shape)) for leaf in jax.tree_util.tree_leaves(tree))


@pytest.mark.parametrize('depth', [18, 34, 50, 101])
def test_resnet_param_counts_and_name_map(depth):
  expected = _count_from_layer_list(depth)
  assert expected == TORCHVISION_TOTALS[depth] - (FC_IN[depth] * 1000 + 1000)
  images = jax.ShapeDtypeStruct((1, 64, 64, 3), jnp.float32)
  variables = _shapes(resnet.ResNet(depth), images)
  assert _count(variables['params']) == expected
  if depth == 50:
    assert expected == 23_508_032
  # The name map covers every parameter and running statistic exactly once, with distinct torchvision keys.
  flat = flax.traverse_util.flatten_dict(variables)
  names = resnet.torchvision_name_map(depth)
  assert set(names) == set(flat)
  assert len(set(names.values())) == len(names)
  n_bn = sum(1 for path in flat if path[-1] == 'mean')
  n_conv = sum(1 for path in flat if path[-1] == 'kernel')
  assert n_bn == n_conv and len(names) == n_conv + 4 * n_bn  # e.g. ResNet-50: 53 convs, 53 BN, 265 entries
  for path, key in names.items():
    shape = flat[path].shape
    if key.endswith('.weight') and len(shape) == 4:
      continue
    assert len(shape) == 1, (path, key)


def test_name_map_hand_picked_keys():
  names = resnet.torchvision_name_map(50)
  assert names[('params', 'conv1', 'kernel')] == 'conv1.weight'
  assert names[('batch_stats', 'bn1', 'var')] == 'bn1.running_var'
  assert names[('params', 'layer1_0', 'downsample_conv', 'kernel')] == 'layer1.0.downsample.0.weight'
  assert names[('params', 'layer3_5', 'bn3', 'scale')] == 'layer3.5.bn3.weight'
  assert names[('batch_stats', 'layer4_0', 'downsample_bn', 'mean')] == 'layer4.0.downsample.1.running_mean'
  assert ('params', 'layer1_1', 'downsample_conv', 'kernel') not in names
  names18 = resnet.torchvision_name_map(18)
  assert ('params', 'layer1_0', 'downsample_conv', 'kernel') not in names18  # 64 -> 64, stride 1
  assert names18[('params', 'layer2_0', 'downsample_bn', 'bias')] == 'layer2.0.downsample.1.bias'
  assert ('params', 'layer1_0', 'conv3', 'kernel') not in names18
  shapes = flax.traverse_util.flatten_dict(_shapes(resnet.ResNet(50), jax.ShapeDtypeStruct((1, 32, 32, 3),
                                                                                           jnp.float32)))
  # torchvision layer2.0.conv2.weight is [128, 128, 3, 3] (stride on the 3x3) and layer2.0.downsample.0 [512, 256, 1, 1].
  assert shapes[('params', 'layer2_0', 'conv2', 'kernel')].shape == (3, 3, 128, 128)
  assert shapes[('params', 'layer2_0', 'downsample_conv', 'kernel')].shape == (1, 1, 256, 512)


def _fpn_count(in_channels, out=256):
  return sum(c * out + out for c in in_channels) + 9 * out * out + out


@pytest.mark.parametrize('depth', [18, 50, 101])
def test_shapes_strides_and_fpn_count_at_240x320_and_239_rows(depth):
  channels = resnet.stage_channels(depth)
  backbone, neck = resnet.ResNet(depth), fpn_lib.FPN(256)
  for rows in (240, 239):
    images = jax.ShapeDtypeStruct((2, rows, 320, 3), jnp.float32)
    variables = _shapes(backbone, images)
    feats = jax.eval_shape(lambda v, x: backbone.apply(v, x), variables, images)
    assert [f.shape for f in feats] == [(2, 60, 80, channels[0]), (2, 30, 40, channels[1]),
                                        (2, 15, 20, channels[2]), (2, 8, 10, channels[3])]
    fpn_vars = _shapes(neck, feats)
    assert set(fpn_vars['params']) == {'lateral_convs_0', 'lateral_convs_1', 'lateral_convs_2', 'lateral_convs_3',
                                       'fpn_convs_0'}
    assert _count(fpn_vars) == _fpn_count(channels)
    p2 = jax.eval_shape(lambda v, f: neck.apply(v, f), fpn_vars, feats)
    assert p2.shape == (2, 60, 80, 256)  # stride 4
  if depth == 50:
    assert _fpn_count(channels) == 1_574_144


def test_nearest_indices_match_pytorch_formula():
  # F.interpolate(size=15) of 8 rows: floor(i * 8 / 15).
  np.testing.assert_array_equal(fpn_lib.nearest_indices(8, 15), [0, 0, 1, 1, 2, 2, 3, 3, 4, 4, 5, 5, 6, 6, 7])
  np.testing.assert_array_equal(fpn_lib.nearest_indices(30, 60), np.arange(60) // 2)
  np.testing.assert_array_equal(fpn_lib.nearest_indices(3, 5), [0, 0, 1, 1, 2])
  x = np.arange(2 * 3 * 4, dtype=np.float32).reshape(1, 2, 3, 4)
  out = fpn_lib.resize_nearest(jnp.asarray(x), (3, 7))
  np.testing.assert_array_equal(out[0], x[0][[0, 0, 1]][:, [0, 0, 0, 1, 1, 2, 2]])


def _np_conv2d(x, kernel, stride, padding, bias=None):
  """Direct 2D cross-correlation, [N, H, W, Cin] x [k, k, Cin, Cout], one output pixel at a time."""
  x = np.pad(np.asarray(x, np.float64), ((0, 0), (padding, padding), (padding, padding), (0, 0)))
  kernel = np.asarray(kernel, np.float64)
  k = kernel.shape[0]
  rows, cols = (x.shape[1] - k) // stride + 1, (x.shape[2] - k) // stride + 1
  out = np.zeros((x.shape[0], rows, cols, kernel.shape[-1]))
  for n, i, j in itertools.product(range(x.shape[0]), range(rows), range(cols)):
    out[n, i, j] = np.einsum('abi,abio->o', x[n, i * stride:i * stride + k, j * stride:j * stride + k], kernel)
  return out if bias is None else out + np.asarray(bias)


def _np_bn(x, params, stats):
  return (x - stats['mean']) / np.sqrt(np.asarray(stats['var'], np.float64) + 1e-5) * params['scale'] + params['bias']


def _randomise(variables, seed):
  """Numpy values for a (possibly eval_shape'd) variable tree: kernels ~ N(0, 1 / fan_in), BN affine and running
  statistics away from their init so that every one of them matters (and no RNG compilation is needed)."""
  rng = np.random.default_rng(seed)
  flat = {}
  for path, leaf in flax.traverse_util.flatten_dict(variables).items():
    if path[-1] == 'kernel':
      value = rng.standard_normal(leaf.shape) / np.sqrt(np.prod(leaf.shape[:-1]))
    elif path[-1] in ('scale', 'var'):
      value = rng.uniform(0.5, 1.5, leaf.shape)
    else:
      value = 0.2 * rng.standard_normal(leaf.shape)
    flat[path] = value.astype(np.float32)
  return flax.traverse_util.unflatten_dict(flat)


@pytest.mark.parametrize('kind', ['basic', 'bottleneck'])
def test_block_matches_numpy(kind):
  x = np.random.default_rng(0).standard_normal((1, 7, 6, 8)).astype(np.float32)
  block = (resnet.BasicBlock(6, stride=2, downsample=True) if kind == 'basic'
           else resnet.Bottleneck(3, stride=2, downsample=True))
  variables = _randomise(_shapes(block, x), seed=1)
  p, s = variables['params'], variables['batch_stats']
  relu = lambda v: np.maximum(v, 0)
  if kind == 'basic':
    out = relu(_np_bn(_np_conv2d(x, p['conv1']['kernel'], 2, 1), p['bn1'], s['bn1']))
    out = _np_bn(_np_conv2d(out, p['conv2']['kernel'], 1, 1), p['bn2'], s['bn2'])
  else:
    out = relu(_np_bn(_np_conv2d(x, p['conv1']['kernel'], 1, 0), p['bn1'], s['bn1']))
    out = relu(_np_bn(_np_conv2d(out, p['conv2']['kernel'], 2, 1), p['bn2'], s['bn2']))  # stride on the 3x3
    out = _np_bn(_np_conv2d(out, p['conv3']['kernel'], 1, 0), p['bn3'], s['bn3'])
  identity = _np_bn(_np_conv2d(x, p['downsample_conv']['kernel'], 2, 0), p['downsample_bn'], s['downsample_bn'])
  expected = relu(out + identity)
  got = block.apply(variables, x)
  assert got.shape == expected.shape == (1, 4, 3, 6 if kind == 'basic' else 12)
  np.testing.assert_allclose(got, expected, rtol=1e-4, atol=1e-4)


def test_fpn_matches_numpy_with_odd_sizes():
  rng = np.random.default_rng(2)
  feats = [rng.standard_normal((1, h, w, c)).astype(np.float32) for h, w, c in
           [(9, 8, 3), (5, 4, 4), (3, 2, 5), (2, 1, 6)]]
  module = fpn_lib.FPN(out_channels=4)
  variables = jax.jit(lambda f: module.init(jax.random.key(0), f))(feats)
  # Init: xavier uniform kernels, zero biases.
  lateral = variables['params']['lateral_convs_2']
  assert np.all(lateral['bias'] == 0) and np.abs(lateral['kernel']).max() <= np.sqrt(6 / (5 + 4))
  assert np.all(variables['params']['fpn_convs_0']['bias'] == 0)
  variables = _randomise(variables, seed=3)
  p = variables['params']
  laterals = [_np_conv2d(f, p[f'lateral_convs_{i}']['kernel'], 1, 0, p[f'lateral_convs_{i}']['bias'])
              for i, f in enumerate(feats)]

  def nearest(x, rows, cols):  # exact integer form of PyTorch's nearest source index
    r = [i * x.shape[1] // rows for i in range(rows)]
    c = [j * x.shape[2] // cols for j in range(cols)]
    return x[:, r][:, :, c]

  for i in (3, 2, 1):
    laterals[i - 1] = laterals[i - 1] + nearest(laterals[i], *laterals[i - 1].shape[1:3])
  expected = _np_conv2d(laterals[0], p['fpn_convs_0']['kernel'], 1, 1, p['fpn_convs_0']['bias'])
  np.testing.assert_allclose(module.apply(variables, feats), expected, rtol=1e-4, atol=1e-4)


def test_frozen_batch_norm_train_equals_eval_and_stats_unchanged():
  images = np.random.default_rng(4).standard_normal((2, 33, 47, 3)).astype(np.float32)
  model = resnet.ResNet(18)
  variables = _randomise(_shapes(model, images), seed=5)
  eval_out = jax.jit(lambda v, x: model.apply(v, x, train=False))(variables, images)
  train_out, updates = jax.jit(lambda v, x: model.apply(v, x, train=True, mutable=['batch_stats']))(variables, images)
  for a, b in zip(eval_out, train_out):
    np.testing.assert_array_equal(a, b)
  for a, b in zip(jax.tree_util.tree_leaves(variables['batch_stats']), jax.tree_util.tree_leaves(updates)):
    np.testing.assert_array_equal(a, b)
  # Odd input sizes follow PyTorch's padded stride-2 arithmetic: 33 -> 17 -> 9 -> 5 -> 3 -> 2.
  assert [o.shape[1:3] for o in eval_out] == [(9, 12), (5, 6), (3, 3), (2, 2)]


def test_resnet_init_follows_torchvision():
  x = np.zeros((1, 8, 8, 256), np.float32)
  block = resnet.BasicBlock(256)
  variables = jax.jit(lambda x: block.init(jax.random.key(0), x))(x)
  kernel = variables['params']['conv2']['kernel']  # [3, 3, 256, 256], fan_out 256 * 9
  np.testing.assert_allclose(np.std(kernel), np.sqrt(2 / (256 * 9)), rtol=0.02)
  # Not truncated: a normal sample this size has values beyond 3 std.
  assert np.abs(kernel).max() > 3 * np.sqrt(2 / (256 * 9))
  bn = variables['params']['bn2']
  stats = variables['batch_stats']['bn2']
  assert np.all(bn['scale'] == 1) and np.all(bn['bias'] == 0)
  assert np.all(stats['mean'] == 0) and np.all(stats['var'] == 1)
  assert all(leaf.dtype == jnp.float32 for leaf in jax.tree_util.tree_leaves(variables))
  # The ResNet's own convolutions use that initializer (the stem: fan_out 64 * 49).
  stem = resnet.conv_kernel_init(jax.random.key(1), (7, 7, 3, 64))
  np.testing.assert_allclose(np.std(stem), np.sqrt(2 / (64 * 49)), rtol=0.03)
  shapes = _shapes(resnet.ResNet(18), jax.ShapeDtypeStruct((1, 32, 32, 3), jnp.float32))
  assert shapes['params']['conv1']['kernel'].shape == (7, 7, 3, 64)


def _expected_frozen(path, frozen_stages):
  top, module = path[0], path[-2]
  if module.startswith('bn') or module == 'downsample_bn':
    return True
  if top in ('conv1', 'bn1'):
    return frozen_stages >= 0
  return int(top[5]) <= frozen_stages


@pytest.mark.parametrize('frozen_stages', [-1, 1, 2])
def test_frozen_param_mask(frozen_stages):
  params = _shapes(resnet.ResNet(50), jax.ShapeDtypeStruct((1, 32, 32, 3), jnp.float32))['params']
  mask = flax.traverse_util.flatten_dict(resnet.frozen_param_mask(params, frozen_stages))
  flat = flax.traverse_util.flatten_dict(params)
  assert set(mask) == set(flat)
  for path, frozen in mask.items():
    assert frozen == _expected_frozen(path, frozen_stages), path
  if frozen_stages == 1:
    trainable = sum(int(np.prod(flat[p].shape)) for p, f in mask.items() if not f)
    # Convs of layer2..layer4 only.
    assert trainable == sum(int(np.prod(flat[p].shape)) for p in flat if p[0][:6] in ('layer2', 'layer3', 'layer4')
                            and p[-1] == 'kernel')


def test_frozen_stages_get_no_gradient():
  images = np.random.default_rng(6).standard_normal((1, 32, 32, 3)).astype(np.float32)
  model = resnet.ResNet(18, frozen_stages=1)
  variables = _randomise(_shapes(model, images), seed=7)

  def loss(params):
    feats = model.apply({'params': params, 'batch_stats': variables['batch_stats']}, images)
    return sum(jnp.sum(jnp.square(f)) for f in feats)

  grads = flax.traverse_util.flatten_dict(jax.jit(jax.grad(loss))(variables['params']))
  for path, grad in grads.items():
    if path[0] in ('conv1', 'bn1') or path[0].startswith('layer1'):
      assert np.all(grad == 0), path
  assert np.abs(grads[('layer2_0', 'conv1', 'kernel')]).max() > 0


def test_bfloat16_compute_and_user_errors():
  images = jax.ShapeDtypeStruct((1, 64, 64, 3), jnp.float32)
  model = resnet.ResNet(18, dtype=jnp.bfloat16)
  variables = _shapes(model, images)
  assert all(leaf.dtype == jnp.float32 for leaf in jax.tree_util.tree_leaves(variables))
  feats = jax.eval_shape(lambda v, x: model.apply(v, x), variables, images)
  assert all(f.dtype == jnp.bfloat16 for f in feats)
  with pytest.raises(ValueError, match='config.model.backbone.depth'):
    resnet.ResNet(42).init(jax.random.key(0), np.zeros((1, 32, 32, 3), np.float32))
  with pytest.raises(ValueError, match='frozen_stages'):
    resnet.frozen_param_mask({}, frozen_stages=7)
