"""ImageNet-pretrained ResNet backbones from `.safetensors` files (torchvision or timm names), without torch.

The original starts its backbone from torchvision's ImageNet ResNet weights. A file saved from a torchvision or a
plain timm ResNet-18/34/50/101 (`safetensors.torch.save_file(model.state_dict(), path)`) is read with the
`safetensors` package's numpy API and mapped onto `models.resnet.ResNet`:

  conv  '<name>.weight' [Cout, Cin, kh, kw] (OIHW)  -> params .../kernel [kh, kw, Cin, Cout] (HWIO)
  BN    '<name>.weight', '.bias'                    -> params .../scale, .../bias
        '<name>.running_mean', '.running_var'       -> batch_stats .../mean, .../var
  names 'layer2.0.downsample.0' -> 'layer2_0/downsample_conv' (`resnet.torchvision_name_map`)

The classifier ('fc.*') and the BatchNorm counters ('*.num_batches_tracked') have no counterpart and are skipped.
A prefix in front of the keys ('module.', 'model.', 'backbone.': whatever precedes the stem's 'conv1.weight') is
removed. Anything else that does not fit (a missing or unexpected key, a wrong shape, another depth, a dtype
numpy cannot hold) is an error that lists it.
timm's plain ResNets use exactly torchvision's names; its deep-stem variants ('resnet50d', ...) are other
architectures and are refused.
"""

import os
import re
from collections.abc import Mapping
from typing import Any

from absl import logging
import jax
import jax.numpy as jnp
import numpy as np

from nerfdet_jax import errors
from nerfdet_jax.models import resnet

# Keys of a torchvision / timm state dict that the backbone has no use for.
_SKIPPED = re.compile(r'^(fc\.(weight|bias)|.*\.num_batches_tracked)$')
# safetensors dtype names that numpy reads; the values are cast to float32.
_FLOAT_DTYPES = ('F16', 'F32', 'F64')


class PretrainedWeightsError(errors.UserError, ValueError):
  """A pretrained file that does not fit the configured backbone."""


def _key_prefix(keys: list[str], path: str) -> str:
  """The prefix in front of the stem's 'conv1.weight' (usually ''); keys without it are unexpected."""
  if 'conv1.weight' in keys:
    return ''
  stems = [k for k in keys if k.endswith('conv1.weight') and 'layer' not in k]
  if len(stems) == 1 and stems[0].endswith('.conv1.weight'):
    return stems[0][:-len('conv1.weight')]
  if any(k.startswith('conv1.0.') for k in keys):
    raise PretrainedWeightsError(
        f'{path} holds a deep-stem ResNet (keys conv1.0.*, as timm\'s resnet*d / resnet*c variants), not a plain '
        'ResNet: save a torchvision resnetXX or a plain timm resnetXX (e.g. resnet50.tv_in1k) instead.')
  raise PretrainedWeightsError(
      f'{path} has no stem convolution "conv1.weight" (nor one common prefix in front of it): it is not a '
      f'torchvision / timm ResNet state dict. First keys: {", ".join(sorted(keys)[:8])}.')


def _layout(keys) -> tuple[str, tuple[int, ...]]:
  """(block kind, blocks per stage) that torchvision-named keys describe."""
  keys = set(keys)
  kind = 'bottleneck' if 'layer1.0.conv3.weight' in keys else 'basic'
  blocks = []
  for stage in range(1, 5):
    count = 0
    while f'layer{stage}.{count}.conv1.weight' in keys:
      count += 1
    blocks.append(count)
  return kind, tuple(blocks)


def infer_depth(keys) -> int | None:
  """The ResNet depth (18 / 34 / 50 / 101) that torchvision-named keys describe, or None if none fits."""
  layout = _layout(keys)
  return next((depth for depth, known in resnet.RESNET_LAYERS.items() if known == layout), None)


def _expected_shapes(depth: int) -> dict[tuple[str, ...], tuple[int, ...]]:
  """{our variable path: shape} of ResNet(depth), from jax.eval_shape (nothing is computed)."""
  model = resnet.ResNet(depth=depth)
  abstract = jax.eval_shape(model.init, jax.random.key(0), jnp.zeros((1, 32, 32, 3), jnp.float32))
  shapes = {}
  for path, leaf in jax.tree_util.tree_leaves_with_path(abstract):
    shapes[tuple(str(getattr(entry, 'key', entry)) for entry in path)] = tuple(leaf.shape)
  return shapes


