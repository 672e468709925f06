"""PyTorch checkpoint files (`torch.save`, zip format) and `.safetensors` files read into numpy, without PyTorch.

A `.pth` file of PyTorch >= 1.6 is a zip archive `<name>/data.pkl` (a pickle of the saved object) beside one raw
little-endian buffer per tensor storage (`<name>/data/<key>`). The pickle names the functions that rebuild its
tensors (`torch._utils._rebuild_tensor_v2`) and its storage types (`torch.FloatStorage`, ...) as globals; an
ordinary `pickle.load` would import and call whatever globals the file names, so a checkpoint could run code.
`read_pth` uses an unpickler that resolves only the globals a state dict needs, to stand-ins written here, and
refuses any other global (`os.system`, `builtins.eval`, any class) before anything from the file runs:

  torch._utils._rebuild_tensor_v2 / _rebuild_tensor / _rebuild_parameter  -> numpy arrays
  torch.<Dtype>Storage, torch.UntypedStorage                               -> their numpy dtype
  collections.OrderedDict                                                   -> dict
  torch.Size                                                                -> tuple

mmcv checkpoints (`{'state_dict': ..., 'meta': ..., 'optimizer': ...}`) and bare state dicts both load:
`read_state_dict` returns the flat {name: array} of either.
"""

import collections
import os
import pickle
import zipfile
from typing import Any

import ml_dtypes
import numpy as np

from nerfdet_jax import errors


class CheckpointFileError(errors.UserError, ValueError):
  """A checkpoint file that cannot be read (not a checkpoint, truncated, or naming a forbidden global)."""


# torch storage type name -> numpy dtype of its elements.
_STORAGE_DTYPES = {
    'FloatStorage': np.float32, 'DoubleStorage': np.float64, 'HalfStorage': np.float16,
    'BFloat16Storage': ml_dtypes.bfloat16, 'LongStorage': np.int64, 'IntStorage': np.int32,
    'ShortStorage': np.int16, 'CharStorage': np.int8, 'ByteStorage': np.uint8, 'BoolStorage': np.bool_,
    'UntypedStorage': np.uint8,
}


class _StorageType:
  """Stand-in for a torch storage class: only its element dtype matters."""

  def __init__(self, name: str):
    self.name = name
    self.dtype = np.dtype(_STORAGE_DTYPES[name])


def _rebuild_tensor(storage: np.ndarray, storage_offset: int, size: tuple, stride: tuple, *unused) -> np.ndarray:
  """torch._utils._rebuild_tensor_v2(storage, offset, size, stride, requires_grad, hooks[, metadata]) in numpy:
  the strided view of the storage, copied (so the archive's buffers can be released)."""
  size, stride = tuple(int(s) for s in size), tuple(int(s) for s in stride)
  if not size:
    return np.array(storage[storage_offset])
  needed = storage_offset + 1 + sum((n - 1) * s for n, s in zip(size, stride)) if all(size) else 0
  if needed > storage.size:
    raise CheckpointFileError(f'a tensor of size {size} and stride {stride} at offset {storage_offset} reaches past '
                              f'its storage of {storage.size} elements: the file is damaged')
  view = np.lib.stride_tricks.as_strided(storage[storage_offset:], shape=size,
                                         strides=tuple(s * storage.itemsize for s in stride), writeable=False)
  return np.array(view)


def _rebuild_parameter(data: np.ndarray, *unused) -> np.ndarray:
  return data


def _torch_size(*args):
  return tuple(*args)


_ALLOWED_GLOBALS = {
    ('torch._utils', '_rebuild_tensor_v2'): _rebuild_tensor,
    ('torch._utils', '_rebuild_tensor'): _rebuild_tensor,
    ('torch._utils', '_rebuild_parameter'): _rebuild_parameter,
    ('collections', 'OrderedDict'): collections.OrderedDict,
    ('torch', 'Size'): _torch_size,
}
_ALLOWED_GLOBALS.update({('torch', name): _StorageType(name) for name in _STORAGE_DTYPES})


