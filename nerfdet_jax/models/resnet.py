"""ResNet-18/34/50/101 image backbone in the torchvision layout (stride on the 3x3 conv of Bottleneck).

Images [N, H, W, 3], ImageNet-normalised RGB float -> stage outputs (C2, C3, C4, C5) at strides 4, 8, 16, 32.
By default every BatchNorm is frozen, as the original's `norm_cfg=BN(requires_grad=False)` + `norm_eval=True`: it
always normalises with its running statistics, which are never updated, and its scale / bias are not trained
(`frozen_param_mask`). `norm_eval=False` (for training from scratch, where there are no pretrained statistics)
uses batch statistics in training instead, updates the running ones (PyTorch's rule: momentum 0.1, unbiased batch
variance; `models.layers.BatchNorm`) and trains scale / bias outside frozen stages. Module names follow
torchvision ('conv1', 'bn1', 'layer1_0', ... with 'conv1', 'bn1', ..., 'downsample_conv', 'downsample_bn'), so
pretrained weights map one to one (`torchvision_name_map`).
"""

from collections.abc import Callable
import functools

import flax.linen as nn
import jax
import jax.numpy as jnp

from nerfdet_jax import errors
from nerfdet_jax.models.layers import BatchNorm, Conv2D

Array = jnp.ndarray

# depth -> (block kind, blocks per stage)
RESNET_LAYERS = {
    18: ('basic', (2, 2, 2, 2)),
    34: ('basic', (3, 4, 6, 3)),
    50: ('bottleneck', (3, 4, 6, 3)),
    101: ('bottleneck', (3, 4, 23, 3)),
}
EXPANSION = {'basic': 1, 'bottleneck': 4}
STAGE_WIDTHS = (64, 128, 256, 512)
STAGE_STRIDES = (1, 2, 2, 2)
BN_EPS = 1e-5  # torchvision

# torchvision / mmdet random init: kaiming normal, fan_out, relu gain (std sqrt(2 / (Cout k^2)), not truncated).
conv_kernel_init = nn.initializers.variance_scaling(2.0, 'fan_out', 'normal')


def _check_depth(depth: int) -> tuple[str, tuple[int, ...]]:
  if depth not in RESNET_LAYERS:
    raise errors.ConfigError(f'ResNet depth {depth!r} is not supported: set config.model.backbone.depth to one of '
                             f'{sorted(RESNET_LAYERS)}.')
  return RESNET_LAYERS[depth]


def _check_frozen_stages(frozen_stages: int) -> None:
  if frozen_stages not in range(-1, 5):
    raise errors.ConfigError(
        f'frozen_stages={frozen_stages!r} must be in -1..4 (-1: nothing, 0: stem, i: stem + layer1..i); '
        'set config.model.backbone.frozen_stages.')


def stage_channels(depth: int) -> tuple[int, ...]:
  """Channels of C2..C5: (64, 128, 256, 512) for ResNet-18/34, (256, 512, 1024, 2048) for 50/101."""
  kind, _ = _check_depth(depth)
  return tuple(width * EXPANSION[kind] for width in STAGE_WIDTHS)


def _conv(features: int, kernel: int, stride: int, name: str, dtype) -> Conv2D:
  # nn.Conv's parameters and value; conv2d picks a faster implementation per backend (XLA:CPU's own kernel
  # gradient is several times its forward).
  return Conv2D(features, kernel, stride, padding=kernel // 2, use_bias=False, kernel_init=conv_kernel_init,
                dtype=dtype, name=name)


def max_pool_3x3_s2(x: Array) -> Array:
  """nn.max_pool(x, (3, 3), (2, 2), padding=((1, 1), (1, 1))) as the max of 9 strided slices (one fused loop;
  XLA:CPU's reduce-window is several times slower). x: [N, H, W, C] -> [N, ceil(H / 2), ceil(W / 2), C]."""
  height, width = x.shape[1:3]
  out_h, out_w = (height - 1) // 2 + 1, (width - 1) // 2 + 1
  padded = jnp.pad(x, ((0, 0), (1, 1), (1, 1), (0, 0)), constant_values=-jnp.inf)
  out = None
  for a in range(3):
    for b in range(3):
      window = padded[:, a:a + 2 * out_h - 1:2, b:b + 2 * out_w - 1:2]
      out = window if out is None else jnp.maximum(out, window)
  return out


def _bn(name: str, dtype, batch_stats: bool) -> Callable[[Array], Array]:
  # batch_stats False: frozen running statistics, identical in training and evaluation (the original).
  return functools.partial(BatchNorm(epsilon=BN_EPS, dtype=dtype, name=name), train=batch_stats)


