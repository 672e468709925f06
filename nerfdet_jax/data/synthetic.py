"""Procedural textured rooms: the embedded stand-in for ScanNet, written in the ScanNet posed-images layout.

A room is an axis-aligned box (4-6 m x 4-6 m x 2.6-3.0 m, floor at z = 0, centred on x = y = 0 so that it lies
inside the default 6.4 x 6.4 m grid around (0, 0, 0.5)) holding 3-10 pieces of furniture. Every piece is a union
of axis-aligned parts with real-world sizes (a table is a top and 4 legs, a chair a seat, a back and 4 legs, ...);
its ground-truth box is the axis-aligned box of its parts. Pieces stand on the floor, do not intersect, and some
stand against the walls. Every surface carries a procedural texture fixed in world coordinates (multi-scale value
noise, stripes, checks), so that the views of a surface agree with each other and disagree with the views of
what hides it: the multi-view variance cue the detector learns from needs that texture.

A camera walks once around a loop inside the room at 1.2-1.8 m, looking across the room at the contents with a
small downward pitch and a small roll, like a hand-held scan. Frames are rendered by vectorised ray casting in
numpy with Lambertian shading (one point light + ambient): colour, exact camera-z depth, and instance ids.

Frames follow the conventions of `nerfdet_jax.geometry`: OpenCV camera axes, pixel centres at integer (u, v),
cam2world poses, intrinsics at the rendered resolution (ScanNet-like: 577 px focal length at 640 x 480, scaled).
Everything is deterministic per (settings.seed, split, scene index).

The written layout is docs/conventions.md, "The scene layout on disk" (so `data/scannet.py` reads it):
  <root>/posed_images/<scene>/NNNNN.jpg, NNNNN.png (uint16 depth, mm), NNNNN.txt (cam2world), intrinsic.txt
  <root>/scannet_instance_data/<scene>_aligned_bbox.npy (K x 7: centre, size, NYU40 id), <scene>_axis_align_matrix.npy
  <root>/meta_data/scannetv2_train.txt, scannetv2_val.txt
  <root>/generator.json (the settings that made the folder)
"""

import dataclasses
import json
import logging
import multiprocessing
import os
import shutil
import socket
import uuid
from collections.abc import Mapping, Sequence

import cv2
import numpy as np

from nerfdet_jax import errors, files, geometry

log = logging.getLogger(__name__)

# Bumped whenever a change to this file changes the rendered data: a cached folder of another version is stale.
GENERATOR_VERSION = 1

CLASSES = ('cabinet', 'bed', 'chair', 'sofa', 'table', 'bookshelf', 'desk')
NYU40_IDS = {'cabinet': 3, 'bed': 4, 'chair': 5, 'sofa': 6, 'table': 7, 'bookshelf': 10, 'desk': 14}
# Relative frequency of each class in a room; beds and sofas are also capped at one per room.
_CLASS_WEIGHTS = {'cabinet': 0.16, 'bed': 0.10, 'chair': 0.22, 'sofa': 0.10, 'table': 0.16, 'bookshelf': 0.12,
                  'desk': 0.14}
_ONE_PER_ROOM = ('bed', 'sofa')
# Classes that stand with their back to a wall (most of the time), as furniture does.
_WALL_CLASSES = ('cabinet', 'bed', 'sofa', 'bookshelf', 'desk')

SCANNET_FOCAL = 577.0            # ScanNet-like colour focal length at 640 x 480
SCANNET_SIZE = (480, 640)
CAMERA_HEIGHT_RANGE = (1.2, 1.8)
_CAMERA_CLEARANCE = 0.35         # metres between a camera and any furniture footprint
_WALL_MARGIN = 0.6               # metres between the camera loop and the walls
_OBJECT_GAP = 0.05               # metres between two footprints
_JPEG_QUALITY = 92

SPLITS = ('train', 'val')        # meta_data/scannetv2_{train,val}.txt


# ----------------------------------------------------------------------------------------------------------------
# Settings


def generator_settings(data_config) -> dict:
  """The settings that determine the generated folder, from `config.data` (a ConfigDict or a mapping)."""
  s = data_config['synthetic'] if isinstance(data_config, Mapping) else data_config.synthetic
  settings = {
      'version': GENERATOR_VERSION,
      'num_train_scenes': int(s['num_train_scenes']),
      'num_val_scenes': int(s['num_val_scenes']),
      'frames_per_scene': int(s['frames_per_scene']),
      'render_size': [int(v) for v in s['render_size']],
      'min_objects': int(s['min_objects']),
      'max_objects': int(s['max_objects']),
      'seed': int(s['seed']),
  }
  # Only when set, so that the axis-aligned rooms keep their settings (and folders) from before it existed.
  if bool(s.get('oriented', False)):
    settings['oriented'] = True
  problems = []
  if settings['num_train_scenes'] < 1 or settings['num_val_scenes'] < 0:
    problems.append('num_train_scenes must be >= 1 and num_val_scenes >= 0')
  if settings['frames_per_scene'] < 2:
    problems.append('frames_per_scene must be >= 2')
  if len(settings['render_size']) != 2 or min(settings['render_size']) < 16:
    problems.append('render_size must be (H, W) with both >= 16')
  if not 1 <= settings['min_objects'] <= settings['max_objects'] <= 12:
    problems.append('need 1 <= min_objects <= max_objects <= 12')
  if problems:
    raise errors.ConfigError(f'Bad config.data.synthetic settings {settings}: ' + '; '.join(problems) + '.')
  return settings


def scene_ids(settings: Mapping, split: str) -> list[str]:
  """Scene ids of a split ('train' or 'val'): 'train_0000', ..., 'val_0000', ..."""
  count = settings['num_train_scenes'] if split == 'train' else settings['num_val_scenes']
  return [f'{split}_{index:04d}' for index in range(count)]


def camera_intrinsics(render_size: Sequence[int]) -> np.ndarray:
  """ScanNet-like intrinsics at the rendered (H, W): focal 577 px at 640 x 480 scaled per axis, centred. [3, 3]."""
  height, width = render_size
  return np.array([[SCANNET_FOCAL * width / SCANNET_SIZE[1], 0.0, (width - 1) / 2],
                   [0.0, SCANNET_FOCAL * height / SCANNET_SIZE[0], (height - 1) / 2],
                   [0.0, 0.0, 1.0]])


# ----------------------------------------------------------------------------------------------------------------
# Materials: procedural textures evaluated in world coordinates


@dataclasses.dataclass(frozen=True)
class Materials:
  """A table of M procedural materials. colour = mix(color_a, color_b, pattern) * detail.

  pattern = w_noise * fbm + w_stripes * stripes + w_checks * checks, on the surface's two in-plane world
  coordinates (metres) shifted by `offset`; stripes vary along in-plane axis `stripe_axis`, warped by the noise.
  """
  color_a: np.ndarray      # [M, 3] RGB in [0, 1]
  color_b: np.ndarray      # [M, 3]
  weights: np.ndarray      # [M, 3] (noise, stripes, checks), rows sum to 1
  noise_freq: np.ndarray   # [M] cycles per metre of the base octave
  stripe_freq: np.ndarray  # [M] stripes per metre
  stripe_axis: np.ndarray  # [M] 0 or 1
  warp: np.ndarray         # [M] stripe phase warp by the noise (wood grain)
  check_freq: np.ndarray   # [M] checks per metre
  detail: np.ndarray       # [M] amplitude of the fine multiplicative noise
  offset: np.ndarray       # [M, 2] metres


