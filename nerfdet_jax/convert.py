"""The original NeRF-Det's released weights as a run folder of this project, without PyTorch.

  python -m nerfdet_jax.convert --src=nerfdet_res50.pth --config=configs/scannet.py --out=runs/nerfdet_r50
  python eval.py --ckpt=runs/nerfdet_r50

`--src` is a checkpoint of the original (mmdetection3d 0.8, facebookresearch/NeRF-Det) or of its mmdetection3d
1.x port (`projects/NeRF-Det`): an mmcv `.pth` ({'meta', 'state_dict', 'optimizer'}), a bare state dict, or a
`.safetensors` file, read by `torch_files` (no code from the file runs). `--out` becomes a run folder that
`eval.py --ckpt` takes as it is: `config.json` (the `--config` given), `checkpoints/0/state` (orbax: params,
batch statistics, step 0) and `conversion.json` (the source file, its SHA-256, the naming scheme, the keys left
unused). It is written under a temporary name and renamed when complete; an existing `--out` is refused.

Names and layouts (the original's -> ours):
  backbone.*                          -> backbone/* (torchvision names, `resnet.torchvision_name_map`)
  neck.lateral_convs.{i}.conv         -> fpn/lateral_convs_{i}        neck.fpn_convs.0.conv -> fpn/fpn_convs_0
  mapping.0                           -> mapping
  nerf_mlp.mlp.base.hidden_layers.{i} -> gmlp/trunk_{i}               nerf_mlp.mlp.sigma_layer.output_layer -> sigma_head
  nerf_mlp.mlp.bottleneck_layer.output_layer -> gmlp/bottleneck
  nerf_mlp.mlp.rgb_layer.hidden_layers.0 / .output_layer             -> gmlp/color_hidden / color_out
  neck_3d.down_layer_{i}.{j}.conv1 / norm1 / conv2 / norm2 / downsample.0 / downsample.1
                                      -> neck/down_layer_{i}/block_{j}/conv1 / norm1 / conv2 / norm2 / downsample_*
     (mmdetection3d 1.x: conv0.conv / conv0.bn / conv1.conv / conv1.bn / downsample.conv / downsample.bn)
  neck_3d.up_block_{i}.0 / .1 / .3 / .4 -> neck/up_block_{i}/upsample / upsample_norm / conv / norm
  neck_3d.out_block_{i}.0 / .1        -> neck/out_block_{i}/conv / norm
  bbox_head.cls_conv / centerness_conv / reg_conv (1.x: conv_cls / conv_center / conv_reg) -> head/*
  bbox_head.scales.{i}.scale          -> head/scale_{i}
  Conv2d weight [O, I, kh, kw] -> kernel [kh, kw, I, O]; Conv3d [O, I, kx, ky, kz] -> [kx, ky, kz, I, O];
  ConvTranspose3d [I, O, kx, ky, kz] -> [kx, ky, kz, I, O] (not flipped); Linear weight [O, I] -> kernel [I, O];
  BatchNorm weight / bias / running_mean / running_var -> scale / bias (params), mean / var (batch_stats).

Knowingly unused: the modules the released forward never calls (`cov`, `mean_mapping`, `cov_mapping`,
`mapping_2d`), the FPN's P3-P5 output convolutions (only P2 is computed), the positional encoders' constant
`scales` buffers and BatchNorm's `num_batches_tracked`. Anything else that does not fit (a missing or unexpected
key, a wrong shape, a non-float dtype, another backbone depth) is one error that lists it all.
"""

import hashlib
import json
import os
import re
import shutil
from collections.abc import Mapping
from typing import Any

from absl import app
from absl import flags
import flax.traverse_util
import jax
import ml_collections
import numpy as np
import orbax.checkpoint as ocp

from nerfdet_jax import checkpoint as ckpt_lib
from nerfdet_jax import cli
from nerfdet_jax import errors
from nerfdet_jax import files
from nerfdet_jax import pretrained
from nerfdet_jax import torch_files
from nerfdet_jax import train_lib
from nerfdet_jax.models import resnet

SCHEMES = ('nerfdet', 'mmdet3d_1x')
CONVERSION_FILE = 'conversion.json'