class BasicBlock(nn.Module):
  """torchvision BasicBlock: 3x3(stride) - BN - ReLU - 3x3 - BN, + identity (1x1(stride) + BN when the shape
  changes), ReLU. [N, H, W, Cin] -> [N, H / stride, W / stride, planes]."""
  planes: int                             # output channels (expansion 1)
  stride: int = 1                         # on conv1 and the shortcut
  downsample: bool = False                # projection shortcut (stride != 1 or Cin != planes)
  dtype: jnp.dtype = jnp.float32          # computation dtype; parameters stay float32
  batch_stats: bool = False               # BatchNorm with batch statistics (training with norm_eval=False)

  @nn.compact
  def __call__(self, x: Array) -> Array:
    norm = lambda name, dtype: _bn(name, dtype, self.batch_stats)
    out = _conv(self.planes, 3, self.stride, 'conv1', self.dtype)(x)
    out = nn.relu(norm('bn1', self.dtype)(out))
    out = _conv(self.planes, 3, 1, 'conv2', self.dtype)(out)
    out = norm('bn2', self.dtype)(out)
    identity = x
    if self.downsample:
      identity = _conv(self.planes, 1, self.stride, 'downsample_conv', self.dtype)(x)
      identity = norm('downsample_bn', self.dtype)(identity)
    return nn.relu(out + identity)


class Bottleneck(nn.Module):
  """torchvision Bottleneck (ResNet v1.5): 1x1 - BN - ReLU - 3x3(stride) - BN - ReLU - 1x1 (x4) - BN, + identity,
  ReLU. [N, H, W, Cin] -> [N, H / stride, W / stride, 4 planes]."""
  planes: int                             # bottleneck width; output channels are 4 * planes
  stride: int = 1                         # on conv2 (the 3x3) and the shortcut
  downsample: bool = False                # projection shortcut (stride != 1 or Cin != 4 planes)
  dtype: jnp.dtype = jnp.float32          # computation dtype; parameters stay float32
  batch_stats: bool = False               # BatchNorm with batch statistics (training with norm_eval=False)

  @nn.compact
  def __call__(self, x: Array) -> Array:
    norm = lambda name, dtype: _bn(name, dtype, self.batch_stats)
    out = _conv(self.planes, 1, 1, 'conv1', self.dtype)(x)
    out = nn.relu(norm('bn1', self.dtype)(out))
    out = _conv(self.planes, 3, self.stride, 'conv2', self.dtype)(out)
    out = nn.relu(norm('bn2', self.dtype)(out))
    out = _conv(self.planes * 4, 1, 1, 'conv3', self.dtype)(out)
    out = norm('bn3', self.dtype)(out)
    identity = x
    if self.downsample:
      identity = _conv(self.planes * 4, 1, self.stride, 'downsample_conv', self.dtype)(x)
      identity = norm('downsample_bn', self.dtype)(identity)
    return nn.relu(out + identity)


class ResNet(nn.Module):
  """ResNet backbone without the classifier: [N, H, W, 3] -> (C2, C3, C4, C5).

  C_i is [N, ceil(H / 2^i), ceil(W / 2^i), stage_channels(depth)[i - 2]] (ceil for odd sizes, as PyTorch's padded
  stride-2 convolutions and pooling give). The stem and the first `frozen_stages` stages get no gradient
  (lax.stop_gradient on the last frozen output); their parameters are marked by `frozen_param_mask`.
  """
  depth: int = 50                         # 18, 34, 50 or 101
  frozen_stages: int = 1                  # -1: none, 0: stem, i: stem + layer1..layer_i (the original: 1)
  dtype: jnp.dtype = jnp.float32          # computation dtype (bfloat16 allowed); parameters stay float32
  norm_eval: bool = True                  # frozen BatchNorm statistics (the original); False: batch statistics

  @nn.compact
  def __call__(self, images: Array, train: bool = False) -> tuple[Array, Array, Array, Array]:
    """images: [N, H, W, 3] ImageNet-normalised RGB. With norm_eval (the default) every BatchNorm is frozen and
    `train` changes nothing; otherwise BatchNorms outside the frozen stages use batch statistics when `train`."""
    kind, blocks = _check_depth(self.depth)
    _check_frozen_stages(self.frozen_stages)
    block_cls = BasicBlock if kind == 'basic' else Bottleneck
    expansion = EXPANSION[kind]

    x = images.astype(self.dtype)
    live = lambda stage: train and not self.norm_eval and stage > self.frozen_stages
    x = _conv(64, 7, 2, 'conv1', self.dtype)(x)
    x = nn.relu(_bn('bn1', self.dtype, live(0))(x))
    x = max_pool_3x3_s2(x)
    if self.frozen_stages == 0:
      x = jax.lax.stop_gradient(x)

    in_channels = 64
    outputs = []
    for stage, (width, stride, count) in enumerate(zip(STAGE_WIDTHS, STAGE_STRIDES, blocks), start=1):
      for index in range(count):
        block_stride = stride if index == 0 else 1
        downsample = index == 0 and (block_stride != 1 or in_channels != width * expansion)
        x = block_cls(width, block_stride, downsample, self.dtype, live(stage), name=f'layer{stage}_{index}')(x)
        in_channels = width * expansion
      if stage == self.frozen_stages:
        x = jax.lax.stop_gradient(x)
      outputs.append(x)
    return tuple(outputs)


