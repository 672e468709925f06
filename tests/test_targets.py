"""Head locations, valid masks and target assignment on the real 40 x 40 x 16 grid, against numpy
re-implementations of the original's algorithms."""

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from nerfdet_jax import boxes as boxes_lib
from tests import helpers
from nerfdet_jax import targets

N_VOXELS = (40, 40, 16)
VOXEL_SIZE = (0.16, 0.16, 0.2)
ORIGIN = np.array([0.0, 0.0, 0.5], np.float32)


@functools.lru_cache(maxsize=None)
def _points():
  return targets.level_points(ORIGIN, N_VOXELS, VOXEL_SIZE)


_assign = jax.jit(targets.assign_targets, static_argnames=('limit', 'topk', 'oriented'))


def test_level_points_layout():
  points = _points()
  assert [p.shape for p in points] == [(40, 40, 16, 3), (20, 20, 8, 3), (10, 10, 4, 3)]
  for level in (1, 2):
    step = 2 ** level
    np.testing.assert_allclose(points[level], points[0][::step, ::step, ::step], atol=1e-6)
    np.testing.assert_allclose(points[level][1, 1, 1] - points[level][0, 0, 0], np.array(VOXEL_SIZE) * step,
                               atol=1e-6)
  np.testing.assert_allclose(points[2][0, 0, 0], [-3.2, -3.2, -1.1], atol=1e-6)
  with pytest.raises(ValueError, match='divisible'):
    targets.level_points(ORIGIN, (40, 40, 15), VOXEL_SIZE)


def _torch_trilinear(volume, out_shape):
  """PyTorch's trilinear upsample (align_corners=False), one output voxel at a time: 8 weighted corners."""
  volume = np.asarray(volume, np.float64)

  def source(dst, in_size, out_size):
    src = max((dst + 0.5) * in_size / out_size - 0.5, 0.0)
    i0 = int(np.floor(src))
    i1 = i0 + 1 if i0 < in_size - 1 else i0
    return (i0, i1), (1.0 - (src - i0), src - i0)

  out = np.zeros(out_shape)
  for i in range(out_shape[0]):
    (x0, x1), (wx0, wx1) = source(i, volume.shape[0], out_shape[0])
    for j in range(out_shape[1]):
      (y0, y1), (wy0, wy1) = source(j, volume.shape[1], out_shape[1])
      for k in range(out_shape[2]):
        (z0, z1), (wz0, wz1) = source(k, volume.shape[2], out_shape[2])
        out[i, j, k] = sum(wx * wy * wz * volume[x, y, z]
                           for x, wx in ((x0, wx0), (x1, wx1))
                           for y, wy in ((y0, wy0), (y1, wy1))
                           for z, wz in ((z0, wz0), (z1, wz1)))
  return out


def _round_half_even_nonzero(values):
  return np.round(values) != 0  # numpy also rounds half to even


def test_level_valid_masks_match_torch_trilinear():
  rng = np.random.default_rng(0)
  count = rng.integers(0, 3, size=(16, 16, 8)) * (rng.uniform(size=(16, 16, 8)) < 0.3)
  masks = [np.asarray(m) for m in jax.jit(targets.level_valid_masks)(count)]
  assert [m.shape for m in masks] == [(16, 16, 8), (8, 8, 4), (4, 4, 2)]
  for level, mask in enumerate(masks):
    expected = _round_half_even_nonzero(_torch_trilinear(count, mask.shape))
    np.testing.assert_array_equal(mask, expected)
    assert 0 < mask.mean() < 1
  np.testing.assert_array_equal(masks[0], count > 0)


