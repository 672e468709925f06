"""A TensorBoard event-file writer with no TensorFlow and no tensorboard import.

An event file is a sequence of TFRecords: uint64 little-endian length, masked CRC-32C of those 8 bytes, the
payload, masked CRC-32C of the payload. Each payload is a serialized `tensorflow.Event` protobuf, encoded here by
hand from the few fields we need:

  Event    { double wall_time = 1; int64 step = 2; string file_version = 3; Summary summary = 5; }
  Summary  { repeated Value value = 1; }
  Value    { string tag = 1; float simple_value = 2; Image image = 4; }
  Image    { int32 height = 1; int32 width = 2; int32 colorspace = 3; bytes encoded_image_string = 4; }

The first record carries file_version "brain.Event:2", which TensorBoard uses to recognise the format.
Only process 0 of a multi-host run should open a writer (several writers into one folder are valid but repeat
every point).
"""

import os
import pathlib
import socket
import struct
import time
from collections.abc import Mapping

import cv2
import numpy as np

_CRC32C_POLY = 0x82F63B78  # Castagnoli polynomial, bit-reflected.


def _crc32c_table() -> tuple[int, ...]:
  table = []
  for byte in range(256):
    crc = byte
    for _ in range(8):
      crc = (crc >> 1) ^ _CRC32C_POLY if crc & 1 else crc >> 1
    table.append(crc)
  return tuple(table)


_CRC32C_TABLE = _crc32c_table()


def crc32c(data: bytes) -> int:
  """CRC-32C (Castagnoli), as TFRecord framing uses: crc32c(b'123456789') == 0xE3069283."""
  crc = 0xFFFFFFFF
  table = _CRC32C_TABLE
  for byte in data:
    crc = table[(crc ^ byte) & 0xFF] ^ (crc >> 8)
  return crc ^ 0xFFFFFFFF


def masked_crc32c(data: bytes) -> int:
  """TFRecord's masked CRC: rotate right by 15 bits, add 0xA282EAD8 (mod 2^32)."""
  crc = crc32c(data)
  return (((crc >> 15) | (crc << 17)) + 0xA282EAD8) & 0xFFFFFFFF


def tfrecord(payload: bytes) -> bytes:
  """One TFRecord: length, masked CRC of the length, payload, masked CRC of the payload."""
  length = struct.pack('<Q', len(payload))
  return length + struct.pack('<I', masked_crc32c(length)) + payload + struct.pack('<I', masked_crc32c(payload))


# ------------------------------------------------------------------ protobuf wire format

_VARINT, _FIXED64, _BYTES, _FIXED32 = 0, 1, 2, 5


def _varint(value: int) -> bytes:
  # Negative int64 values are written as their 64-bit two's complement (10 bytes), as protobuf does.
  value &= 0xFFFFFFFFFFFFFFFF
  out = bytearray()
  while True:
    low = value & 0x7F
    value >>= 7
    if value:
      out.append(low | 0x80)
    else:
      out.append(low)
      return bytes(out)


def _key(field: int, wire_type: int) -> bytes:
  return _varint((field << 3) | wire_type)


def _int_field(field: int, value: int) -> bytes:
  return _key(field, _VARINT) + _varint(value)


def _bytes_field(field: int, value: bytes) -> bytes:
  return _key(field, _BYTES) + _varint(len(value)) + value


def _event(wall_time: float, step: int, *, file_version: str | None = None, summary: bytes | None = None) -> bytes:
  payload = _key(1, _FIXED64) + struct.pack('<d', wall_time) + _int_field(2, step)
  if file_version is not None:
    payload += _bytes_field(3, file_version.encode())
  if summary is not None:
    payload += _bytes_field(5, summary)
  return payload


def _scalar_value(tag: str, value: float) -> bytes:
  return _bytes_field(1, tag.encode()) + _key(2, _FIXED32) + struct.pack('<f', value)


def _image_value(tag: str, height: int, width: int, png: bytes) -> bytes:
  # colorspace 3 = RGB in TensorFlow's Summary.Image.
  image = _int_field(1, height) + _int_field(2, width) + _int_field(3, 3) + _bytes_field(4, png)
  return _bytes_field(1, tag.encode()) + _bytes_field(4, image)


def _summary(values: list[bytes]) -> bytes:
  return b''.join(_bytes_field(1, value) for value in values)


