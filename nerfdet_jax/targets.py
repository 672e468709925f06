"""Detection-head locations, valid masks and FCOS-style target assignment (the original's `ScanNetImVoxelHeadV2`).

Level l of the head has n_voxels // 2^l locations spaced voxel_size * 2^l, all from the same grid origin, so the
coarse locations coincide with the even-index locations of the finer level. The levels are concatenated finest
first, each flattened x-major with z fastest (the original's 'ij' meshgrid): 25,600 + 3,200 + 400 = 29,200
locations for the 40 x 40 x 16 grid.

All functions are pure jnp and jittable for fixed shapes; the number of levels and grid sizes are static.
"""

from collections.abc import Sequence

import jax
import jax.numpy as jnp
import numpy as np

from nerfdet_jax import boxes as boxes_lib
from nerfdet_jax import errors
from nerfdet_jax import geometry

Array = jax.Array


def _check_divisible(shape: Sequence[int], n_levels: int, what: str) -> None:
  factor = 2 ** (n_levels - 1)
  if any(int(n) % factor for n in shape):
    raise errors.ConfigError(
        f'{what} {tuple(int(n) for n in shape)} must be divisible by 2^(n_levels - 1) = {factor} '
        f'for {n_levels} head levels (the 3D neck halves the grid per level); change model.n_voxels.')


