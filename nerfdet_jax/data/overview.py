"""Prints a summary of a prepared dataset and writes PNGs of a few views with the ground-truth boxes drawn in.

  python -m nerfdet_jax.data.overview --config=configs/synthetic.py:tiny --out=/tmp/inspect
  python -m nerfdet_jax.data.overview --config=configs/scannet.py --split=validation --scenes=3 --views=4

The summary counts, per split, the scenes, frames (total / min / max per scene), the boxes per class of
config.data.class_names, and the scenes without boxes. The PNGs show what the model sees: views as the
evaluation pipeline makes them (resized, padded), the boxes projected with the pipeline's world2cam and
intrinsics (small images are upscaled for legibility), `<out>/<scene>_<source|target>_<k>.png`. Synthetic rooms are generated and prepared on first use.
"""

import collections
import json
import os

import cv2
import numpy as np
from absl import app
from absl import flags

from nerfdet_jax import cli

_CONFIG = cli.define_config_file(
    'config', 'synthetic', 'A config by name or path[:variant,...].',
    lock_config=True)
_SPLIT = flags.DEFINE_string('split', None, 'Split whose views are drawn (default config.data.val_split, else '
                             'config.data.train_split).')
_SCENES = flags.DEFINE_integer('scenes', 2, 'Scenes to draw.')
_VIEWS = flags.DEFINE_integer('views', 3, 'Source views drawn per scene (plus its first target view).')
_OUT = flags.DEFINE_string('out', 'inspect', 'Folder for the PNGs.')


def summarize(data_config) -> dict:
  """Per split: scenes, frame counts, boxes per class (config.data.class_names), scenes without boxes."""
  from nerfdet_jax.data import builders, scannet  # pylint: disable=import-outside-toplevel
  path = builders.ensure_prepared(data_config)
  summary = {'dataset': path, 'splits': {}}
  for split, scenes in builders.load_metadata(path)['scenes'].items():
    frames = [s['num_frames'] for s in scenes]
    per_class = collections.Counter()
    without_boxes = 0
    for s in scenes:
      keep, labels = scannet.map_labels(np.asarray(s['box_nyu40_ids'], np.int64), data_config.nyu40_ids)
      per_class.update(data_config.class_names[label] for label in labels[keep])
      without_boxes += int(not keep.any())
    summary['splits'][split] = {
        'scenes': len(scenes), 'frames': int(sum(frames)), 'frames_per_scene_min': int(min(frames, default=0)),
        'frames_per_scene_max': int(max(frames, default=0)),
        'boxes_per_class': {name: per_class.get(name, 0) for name in data_config.class_names},
        'scenes_without_boxes': without_boxes}
  return summary


def _upscale(image: np.ndarray, intrinsics: np.ndarray, min_width: int = 320):
  """Nearest-neighbour upscale by an integer factor f (legible boxes on small images) with matching intrinsics:
  pixel centre u maps to f * u + (f - 1) / 2."""
  factor = max(1, -(-min_width // image.shape[1]))
  if factor == 1:
    return image, intrinsics
  image = cv2.resize(image, None, fx=factor, fy=factor, interpolation=cv2.INTER_NEAREST)
  affine = np.array([[factor, 0, (factor - 1) / 2], [0, factor, (factor - 1) / 2], [0, 0, 1]])
  return image, affine @ np.asarray(intrinsics, np.float64)


def draw_views(config, split: str, out_dir: str, num_scenes: int, num_views: int) -> list[str]:
  """Writes PNGs of the first scenes of a split with their boxes; returns the paths."""
  from nerfdet_jax import visualize  # pylint: disable=import-outside-toplevel
  from nerfdet_jax.data import pipeline  # pylint: disable=import-outside-toplevel
  config.runtime.worker_count = 0
  os.makedirs(out_dir, exist_ok=True)
  loader = pipeline.make_loader(config, split, train=False, batch_size=1, process_index=0, process_count=1)
  written = []
  for batch, _ in zip(loader, range(min(num_scenes, len(loader)))):
    scene = str(batch['scene_id'][0])
    mask = batch['box_mask'][0]
    boxes, labels = batch['boxes'][0][mask], batch['labels'][0][mask]
    views = [('source', k, batch['images'], batch['world2cam'], batch['intrinsics'])
             for k in range(min(num_views, batch['images'].shape[1]))]
    if batch['target_images'].shape[1]:
      views.append(('target', 0, batch['target_images'], batch['target_world2cam'], batch['target_intrinsics']))
    for kind, k, images, world2cam, intrinsics in views:
      image, view_intrinsics = _upscale(images[0, k], intrinsics[0, k])
      drawn = visualize.draw_boxes(image, boxes, labels, world2cam[0, k], view_intrinsics,
                                   class_names=tuple(config.data.class_names))
      path = os.path.join(out_dir, f'{scene}_{kind}_{k}.png')
      cv2.imwrite(path, drawn[..., ::-1])
      written.append(path)
  return written


def main(argv):
  if len(argv) > 1:
    raise app.UsageError(f'Unexpected arguments: {argv[1:]}')
  config = _CONFIG.value
  summary = summarize(config.data)
  print(json.dumps(summary, indent=1))
  splits = summary['splits']
  split = _SPLIT.value or (config.data.val_split if config.data.val_split in splits else config.data.train_split)
  for path in draw_views(config, split, _OUT.value, _SCENES.value, _VIEWS.value):
    print(f'wrote {path}')


if __name__ == '__main__':
  cli.run(main)