def test_level_valid_masks_half_rounds_to_invalid():
  count = np.zeros((8, 8, 4), np.float32)
  count[0:2, 0:2, 0:2] = [[[1, 1], [1, 1]], [[0, 0], [0, 0]]]  # block mean exactly 0.5 -> round(0.5) = 0
  count[2:4, 0:2, 0:2] = [[[1, 1], [1, 1]], [[1, 0], [0, 0]]]  # 5 / 8 -> valid
  count[4:6, 2:4, 0:2] = 3.0 / 8.0 * 4                           # every entry 1.5 -> round(1.5) = 2, valid
  # Level 2 sees only the central 2 x 2 x 2 of each 4 x 4 x 4 block: exactly half of it set -> invalid.
  count[5:7, 5:7, 1:3] = [[[1, 1], [1, 1]], [[0, 0], [0, 0]]]
  count[4, 4, 0] = 8.0                                            # a corner voxel: invisible to level 2
  masks = [np.asarray(m) for m in targets.level_valid_masks(count)]
  assert not masks[1][0, 0, 0] and masks[1][1, 0, 0] and masks[1][2, 1, 0]
  assert not masks[2][1, 1, 0]
  for level, mask in enumerate(masks):
    np.testing.assert_array_equal(mask, _round_half_even_nonzero(_torch_trilinear(count, mask.shape)))


def _reference_centerness(d):
  with np.errstate(invalid='ignore', divide='ignore'):
    value = (np.minimum(d[..., 0], d[..., 1]) / np.maximum(d[..., 0], d[..., 1])
             * np.minimum(d[..., 2], d[..., 3]) / np.maximum(d[..., 2], d[..., 3])
             * np.minimum(d[..., 4], d[..., 5]) / np.maximum(d[..., 4], d[..., 5]))
    return np.sqrt(value)


def _reference_choice(dists, volumes, scales, n_levels, limit, topk):
  """The original's conditions 1-3 and the smallest volume (`get_targets`, both heads alike), line by line:
  dists [N, B, 6+] face distances -> (chosen box [N], assigned [N], level of each box [B])."""
  inside = dists[..., :6].min(-1) > 0
  per_scale = np.stack([inside[scales == i].sum(0) for i in range(n_levels)])
  lower = per_scale < limit
  extra = np.arange(n_levels, 0, -1)[:, None]
  lower_index = np.maximum(np.argmax(lower.astype(int) * extra, axis=0) - 1, 0)
  best = np.where(np.all(~lower, axis=0), n_levels - 1, lower_index)
  on_best = best[None, :] == scales[:, None]
  ctr = np.where(inside & on_best, _reference_centerness(dists), np.float32(-1))
  top = -np.sort(-ctr, axis=0)[topk]
  keep = ctr > top[None]
  vol = np.where(inside & on_best & keep, volumes, np.float32(1e8))
  return vol.argmin(1), vol.min(1) != 1e8, best


def _reference_assign(points, box_array, labels, limit=27, topk=18):
  """A line-by-line numpy transcription of the original's `get_targets` (float32, [N, B, 6] distances)."""
  level_points = [np.asarray(p, np.float32).reshape(-1, 3) for p in points]
  scales = np.concatenate([np.full(len(p), i) for i, p in enumerate(level_points)])
  pts = np.concatenate(level_points)
  n_points, n_boxes = len(pts), len(box_array)
  gt = np.broadcast_to(box_array.astype(np.float32)[None], (n_points, n_boxes, 6))
  volumes = np.broadcast_to((gt[0, :, 3] * gt[0, :, 4] * gt[0, :, 5])[None], (n_points, n_boxes))
  ep = np.broadcast_to(pts[:, None], (n_points, n_boxes, 3))
  dists = np.stack([ep[..., 0] - gt[..., 0] + gt[..., 3] / 2, gt[..., 0] + gt[..., 3] / 2 - ep[..., 0],
                    ep[..., 1] - gt[..., 1] + gt[..., 4] / 2, gt[..., 1] + gt[..., 4] / 2 - ep[..., 1],
                    ep[..., 2] - gt[..., 2] + gt[..., 5] / 2, gt[..., 2] + gt[..., 5] / 2 - ep[..., 2]], -1)
  index, assigned, best = _reference_choice(dists, volumes, scales, len(points), limit, topk)
  chosen = dists[np.arange(n_points), index]
  box_targets = np.concatenate([pts - chosen[:, 0::2], pts + chosen[:, 1::2]], 1)
  return {'labels': np.where(assigned, labels[index], -1),
          'centerness': np.where(assigned, _reference_centerness(chosen), 0),
          'box_targets': np.where(assigned[:, None], box_targets, 0), 'level_of_box': best}