def _is_batch_norm(name: str) -> bool:
  return name.startswith('bn') or name == 'downsample_bn'


def torchvision_name_map(depth: int) -> dict[tuple[str, ...], str]:
  """{our variable path: torchvision state_dict key} for every parameter and running statistic of ResNet(depth).

  Paths start with the collection: ('params', 'layer1_0', 'conv1', 'kernel') -> 'layer1.0.conv1.weight'.
  Conv kernels are ours [kh, kw, Cin, Cout] vs torchvision's [Cout, Cin, kh, kw] (a loader transposes them with
  (2, 3, 1, 0)); BN 'scale', 'bias', 'mean', 'var' are 'weight', 'bias', 'running_mean', 'running_var'.
  torchvision's 'num_batches_tracked' and 'fc.*' have no counterpart.
  """
  kind, blocks = _check_depth(depth)
  expansion = EXPANSION[kind]
  names: dict[tuple[str, ...], str] = {}

  def add_conv(ours: tuple[str, ...], theirs: str):
    names[('params',) + ours + ('kernel',)] = f'{theirs}.weight'

  def add_bn(ours: tuple[str, ...], theirs: str):
    names[('params',) + ours + ('scale',)] = f'{theirs}.weight'
    names[('params',) + ours + ('bias',)] = f'{theirs}.bias'
    names[('batch_stats',) + ours + ('mean',)] = f'{theirs}.running_mean'
    names[('batch_stats',) + ours + ('var',)] = f'{theirs}.running_var'

  add_conv(('conv1',), 'conv1')
  add_bn(('bn1',), 'bn1')
  in_channels = 64
  convs = 2 if kind == 'basic' else 3
  for stage, (width, stride, count) in enumerate(zip(STAGE_WIDTHS, STAGE_STRIDES, blocks), start=1):
    for index in range(count):
      ours, theirs = f'layer{stage}_{index}', f'layer{stage}.{index}'
      for conv in range(1, convs + 1):
        add_conv((ours, f'conv{conv}'), f'{theirs}.conv{conv}')
        add_bn((ours, f'bn{conv}'), f'{theirs}.bn{conv}')
      if index == 0 and (stride != 1 or in_channels != width * expansion):
        add_conv((ours, 'downsample_conv'), f'{theirs}.downsample.0')
        add_bn((ours, 'downsample_bn'), f'{theirs}.downsample.1')
      in_channels = width * expansion
  return names


def frozen_param_mask(params, frozen_stages: int = 1, norm_eval: bool = True):
  """Which backbone parameters the optimiser must leave alone.

  Args:
    params: the ResNet's 'params' collection (variables['params']), any pytree keyed by module names.
    frozen_stages: as ResNet.frozen_stages.
    norm_eval: as ResNet.norm_eval.

  Returns:
    A pytree of bools with the structure of `params`: True for the stem ('conv1', 'bn1') when frozen_stages >= 0,
    everything in layer1..layer_{frozen_stages}, and (with norm_eval) the scale / bias of every BatchNorm.
  """
  _check_frozen_stages(frozen_stages)
  frozen_tops = set()
  if frozen_stages >= 0:
    frozen_tops.update(('conv1', 'bn1'))

  def frozen(path, _):
    keys = [getattr(entry, 'key', str(entry)) for entry in path]
    top = keys[0]
    if top in frozen_tops:
      return True
    if top.startswith('layer') and '_' in top and int(top[len('layer'):top.index('_')]) <= frozen_stages:
      return True
    return norm_eval and any(_is_batch_norm(key) for key in keys[:-1])

  return jax.tree_util.tree_map_with_path(frozen, params)

