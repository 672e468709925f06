"""The training logs (`train_lib.MetricLogger`: metrics.jsonl + tensorboardX event files), read back with
TensorBoard's own reader.

`tensorboard` is a test-only dependency (pyproject `test` extra): an independent decoder of the event files; it
runs without TensorFlow through its bundled stub.
"""

import json
import os

import cv2
import numpy as np
import pytest
from tensorboard.backend.event_processing import event_accumulator

from nerfdet_jax import train_lib


def _accumulator(folder):
  [name] = [f for f in os.listdir(folder) if f.startswith('events.out.tfevents.')]
  acc = event_accumulator.EventAccumulator(str(folder / name), size_guidance={
      'scalars': 0, 'images': 0, 'histograms': 0, 'tensors': 0})
  acc.Reload()
  return acc, name


def test_scalars_image_histogram_and_text_round_trip(tmp_path):
  rng = np.random.default_rng(1)
  image = rng.integers(0, 256, (17, 23, 3), dtype=np.uint8)
  logger = train_lib.MetricLogger(str(tmp_path))
  logger.write(0, {'total': 0.1})
  logger.write(10, {'total': 2.5, 'lr': np.float32(1e-4), 'note': 'not a number'})
  logger.write(2**40, {'total': np.array(-3.0)}, prefix='val')
  logger.image('val/render', image, 10)
  edges = np.linspace(0.0, 1.0, 5)
  logger.histogram('val/opacity', [0, 3, 1, 0], edges, 10)
  logger.histogram('val/empty', [0, 0, 0, 0], edges, 10)         # nothing to show: not written
  logger.text('config', 'lr = 1e-3', 0)
  logger.close()

  acc, name = _accumulator(tmp_path)
  assert f'.{os.getpid()}.' in name
  assert set(acc.Tags()['scalars']) == {'train/total', 'train/lr', 'val/total'}
  assert [(e.step, e.value) for e in acc.Scalars('train/total')] == [(0, float(np.float32(0.1))), (10, 2.5)]
  [lr] = acc.Scalars('train/lr')
  assert (lr.step, lr.value) == (10, float(np.float32(1e-4)))
  [late] = acc.Scalars('val/total')
  assert (late.step, late.value) == (2**40, -3.0)
  [shown] = acc.Images('val/render')
  assert (shown.step, shown.height, shown.width) == (10, 17, 23)
  decoded = cv2.imdecode(np.frombuffer(shown.encoded_image_string, np.uint8), cv2.IMREAD_COLOR)[..., ::-1]
  np.testing.assert_array_equal(decoded, image)
  assert acc.Tags()['histograms'] == ['val/opacity']
  [histogram] = acc.Histograms('val/opacity')
  value = histogram.histogram_value
  assert histogram.step == 10 and value.num == 4 and (value.min, value.max) == (0.25, 0.75)
  assert list(value.bucket_limit) == [0.25, 0.5, 0.75, 1.0] and list(value.bucket) == [0, 3, 1, 0]
  assert value.sum == pytest.approx(3 * 0.375 + 0.625)
  [text] = acc.Tensors('config/text_summary')
  assert text.tensor_proto.string_val[0].decode() == 'lr = 1e-3'
  # metrics.jsonl holds every value, strings too; TensorBoard only the scalars.
  lines = [json.loads(line) for line in (tmp_path / 'metrics.jsonl').read_text().splitlines()]
  assert lines[1] == {'step': 10, 'train/total': 2.5, 'train/lr': float(np.float32(1e-4)), 'train/note':
                      'not a number'}


def test_bad_images_and_histograms_are_refused(tmp_path):
  logger = train_lib.MetricLogger(str(tmp_path))
  with pytest.raises(ValueError, match='RGB uint8'):
    logger.image('img', np.zeros((4, 4, 3), np.float32), 0)
  with pytest.raises(ValueError, match='RGB uint8'):
    logger.image('img', np.zeros((4, 4), np.uint8), 0)
  with pytest.raises(ValueError, match=r'\(3,\) counts for 5 edges'):
    logger.histogram('h', [1, 2, 3], np.linspace(0, 1, 5), 0)
  logger.close()


def test_two_loggers_of_one_folder_keep_their_own_files(tmp_path):
  """A restarted run opens a second writer on its workdir: both files stay readable, each with its own points."""
  first = train_lib.MetricLogger(str(tmp_path))
  first.write(1, {'a': 1.0})
  first.close()
  second = train_lib.MetricLogger(str(tmp_path))
  second.write(2, {'a': 2.0})
  second.close()
  names = sorted(f for f in os.listdir(tmp_path) if f.startswith('events.out.tfevents.'))
  steps = []
  for name in names:
    acc = event_accumulator.EventAccumulator(str(tmp_path / name), size_guidance={'scalars': 0})
    acc.Reload()
    steps.extend((e.step, e.value) for e in acc.Scalars('train/a'))
  assert sorted(steps) == [(1, 1.0), (2, 2.0)]