def _torch_shape(ours: tuple[str, ...], shape: tuple[int, ...]) -> tuple[int, ...]:
  return (shape[3], shape[2], shape[0], shape[1]) if ours[-1] == 'kernel' else shape


def _nest(flat: Mapping[tuple[str, ...], Any]) -> dict:
  tree: dict = {}
  for path, value in flat.items():
    node = tree
    for key in path[:-1]:
      node = node.setdefault(key, {})
    node[path[-1]] = value
  return tree


def convert_state_dict(state_dict: Mapping[str, Any], depth: int, source: str = 'the state dict') -> dict:
  """Maps a torchvision / timm ResNet state dict onto ResNet(depth)'s variables.

  Args:
    state_dict: {key: array} with torchvision names (conv weights OIHW, BN weight / bias / running_mean /
      running_var), e.g. `{k: v.numpy() for k, v in model.state_dict().items()}`.
    depth: 18, 34, 50 or 101 (config.model.backbone.depth).
    source: what to call the state dict in error messages (the file path).

  Returns:
    {'params': ..., 'batch_stats': ...}: nested dicts of float32 numpy arrays with the structure of
    `ResNet(depth).init(...)` (kernels HWIO), ready to replace variables['params']['backbone'] and
    variables['batch_stats']['backbone'] of NeRFDet (`replace_backbone`).

  Raises:
    PretrainedWeightsError: naming every missing / unexpected key, wrong shape, or the depth the file holds.
  """
  shapes = {k: tuple(np.shape(v)) for k, v in state_dict.items()}
  return _convert(state_dict.__getitem__, shapes, depth, source)


def _convert(get, shapes: Mapping[str, tuple[int, ...]], depth: int, source: str,
             dtypes: Mapping[str, str] | None = None) -> dict:
  """convert_state_dict on {key: shape} (and optional safetensors dtype names): every check runs before `get`
  (key -> array) reads a value, and only the keys that are used are read."""
  if depth not in resnet.RESNET_LAYERS:
    raise PretrainedWeightsError(f'ResNet depth {depth!r} is not supported; use one of '
                                 f'{sorted(resnet.RESNET_LAYERS)}.')
  keys = list(shapes)
  prefix = _key_prefix(keys, source)
  plain = {(k[len(prefix):] if k.startswith(prefix) else k): k for k in keys}
  found = infer_depth(plain)
  if found is not None and found != depth:
    raise PretrainedWeightsError(
        f'{source} holds a ResNet-{found}, but config.model.backbone.depth is {depth}: set '
        f'--config.model.backbone.depth={found} or use a ResNet-{depth} file.')
  names = resnet.torchvision_name_map(depth)
  wanted = set(names.values())
  missing = sorted(wanted - set(plain))
  unexpected = sorted(k for k in plain if k not in wanted and not _SKIPPED.match(k))
  problems = []
  if found is None:
    kind, blocks = _layout(plain)
    problems.append(f'its keys describe {kind} blocks {blocks} per stage, which is no ResNet-18/34/50/101')
  if missing:
    problems.append(f'missing keys ({len(missing)}): {", ".join(missing)}')
  if unexpected:
    problems.append(f'unexpected keys ({len(unexpected)}): {", ".join(sorted(plain[k] for k in unexpected))}')
  expected = _expected_shapes(depth)
  wrong = [f'{plain[theirs]} has shape {shapes[plain[theirs]]}, expected {_torch_shape(ours, expected[ours])}'
           for ours, theirs in names.items()
           if theirs in plain and tuple(shapes[plain[theirs]]) != _torch_shape(ours, expected[ours])]
  if wrong:
    problems.append(f'wrong shapes ({len(wrong)}): {"; ".join(wrong)}')
  if dtypes is not None:
    bad = sorted(f'{plain[t]} is {dtypes[plain[t]]}' for t in wanted & set(plain)
                 if dtypes[plain[t]] not in _FLOAT_DTYPES)
    if bad:
      problems.append(f'dtypes numpy cannot read or that are not floats ({len(bad)}): {", ".join(bad[:5])}; '
                      'save the state dict as float32 (model.float().state_dict())')
  if problems:
    raise PretrainedWeightsError(f'{source} does not fit a ResNet-{depth} backbone:\n  ' + '\n  '.join(problems))

  flat = {}
  for ours, theirs in names.items():
    value = np.asarray(get(plain[theirs]), np.float32)
    flat[ours] = np.ascontiguousarray(value.transpose(2, 3, 1, 0)) if ours[-1] == 'kernel' else value
  tree = _nest(flat)
  return {'params': tree['params'], 'batch_stats': tree['batch_stats']}