# Keys of the original's checkpoints that no computation of the released models reads.
KNOWN_UNUSED = re.compile(
    r'^(cov|mean_mapping|cov_mapping|mapping_2d)\.'
    r'|^neck\.fpn_convs\.[1-9]\d*\.'
    r'|^nerf_mlp\.(posi_encoder|view_encoder)\.scales$'
    r'|\.num_batches_tracked$')

_GMLP = {'trunk': 'mlp.base.hidden_layers', 'sigma_head': 'mlp.sigma_layer.output_layer',
         'bottleneck': 'mlp.bottleneck_layer.output_layer', 'color_hidden': 'mlp.rgb_layer.hidden_layers.0',
         'color_out': 'mlp.rgb_layer.output_layer'}
_BLOCK = {'nerfdet': {'conv1': 'conv1', 'norm1': 'norm1', 'conv2': 'conv2', 'norm2': 'norm2',
                      'downsample_conv': 'downsample.0', 'downsample_norm': 'downsample.1'},
          'mmdet3d_1x': {'conv1': 'conv0.conv', 'norm1': 'conv0.bn', 'conv2': 'conv1.conv', 'norm2': 'conv1.bn',
                         'downsample_conv': 'downsample.conv', 'downsample_norm': 'downsample.bn'}}
_UP_BLOCK = {'upsample': '0', 'upsample_norm': '1', 'conv': '3', 'norm': '4'}
_OUT_BLOCK = {'conv': '0', 'norm': '1'}
_HEAD = {'nerfdet': {'cls_conv': 'cls_conv', 'centerness_conv': 'centerness_conv', 'reg_conv': 'reg_conv'},
         'mmdet3d_1x': {'cls_conv': 'conv_cls', 'centerness_conv': 'conv_center', 'reg_conv': 'conv_reg'}}
_LEAF = {'kernel': 'weight', 'bias': 'bias', 'scale': 'weight', 'mean': 'running_mean', 'var': 'running_var'}


class ConversionError(errors.UserError, ValueError):
  """A checkpoint that does not fit the configured model."""


def _module_index(name: str) -> tuple[str, str]:
  """'lateral_convs_2' -> ('lateral_convs', '2')."""
  base, _, index = name.rpartition('_')
  return base, index


def source_name(path: tuple[str, ...], scheme: str, backbone_names: Mapping[tuple[str, ...], str]) -> str:
  """The original's state-dict key of our variable `path` (collection first: ('params', 'fpn', ...))."""
  collection, top, *rest = path
  leaf = _LEAF.get(rest[-1], '') if rest else ''
  if top == 'backbone':
    return 'backbone.' + backbone_names[(collection,) + tuple(rest)]
  if top == 'fpn':
    base, index = _module_index(rest[0])
    return f'neck.{base}.{index}.conv.{leaf}'
  if top == 'mapping':
    return f'mapping.0.{leaf}'
  if top == 'gmlp':
    base, index = _module_index(rest[0])
    if base == 'trunk':
      return f'nerf_mlp.{_GMLP["trunk"]}.{index}.{leaf}'
    return f'nerf_mlp.{_GMLP[rest[0]]}.{leaf}'
  if top == 'neck':
    kind, index = _module_index(rest[0])
    if kind == 'down_layer':
      _, block = _module_index(rest[1])
      return f'neck_3d.down_layer_{index}.{block}.{_BLOCK[scheme][rest[2]]}.{leaf}'
    table = _UP_BLOCK if kind == 'up_block' else _OUT_BLOCK
    return f'neck_3d.{rest[0]}.{table[rest[1]]}.{leaf}'
  if top == 'head':
    if rest[0].startswith('scale_'):
      return f'bbox_head.scales.{_module_index(rest[0])[1]}.scale'
    return f'bbox_head.{_HEAD[scheme][rest[0]]}.{leaf}'
  raise ConversionError(f'No name in the original for our variable {"/".join(path)}')


def to_ours(value: np.ndarray, path: tuple[str, ...]) -> np.ndarray:
  """The original's layout -> ours (see the module docstring)."""
  if path[-1] != 'kernel':
    return value
  if value.ndim == 2:                                   # Linear [O, I]
    return value.T
  if value.ndim == 4:                                   # Conv2d [O, I, kh, kw]
    return value.transpose(2, 3, 1, 0)
  if path[-2] == 'upsample':                            # ConvTranspose3d [I, O, kx, ky, kz]
    return value.transpose(2, 3, 4, 0, 1)
  return value.transpose(2, 3, 4, 1, 0)                 # Conv3d [O, I, kx, ky, kz]


