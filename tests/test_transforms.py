"""Per-scene transforms (data/transforms.py): view sampling, keep-ratio resizing and padding of frames and depth."""

import cv2
import numpy as np
import pytest

from nerfdet_jax import geometry
from nerfdet_jax.data import transforms


def test_sample_views():
  rng = np.random.default_rng(0)
  seen = np.zeros(30, int)
  for _ in range(200):
    sources, targets = transforms.sample_views(30, 12, 3, rng)
    assert len(sources) == 9 and len(targets) == 3
    assert len(np.unique(sources)) == 9 and len(np.unique(targets)) == 3
    assert not set(sources) & set(targets)
    assert np.all(np.diff(sources) > 0) and np.all(np.diff(targets) > 0)
    seen[sources] += 1
  assert np.all(seen > 0)
  # Fewer frames than drawn: distinct targets first, then sources with replacement from the rest.
  repeats = 0
  for _ in range(50):
    sources, targets = transforms.sample_views(5, 12, 2, rng)
    assert len(sources) == 10 and len(np.unique(targets)) == 2 and not set(sources) & set(targets)
    assert np.all(np.diff(sources) >= 0)
    repeats += len(np.unique(sources)) < len(sources)
  assert repeats == 50
  sources, targets = transforms.sample_views(3, 5, 0, rng)
  assert len(sources) == 5 and targets.shape == (0,)
  with pytest.raises(ValueError, match='Scene lonely has 2 usable frames; it needs at least 3'):
    transforms.sample_views(2, 5, 2, rng, 'lonely')


def test_resize_and_pad_match_the_original_sizes():
  rng = np.random.default_rng(1)
  image = rng.integers(0, 256, (968, 1296, 3), dtype=np.uint8)
  k = np.array([[1169.6, 0, 646.3], [0, 1167.1, 489.9], [0, 0, 1]])
  padded, scaled = transforms.resize_and_pad(image, k, (240, 320))
  assert padded.shape == (240, 320, 3) and np.all(padded[239] == 0)
  np.testing.assert_array_equal(padded[:239], cv2.resize(image, (320, 239), interpolation=cv2.INTER_LINEAR))
  np.testing.assert_allclose(scaled, np.asarray(geometry.scale_intrinsics(k, 320 / 1296, 239 / 968)), rtol=1e-6)
  same, unscaled = transforms.resize_and_pad(image[:480, :640], k, (480, 640))
  np.testing.assert_array_equal(same, image[:480, :640])
  np.testing.assert_array_equal(unscaled, k)
  assert transforms.resize_shape(480, 640, (240, 320)) == (240, 320)
  assert transforms.resize_shape(192, 256, (240, 320)) == (240, 320)      # upscaling keeps the ratio too
  # Depth: nearest neighbour (no blending across the step), to the colour frame's resized size, zero padded.
  depth = np.full((480, 640), 1500, np.uint16)
  depth[:, 333:] = 4000
  depth[10, 10] = 0
  metres = transforms.resize_depth(depth, (968, 1296), (240, 320))
  assert metres.shape == (240, 320) and np.all(metres[239] == 0)
  assert set(np.unique(metres[:239]).tolist()) <= {0.0, 1.5, 4.0}
  np.testing.assert_allclose(metres[:239], cv2.resize(depth, (320, 239), interpolation=cv2.INTER_NEAREST) / 1000)