def _hsv(h: float, s: float, v: float) -> np.ndarray:
  """One HSV colour (h in degrees) -> RGB [3] in [0, 1]."""
  pixel = np.array([[[h / 2, s * 255, v * 255]]], np.float32).astype(np.uint8)
  return cv2.cvtColor(pixel, cv2.COLOR_HSV2RGB)[0, 0].astype(np.float64) / 255


def _material(rng: np.random.Generator, family: str) -> dict:
  """Parameters of one material of a family (wood, fabric, metal, paint, book, wall, floor, ceiling)."""
  u = rng.uniform
  if family == 'wood':
    a = _hsv(u(18, 40), u(0.45, 0.75), u(0.45, 0.8))
    b = a * u(0.45, 0.7)
    w = (0.3, 0.7, 0.0)
    extra = dict(stripe_freq=u(8, 20), warp=u(1.0, 3.0), noise_freq=u(2, 5))
  elif family == 'fabric':
    a = _hsv(u(0, 360), u(0.2, 0.7), u(0.35, 0.85))
    b = _hsv(u(0, 360), u(0.2, 0.7), u(0.2, 0.7)) if rng.random() < 0.5 else a * u(0.5, 0.75)
    w = (0.6, 0.0, 0.4) if rng.random() < 0.4 else (0.75, 0.25, 0.0)
    extra = dict(noise_freq=u(3, 8), check_freq=u(4, 10), stripe_freq=u(6, 14))
  elif family == 'metal':
    a = _hsv(u(0, 360), u(0.0, 0.15), u(0.35, 0.8))
    b = a * u(0.55, 0.8)
    w = (0.6, 0.4, 0.0)
    extra = dict(noise_freq=u(6, 12), stripe_freq=u(25, 40), warp=0.3)
  elif family == 'paint':
    a = _hsv(u(0, 360), u(0.15, 0.6), u(0.5, 0.9))
    b = a * u(0.6, 0.85)
    w = (1.0, 0.0, 0.0)
    extra = dict(noise_freq=u(3, 9))
  elif family == 'book':
    a = _hsv(u(0, 360), u(0.5, 0.9), u(0.4, 0.9))
    b = _hsv(u(0, 360), u(0.5, 0.9), u(0.3, 0.8))
    w = (0.15, 0.85, 0.0)
    extra = dict(stripe_freq=u(14, 30), warp=0.2, noise_freq=u(4, 8))
  elif family == 'wall':
    a = _hsv(u(0, 360), u(0.05, 0.35), u(0.65, 0.95))
    b = a * u(0.7, 0.88)
    w = (0.35, 0.65, 0.0) if rng.random() < 0.5 else (1.0, 0.0, 0.0)
    extra = dict(stripe_freq=u(2, 7), noise_freq=u(1.5, 5))
  elif family == 'floor':
    a = _hsv(u(10, 45), u(0.2, 0.7), u(0.35, 0.75))
    b = a * u(0.5, 0.75)
    tiles = rng.random() < 0.4
    w = (0.3, 0.0, 0.7) if tiles else (0.3, 0.7, 0.0)
    extra = dict(check_freq=u(1.5, 3.5), stripe_freq=u(4, 8), warp=u(0.5, 2.0), noise_freq=u(2, 6))
  elif family == 'ceiling':
    a = _hsv(u(0, 360), u(0.0, 0.1), u(0.8, 0.95))
    b = a * u(0.8, 0.9)
    w = (1.0, 0.0, 0.0)
    extra = dict(noise_freq=u(1, 4))
  else:
    raise ValueError(f'unknown material family {family!r}')
  params = dict(color_a=a, color_b=b, weights=np.asarray(w, np.float64), noise_freq=4.0, stripe_freq=10.0,
                stripe_axis=int(rng.integers(2)), warp=0.0, check_freq=4.0, detail=u(0.15, 0.3),
                offset=rng.uniform(-50, 50, size=2))
  params.update(extra)
  return params


def _stack_materials(params: list[dict]) -> Materials:
  fields = {f.name: np.stack([np.asarray(p[f.name], np.float64) for p in params]) for f in
            dataclasses.fields(Materials)}
  fields['stripe_axis'] = fields['stripe_axis'].astype(np.int64)
  return Materials(**{k: (v if k == 'stripe_axis' else v.astype(np.float32)) for k, v in fields.items()})


def _value_noise(table: np.ndarray, x: np.ndarray, y: np.ndarray) -> np.ndarray:
  """Smooth periodic value noise in [0, 1]. table: [T, T] with T a power of two; x, y: [N] lattice units -> [N]."""
  size = table.shape[0]
  flat = table.ravel()
  x0, y0 = np.floor(x), np.floor(y)
  fx, fy = x - x0, y - y0
  fx, fy = fx * fx * (3 - 2 * fx), fy * fy * (3 - 2 * fy)
  ix, iy = x0.astype(np.int32) & (size - 1), y0.astype(np.int32) & (size - 1)
  jx, jy = (ix + 1) & (size - 1), ((iy + 1) & (size - 1)) * size
  iy = iy * size
  top = flat[iy + ix] * (1 - fx) + flat[iy + jx] * fx
  bottom = flat[jy + ix] * (1 - fx) + flat[jy + jx] * fx
  return top * (1 - fy) + bottom * fy


def shade_texture(materials: Materials, noise: np.ndarray, material: np.ndarray, coords: np.ndarray) -> np.ndarray:
  """Albedo of surface points. material: [N] indices; coords: [N, 2] in-plane world metres -> [N, 3] in [0, 1]."""
  s = coords[:, 0] + materials.offset[material, 0]
  t = coords[:, 1] + materials.offset[material, 1]
  freq = materials.noise_freq[material]
  fbm = (_value_noise(noise, s * freq, t * freq) * 0.57 + _value_noise(noise, s * freq * 2.03 + 17.0,
                                                                        t * freq * 2.03) * 0.29
         + _value_noise(noise, s * freq * 4.1, t * freq * 4.1 + 31.0) * 0.14)
  along = np.where(materials.stripe_axis[material] == 0, s, t)
  stripes = 0.5 + 0.5 * np.sin(2 * np.pi * (along * materials.stripe_freq[material]
                                             + materials.warp[material] * fbm))
  check_freq = materials.check_freq[material]
  checks = (np.floor(s * check_freq) + np.floor(t * check_freq)) % 2
  weights = materials.weights[material]
  pattern = weights[:, 0] * fbm + weights[:, 1] * stripes + weights[:, 2] * checks
  fine = _value_noise(noise, s * 37.0 + 5.0, t * 37.0)
  detail = 1 + materials.detail[material] * (fine - 0.5)
  color_a, color_b = materials.color_a[material], materials.color_b[material]
  return (color_a + (color_b - color_a) * pattern[:, None]) * detail[:, None]