class _StateDictUnpickler(pickle.Unpickler):
  """Unpickles a `torch.save` archive's data.pkl with the stand-ins above and nothing else."""

  def __init__(self, file, archive: zipfile.ZipFile, prefix: str, path: str):
    super().__init__(file)
    self._archive, self._prefix, self._path = archive, prefix, path
    self._storages: dict[str, np.ndarray] = {}

  def find_class(self, module: str, name: str) -> Any:
    try:
      return _ALLOWED_GLOBALS[(module, name)]
    except KeyError:
      raise CheckpointFileError(
          f'{self._path} refers to the Python global {module}.{name}, which a state dict does not need; the file '
          'is refused without running anything from it. Only tensors, storages and dicts are read: re-save the '
          'weights alone (torch.save(model.state_dict(), path)) or as .safetensors.') from None

  def persistent_load(self, pid: Any) -> np.ndarray:
    # ('storage', storage type, key, location, numel): one raw buffer of the archive.
    if not (isinstance(pid, tuple) and len(pid) == 5 and pid[0] == 'storage' and isinstance(pid[1], _StorageType)):
      raise CheckpointFileError(f'{self._path} holds a persistent object {pid!r:.80} that is not a tensor storage')
    _, storage_type, key, _, numel = pid
    if key not in self._storages:
      name = f'{self._prefix}data/{key}'
      try:
        raw = self._archive.read(name)
      except KeyError:
        raise CheckpointFileError(f'{self._path} lacks the storage {name}: the file is incomplete') from None
      itemsize = storage_type.dtype.itemsize
      if storage_type.name != 'UntypedStorage' and len(raw) < int(numel) * itemsize:
        raise CheckpointFileError(f'{self._path}: storage {name} has {len(raw)} bytes, {int(numel) * itemsize} '
                                  'expected: the file is damaged')
      self._storages[key] = np.frombuffer(raw[:len(raw) // itemsize * itemsize], dtype=storage_type.dtype)
    return self._storages[key]


def read_pth(path: str) -> Any:
  """The object saved in a `torch.save` zip archive, with tensors as numpy arrays (see the module docstring)."""
  if not os.path.isfile(path):
    raise FileNotFoundError(f'{path} does not exist')
  try:
    archive = zipfile.ZipFile(path)
  except zipfile.BadZipFile as e:
    with open(path, 'rb') as f:
      head = f.read(2)
    hint = ('it is a legacy (PyTorch < 1.6) pickle file: re-save it with a current PyTorch, or as .safetensors'
            if head == b'\x80\x02' else 'the file is truncated or not a PyTorch checkpoint')
    raise CheckpointFileError(f'{path} is not a readable torch.save zip archive ({e}): {hint}') from None
  with archive:
    pickles = [n for n in archive.namelist() if n.endswith('data.pkl') and n.count('/') == 1]
    if len(pickles) != 1:
      raise CheckpointFileError(f'{path} is a zip archive without one <name>/data.pkl: not a torch.save file')
    prefix = pickles[0][:-len('data.pkl')]
    byteorder = prefix + 'byteorder'
    if byteorder in archive.namelist() and archive.read(byteorder).strip() != b'little':
      raise CheckpointFileError(f'{path} was saved on a big-endian machine; re-save it on a little-endian one')
    try:
      with archive.open(pickles[0]) as f:
        return _StateDictUnpickler(f, archive, prefix, path).load()
    except CheckpointFileError:
      raise
    except (pickle.UnpicklingError, EOFError, zipfile.BadZipFile, ValueError, TypeError, IndexError) as e:
      raise CheckpointFileError(f'{path}: its pickle cannot be read ({type(e).__name__}: {e}); the file is '
                                'damaged') from None


def read_safetensors(path: str) -> dict[str, np.ndarray]:
  from safetensors import SafetensorError  # pylint: disable=import-outside-toplevel
  from safetensors.numpy import load_file  # pylint: disable=import-outside-toplevel
  if not os.path.isfile(path):
    raise FileNotFoundError(f'{path} does not exist')
  try:
    return dict(load_file(path))
  except (SafetensorError, OSError, ValueError) as e:
    raise CheckpointFileError(f'{path} is not a readable .safetensors file ({e})') from None


def _flatten(tree: Any, prefix: str, out: dict[str, np.ndarray], path: str) -> None:
  for key, value in tree.items():
    name = f'{prefix}{key}'
    if isinstance(value, np.ndarray):
      out[name] = value
    elif isinstance(value, dict):
      _flatten(value, name + '.', out, path)
    else:
      raise CheckpointFileError(f'{path}: state dict entry {name!r} is a {type(value).__name__}, not a tensor')


def read_state_dict(path: str) -> dict[str, np.ndarray]:
  """{parameter name: array} of a `.pth` / `.pt` (a bare state dict or an mmcv checkpoint holding one under
  'state_dict') or a `.safetensors` file."""
  path = os.path.abspath(os.path.expanduser(path))
  if path.endswith('.safetensors'):
    return read_safetensors(path)
  saved = read_pth(path)
  if not isinstance(saved, dict):
    raise CheckpointFileError(f'{path} holds a {type(saved).__name__}, not a state dict')
  if 'state_dict' in saved and isinstance(saved['state_dict'], dict):
    saved = saved['state_dict']          # mmcv: {'meta', 'state_dict', 'optimizer'}
  elif 'model' in saved and isinstance(saved['model'], dict) and not isinstance(saved['model'], np.ndarray):
    saved = saved['model']               # other trainers' {'model': state_dict, ...}
  out: dict[str, np.ndarray] = {}
  _flatten(saved, '', out, path)
  if not out:
    raise CheckpointFileError(f'{path} holds no tensors')
  return out