def _check_against_reference(result, expected, box_mask=None):
  result = jax.tree.map(np.asarray, result)
  np.testing.assert_array_equal(result['labels'], expected['labels'])
  np.testing.assert_allclose(result['centerness'], expected['centerness'], rtol=1e-6, atol=1e-7)
  np.testing.assert_allclose(result['box_targets'], expected['box_targets'], atol=2e-6)
  level = expected['level_of_box'] if box_mask is None else np.where(box_mask, expected['level_of_box'], -1)
  np.testing.assert_array_equal(result['level_of_box'], level)


def _run(box_array, labels, box_mask=None, **kwargs):
  box_mask = np.ones(len(box_array), bool) if box_mask is None else box_mask
  return jax.tree.map(np.asarray, _assign(_points(), jnp.asarray(box_array, jnp.float32),
                                          jnp.asarray(labels, jnp.int32), jnp.asarray(box_mask), **kwargs))


CHAIR = [0.53, -1.07, 0.41, 0.5, 0.5, 0.9]   # 36 / 8 / 1 inside locations per level -> level 0
BED = [-1.05, 0.93, 0.45, 2.0, 1.6, 1.0]     # 600 / 90 / 6 -> level 1
WALL = [0.2, 0.1, 0.6, 5.0, 4.0, 2.4]        # 9300 / 1152 / 144 -> level 2
SMALL = [2.05, 2.05, 0.5, 0.3, 0.3, 0.3]     # 4 inside locations at level 0: fewer than 19 candidates


def _level_slice(level):
  sizes = [int(np.prod(p.shape[:3])) for p in _points()]
  start = sum(sizes[:level])
  return slice(start, start + sizes[level])


def test_level_choice_and_top18_on_real_grid():
  box_array = np.array([CHAIR, BED, WALL, SMALL], np.float32)
  labels = np.array([2, 1, 11, 5])
  result = _run(box_array, labels)
  np.testing.assert_array_equal(result['level_of_box'], [0, 1, 2, 0])
  for box, label, level, expected_count in zip(box_array, labels, [0, 1, 2, 0], [18, 18, 18, 4]):
    hits = np.flatnonzero(result['labels'] == label)
    assert len(hits) == expected_count
    level_range = _level_slice(level)
    assert ((hits >= level_range.start) & (hits < level_range.stop)).all()
    np.testing.assert_allclose(result['box_targets'][hits],
                               np.tile(np.concatenate([box[:3] - box[3:] / 2, box[:3] + box[3:] / 2]),
                                       (len(hits), 1)), atol=1e-6)
    assert (result['centerness'][hits] > 0).all() and (result['centerness'][hits] <= 1).all()
  # The chair keeps exactly its 18 most central locations: a brute-force centerness over its level.
  pts = np.asarray(_points()[0]).reshape(-1, 3)
  box = box_array[0]
  low, high = pts - (box[:3] - box[3:] / 2), (box[:3] + box[3:] / 2) - pts
  inside = np.minimum(low, high).min(1) > 0
  with np.errstate(invalid='ignore'):
    ctr = np.sqrt(np.prod(np.minimum(low, high) / np.maximum(low, high), axis=1))
  best18 = np.flatnonzero(inside)[np.argsort(-ctr[inside], kind='stable')[:18]]
  np.testing.assert_array_equal(np.sort(best18), np.flatnonzero(result['labels'] == 2))
  np.testing.assert_allclose(result['centerness'][best18], ctr[best18], rtol=1e-5)
  assert np.sort(ctr[inside])[::-1][17] > np.sort(ctr[inside])[::-1][18]  # no tie at the cut
  _check_against_reference(result, _reference_assign(_points(), box_array, labels))