def _their_shape(shape: tuple[int, ...], path: tuple[str, ...]) -> tuple[int, ...]:
  """The shape the original stores for our variable of `shape` (the inverse of `to_ours` on shapes)."""
  probe = np.empty(shape, np.bool_)
  if path[-1] != 'kernel':
    return shape
  if len(shape) == 2:
    return probe.T.shape
  if len(shape) == 4:
    return probe.transpose(3, 2, 0, 1).shape
  if path[-2] == 'upsample':
    return probe.transpose(3, 4, 0, 1, 2).shape
  return probe.transpose(4, 3, 0, 1, 2).shape


def detect_scheme(keys) -> str:
  """'mmdet3d_1x' when the head's convolutions carry the port's names, else 'nerfdet' (the original)."""
  return 'mmdet3d_1x' if any(k.startswith('bbox_head.conv_cls.') for k in keys) else 'nerfdet'


def _strip_prefix(state_dict: Mapping[str, np.ndarray]) -> dict[str, np.ndarray]:
  """Removes a 'module.' (DistributedDataParallel) prefix that every key carries."""
  if state_dict and all(k.startswith('module.') for k in state_dict):
    return {k[len('module.'):]: v for k, v in state_dict.items()}
  return dict(state_dict)


def convert_state_dict(state_dict: Mapping[str, np.ndarray], config: ml_collections.ConfigDict,
                       source: str = 'the state dict') -> tuple[dict, dict]:
  """The original's state dict -> ({'params', 'batch_stats'} of the model `config` builds, report).

  The report: {'scheme': 'nerfdet' | 'mmdet3d_1x', 'unused': [keys knowingly left out]}. Raises ConversionError
  listing every missing, unexpected, wrongly shaped or non-float key (and the backbone depth the file holds when
  it is not config.model.backbone.depth).
  """
  state_dict = _strip_prefix(state_dict)
  scheme = detect_scheme(state_dict)
  depth = config.model.backbone.depth
  backbone_keys = [k[len('backbone.'):] for k in state_dict if k.startswith('backbone.')]
  found = pretrained.infer_depth(backbone_keys) if backbone_keys else None
  if found is not None and found != depth:
    raise ConversionError(f'{source} holds a ResNet-{found} backbone, but config.model.backbone.depth is {depth}: '
                          f'use a config with depth {found} (configs/scannet.py:r101 for the R101 model).')
  abstract = train_lib.init_variables(config, abstract=True)
  targets = {}
  for collection in ('params', 'batch_stats'):
    for path, leaf in flax.traverse_util.flatten_dict(abstract.get(collection, {})).items():
      targets[(collection,) + path] = tuple(leaf.shape)
  backbone_names = resnet.torchvision_name_map(depth)
  names = {path: source_name(path, scheme, backbone_names) for path in targets}
  wanted = set(names.values())
  missing = sorted(wanted - set(state_dict))
  unused = sorted(k for k in state_dict if k not in wanted and KNOWN_UNUSED.search(k))
  unexpected = sorted(k for k in state_dict if k not in wanted and not KNOWN_UNUSED.search(k))
  wrong, bad_dtype = [], []
  for path, theirs in sorted(names.items()):
    if theirs not in state_dict:
      continue
    value = state_dict[theirs]
    expected = _their_shape(targets[path], path)
    if tuple(value.shape) != expected:
      wrong.append(f'{theirs} has shape {tuple(value.shape)}, expected {expected} (for {"/".join(path)})')
    if not np.issubdtype(value.dtype, np.floating) and value.dtype.name != 'bfloat16':
      bad_dtype.append(f'{theirs} is {value.dtype}')
  problems = []
  if missing:
    problems.append(f'missing keys ({len(missing)}): {", ".join(missing)}')
  if unexpected:
    problems.append(f'unexpected keys ({len(unexpected)}): {", ".join(unexpected)}')
  if wrong:
    problems.append(f'wrong shapes ({len(wrong)}): {"; ".join(wrong)}')
  if bad_dtype:
    problems.append(f'not floating point ({len(bad_dtype)}): {", ".join(bad_dtype)}')
  if problems:
    raise ConversionError(f'{source} does not fit the model of this config (scheme {scheme}):\n  '
                          + '\n  '.join(problems))
  flat = {path: np.array(to_ours(np.asarray(state_dict[theirs], np.float32), path), order='C')  # keeps 0-d
          for path, theirs in names.items()}
  tree = flax.traverse_util.unflatten_dict(flat)
  variables = {'params': tree.get('params', {}), 'batch_stats': tree.get('batch_stats', {})}
  return variables, {'scheme': scheme, 'unused': unused}


