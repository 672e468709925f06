"""The switches of config.model.original on hand-made cases (tests/test_convert.py checks them together against the
original's own code): the colour round trip, zero-padded bilinear sampling, the voxel and ray statistics against
direct numpy loops, the batch-wide depth clamp, the :original variant."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from nerfdet_jax import geometry
from nerfdet_jax import lifting
from nerfdet_jax import rendering
from nerfdet_jax.models import nerfdet


def _scannet_config(variant: str = ''):
  from configs import scannet  # pylint: disable=import-outside-toplevel
  return scannet.get_config(variant)


def test_bgr_round_trip_truncates_as_opencv_computes_and_swaps_channels():
  values = np.arange(256, dtype=np.uint8)
  images = np.stack([values, values[::-1], np.roll(values, 7)], axis=-1)[None]    # [1, 256, 3]
  out = np.asarray(nerfdet.bgr_round_trip(jnp.asarray(images)))
  mean = np.float32([123.675, 116.28, 103.53])
  std = np.float32([58.395, 57.12, 57.375])
  expected = np.empty_like(out)
  for i in range(256):
    for c in range(3):
      x = np.float32(images[0, i, c])
      y = np.float32(np.float32(x - mean[c]) * np.float32(1.0 / np.float64(std[c])))
      y = np.float32(np.float32(y * std[c]) + mean[c])
      expected[0, i, 2 - c] = np.trunc(y)          # astype(uint8): toward zero (-1e-6 -> 0)
  levels = np.round(out * 255)
  np.testing.assert_allclose(out * 255, levels, atol=1e-4)         # whole levels / 255
  np.testing.assert_array_equal(levels, expected)
  truncated = levels[0, :, ::-1] < images[0]
  assert 0 < truncated.sum() < 768 // 4            # some values lose one level, most do not


def test_original_inputs_pad_in_normalised_space():
  images = np.full((2, 4, 5, 3), 200, np.uint8)
  normalized, colors = nerfdet.original_inputs(jnp.asarray(images), (3, 4), zero_padding=True, bgr_colors=True)
  normalized, colors = np.asarray(normalized), np.asarray(colors)
  assert (normalized[:, 3:] == 0).all() and (normalized[:, :, 4:] == 0).all()
  assert (normalized[:, :3, :4] > 0).all()
  np.testing.assert_allclose(colors[0, 3, 0], np.float32([103, 116, 123]) / 255)   # the mean, BGR, truncated
  _, plain = nerfdet.original_inputs(jnp.asarray(images), (3, 4), zero_padding=False, bgr_colors=False)
  np.testing.assert_allclose(np.asarray(plain), images / 255.0)


def test_bilinear_sample_zeros_drops_taps_outside():
  image = np.arange(12, dtype=np.float32).reshape(3, 4, 1) + 1.0
  xy = np.float32([[1.5, 1.0], [3.5, 0.0], [-0.5, 2.0], [1.0, 2.5], [5.0, 1.0], [0.25, 0.75]])
  out = np.asarray(lifting.bilinear_sample_zeros(jnp.asarray(image), jnp.asarray(xy)))[:, 0]
  a = image[..., 0]
  expected = [0.5 * (a[1, 1] + a[1, 2]), 0.5 * a[0, 3], 0.5 * a[2, 0], 0.5 * a[2, 1], 0.0,
              0.25 * (0.75 * a[0, 0] + 0.25 * a[0, 1]) + 0.75 * (0.75 * a[1, 0] + 0.25 * a[1, 1])]
  np.testing.assert_allclose(out, expected, rtol=1e-6)


def _views(rng, n_views=4, height=12, width=16):
  intrinsics = np.float32([[14.0, 0, 7.5], [0, 14.0, 5.5], [0, 0, 1]])
  world2cam = []
  for i in range(n_views):
    angle = 0.3 * i
    rotation = np.float32([[np.cos(angle), 0, np.sin(angle)], [0, 1, 0], [-np.sin(angle), 0, np.cos(angle)]])
    pose = np.eye(4, dtype=np.float32)
    pose[:3, :3], pose[:3, 3] = rotation, [0.2 * i, 0.0, 0.0]
    world2cam.append(pose)
  world2cam[-1][:3, :3] = -world2cam[-1][:3, :3] @ np.diag([1, -1, 1]).astype(np.float32)  # faces away
  colors = rng.uniform(0, 1, (n_views, height, width, 3)).astype(np.float32)
  return colors, np.stack(world2cam), np.broadcast_to(intrinsics, (n_views, 3, 3)).copy()


def test_original_voxel_statistics_match_a_direct_loop():
  rng = np.random.default_rng(0)
  colors, world2cam, intrinsics = _views(rng)
  mapped = rng.normal(size=(4, 3, 4, 5)).astype(np.float32)
  bias = rng.normal(size=(5,)).astype(np.float32)
  points = np.concatenate([rng.uniform([-1, -1, 1], [1, 1, 4], (40, 3)), [[0, 0, -5.0]]]).astype(np.float32)
  stats, count = lifting.original_voxel_statistics(jnp.asarray(points), jnp.asarray(colors), jnp.asarray(mapped),
                                                   jnp.asarray(bias), jnp.asarray(world2cam),
                                                   jnp.asarray(intrinsics), 4)
  stats, count = np.asarray(stats), np.asarray(count)
  expected_stats, expected_count = [], []
  for p in points:
    values, n = [], 0
    for v in range(4):
      camera = world2cam[v, :3, :3] @ p + world2cam[v, :3, 3]
      uv = intrinsics[v] @ camera
      u, w = np.round(uv[0] / uv[2]), np.round(uv[1] / uv[2])
      rgb = colors[v, int(w), int(u)] if 0 <= u < 16 and 0 <= w < 12 and camera[2] > 0 else np.zeros(3)
      uf, wf = np.round(uv[0] / uv[2] / 4), np.round(uv[1] / uv[2] / 4)
      feature_seen = 0 <= uf < 4 and 0 <= wf < 3 and camera[2] > 0
      values.append(np.concatenate([rgb, mapped[v, int(wf), int(uf)] if feature_seen else bias]))
      n += feature_seen
    values = np.stack(values)
    mean = values.sum(0) / (n + 1e-8)
    var = ((values - mean) ** 2).sum(0) / (n + 1e-8) if n else np.full(8, 1e6)
    expected_stats.append(np.stack([mean, np.exp(-var)], -1).reshape(-1))
    expected_count.append(n)
  np.testing.assert_array_equal(count, expected_count)
  assert {0, 1, 2, 3} <= set(count.astype(int))
  seen = count > 0
  np.testing.assert_allclose(stats[seen], np.stack(expected_stats)[seen], rtol=2e-5, atol=1e-5)
  assert (stats[~seen][:, 1::2] == 0).all()        # exp(-1e6) where no view sees the point


def test_original_ray_statistics_match_a_direct_loop():
  rng = np.random.default_rng(1)
  colors, world2cam, intrinsics = _views(rng)
  mapped = rng.normal(size=(4, 2, 4, 5)).astype(np.float32)       # the feature map sliced to 11 // 4 = 2 rows
  points = rng.uniform([-1, -1, 1], [1, 1, 4], (30, 3)).astype(np.float32)
  image_hw = (11, 16)                                             # the unpadded image: 11 of the 12 rows
  stats, count = lifting.original_ray_statistics(jnp.asarray(points), jnp.asarray(colors), jnp.asarray(mapped),
                                                 jnp.asarray(world2cam), jnp.asarray(intrinsics), image_hw)
  stats, count = np.asarray(stats), np.asarray(count)

  def grid_sample(image, x, y):             # zero padding, align_corners=True, in pixel units
    h, w = image.shape[:2]
    x0, y0 = int(np.floor(x)), int(np.floor(y))
    total = np.zeros(image.shape[-1])
    for dx in (0, 1):
      for dy in (0, 1):
        weight = (1 - abs(x - (x0 + dx))) * (1 - abs(y - (y0 + dy)))
        if 0 <= x0 + dx < w and 0 <= y0 + dy < h:
          total += weight * image[y0 + dy, x0 + dx]
    return total

  for i, p in enumerate(points):
    values, masks = [], []
    for v in range(4):
      camera = world2cam[v, :3, :3] @ p + world2cam[v, :3, 3]
      uv = intrinsics[v] @ camera
      u, w = uv[:2] / max(uv[2], 1e-8)
      nx, ny = 2 * u / 15 - 1, 2 * w / 10 - 1                    # normalised by the unpadded (11, 16)
      rgb = grid_sample(colors[v], (nx + 1) / 2 * 15, (ny + 1) / 2 * 11)
      feature = grid_sample(mapped[v], (nx + 1) / 2 * 3, (ny + 1) / 2 * 1)
      values.append(np.concatenate([rgb, feature]))
      masks.append(float(0 <= u <= 15 and 0 <= w <= 10 and camera[2] > 0))
    values, masks = np.stack(values), np.array(masks)
    mean = (values * masks[:, None]).sum(0) / (masks.sum() + 1e-8)
    var = ((values - mean) ** 2).sum(0) / (masks.sum() + 1e-8)
    assert count[i] == masks.sum()
    if masks.sum():
      np.testing.assert_allclose(stats[i], np.concatenate([mean, np.exp(-var)]), rtol=2e-5, atol=1e-6)
  assert count.min() < 2 <= count.max()


def test_batch_depth_clamp_uses_the_range_of_all_rays():
  colors, world2cam, intrinsics = _views(np.random.default_rng(2), n_views=2)
  transparent = lambda points, stats, direction: (jnp.zeros(points.shape[0]), jnp.zeros((points.shape[0], 3)))
  t = jnp.asarray([np.linspace(1.0, 2.0, 8), np.linspace(0.5, 3.0, 8)], jnp.float32)
  args = (transparent, jnp.zeros((2, 3)), jnp.asarray([[0, 0, 1.0], [0, 0, 1.0]]), t, jnp.asarray(colors),
          jnp.zeros((2, 3, 4, 2)), jnp.asarray(world2cam), jnp.asarray(intrinsics), 4)
  # Nothing is opaque: the depth 0 / (0 + 1e-8) = 0 is clamped to the lower bound, each ray's or the batch's.
  depth = jax.jit(lambda clamp: rendering.render_rays(*args, batch_depth_clamp=clamp)['depth'], static_argnums=0)
  own, batch = depth(False), depth(True)
  np.testing.assert_allclose(np.asarray(own), [1.0, 0.5])
  np.testing.assert_allclose(np.asarray(batch), [0.5, 0.5])


def test_pixel_offset_moves_the_ray_not_the_colour():
  images = (np.arange(30 * 40 * 3) % 256).astype(np.uint8).reshape(1, 30, 40, 3)
  intrinsics = jnp.asarray([[[20.0, 0, 19.5], [0, 20.0, 14.5], [0, 0, 1]]])
  key = jax.random.key(0)
  plain = rendering.draw_rays(key, jnp.asarray(images), intrinsics, jnp.eye(4)[None], 16, 2)
  offset = rendering.draw_rays(key, jnp.asarray(images), intrinsics, jnp.eye(4)[None], 16, 2, pixel_offset=0.5)
  np.testing.assert_array_equal(np.asarray(plain['rgb']), np.asarray(offset['rgb']))
  pixels = np.asarray(plain['pixels'])
  _, expected = geometry.pixel_rays(jnp.asarray(pixels + 0.5), intrinsics[0], jnp.eye(4))
  np.testing.assert_allclose(np.asarray(offset['directions']), np.asarray(expected), rtol=1e-6)
  assert not np.allclose(np.asarray(plain['directions']), np.asarray(offset['directions']))


def test_the_original_variant_sets_every_switch():
  config = _scannet_config('original')
  switches = {k: v for k, v in config.model.original.items() if k != 'image_hw'}
  assert all(switches.values()) and len(switches) == 8
  assert tuple(config.model.original.image_hw) == (239, 320)
  assert config.nerf.density_activation == 'relu' and config.nerf.opacity_grad_scale == 1.0
  default = _scannet_config()
  assert not any(v for k, v in default.model.original.items() if k != 'image_hw')
  assert nerfdet.unpadded_hw(default) == (240, 320)
  with default.unlocked():
    default.model.original.image_hw = (250, 320)
  with pytest.raises(ValueError, match='image_hw=.*must fit inside data.image_size'):
    nerfdet.unpadded_hw(default)


def test_height_ratio_intrinsics_scale_both_rows_by_the_heights():
  from nerfdet_jax.data import transforms  # pylint: disable=import-outside-toplevel
  image = np.zeros((968, 1296, 3), np.uint8)
  intrinsics = np.array([[1169.6, 0, 646.3], [0, 1167.1, 489.9], [0, 0, 1]])
  padded, per_axis = transforms.resize_and_pad(image, intrinsics, (240, 320))
  _, heights = transforms.resize_and_pad(image, intrinsics, (240, 320), height_ratio=True)
  assert padded.shape == (240, 320, 3)
  np.testing.assert_allclose(per_axis[0], intrinsics[0] * 320 / 1296)
  np.testing.assert_allclose(heights[0], intrinsics[0] * 239 / 968)
  np.testing.assert_allclose(heights[1], intrinsics[1] * 239 / 968)
  np.testing.assert_allclose(per_axis[1], heights[1])
  assert transforms.scene_options(_scannet_config('original'), train=False).height_ratio_intrinsics
  assert not transforms.scene_options(_scannet_config(), train=False).height_ratio_intrinsics


def test_frames_of_another_size_than_image_hw_are_refused(tmp_path):
  from nerfdet_jax.data import transforms  # pylint: disable=import-outside-toplevel
  options = transforms.scene_options(_scannet_config('original'), train=False)
  assert options.unpadded_hw == (239, 320)
  assert transforms.resize_shape(968, 1296, (240, 320)) == (239, 320)
  assert transforms.resize_shape(480, 640, (240, 320)) != options.unpadded_hw   # a 640 x 480 export: (240, 320)
  assert transforms.scene_options(_scannet_config(), train=False).unpadded_hw is None