def test_smallest_volume_wins_and_padding_is_ignored():
  inner = [0.53, -1.07, 0.41, 0.5, 0.5, 0.9]
  outer = [0.58, -1.02, 0.41, 0.8, 0.7, 1.0]   # contains most of `inner`, also on level 0
  far = [-2.0, 2.0, 0.5, 0.6, 0.6, 0.6]
  box_array = np.array([outer, inner, far, far], np.float32)
  labels = np.array([3, 7, 9, 4])
  box_mask = np.array([True, True, False, True])  # box 2 is padding on top of box 3
  result = _run(box_array, labels, box_mask)
  assert result['level_of_box'][2] == -1
  assert not (result['labels'] == 9).any()
  np.testing.assert_array_equal(result['level_of_box'][[0, 1, 3]], [0, 0, 0])
  # Locations in the top-18 of both boxes go to the smaller one.
  alone = _run(box_array[:1], labels[:1])
  shared = np.flatnonzero((alone['labels'] == 3) & (result['labels'] != 3))
  assert len(shared) > 0 and (result['labels'][shared] == 7).all()
  assert (result['labels'] == 3).sum() > 0
  # Same answer as without the padded box, and as the reference on the real boxes.
  without = _run(box_array[[0, 1, 3]], labels[[0, 1, 3]])
  for key in ('labels', 'centerness', 'box_targets'):
    np.testing.assert_array_equal(result[key], without[key])
  _check_against_reference(without, _reference_assign(_points(), box_array[[0, 1, 3]], labels[[0, 1, 3]]))


def test_no_boxes():
  num_points = 25600 + 3200 + 400
  for box_array, box_mask in [(np.zeros((0, 6)), np.zeros(0, bool)), (np.ones((4, 6)), np.zeros(4, bool))]:
    result = jax.tree.map(np.asarray, targets.assign_targets(_points(), box_array, np.zeros(len(box_array), int),
                                                             box_mask))
    assert result['labels'].shape == (num_points,) and (result['labels'] == -1).all()
    assert (result['centerness'] == 0).all() and (result['box_targets'] == 0).all()
    assert (result['level_of_box'] == -1).all() and result['level_of_box'].shape == (len(box_array),)


def test_matches_reference_on_random_scenes():
  rng = np.random.default_rng(3)
  for limit, topk in [(27, 18), (8, 5)]:
    num = 24
    centres = np.stack([rng.uniform(-3.0, 3.0, num), rng.uniform(-3.0, 3.0, num), rng.uniform(-0.9, 1.7, num)], 1)
    sizes = np.exp(rng.uniform(np.log(0.15), np.log(4.0), (num, 3)))
    sizes[-3:] = rng.uniform(3.0, 5.0, (3, 3))  # a few room-sized boxes reach level 2
    box_array = np.concatenate([centres, sizes], 1).astype(np.float32)
    labels = rng.integers(0, 18, num)
    result = _run(box_array, labels, limit=limit, topk=topk)
    _check_against_reference(result, _reference_assign(_points(), box_array, labels, limit, topk))
    assert len(set(result['level_of_box'])) == 3 and (result['labels'] >= 0).sum() > topk * num // 2