def _sha256(path: str) -> str:
  digest = hashlib.sha256()
  with open(path, 'rb') as f:
    for block in iter(lambda: f.read(1 << 20), b''):
      digest.update(block)
  return digest.hexdigest()


def write_run(out: str, config: ml_collections.ConfigDict, variables: Mapping[str, Any],
              record: Mapping[str, Any]) -> str:
  """Writes the run folder `out` (config.json, checkpoints/0/state, conversion.json) under a temporary name and
  renames it into place; an existing `out` is refused. Returns the absolute path."""
  out = os.path.abspath(os.path.expanduser(out))
  if os.path.exists(out):
    raise errors.OutputExistsError(f'--out={out} exists; choose a new folder (a converted run is never overwritten).')
  os.makedirs(os.path.dirname(out), exist_ok=True)
  partial = f'{out}.partial-{os.getpid()}'
  shutil.rmtree(partial, ignore_errors=True)
  try:
    os.makedirs(partial)
    ckpt_lib.write_config(partial, config)
    state = {'params': variables['params'], 'batch_stats': variables['batch_stats'], 'step': np.int32(0)}
    checkpointer = ocp.StandardCheckpointer()
    checkpointer.save(os.path.join(partial, ckpt_lib.CHECKPOINT_DIR, '0', 'state'), state)
    checkpointer.wait_until_finished()
    checkpointer.close()
    files.write_json_atomic(os.path.join(partial, CONVERSION_FILE), dict(record), indent=2)
    os.rename(partial, out)
  except BaseException:
    shutil.rmtree(partial, ignore_errors=True)
    raise
  return out


def convert(src: str, config: ml_collections.ConfigDict, out: str) -> str:
  """Reads `src`, converts it for `config` and writes the run folder `out` (see the module docstring)."""
  src = os.path.abspath(os.path.expanduser(src))
  state_dict = torch_files.read_state_dict(src)
  variables, report = convert_state_dict(state_dict, config, source=src)
  record = {'source': src, 'sha256': _sha256(src), 'scheme': report['scheme'],
            'converted': sum(int(np.size(v)) for v in jax.tree.leaves(variables)),
            'unused_keys': report['unused']}
  return write_run(out, config, variables, record)


_SRC = flags.DEFINE_string('src', None, "The original's checkpoint (.pth / .pt / .safetensors).")
_OUT = flags.DEFINE_string('out', None, 'The run folder to write (must not exist).')
_CONFIG = cli.define_config_file('config', None, 'Config file, path[:variant,...] (e.g. '
                                          'configs/scannet.py, configs/scannet.py:r101).', lock_config=True)


def main(argv):
  cli.quiet_library_logs()
  if len(argv) > 1:
    raise app.UsageError(f'Unexpected arguments: {argv[1:]}')
  if not _SRC.value or not _OUT.value or _CONFIG.value is None:
    raise app.UsageError('--src, --config and --out are required.')
  try:
    out = convert(_SRC.value, _CONFIG.value, _OUT.value)
  except (ConversionError, torch_files.CheckpointFileError, FileExistsError, FileNotFoundError) as e:
    raise SystemExit(f'nerfdet_jax.convert: {e}') from None
  with open(os.path.join(out, CONVERSION_FILE)) as f:
    record = json.load(f)
  print(f'Wrote {out} ({record["converted"]:,} values, scheme {record["scheme"]}, '
        f'{len(record["unused_keys"])} keys knowingly unused). Evaluate with: python eval.py --ckpt={out}')


if __name__ == '__main__':
  cli.run(main)