# ----------------------------------------------------------------------------------------------------------------
# Furniture: parts in a local frame, footprint [0, w] x [0, d], front at y = 0, back at y = d, z up from the floor


def _box(x0, x1, y0, y1, z0, z1):
  return (np.array([x0, y0, z0]), np.array([x1, y1, z1]))


def _table(rng):
  w, d, h = rng.uniform(0.8, 1.6), rng.uniform(0.6, 1.0), rng.uniform(0.70, 0.78)
  top, leg, inset = rng.uniform(0.03, 0.05), rng.uniform(0.04, 0.07), rng.uniform(0.02, 0.08)
  parts = [(_box(0, w, 0, d, h - top, h), 'top')]
  for x in (inset, w - inset - leg):
    for y in (inset, d - inset - leg):
      parts.append((_box(x, x + leg, y, y + leg, 0, h - top), 'legs'))
  return parts, {'top': 'wood', 'legs': 'wood' if rng.random() < 0.6 else 'metal'}


def _chair(rng):
  w, d = rng.uniform(0.42, 0.52), rng.uniform(0.42, 0.52)
  seat_h, seat_t = rng.uniform(0.42, 0.48), rng.uniform(0.04, 0.06)
  back_h, back_t, leg = rng.uniform(0.35, 0.5), rng.uniform(0.03, 0.06), rng.uniform(0.03, 0.045)
  parts = [(_box(0, w, 0, d, seat_h - seat_t, seat_h), 'seat'),
           (_box(0, w, d - back_t, d, seat_h, seat_h + back_h), 'back')]
  for x in (0, w - leg):
    for y in (0, d - leg):
      parts.append((_box(x, x + leg, y, y + leg, 0, seat_h - seat_t), 'legs'))
  seat = 'fabric' if rng.random() < 0.6 else 'wood'
  return parts, {'seat': seat, 'back': seat, 'legs': 'metal' if rng.random() < 0.5 else 'wood'}


def _bed(rng):
  w, length = rng.uniform(1.0, 1.9), rng.uniform(1.95, 2.15)
  base_h, mattress = rng.uniform(0.25, 0.35), rng.uniform(0.18, 0.28)
  head_t, head_h = rng.uniform(0.05, 0.1), rng.uniform(0.9, 1.25)
  foot = length - head_t
  top = base_h + mattress
  parts = [(_box(0, w, 0, foot, 0, base_h), 'base'),
           (_box(0.03, w - 0.03, 0.02, foot - 0.02, base_h, top), 'mattress'),
           (_box(0, w, foot, length, 0, head_h), 'headboard'),
           (_box(0.1 * w, 0.9 * w, foot - 0.5, foot - 0.12, top, top + rng.uniform(0.08, 0.14)), 'pillow')]
  return parts, {'base': 'wood', 'headboard': 'wood' if rng.random() < 0.5 else 'fabric', 'mattress': 'fabric',
                 'pillow': 'fabric'}


def _sofa(rng):
  w, d = rng.uniform(1.5, 2.4), rng.uniform(0.8, 1.0)
  seat_h, back_t, back_h = rng.uniform(0.38, 0.45), rng.uniform(0.15, 0.25), rng.uniform(0.75, 0.95)
  arm_w, arm_h = rng.uniform(0.12, 0.22), rng.uniform(0.55, 0.68)
  front = d - back_t
  parts = [(_box(arm_w, w - arm_w, 0, front, 0, seat_h), 'base'),
           (_box(0, w, front, d, 0, back_h), 'back'),
           (_box(0, arm_w, 0, front, 0, arm_h), 'arms'),
           (_box(w - arm_w, w, 0, front, 0, arm_h), 'arms')]
  return parts, {'base': 'fabric', 'back': 'fabric', 'arms': 'fabric'}


def _cabinet(rng):
  w, d, h = rng.uniform(0.5, 1.2), rng.uniform(0.35, 0.6), rng.uniform(0.7, 2.0)
  plinth, door_t = 0.08, 0.02
  parts = [(_box(0.03, w - 0.03, 0.03 + door_t, d, 0, plinth), 'body'),
           (_box(0, w, door_t, d, plinth, h), 'body')]
  handle_z = min(h - 0.15, rng.uniform(0.8, 1.1)) if h > 1.2 else h - 0.12
  for x0, x1, hx in ((0.01, w / 2 - 0.005, w / 2 - 0.06), (w / 2 + 0.005, w - 0.01, w / 2 + 0.04)):
    parts.append((_box(x0, x1, 0, door_t, plinth + 0.01, h - 0.01), 'doors'))
    parts.append((_box(hx, hx + 0.02, -0.03, 0, handle_z - 0.06, handle_z + 0.06), 'handles'))
  return parts, {'body': 'paint' if rng.random() < 0.5 else 'wood', 'doors': 'paint' if rng.random() < 0.5 else 'wood',
                 'handles': 'metal'}


def _bookshelf(rng):
  w, d, h = rng.uniform(0.6, 1.2), rng.uniform(0.25, 0.4), rng.uniform(1.2, 2.0)
  t = rng.uniform(0.02, 0.03)
  parts = [(_box(0, t, 0, d, 0, h), 'frame'), (_box(w - t, w, 0, d, 0, h), 'frame'),
           (_box(t, w - t, 0, d, h - t, h), 'frame'), (_box(t, w - t, 0, d, 0, 0.06), 'frame'),
           (_box(t, w - t, d - 0.01, d, 0.06, h - t), 'frame')]
  levels = int(np.clip(round((h - 0.06) / 0.38), 3, 5))
  spacing = (h - 0.06 - t) / levels
  for level in range(levels):
    bottom = 0.06 + level * spacing
    if level > 0:
      parts.append((_box(t, w - t, 0, d - 0.01, bottom - t, bottom), 'frame'))
    inner = w - 2 * t
    width = inner * rng.uniform(0.4, 0.95)
    x0 = t + rng.uniform(0, inner - width)
    parts.append((_box(x0, x0 + width, 0.03, d - 0.03, bottom, bottom + rng.uniform(0.15, spacing - 0.06)),
                  f'books{level}'))
  roles = {'frame': 'wood'}
  roles.update({f'books{level}': 'book' for level in range(levels)})
  return parts, roles