def load_resnet(path: str, depth: int) -> dict:
  """Reads a torchvision / timm ResNet-`depth` `.safetensors` file into our layout.

  Args:
    path: the file (`safetensors.torch.save_file(model.state_dict(), path)` of a torchvision / timm ResNet).
    depth: 18, 34, 50 or 101.

  Returns:
    {'params': ..., 'batch_stats': ...} as `convert_state_dict` (float32 numpy, kernels HWIO).

  Raises:
    FileNotFoundError: no such file. PretrainedWeightsError: the file does not fit (the message lists why).
  """
  from safetensors import safe_open  # pylint: disable=import-outside-toplevel
  from safetensors import SafetensorError  # pylint: disable=import-outside-toplevel
  path = os.path.abspath(os.path.expanduser(str(path)))
  if not os.path.isfile(path):
    raise errors.MissingInputError(
        f'Pretrained backbone file {path!r} does not exist (config.model.backbone.pretrained). '
        'See the README, "Pretrained backbones", for how to save one.')
  try:
    with safe_open(path, framework='np') as handle:
      slices = {k: handle.get_slice(k) for k in handle.keys()}
      shapes = {k: tuple(s.get_shape()) for k, s in slices.items()}
      dtypes = {k: str(s.get_dtype()) for k, s in slices.items()}
      converted = _convert(handle.get_tensor, shapes, depth, path, dtypes)
  except SafetensorError as error:
    raise PretrainedWeightsError(f'{path} is not a readable .safetensors file ({error}). Save the state dict '
                                 'with safetensors.torch.save_file(model.state_dict(), path).') from error
  logging.info('Read a ResNet-%d backbone from %s', depth, path)
  return converted


def load_backbone(config) -> dict | None:
  """The pretrained backbone named by config.model.backbone.pretrained, or None when it is ''."""
  path = str(config.model.backbone.pretrained)
  if not path:
    return None
  return load_resnet(path, int(config.model.backbone.depth))


def replace_backbone(variables: Mapping[str, Any], backbone: Mapping[str, Any]) -> dict:
  """`variables` with their 'backbone' entries of 'params' and 'batch_stats' replaced by `backbone`.

  Works on concrete and traced arrays alike (inside jit / eval_shape), so the state is built with the pretrained
  values before the optimiser state is created from it.

  Args:
    variables: NeRFDet variables {'params': {'backbone': ..., ...}, 'batch_stats': {'backbone': ..., ...}, ...}.
    backbone: {'params': ..., 'batch_stats': ...} of the same ResNet (`load_resnet`).

  Raises:
    PretrainedWeightsError: when the trees or shapes differ (e.g. another depth than the model's).
  """
  for collection in ('params', 'batch_stats'):
    have = variables.get(collection, {}).get('backbone')
    new = backbone.get(collection)
    if have is None or new is None:
      raise PretrainedWeightsError(f'replace_backbone: both trees need {collection!r}/backbone (and the pretrained '
                                   f'one {collection!r}).')
    have_paths = {jax.tree_util.keystr(p): np.shape(x) for p, x in jax.tree_util.tree_leaves_with_path(have)}
    new_paths = {jax.tree_util.keystr(p): np.shape(x) for p, x in jax.tree_util.tree_leaves_with_path(new)}
    if have_paths != new_paths:
      differ = sorted(k for k in set(have_paths) | set(new_paths) if have_paths.get(k) != new_paths.get(k))
      raise PretrainedWeightsError(
          f'The pretrained backbone does not fit the model\'s {collection}: {len(differ)} entries differ '
          f'(first: {", ".join(differ[:5])}). Is config.model.backbone.depth the depth of the file?')
  out = dict(variables)
  for collection in ('params', 'batch_stats'):
    tree = dict(variables[collection])
    tree['backbone'] = jax.tree.map(lambda old, x: jnp.asarray(x, old.dtype), variables[collection]['backbone'],
                                    backbone[collection])
    out[collection] = tree
  return out