def _reference_assign_oriented(points, box_array, labels, limit=27, topk=18):
  """The original's `SunRgbdImVoxelHeadV2.get_targets`, line by line in numpy (float32), in its own (0.x) yaw:
  the caller passes the boxes with their yaw negated."""
  level_points = [np.asarray(p, np.float32).reshape(-1, 3) for p in points]
  scales = np.concatenate([np.full(len(p), i) for i, p in enumerate(level_points)])
  pts = np.concatenate(level_points)
  n_points, n_boxes = len(pts), len(box_array)
  volumes = np.broadcast_to((box_array[:, 3] * box_array[:, 4] * box_array[:, 5])[None], (n_points, n_boxes))
  gt = np.broadcast_to(box_array.astype(np.float32)[None], (n_points, n_boxes, 7))
  ep = np.broadcast_to(pts[:, None], (n_points, n_boxes, 3))
  shift = np.stack((ep[..., 0] - gt[..., 0], ep[..., 1] - gt[..., 1], ep[..., 2] - gt[..., 2]), -1)
  shift = helpers.rotation_3d_in_axis_z_old(shift.transpose(1, 0, 2), -gt[0, :, 6]).transpose(1, 0, 2)
  centers = gt[..., :3] + shift
  dists = np.stack([centers[..., 0] - gt[..., 0] + gt[..., 3] / 2, gt[..., 0] + gt[..., 3] / 2 - centers[..., 0],
                    centers[..., 1] - gt[..., 1] + gt[..., 4] / 2, gt[..., 1] + gt[..., 4] / 2 - centers[..., 1],
                    centers[..., 2] - gt[..., 2] + gt[..., 5] / 2, gt[..., 2] + gt[..., 5] / 2 - centers[..., 2]],
                   -1)
  index, assigned, best = _reference_choice(dists, volumes, scales, len(points), limit, topk)
  chosen = dists[np.arange(n_points), index]
  return {'labels': np.where(assigned, labels[index], -1),
          'centerness': np.where(assigned, _reference_centerness(chosen), 0),
          'box_targets': np.where(assigned[:, None], gt[np.arange(n_points), index], 0), 'level_of_box': best}


def test_oriented_targets_match_the_original_transcription():
  rng = np.random.default_rng(7)
  num = 24
  centres = np.stack([rng.uniform(-3.0, 3.0, num), rng.uniform(-3.0, 3.0, num), rng.uniform(-0.9, 1.7, num)], 1)
  sizes = np.exp(rng.uniform(np.log(0.2), np.log(3.0), (num, 3)))
  sizes[-3:] = rng.uniform(3.0, 5.0, (3, 3))
  yaws = rng.uniform(-np.pi, np.pi, (num, 1))
  box_array = np.concatenate([centres, sizes, yaws], 1).astype(np.float32)
  labels = rng.integers(0, 17, num)
  result = _run(box_array, labels, oriented=True)
  theirs = _reference_assign_oriented(_points(), box_array * np.float32([1, 1, 1, 1, 1, 1, -1]), labels)
  theirs['box_targets'][:, 6] *= -1
  # Locations exactly on a face can fall on either side in float32 (the two orders of the rotation round
  # differently): compare where both agree the location is assigned, and require that to be nearly everywhere.
  same = result['labels'] == theirs['labels']
  assert same.mean() > 0.999 and (result['labels'] >= 0).sum() > 200
  np.testing.assert_allclose(result['centerness'][same], theirs['centerness'][same], atol=1e-4)
  np.testing.assert_allclose(result['box_targets'][same], theirs['box_targets'][same], atol=1e-6)
  np.testing.assert_array_equal(result['level_of_box'], theirs['level_of_box'])
  assert len(set(result['level_of_box'])) == 3


def test_oriented_targets_with_zero_yaw_are_the_axis_aligned_ones():
  box_array = np.array([CHAIR, BED, WALL, SMALL], np.float32)
  labels = np.array([2, 1, 5, 0])
  plain = _run(box_array, labels)
  turned = _run(np.concatenate([box_array, np.zeros((4, 1), np.float32)], 1), labels, oriented=True)
  np.testing.assert_array_equal(turned['labels'], plain['labels'])
  np.testing.assert_allclose(turned['centerness'], plain['centerness'], rtol=2e-6)
  np.testing.assert_array_equal(turned['level_of_box'], plain['level_of_box'])
  positive = plain['labels'] >= 0
  np.testing.assert_allclose(boxes_lib.center_size_to_corners(turned['box_targets'][positive])[:, :6],
                             plain['box_targets'][positive], atol=1e-6)
  # A box turned by 90 degrees with its sizes swapped covers the same locations.
  swapped = box_array.copy()
  swapped[:, [3, 4]] = box_array[:, [4, 3]]
  quarter = _run(np.concatenate([swapped, np.full((4, 1), np.pi / 2, np.float32)], 1), labels, oriented=True)
  np.testing.assert_array_equal(quarter['labels'], plain['labels'])
  np.testing.assert_allclose(quarter['centerness'], plain['centerness'], atol=1e-5)