def _desk(rng):
  w, d, h = rng.uniform(1.0, 1.6), rng.uniform(0.55, 0.8), rng.uniform(0.72, 0.76)
  top, panel, drawer_w = 0.03, rng.uniform(0.02, 0.04), rng.uniform(0.35, 0.45)
  parts = [(_box(0, w, 0, d, h - top, h), 'top'), (_box(0, panel, 0, d, 0, h - top), 'body'),
           (_box(w - drawer_w, w, 0.015, d, 0, h - top), 'body'),
           (_box(panel, w - drawer_w, d - 0.02, d, h - 0.45, h - top), 'body')]
  drawers = int(rng.integers(2, 4))
  step = (h - top - 0.04) / drawers
  for i in range(drawers):
    z0 = 0.02 + i * step
    parts.append((_box(w - drawer_w + 0.01, w - 0.01, 0, 0.015, z0 + 0.01, z0 + step - 0.01), 'drawers'))
  return parts, {'top': 'wood', 'body': 'paint' if rng.random() < 0.5 else 'wood', 'drawers': 'paint'}


_BUILDERS = {'table': _table, 'chair': _chair, 'bed': _bed, 'sofa': _sofa, 'cabinet': _cabinet,
             'bookshelf': _bookshelf, 'desk': _desk}


def _place_parts(parts, quarter_turns: int, centre_xy: np.ndarray):
  """Rotates local parts by quarter_turns * 90 degrees about the footprint centre, then moves it to centre_xy.

  Returns lo [P, 3], hi [P, 3] world metres. Turn k sends the local back (+y) to world +y, -x, -y, +x for k = 0..3.
  """
  lo = np.stack([p[0][0] for p in parts])
  hi = np.stack([p[0][1] for p in parts])
  footprint_lo = lo.min(0)[:2]
  footprint_hi = hi.max(0)[:2]
  # The footprint used for placement is the extent of all parts (handles and drawer fronts included).
  mid = (footprint_lo + footprint_hi) / 2
  angle = quarter_turns * np.pi / 2
  rot = np.round(np.array([[np.cos(angle), -np.sin(angle)], [np.sin(angle), np.cos(angle)]]))
  corners_a = (lo[:, :2] - mid) @ rot.T
  corners_b = (hi[:, :2] - mid) @ rot.T
  world_lo = np.concatenate([np.minimum(corners_a, corners_b) + centre_xy, lo[:, 2:]], axis=1)
  world_hi = np.concatenate([np.maximum(corners_a, corners_b) + centre_xy, hi[:, 2:]], axis=1)
  return world_lo, world_hi


def _footprint_size(parts, quarter_turns: int) -> np.ndarray:
  lo = np.stack([p[0][0] for p in parts]).min(0)[:2]
  hi = np.stack([p[0][1] for p in parts]).max(0)[:2]
  size = hi - lo
  return size[::-1] if quarter_turns % 2 else size


# ----------------------------------------------------------------------------------------------------------------
# A room


@dataclasses.dataclass(frozen=True)
class Room:
  """One generated scene. Boxes are centre + size, world metres; parts are (lo, hi) corners."""
  scene_id: str
  room_lo: np.ndarray          # [3]
  room_hi: np.ndarray          # [3]
  part_lo: np.ndarray          # [P, 3]
  part_hi: np.ndarray          # [P, 3]
  part_object: np.ndarray      # [P] index of the object a part belongs to
  part_material: np.ndarray    # [P] material index
  face_material: np.ndarray    # [6] material of the room faces -x, +x, -y, +y, floor, ceiling
  object_classes: tuple        # K class names
  boxes: np.ndarray            # [K, 6] centre + size (oriented rooms: along the object's own axes)
  materials: Materials
  noise: np.ndarray            # [T, T] value-noise lattice
  light: np.ndarray            # [3] point light, world metres
  light_power: float
  ambient: float
  cam2world: np.ndarray        # [F, 4, 4]
  intrinsics: np.ndarray       # [3, 3] at render_size
  render_size: tuple           # (H, W)
  # Oriented rooms: object k is turned by yaws[k] (radians about +z, counter-clockwise) about its box centre; its
  # parts (part_lo / part_hi) are given in the unturned pose. Axis-aligned rooms: None.
  yaws: np.ndarray | None = None

  def object_yaws(self) -> np.ndarray:
    return np.zeros(len(self.boxes)) if self.yaws is None else np.asarray(self.yaws, np.float64)

  @property
  def nyu40_ids(self) -> np.ndarray:
    return np.array([NYU40_IDS[name] for name in self.object_classes], np.int64)