# ------------------------------------------------------------------ writer


def _check_tag(tag) -> str:
  if not isinstance(tag, str) or not tag:
    raise ValueError(f'SummaryWriter: a tag must be a non-empty string, got {tag!r}.')
  return tag


def _check_step(step) -> int:
  if isinstance(step, (bool, np.bool_)) or not isinstance(step, (int, np.integer)):
    # Also accepts 0-d integer arrays (a step fetched from a device).
    array = np.asarray(step)
    if array.ndim != 0 or not np.issubdtype(array.dtype, np.integer):
      raise ValueError(f'SummaryWriter: step must be an integer, got {step!r}.')
  return int(step)


def _check_value(tag: str, value) -> float:
  try:
    return float(value)
  except (TypeError, ValueError) as error:
    raise ValueError(f'SummaryWriter: the value for {tag!r} must be a real scalar, got {value!r}.') from error


class SummaryWriter:
  """Writes scalars and images to `<logdir>/events.out.tfevents.<int time>.<hostname>`, readable by TensorBoard.

  A second writer opened on the same folder in the same second gets a `.<n>` suffix instead of overwriting.
  Records are buffered; `flush()` pushes them to disk, `close()` (or leaving a `with` block) flushes and closes.

    with SummaryWriter(workdir) as writer:
      writer.scalars({'loss/total': 0.3, 'lr': 1e-4}, step=100)
      writer.image('val/render', rgb_uint8, step=100)
  """

  def __init__(self, logdir: str | os.PathLike):
    self.logdir = pathlib.Path(logdir).expanduser()
    self.logdir.mkdir(parents=True, exist_ok=True)
    wall_time = time.time()
    base = f'events.out.tfevents.{int(wall_time)}.{socket.gethostname()}'
    path = self.logdir / base
    copy = 0
    while True:
      try:
        self._file = open(path, 'xb')  # pylint: disable=consider-using-with
        break
      except FileExistsError:
        copy += 1
        path = self.logdir / f'{base}.{copy}'
    self.path = path
    self._file.write(tfrecord(_event(wall_time, 0, file_version='brain.Event:2')))
    self._file.flush()

  def _write_summary(self, values: list[bytes], step) -> None:
    if self._file is None:
      raise ValueError(f'SummaryWriter for {self.path} is closed; open a new one to write more.')
    self._file.write(tfrecord(_event(time.time(), _check_step(step), summary=_summary(values))))

  def scalar(self, tag: str, value, step: int) -> None:
    """One scalar (anything `float()` accepts: Python / numpy / 0-d device arrays), stored as float32."""
    self._write_summary([_scalar_value(_check_tag(tag), _check_value(tag, value))], step)

  def scalars(self, values: Mapping[str, object], step: int) -> None:
    """Several scalars at one step, in one event: {tag: value}."""
    values = [_scalar_value(_check_tag(tag), _check_value(tag, value)) for tag, value in values.items()]
    self._write_summary(values, step)

  def image(self, tag: str, image, step: int) -> None:
    """One RGB image: [H, W, 3] uint8, stored PNG-encoded."""
    image = np.asarray(image)
    if image.dtype != np.uint8 or image.ndim != 3 or image.shape[2] != 3:
      raise ValueError(f'SummaryWriter.image({tag!r}): expected an RGB uint8 array [H, W, 3], got {image.dtype} '
                       f'{image.shape}; convert floats in [0, 1] with '
                       '(np.clip(x, 0, 1) * 255).round().astype(np.uint8).')
    ok, png = cv2.imencode('.png', np.ascontiguousarray(image[..., ::-1]))  # OpenCV encodes BGR.
    if not ok:
      raise ValueError(f'SummaryWriter.image({tag!r}): PNG encoding failed for an image of shape {image.shape}.')
    self._write_summary([_image_value(_check_tag(tag), image.shape[0], image.shape[1], png.tobytes())], step)

  def flush(self) -> None:
    if self._file is not None:
      self._file.flush()

  def close(self) -> None:
    """Flushes and closes the file; calling it again does nothing."""
    if self._file is not None:
      self._file.close()
      self._file = None

  def __enter__(self) -> 'SummaryWriter':
    return self

  def __exit__(self, *exc_info) -> None:
    self.close()
