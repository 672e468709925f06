"""Prepares a dataset once (TFDS array_record shards; no TensorFlow needed).

  nerfdet-prepare scannet --src=/data/scannet --data_dir=~/tensorflow_datasets
  nerfdet-prepare arkitscenes --src=/data/arkitscenes/3dod --data_dir=~/tensorflow_datasets     (data/arkitscenes.py)
  nerfdet-prepare synthetic --config=synthetic
  nerfdet-prepare capture --transforms=my_room/transforms.json --out=captures/my_room    (data/capture_import.py)
  python -m nerfdet_jax.data.prepare synthetic --config=configs/synthetic.py:tiny --config.data.root=/tmp/rooms

`scannet` reads a folder in the ScanNet posed-images layout (README, "Preparing ScanNet") and writes
<data_dir>/scannet_multiview/default/1.0.0. `synthetic` generates the procedural rooms into config.data.root if
they are not there, then writes them under config.data.data_dir. Preparing an already prepared dataset does
nothing when its source has not changed (a fingerprint of the source's file names, sizes and times is kept with
the dataset); a dataset of another source, or of a changed one, is refused unless `--overwrite` rebuilds it. An
interrupted run leaves no partial output (TFDS writes to a temporary folder and renames it; the leftovers of a
killed run are removed by the next one).
"""


from absl import app
from absl import flags

from nerfdet_jax import cli

_CONFIG = cli.define_config_file(
    'config', 'synthetic', 'A config by name or path[:variant,...] (synthetic: uses config.data).', lock_config=True)
_SRC = flags.DEFINE_string('src', None, 'scannet: the folder in the ScanNet posed-images layout; arkitscenes: the '
                           '3dod folder holding Training/ and Validation/.')
_DATA_DIR = flags.DEFINE_string('data_dir', None, 'Where the prepared dataset goes (default: config.data.data_dir '
                                'for synthetic, ~/tensorflow_datasets for scannet).')

_OVERWRITE = flags.DEFINE_bool('overwrite', False, 'scannet / arkitscenes: rebuild a dataset that --data_dir already holds from '
                               'another source, or from this one before its files changed; capture: replace --out.')

_TRANSFORMS = flags.DEFINE_string('transforms', None, 'capture: a nerfstudio / instant-ngp transforms.json.')
_OUT = flags.DEFINE_string('out', None, 'capture: the capture folder to write (for eval.py --scene).')
_WORLD_UP = flags.DEFINE_enum('world_up', 'y', ['y', 'z'], 'capture: the world axis that points up in the file '
                              '(y: ARKit-style exports, Polycam, Record3D; z: already z-up).')
_FLOOR_HEIGHT = flags.DEFINE_float('floor_height', None, 'capture: the floor\'s height in the file\'s world after '
                                   'the z-up turn (default: 1.4 m below the cameras\' mean height).')
_DEPTH_UNIT = flags.DEFINE_float('depth_unit', None, 'capture: metres per stored depth value (default 0.001 for '
                                 '16-bit PNGs, 1 for .npy).')

_USAGE = ('usage: nerfdet-prepare {scannet --src=DIR [--data_dir=DIR] | arkitscenes --src=DIR [--data_dir=DIR] | '
          'synthetic [--config=...] | capture --transforms=FILE --out=DIR}')


def main(argv):
  from nerfdet_jax.data import builders  # pylint: disable=import-outside-toplevel
  if len(argv) != 2 or argv[1] not in ('scannet', 'arkitscenes', 'synthetic', 'capture'):
    raise app.UsageError(_USAGE)
  if argv[1] == 'capture':
    from nerfdet_jax.data import capture_import  # pylint: disable=import-outside-toplevel
    if not _TRANSFORMS.value or not _OUT.value:
      raise app.UsageError('prepare capture needs --transforms=<transforms.json> and --out=<folder>.\n' + _USAGE)
    summary = capture_import.convert_transforms(_TRANSFORMS.value, _OUT.value, world_up=_WORLD_UP.value,
                                                floor_height=_FLOOR_HEIGHT.value, depth_unit=_DEPTH_UNIT.value,
                                                overwrite=_OVERWRITE.value)
    print(f'Wrote {summary["out"]}: {summary["frames"]} frames of {summary["image_size"][0]}x'
          f'{summary["image_size"][1]} ({summary["undistorted"]} undistorted, {summary["depth_frames"]} with depth), '
          f'floor at {summary["floor_height"]:.3f} m of the file\'s height moved to z = 0. Detect in it with '
          f'eval.py --ckpt=RUN --scene={summary["out"]} --center_grid=cameras')
    return
  if argv[1] == 'scannet':
    if not _SRC.value:
      raise app.UsageError('prepare scannet needs --src=<folder in the ScanNet posed-images layout>.\n' + _USAGE)
    path = builders.prepare_scannet(_SRC.value, _DATA_DIR.value or '~/tensorflow_datasets',
                                    overwrite=_OVERWRITE.value)
  elif argv[1] == 'arkitscenes':
    if not _SRC.value:
      raise app.UsageError('prepare arkitscenes needs --src=<the 3dod folder with Training/ and Validation/>.\n'
                           + _USAGE)
    path = builders.prepare_arkitscenes(_SRC.value, _DATA_DIR.value or '~/tensorflow_datasets',
                                        overwrite=_OVERWRITE.value)
  else:
    config = _CONFIG.value
    if config.data.name != 'synthetic_rooms':
      raise app.UsageError(f'prepare synthetic needs a synthetic_rooms config; {config.data.name!r} is not.')
    if _DATA_DIR.value:
      config.data.data_dir = _DATA_DIR.value
    path = builders.prepare_synthetic(config.data)
  print(f'Prepared: {path}')


def run() -> None:
  """The `nerfdet-prepare` console script."""
  cli.run(main)


if __name__ == '__main__':
  run()