def surface_distance(room: Room, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
  """Distance from world points to the nearest surface of a room (walls, floor, ceiling, furniture parts).

  Args:
    room: the scene.
    points: [N, 3] world metres.

  Returns:
    distance: [N] metres to the nearest surface, >= 0 (inside a part: to that part's boundary; outside the room:
      to the room's boundary).
    free: [N] bool, the point lies in the room's free space (inside the room, outside every part).
  """
  points = np.asarray(points, np.float64)
  inside_room = np.all((points > room.room_lo) & (points < room.room_hi), axis=-1)
  to_walls = np.minimum(points - room.room_lo, room.room_hi - points).min(-1)      # inside: to the nearest face
  outside_room = np.linalg.norm(np.maximum(np.maximum(room.room_lo - points, points - room.room_hi), 0.0), axis=-1)
  distance = np.where(inside_room, to_walls, outside_room)
  inside_part = np.zeros(len(points), bool)
  yaws = room.object_yaws()
  for lo, hi, k in zip(room.part_lo, room.part_hi, room.part_object):
    local = points
    if yaws[k] != 0:     # a turned object: the points in its own frame (distances are unchanged by the turn)
      offset = points[:, :2] - room.boxes[k, :2]
      turned = _turn_xy([offset[:, 0], offset[:, 1]], -yaws[k], np.float64)
      local = np.concatenate([np.stack(turned, -1) + room.boxes[k, :2], points[:, 2:]], axis=1)
    gap = np.maximum(np.maximum(lo - local, local - hi), 0.0)
    outside = np.linalg.norm(gap, axis=-1)
    within = np.all((local >= lo) & (local <= hi), axis=-1)
    depth_inside = np.minimum(local - lo, hi - local).min(-1)
    distance = np.minimum(distance, np.where(within, depth_inside, outside))
    inside_part |= within
  return distance, inside_room & ~inside_part


def _camera_loop(rng: np.random.Generator, half: np.ndarray, num_frames: int):
  """A hand-held-scan-like trajectory: one loop around the room, looking across it.

  Returns positions [F, 3] and gaze targets [F, 3], world metres.
  """
  centre = rng.uniform(-0.15, 0.15, size=2) * half
  scale = rng.uniform(0.25, 0.6)
  radii = scale * (half - _WALL_MARGIN - np.abs(centre))
  start, turn = rng.uniform(0, 2 * np.pi), rng.choice([-1.0, 1.0])
  phases = rng.uniform(0, 2 * np.pi, size=4)
  steps = np.arange(num_frames) + rng.uniform(-0.25, 0.25, size=num_frames)
  theta = start + turn * 2 * np.pi * steps / num_frames
  wobble = 1 + 0.1 * np.sin(3 * theta + phases[0])
  xy = centre + np.stack([radii[0] * np.cos(theta), radii[1] * np.sin(theta)], -1) * wobble[:, None]
  z = 1.5 + 0.22 * np.sin(2 * theta + phases[1]) + rng.uniform(-0.05, 0.05, size=num_frames)
  positions = np.concatenate([xy, np.clip(z, *CAMERA_HEIGHT_RANGE)[:, None]], axis=1)
  # Gaze sweeps the far side of the room, +-35 degrees around the opposite direction, at furniture height.
  gaze = theta + np.pi + 0.6 * np.sin(2 * theta + phases[2])
  reach = half - 0.4
  gaze_xy = np.stack([reach[0] * np.cos(gaze), reach[1] * np.sin(gaze)], -1)
  gaze_z = 0.55 + 0.3 * np.sin(3 * theta + phases[3])
  targets = np.concatenate([gaze_xy, gaze_z[:, None]], axis=1)
  return positions, targets


def _aim_at_contents(positions: np.ndarray, sweep: np.ndarray, boxes: np.ndarray) -> np.ndarray:
  """Pulls each gaze target towards the furniture near the sweep direction, as a person scanning a room does.

  positions, sweep: [F, 3] camera centres and sweep targets; boxes: [K, 6]. Returns targets [F, 3].
  """
  to_sweep = sweep[:, :2] - positions[:, :2]
  to_objects = boxes[None, :, :2] - positions[:, None, :2]
  angle = np.arctan2(to_objects[..., 1], to_objects[..., 0]) - np.arctan2(to_sweep[:, 1], to_sweep[:, 0])[:, None]
  angle = (angle + np.pi) % (2 * np.pi) - np.pi
  weights = np.exp(-(angle / 0.5) ** 2)
  total = weights.sum(1, keepdims=True) + 0.2
  centres = np.concatenate([boxes[:, :2], np.minimum(boxes[:, 2:3], 1.0)], axis=1)
  return (weights @ centres + 0.2 * sweep) / total


def _rect_distance(point_xy: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
  """Distance from points [N, 2] to an axis-aligned rectangle [lo, hi] (0 inside) -> [N]."""
  gap = np.maximum(np.maximum(lo - point_xy, point_xy - hi), 0)
  return np.linalg.norm(gap, axis=-1)


def generate_room(settings: Mapping, split: str, index: int) -> Room:
  """Generates scene `index` of `split` ('train' / 'val'), deterministically from settings['seed']."""
  rng = np.random.default_rng([settings['seed'], SPLITS.index(split), index, GENERATOR_VERSION])
  height, width = settings['render_size']
  for _ in range(20):
    size = np.array([rng.uniform(4.0, 6.0), rng.uniform(4.0, 6.0), rng.uniform(2.6, 3.0)])
    half = size[:2] / 2
    positions, targets = _camera_loop(rng, half, settings['frames_per_scene'])
    objects = _place_objects(rng, half, positions[:, :2], int(rng.integers(settings['min_objects'],
                                                                            settings['max_objects'] + 1)),
                             oriented=bool(settings.get('oriented', False)))
    if len(objects) >= settings['min_objects']:
      break
  else:
    raise RuntimeError(f'could not place {settings["min_objects"]} objects in scene {split}_{index:04d}; lower '
                       'config.data.synthetic.min_objects.')

  # Room faces -x, +x, -y, +y, floor, ceiling; most rooms have one wall material, some a feature wall pair.
  wall = _material(rng, 'wall')
  walls = [wall] * 4 if rng.random() < 0.7 else [wall, wall, _material(rng, 'wall'), _material(rng, 'wall')]
  params = walls + [_material(rng, 'floor'), _material(rng, 'ceiling')]
  face_material = np.arange(6)
  part_lo, part_hi, part_object, part_material = [], [], [], []
  for object_index, (name, lo, hi, roles, part_roles, _) in enumerate(objects):
    role_material = {}
    for role, family in roles.items():
      role_material[role] = len(params)
      params.append(_material(rng, family))
    part_lo.append(lo)
    part_hi.append(hi)
    part_object.append(np.full(len(lo), object_index))
    part_material.append(np.array([role_material[role] for role in part_roles]))
  part_lo, part_hi = np.concatenate(part_lo), np.concatenate(part_hi)
  part_object = np.concatenate(part_object)
  boxes = []
  for object_index in range(len(objects)):
    lo = part_lo[part_object == object_index].min(0)
    hi = part_hi[part_object == object_index].max(0)
    boxes.append(np.concatenate([(lo + hi) / 2, hi - lo]))

  targets = _aim_at_contents(positions, targets, np.stack(boxes))
  rolls = np.deg2rad(np.clip(rng.normal(0, 2.5, size=len(positions)), -6, 6))
  cam2world = np.stack([geometry.look_at(p, t, r) for p, t, r in zip(positions, targets, rolls)])
  light = np.array([rng.uniform(-0.3, 0.3) * size[0], rng.uniform(-0.3, 0.3) * size[1], size[2] - 0.3])
  return Room(
      scene_id=f'{split}_{index:04d}',
      room_lo=np.array([-half[0], -half[1], 0.0]), room_hi=np.array([half[0], half[1], size[2]]),
      part_lo=part_lo, part_hi=part_hi, part_object=part_object,
      part_material=np.concatenate(part_material), face_material=face_material,
      object_classes=tuple(o[0] for o in objects), boxes=np.stack(boxes),
      materials=_stack_materials(params), noise=rng.random((64, 64)).astype(np.float32),
      light=light, light_power=float(rng.uniform(0.9, 1.2)), ambient=float(rng.uniform(0.3, 0.42)),
      cam2world=cam2world, intrinsics=camera_intrinsics((height, width)), render_size=(height, width),
      yaws=np.array([o[5] for o in objects]) if settings.get('oriented', False) else None)


def _place_objects(rng: np.random.Generator, half: np.ndarray, cameras_xy: np.ndarray, count: int,
                   oriented: bool = False):
  """Places up to `count` pieces of furniture on the floor: no overlaps, clear of the cameras, some at walls.

  Axis-aligned rooms turn each object by a multiple of 90 degrees and give its parts in the turned pose. Oriented
  rooms give the parts unturned (the object's own frame, placed at its centre) with a yaw: the quarter turn of a
  piece against a wall (half of the wall classes), any angle for a free-standing one; placement then uses the
  turned footprint's extent.

  Returns a list of (class name, part lo [P, 3], part hi [P, 3], role -> family, role of each part, yaw).
  """
  names = list(_CLASS_WEIGHTS)
  weights = np.array([_CLASS_WEIGHTS[n] for n in names])
  placed, footprints = [], []
  for _ in range(count * 6):
    if len(placed) == count:
      break
    allowed = [n for n in names if not (n in _ONE_PER_ROOM and any(p[0] == n for p in placed))]
    p = np.array([weights[names.index(n)] for n in allowed])
    name = allowed[rng.choice(len(allowed), p=p / p.sum())]
    parts, families = _BUILDERS[name](rng)
    for _ in range(30):
      # Oriented rooms put half of the wall pieces against a wall (the other half stand free, at any angle).
      if name in _WALL_CLASSES and rng.random() < (0.5 if oriented else 0.85):
        turns = int(rng.integers(4))           # back to wall +y, -x, -y, +x
        extent = _footprint_size(parts, turns)
        gap = rng.uniform(0.0, 0.05)
        along_axis = 0 if turns % 2 == 0 else 1
        room_half = half[along_axis] - extent[along_axis] / 2
        if room_half <= 0:
          continue
        centre = np.zeros(2)
        centre[along_axis] = rng.uniform(-room_half, room_half)
        across = 1 - along_axis
        sign = 1.0 if turns in (0, 3) else -1.0
        centre[across] = sign * (half[across] - gap - extent[across] / 2)
        yaw = turns * np.pi / 2
      else:
        turns = int(rng.integers(4))
        extent = _footprint_size(parts, turns)
        yaw = turns * np.pi / 2
        if oriented:
          yaw = float(rng.uniform(-np.pi, np.pi))
          size = _footprint_size(parts, 0)
          extent = np.abs(np.cos(yaw)) * size + np.abs(np.sin(yaw)) * size[::-1]
        room_half = half - extent / 2 - 0.05
        if np.any(room_half <= 0):
          continue
        centre = rng.uniform(-room_half, room_half)
      lo, hi = centre - extent / 2, centre + extent / 2
      if np.any(_rect_distance(cameras_xy, lo, hi) < _CAMERA_CLEARANCE):
        continue
      if any(np.all(lo < other_hi + _OBJECT_GAP) and np.all(other_lo < hi + _OBJECT_GAP)
             for other_lo, other_hi in footprints):
        continue
      part_lo, part_hi = _place_parts(parts, 0 if oriented else turns, centre)
      placed.append((name, part_lo, part_hi, families, [role for _, role in parts], yaw if oriented else 0.0))
      footprints.append((lo, hi))
      break
  return placed


# ----------------------------------------------------------------------------------------------------------------
# Rendering


def _slab(origin: np.ndarray, inv_dir: Sequence[np.ndarray], lo: np.ndarray, hi: np.ndarray):
  """Ray / box slab test, one array per axis (the last axis of a size-3 array reduces slowly in numpy).

  Args:
    origin: [3] ray origin.
    inv_dir: 3 arrays [...] of 1 / direction per axis.
    lo, hi: [..., 3] box corners, broadcasting against inv_dir[i][..., None] when the boxes are batched.

  Returns:
    t_near, t_far: entry and exit parameters [...]; entry_axis [...] int: the axis of the entry face.
  """
  t_min, t_max = [], []
  for a in range(3):
    t1 = (lo[..., a] - origin[a]) * inv_dir[a]
    t2 = (hi[..., a] - origin[a]) * inv_dir[a]
    t_min.append(np.minimum(t1, t2))
    t_max.append(np.maximum(t1, t2))
  near_xy = np.maximum(t_min[0], t_min[1])
  near = np.maximum(near_xy, t_min[2])
  far = np.minimum(np.minimum(t_max[0], t_max[1]), t_max[2])
  entry_axis = np.where(t_min[2] >= near_xy, 2, np.where(t_min[1] >= t_min[0], 1, 0))
  return near, far, entry_axis


def render_view(room: Room, cam2world: np.ndarray, intrinsics: np.ndarray | None = None,
                render_size: Sequence[int] | None = None):
  """Ray-casts one view of a room.

  Args:
    room: the scene.
    cam2world: [4, 4] camera -> world (OpenCV axes).
    intrinsics: [3, 3] at render_size (default: the room's).
    render_size: (H, W) (default: the room's).

  Returns:
    rgb: [H, W, 3] uint8; depth: [H, W] float32 camera-z metres (exact, every pixel hits a surface);
    instance: [H, W] int32 object index of the visible surface, -1 for the room's walls, floor and ceiling.
  """
  intrinsics = room.intrinsics if intrinsics is None else np.asarray(intrinsics, np.float64)
  height, width = room.render_size if render_size is None else render_size
  num_rays = height * width
  cols = np.tile(np.arange(width, dtype=np.float32), height)
  rows = np.repeat(np.arange(height, dtype=np.float32), width)
  x_cam = (cols - np.float32(intrinsics[0, 2])) / np.float32(intrinsics[0, 0])
  y_cam = (rows - np.float32(intrinsics[1, 2])) / np.float32(intrinsics[1, 1])
  rot = cam2world[:3, :3].astype(np.float32)
  origin = cam2world[:3, 3].astype(np.float32)
  # World directions with camera-z component 1, so the ray parameter is camera depth.
  dirs = [rot[a, 0] * x_cam + rot[a, 1] * y_cam + rot[a, 2] for a in range(3)]
  # Components that round to ~0 keep their sign, so that the exit-plane choice below agrees with 1 / d.
  dirs = [_away_from_zero(d) for d in dirs]
  inv_dir = [np.float32(1) / d for d in dirs]

  # The camera is inside the room: the visible room face is where the ray leaves it.
  room_lo, room_hi = room.room_lo.astype(np.float32), room.room_hi.astype(np.float32)
  t_axes = [(np.where(dirs[a] > 0, room_hi[a], room_lo[a]) - origin[a]) * inv_dir[a] for a in range(3)]
  t_xy = np.minimum(t_axes[0], t_axes[1])
  t = np.minimum(t_xy, t_axes[2])
  axis = np.where(t_axes[2] <= t_xy, 2, np.where(t_axes[1] <= t_axes[0], 1, 0))
  positive = np.choose(axis, [d > 0 for d in dirs])
  material = room.face_material[axis * 2 + positive]
  instance = np.full(num_rays, -1, np.int32)

  # Furniture, nearest object first; each object is tested only on the pixels of its projected bounding box. A
  # turned object (oriented rooms) is hit-tested in its own frame: the rays turned by -yaw about its centre.
  world2cam = np.linalg.inv(cam2world)
  order = np.argsort(np.linalg.norm(room.boxes[:, :3] - cam2world[:3, 3], axis=-1))
  part_lo, part_hi = room.part_lo.astype(np.float32), room.part_hi.astype(np.float32)
  yaws = room.object_yaws()
  ray_object = np.full(num_rays, -1, np.int64)    # the turned object a ray hits (-1: none)
  for k in order:
    part_ids = np.nonzero(room.part_object == k)[0]
    lo, hi = part_lo[part_ids], part_hi[part_ids]
    obj_lo, obj_hi = lo.min(0), hi.max(0)
    turned = yaws[k] != 0
    world_lo, world_hi = (_turned_extent(obj_lo, obj_hi, room.boxes[k, :2], yaws[k]) if turned else
                          (obj_lo, obj_hi))
    rays = _rays_in_projected_box(world_lo, world_hi, world2cam, intrinsics, height, width)
    if rays is None:
      rays = np.arange(num_rays)
    if rays.size == 0:
      continue
    # The rays of the projected box (those alone turned into a turned object's frame) and their 1 / direction.
    if turned:
      k_origin, k_dirs = _to_object_frame(origin, [d[rays] for d in dirs], room.boxes[k, :2], yaws[k])
      k_inv = [np.float32(1) / d for d in k_dirs]
    else:
      k_origin, k_inv = origin, [d[rays] for d in inv_dir]
    near, far, _ = _slab(k_origin, k_inv, obj_lo, obj_hi)
    hit = (near <= far) & (far > 0) & (near < t[rays])
    rays, k_inv = rays[hit], [d[hit] for d in k_inv]
    if rays.size == 0:
      continue
    near, far, entry = _slab(k_origin, [d[:, None] for d in k_inv], lo[None], hi[None])
    near = np.where((near <= far) & (near > 0), near, np.inf)
    best = near.argmin(-1)
    picked = np.arange(len(rays))
    t_best = near[picked, best]
    closer = t_best < t[rays]
    rays, best, picked = rays[closer], best[closer], picked[closer]
    t[rays] = t_best[closer]
    axis[rays] = entry[picked, best]
    material[rays] = room.part_material[part_ids[best]]
    instance[rays] = k
    ray_object[rays] = k if turned else -1

  points = [origin[a] + dirs[a] * t for a in range(3)]
  # Lambertian shading: the normal is +-e_axis (of the object's own frame for a turned object), facing the camera.
  to_light = [np.float32(room.light[a]) - points[a] for a in range(3)]
  distance = np.sqrt(to_light[0] ** 2 + to_light[1] ** 2 + to_light[2] ** 2)
  # Texture coordinates: the two in-plane axes of the face (x-face: y, z; y-face: x, z; z-face: x, y).
  # The rays that hit a turned object see it in its own frame: their points, directions and light vectors turned
  # by -yaw (points about the object's centre).
  frame_points, frame_dirs, frame_light = list(points), list(dirs), list(to_light)
  hit_turned = np.nonzero(ray_object >= 0)[0]
  if hit_turned.size:
    centre, yaw = room.boxes[ray_object[hit_turned], :2], yaws[ray_object[hit_turned]]
    for values, about in ((frame_points, centre), (frame_dirs, np.zeros_like(centre)),
                          (frame_light, np.zeros_like(centre))):
      turned = _turn_xy([values[a][hit_turned] - about[:, a] for a in range(2)], -yaw)
      for a in range(2):
        values[a] = values[a].copy()
        values[a][hit_turned] = turned[a] + about[:, a]
  facing = -np.sign(np.choose(axis, frame_dirs)) * np.choose(axis, frame_light)
  lambert = np.maximum(facing / distance, 0)
  falloff = np.float32(room.light_power) / (1 + np.float32(0.04) * distance ** 2)
  shade = np.float32(room.ambient) + np.float32(1 - room.ambient) * lambert * falloff
  coord_s = np.where(axis == 0, frame_points[1], frame_points[0])
  coord_t = np.where(axis == 2, frame_points[1], frame_points[2])
  albedo = shade_texture(room.materials, room.noise, material, np.stack([coord_s, coord_t], -1))
  rgb = np.clip(albedo * shade[:, None] * 255 + 0.5, 0, 255).astype(np.uint8).reshape(height, width, 3)
  return rgb, t.reshape(height, width), instance.reshape(height, width)


def _turn_xy(xy, yaw, dtype=np.float32):
  """[x, y] arrays turned counter-clockwise by yaw (radians, scalar or per element), with cos / sin in `dtype` (the
  renderer's float32; float64 for the geometry queries)."""
  c, s = np.cos(yaw).astype(dtype), np.sin(yaw).astype(dtype)
  return [c * xy[0] - s * xy[1], s * xy[0] + c * xy[1]]


def _away_from_zero(d: np.ndarray) -> np.ndarray:
  """Direction components that round to ~0 keep their sign (so that exit-plane choices agree with 1 / d)."""
  return np.where(np.abs(d) < 1e-12, np.copysign(np.float32(1e-12), d), d)


def _to_object_frame(origin, dirs, centre_xy, yaw):
  """A ray bundle (origin [3], dirs 3 x [R]) in the frame of an object turned by yaw about centre_xy."""
  centre = np.asarray(centre_xy, np.float32)
  ox, oy = _turn_xy([origin[0] - centre[0], origin[1] - centre[1]], -yaw)
  dx, dy = _turn_xy([dirs[0], dirs[1]], -yaw)
  return (np.array([ox + centre[0], oy + centre[1], origin[2]], np.float32),
          [_away_from_zero(dx), _away_from_zero(dy), dirs[2]])


def _turned_extent(lo, hi, centre_xy, yaw):
  """The world axis-aligned extent of the box [lo, hi] (object frame) turned by yaw about centre_xy."""
  corners = np.array([[x, y] for x in (lo[0], hi[0]) for y in (lo[1], hi[1])], np.float64) - centre_xy
  turned = np.stack(_turn_xy([corners[:, 0], corners[:, 1]], yaw, np.float64), -1) + centre_xy
  return (np.array([*turned.min(0), lo[2]], np.float32), np.array([*turned.max(0), hi[2]], np.float32))


def _rays_in_projected_box(lo, hi, world2cam, intrinsics, height, width):
  """Pixel indices (raster order) inside the projection of a box; None when the box reaches behind the camera."""
  corners = np.stack(np.meshgrid(*zip(lo, hi), indexing='ij'), -1).reshape(-1, 3)
  cam = corners @ world2cam[:3, :3].T + world2cam[:3, 3]
  if np.any(cam[:, 2] < 1e-3):
    return None
  pix = cam @ intrinsics.T
  uv = pix[:, :2] / pix[:, 2:]
  u0, v0 = np.floor(uv.min(0)).astype(int) - 1
  u1, v1 = np.ceil(uv.max(0)).astype(int) + 1
  u0, v0, u1, v1 = max(u0, 0), max(v0, 0), min(u1, width - 1), min(v1, height - 1)
  if u0 > u1 or v0 > v1:
    return np.zeros(0, np.int64)
  rows, cols = np.mgrid[v0:v1 + 1, u0:u1 + 1]
  return (rows * width + cols).ravel()


# ----------------------------------------------------------------------------------------------------------------
# Writing the ScanNet layout


def _write_matrix(path: str, matrix: np.ndarray) -> None:
  np.savetxt(path, matrix, fmt='%.9f')


def write_scene(root: str, room: Room) -> None:
  """Renders every frame of `room` and writes it into `root` in the ScanNet posed-images layout.

  Writes into a temporary folder and renames it, so an interrupted run leaves no half-written scene: the scene
  folder under posed_images/ appears last, after its box files.
  """
  writer = f'{socket.gethostname()}.{os.getpid()}.{uuid.uuid4().hex[:8]}'   # `remove_dead_writers_leftovers`
  tmp = os.path.join(root, '.incomplete', f'{room.scene_id}.{writer}')
  frames_dir = os.path.join(tmp, room.scene_id)
  os.makedirs(frames_dir)
  try:
    intrinsic = np.eye(4)
    intrinsic[:3, :3] = room.intrinsics
    _write_matrix(os.path.join(frames_dir, 'intrinsic.txt'), intrinsic)
    for index, pose in enumerate(room.cam2world):
      rgb, depth, _ = render_view(room, pose)
      name = os.path.join(frames_dir, f'{index:05d}')
      ok_jpg, jpg = cv2.imencode('.jpg', rgb[..., ::-1], [cv2.IMWRITE_JPEG_QUALITY, _JPEG_QUALITY])
      depth_mm = np.clip(np.round(depth * 1000), 0, 65535).astype(np.uint16)
      ok_png, png = cv2.imencode('.png', depth_mm)
      if not (ok_jpg and ok_png):
        raise RuntimeError(f'OpenCV failed to encode frame {index} of {room.scene_id}')
      with open(name + '.jpg', 'wb') as f:
        f.write(jpg.tobytes())
      with open(name + '.png', 'wb') as f:
        f.write(png.tobytes())
      _write_matrix(name + '.txt', pose)
    instance_dir = os.path.join(root, 'scannet_instance_data')
    os.makedirs(instance_dir, exist_ok=True)
    bbox = np.concatenate([room.boxes, room.nyu40_ids[:, None].astype(np.float64)], axis=1)
    arrays = [('aligned_bbox', bbox), ('axis_align_matrix', np.eye(4))]
    if room.yaws is not None:
      arrays.append(('bbox_yaw', np.asarray(room.yaws, np.float32)))
    for suffix, array in arrays:
      np.save(os.path.join(tmp, f'{suffix}.npy'), array)
      os.replace(os.path.join(tmp, f'{suffix}.npy'), os.path.join(instance_dir, f'{room.scene_id}_{suffix}.npy'))
    target = os.path.join(root, 'posed_images', room.scene_id)
    os.makedirs(os.path.dirname(target), exist_ok=True)
    try:
      os.rename(frames_dir, target)
    except OSError:
      if not os.path.isdir(target):   # another process finished the same scene first: keep its copy
        raise
  finally:
    shutil.rmtree(tmp, ignore_errors=True)


def _init_worker() -> None:
  cv2.setNumThreads(1)   # one process per core already


def _generate_and_write(task) -> str:
  root, settings, split, index = task
  room = generate_room(settings, split, index)
  write_scene(root, room)
  return room.scene_id


def _settings_difference(found: Mapping, wanted: Mapping) -> str:
  keys = sorted(set(found) | set(wanted))
  return ', '.join(f'{k}: folder has {found.get(k)!r}, config wants {wanted.get(k)!r}'
                   for k in keys if found.get(k) != wanted.get(k))


def dataset_complete(root: str, settings: Mapping) -> bool:
  """Whether `root` holds every scene and both split lists of `settings`."""
  for split in SPLITS:
    if not os.path.exists(os.path.join(root, 'meta_data', f'scannetv2_{split}.txt')):
      return False
    if not all(os.path.isdir(os.path.join(root, 'posed_images', s)) for s in scene_ids(settings, split)):
      return False
  return True


def remove_dead_writers_leftovers(root: str) -> list[str]:
  """Removes the .incomplete/<scene>.<host>.<pid>.<hex> folders of writers on this host that are no longer
  running (a killed generation), with a warning; returns their names. Folders of live processes or of other hosts stay."""
  folder = os.path.join(root, '.incomplete')
  if not os.path.isdir(folder):
    return []
  host, removed = socket.gethostname(), []
  for name in sorted(os.listdir(folder)):
    writer = name.split('.', 1)[1].rsplit('.', 2) if '.' in name else []
    if len(writer) != 3 or writer[0] != host or not writer[1].isdigit() or files.process_alive(int(writer[1])):
      continue
    shutil.rmtree(os.path.join(folder, name), ignore_errors=True)
    removed.append(name)
  if removed:
    log.warning('%s: removed %d half-written scene folder(s) of an interrupted generation (%s).', root,
                len(removed), ', '.join(removed[:5]) + (' ...' if len(removed) > 5 else ''))
  return removed


def ensure_dataset(data_config, *, num_workers: int | None = None, progress: bool = True) -> str:
  """Generates the synthetic rooms into `config.data.root` unless they are there already; returns the root.

  The folder is keyed by the generator settings (`generator.json`): an existing folder made with other settings is
  an error naming the differing settings (delete it or point config.data.root elsewhere); a folder left by an
  interrupted run is completed (finished scenes are kept). Each scene is written to a temporary folder and renamed.

  Args:
    data_config: `config.data` (uses root and synthetic.*).
    num_workers: processes to render with; None = min(2, cpu count) when there are >= 8 scenes to render, else 1.
    progress: show a tqdm bar.
  """
  if not str(data_config.root):
    raise errors.ConfigError('config.data.root is empty: set it to the folder the synthetic rooms are generated into.')
  root = os.path.abspath(os.path.expanduser(str(data_config.root)))
  settings = generator_settings(data_config)
  key_path = os.path.join(root, 'generator.json')
  if os.path.exists(key_path):
    with open(key_path) as f:
      found = json.load(f)
    if found != settings:
      raise errors.InputError(
          f'The synthetic dataset folder {root} was generated with other settings '
          f'({_settings_difference(found, settings)}). '
          'Delete the folder to regenerate it, or set config.data.root to another folder.')
  elif os.path.isdir(root) and os.listdir(root):
    raise errors.InputError(f'{root} exists and is not a synthetic dataset folder (no generator.json): set '
                            'config.data.root to an empty or new folder.')
  remove_dead_writers_leftovers(root)
  if dataset_complete(root, settings):
    return root
  os.makedirs(root, exist_ok=True)
  files.write_text_atomic(key_path, json.dumps(settings, indent=1, sort_keys=True))
  tasks = [(root, settings, split, index) for split in SPLITS for index in range(len(scene_ids(settings, split)))
           if not os.path.isdir(os.path.join(root, 'posed_images', f'{split}_{index:04d}'))]
  if num_workers is None:
    num_workers = min(2, os.cpu_count() or 1) if len(tasks) >= 8 else 1
  import tqdm  # pylint: disable=import-outside-toplevel
  bar = tqdm.tqdm(total=len(tasks), desc=f'Generating synthetic rooms in {root}', unit='scene',
                  disable=not progress)
  with bar:
    if num_workers > 1:
      # Spawned, not forked: the parent may run JAX threads, which fork does not survive.
      with multiprocessing.get_context('spawn').Pool(num_workers, initializer=_init_worker) as pool:
        for _ in pool.imap_unordered(_generate_and_write, tasks):
          bar.update()
    else:
      for task in tasks:
        _generate_and_write(task)
        bar.update()
  os.makedirs(os.path.join(root, 'meta_data'), exist_ok=True)
  for split in SPLITS:
    files.write_text_atomic(os.path.join(root, 'meta_data', f'scannetv2_{split}.txt'),
                       ''.join(f'{scene}\n' for scene in scene_ids(settings, split)))
  try:
    os.rmdir(os.path.join(root, '.incomplete'))   # only when empty: another process may still be writing
  except OSError:
    pass
  return root
