"""The event-file writer, read back with TensorBoard's own reader.

`tensorboard` is a test-only dependency (pyproject `test` extra): an independent decoder of our records and protobufs;
it runs without TensorFlow through its bundled stub.
"""

import re
import socket

import cv2
import numpy as np
import pytest
from tensorboard.backend.event_processing import event_accumulator
from tensorboard.backend.event_processing import event_file_loader
from tensorboard.compat.tensorflow_stub import errors as tb_errors
from tensorboard.compat.tensorflow_stub import pywrap_tensorflow as tb_stub

from nerfdet_jax import tensorboard as tb


def test_crc32c_known_vectors():
  assert tb.crc32c(b'123456789') == 0xE3069283
  assert tb.crc32c(b'') == 0
  # RFC 3720 (iSCSI) appendix B.4 test vectors.
  assert tb.crc32c(bytes(32)) == 0x8A9136AA
  assert tb.crc32c(b'\xff' * 32) == 0x62A8AB43
  assert tb.crc32c(bytes(range(32))) == 0x46DD794E
  assert tb.crc32c(bytes(range(31, -1, -1))) == 0x113FDB5C


def test_masked_crc32c_matches_tensorboard():
  rng = np.random.default_rng(0)
  for size in (0, 1, 7, 8, 255, 4096):
    data = rng.integers(0, 256, size, dtype=np.uint8).tobytes()
    assert tb.masked_crc32c(data) == tb_stub.masked_crc32c(data)


def _raw_events(path):
  return list(event_file_loader.LegacyEventFileLoader(str(path)).Load())


def test_scalars_and_image_round_trip(tmp_path):
  rng = np.random.default_rng(1)
  image = rng.integers(0, 256, (17, 23, 3), dtype=np.uint8)
  with tb.SummaryWriter(tmp_path / 'logs') as writer:
    writer.scalar('loss/total', 0.1, step=0)
    writer.scalars({'loss/total': 2.5, 'lr': np.float32(1e-4)}, step=10)
    writer.scalar('loss/total', np.array(-3.0), step=2**40)
    writer.image('val/render', image, step=10)
  assert writer.path.parent == tmp_path / 'logs'
  assert re.fullmatch(rf'events\.out\.tfevents\.\d+\.{re.escape(socket.gethostname())}', writer.path.name)

  events = _raw_events(writer.path)
  assert events[0].file_version == 'brain.Event:2' and events[0].step == 0
  assert [e.step for e in events[1:]] == [0, 10, 2**40, 10]
  assert all(e.wall_time >= events[0].wall_time > 1e9 for e in events)
  pairs = [(v.tag, v.simple_value) for v in events[2].summary.value]
  assert pairs == [('loss/total', 2.5), ('lr', float(np.float32(1e-4)))]
  image_value = events[4].summary.value[0]
  assert image_value.tag == 'val/render'
  assert (image_value.image.height, image_value.image.width, image_value.image.colorspace) == (17, 23, 3)

  # What TensorBoard shows: the accumulator, keeping every point.
  acc = event_accumulator.EventAccumulator(str(writer.path), size_guidance={'scalars': 0, 'images': 0})
  acc.Reload()
  assert set(acc.Tags()['scalars']) == {'loss/total', 'lr'} and acc.Tags()['images'] == ['val/render']
  loss = [(e.step, e.value) for e in acc.Scalars('loss/total')]
  assert loss == [(0, float(np.float32(0.1))), (10, 2.5), (2**40, -3.0)]
  [lr] = acc.Scalars('lr')
  assert (lr.step, lr.value) == (10, float(np.float32(1e-4)))
  [shown] = acc.Images('val/render')
  assert (shown.step, shown.height, shown.width) == (10, 17, 23)
  decoded = cv2.imdecode(np.frombuffer(shown.encoded_image_string, np.uint8), cv2.IMREAD_COLOR)[..., ::-1]
  np.testing.assert_array_equal(decoded, image)


def test_negative_step_and_flush(tmp_path):
  writer = tb.SummaryWriter(tmp_path)
  writer.scalar('x', 1.0, step=-5)
  writer.flush()
  # Readable before close: flush puts the records on disk.
  events = _raw_events(writer.path)
  assert events[1].step == -5 and events[1].summary.value[0].simple_value == 1.0
  writer.close()
  writer.close()  # a second close does nothing
  with pytest.raises(ValueError, match='is closed'):
    writer.scalar('x', 1.0, step=1)


def test_two_writers_in_one_second_do_not_collide(tmp_path, monkeypatch):
  monkeypatch.setattr(tb.time, 'time', lambda: 1700000000.25)
  with tb.SummaryWriter(tmp_path) as first, tb.SummaryWriter(tmp_path) as second:
    first.scalar('a', 1.0, step=1)
    second.scalar('b', 2.0, step=1)
  assert first.path.name == f'events.out.tfevents.1700000000.{socket.gethostname()}'
  assert second.path.name == first.path.name + '.1'
  assert [v.tag for e in _raw_events(first.path)[1:] for v in e.summary.value] == ['a']
  assert [v.tag for e in _raw_events(second.path)[1:] for v in e.summary.value] == ['b']
  assert _raw_events(second.path)[0].wall_time == 1700000000.25


def test_record_framing_is_checked_by_the_reader(tmp_path):
  # TensorBoard's record reader checks both CRCs of every record: ours pass, and one flipped payload byte fails.
  with tb.SummaryWriter(tmp_path) as writer:
    writer.scalar('x', 1.0, step=1)
  good = writer.path.read_bytes()
  reader = tb_stub.PyRecordReader_New(str(writer.path))
  payloads = []
  with pytest.raises(tb_errors.OutOfRangeError):
    while True:
      reader.GetNext()
      payloads.append(reader.record())
  assert len(payloads) == 2 and good == b''.join(tb.tfrecord(payload) for payload in payloads)
  corrupt = bytearray(good)
  corrupt[-6] ^= 0xFF  # the last payload byte but one (the final 4 bytes are its CRC)
  writer.path.write_bytes(bytes(corrupt))
  reader = tb_stub.PyRecordReader_New(str(writer.path))
  reader.GetNext()
  with pytest.raises(tb_errors.DataLossError, match='crc32 check'):
    reader.GetNext()


def test_user_errors(tmp_path):
  with tb.SummaryWriter(tmp_path) as writer:
    with pytest.raises(ValueError, match='RGB uint8'):
      writer.image('img', np.zeros((4, 4, 3), np.float32), step=0)
    with pytest.raises(ValueError, match='RGB uint8'):
      writer.image('img', np.zeros((4, 4), np.uint8), step=0)
    with pytest.raises(ValueError, match='step must be an integer'):
      writer.scalar('x', 1.0, step=1.5)
    with pytest.raises(ValueError, match='non-empty string'):
      writer.scalar('', 1.0, step=1)
    with pytest.raises(ValueError, match="value for 'x' must be a real scalar"):
      writer.scalar('x', 'high', step=1)
    writer.scalar('x', 1.0, step=np.int64(3))
  assert [e.step for e in _raw_events(writer.path)] == [0, 3]