def level_points(origin: Array, n_voxels: Sequence[int], voxel_size: Sequence[float],
                 n_levels: int = 3) -> list[Array]:
  """Locations of every head level.

  Args:
    origin: [3] world metres, the grid centre (after any training-time shift).
    n_voxels: (X, Y, Z) of level 0, each divisible by 2^(n_levels - 1).
    voxel_size: (sx, sy, sz) metres of level 0.
    n_levels: number of levels.

  Returns:
    list over levels of [X_l, Y_l, Z_l, 3] world metres, X_l = X // 2^l, spacing voxel_size * 2^l, from
    `geometry.voxel_points` with the same origin.
  """
  _check_divisible(n_voxels, n_levels, 'n_voxels')
  return [geometry.voxel_points(origin, [int(n) // 2 ** level for n in n_voxels],
                                [float(s) * 2 ** level for s in voxel_size])
          for level in range(n_levels)]


def _linear_resize_weights(in_size: int, out_size: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
  """PyTorch's 1-D linear interpolation (align_corners=False, no antialias) as gather indices and weights."""
  scale = in_size / out_size
  source = np.maximum((np.arange(out_size) + 0.5) * scale - 0.5, 0.0)
  lower = np.floor(source).astype(np.int32)
  upper = np.minimum(lower + 1, in_size - 1)
  upper_weight = (source - lower).astype(np.float32)
  return lower, upper, upper_weight


def level_valid_masks(count: Array, n_levels: int = 3) -> list[Array]:
  """Valid locations per level, from the per-voxel view count (the original's trilinear resize + round + bool).

  The original resizes the count volume with `nn.Upsample(mode='trilinear')` (align_corners=False, no antialias)
  to each level's size and keeps round(value) != 0, rounding half to even. For the power-of-two levels this is:
  level 0: count > 0; level 1: mean of each 2x2x2 block > 0.5; level 2: mean of the central 2x2x2 of each 4x4x4
  block > 0.5 (a mean of exactly 0.5 is invalid).

  Args:
    count: [X, Y, Z] number of source views that see each level-0 voxel (int or float).
    n_levels: number of levels; X, Y, Z must be divisible by 2^(n_levels - 1).

  Returns:
    list over levels of [X // 2^l, Y // 2^l, Z // 2^l] bool.
  """
  _check_divisible(count.shape, n_levels, 'count shape')
  volume = jnp.asarray(count, jnp.float32)
  masks = []
  for level in range(n_levels):
    resized = volume
    for axis, in_size in enumerate(volume.shape):
      lower, upper, upper_weight = _linear_resize_weights(in_size, in_size // 2 ** level)
      shape = [1, 1, 1]
      shape[axis] = -1
      weight = jnp.asarray(upper_weight).reshape(shape)
      resized = ((1.0 - weight) * jnp.take(resized, jnp.asarray(lower), axis=axis)
                 + weight * jnp.take(resized, jnp.asarray(upper), axis=axis))
    masks.append(jnp.round(resized) != 0)
  return masks


def _centerness(lows: Sequence[Array], highs: Sequence[Array]) -> Array:
  """sqrt(prod_axes min(d-, d+) / max(d-, d+)), evaluated left to right as the original's `compute_centerness`.

  Exact for locations inside the box (all distances > 0); elsewhere a finite junk value that callers mask.
  """
  value = None
  for low, high in zip(lows, highs):
    ratio_num, ratio_den = jnp.minimum(low, high), jnp.maximum(low, high)
    ratio_den = jnp.where(ratio_den > 0, ratio_den, 1.0)
    value = ratio_num / ratio_den if value is None else value * ratio_num / ratio_den
  return jnp.sqrt(jnp.maximum(value, 0.0))


def assign_targets(points: Sequence[Array], boxes: Array, labels: Array, box_mask: Array, *, limit: int = 27,
                   topk: int = 18, oriented: bool = False) -> dict[str, Array]:
  """Head targets of ONE scene (the original's `get_targets`, docs/conventions.md).

  1. Face distances of every (location, box) pair; a location is inside a box when all six are > 0.
  2. Each box picks one level from its inside-location counts c_l: the first level l with c_l < `limit`, minus
     one (clamped at 0); the last level when every level has >= `limit` (in effect the coarsest level that still
     has `limit` interior locations).
  3. centerness = sqrt(prod_axes min/max of the two face distances), -1 outside the box or off its level; a
     location stays a candidate of the box when its centerness is strictly greater than the (topk+1)-th largest
     of the box (the top-`topk`; every candidate when the box has fewer than topk + 1).
  4. A location claimed by several boxes takes the smallest-volume one (equal volumes: the lower box index).
  5. Targets from the chosen box: label, centerness of the location in it, and the box's min / max corners.

  `oriented=True` (the original's `SunRgbdImVoxelHeadV2.get_targets`): boxes are [B, 7] with a yaw; the face
  distances are measured along the box's own axes (the location's offset from the centre turned by -yaw), and the
  box targets are the boxes themselves (centre, size, yaw). With yaw 0 the distances are the axis-aligned ones.

  Padded boxes (box_mask False) are never assigned and never count. Memory: a few [N, B] arrays.

  Args:
    points: list over levels of [X_l, Y_l, Z_l, 3] world metres (`level_points`).
    boxes: [B, 6+] GT boxes, centre + size, world metres (axis-aligned; extra columns ignored).
    labels: [B] int class indices.
    box_mask: [B] bool, False for padding.
    limit: the level-choice threshold (27).
    topk: locations kept per box by centerness (18).
    oriented: boxes with yaw, as above.

  Returns:
    dict over the N = sum_l X_l Y_l Z_l locations (levels concatenated, each flattened x-major, z fastest):
      labels [N] int32, -1 = background;
      centerness [N] float32 in (0, 1] at positives, 0 at background;
      box_targets [N, 6] min / max corners of the assigned box, world metres (zeros at background); oriented:
        [N, 7] the assigned box (centre, size, yaw);
      level_of_box [B] int32, the level each box uses (-1 for padded boxes).
  """
  flat_points = [jnp.reshape(p, (-1, 3)).astype(jnp.float32) for p in points]
  level_sizes = [p.shape[0] for p in flat_points]
  locations = jnp.concatenate(flat_points, axis=0)
  num_points, num_boxes, n_levels = locations.shape[0], boxes.shape[0], len(flat_points)
  target_width = 7 if oriented else 6
  if oriented and boxes.shape[-1] < 7:
    raise errors.ConfigError(f'assign_targets(oriented=True) needs boxes with a yaw column, [B, 7]; got '
                             f'{tuple(boxes.shape)}: a batch built with head.oriented = True carries them.')
  if num_boxes == 0:
    return {'labels': jnp.full((num_points,), -1, jnp.int32),
            'centerness': jnp.zeros((num_points,), jnp.float32),
            'box_targets': jnp.zeros((num_points, target_width), jnp.float32),
            'level_of_box': jnp.zeros((0,), jnp.int32)}
  if num_points < topk + 1:
    raise errors.ConfigError(f'assign_targets needs at least topk + 1 = {topk + 1} locations, got {num_points}; '
                             f'use a larger grid or a smaller head.centerness_topk.')
  boxes = jnp.asarray(boxes, jnp.float32)
  box_mask = jnp.asarray(box_mask, bool)
  center, size = boxes[:, :3], boxes[:, 3:6]

  # Face distances [N, B] per axis, written as the original (point - centre + size / 2, centre + size / 2 - point)
  # so that locations on a face fall on the same side of 0.
  if oriented:
    # The offset from the centre in the box's own frame: turned by -yaw about z.
    offset = locations[:, None, :] - center[None, :, :]
    local = jnp.moveaxis(boxes_lib.rotate_z(offset, -boxes[None, :, 6]), -1, 0)
    lows = [local[a] + size[None, :, a] / 2 for a in range(3)]
    highs = [size[None, :, a] / 2 - local[a] for a in range(3)]
  else:
    lows = [(locations[:, None, a] - center[None, :, a]) + size[None, :, a] / 2 for a in range(3)]
    highs = [(center[None, :, a] + size[None, :, a] / 2) - locations[:, None, a] for a in range(3)]
  inside = (jnp.minimum(jnp.minimum(jnp.minimum(lows[0], highs[0]), jnp.minimum(lows[1], highs[1])),
                        jnp.minimum(lows[2], highs[2])) > 0) & box_mask[None, :]

  # Level choice from the inside counts per level [L, B].
  starts = np.cumsum([0] + level_sizes)
  level_counts = jnp.stack([jnp.sum(inside[starts[l]:starts[l + 1]], axis=0) for l in range(n_levels)])
  below_limit = level_counts < limit
  first_below = jnp.argmax(below_limit, axis=0)
  best_level = jnp.where(jnp.any(below_limit, axis=0), jnp.maximum(first_below - 1, 0), n_levels - 1)
  location_level = jnp.asarray(np.repeat(np.arange(n_levels), level_sizes), jnp.int32)
  candidate = inside & (location_level[:, None] == best_level[None, :])

  # Top-k by centerness per box; -1 marks non-candidates, so a box with <= topk candidates keeps them all.
  centerness = jnp.where(candidate, _centerness(lows, highs), -1.0)
  kth_largest = jax.lax.top_k(centerness.T, topk + 1)[0][:, -1]
  keep = centerness > kth_largest[None, :]

  # Smallest volume among the boxes that keep a location.
  volume = jnp.prod(size, axis=1)
  chosen = jnp.argmin(jnp.where(keep, volume[None, :], jnp.inf), axis=1)
  assigned = jnp.any(keep, axis=1)

  pick = lambda matrix: jnp.take_along_axis(matrix, chosen[:, None], axis=1)[:, 0]
  chosen_centerness = _centerness([pick(d) for d in lows], [pick(d) for d in highs])
  corners = boxes[:, :7] if oriented else boxes_lib.center_size_to_corners(boxes)[:, :6]
  return {
      'labels': jnp.where(assigned, jnp.asarray(labels, jnp.int32)[chosen], -1),
      'centerness': jnp.where(assigned, chosen_centerness, 0.0),
      'box_targets': jnp.where(assigned[:, None], corners[chosen], 0.0),
      'level_of_box': jnp.where(box_mask, best_level, -1).astype(jnp.int32),
  }
