"""Prepares a dataset once (TFDS array_record shards; no TensorFlow needed).

  nerfdet-prepare scannet --src=/data/scannet --data_dir=~/tensorflow_datasets
  nerfdet-prepare synthetic --config=synthetic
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
_SRC = flags.DEFINE_string('src', None, 'scannet: the folder in the ScanNet posed-images layout.')
_DATA_DIR = flags.DEFINE_string('data_dir', None, 'Where the prepared dataset goes (default: config.data.data_dir '
                                'for synthetic, ~/tensorflow_datasets for scannet).')

_OVERWRITE = flags.DEFINE_bool('overwrite', False, 'scannet: rebuild a dataset that --data_dir already holds from '
                               'another source, or from this one before its files changed.')

_USAGE = 'usage: nerfdet-prepare {scannet --src=DIR [--data_dir=DIR] | synthetic [--config=...]}'


def main(argv):
  from nerfdet_jax.data import builders  # pylint: disable=import-outside-toplevel
  if len(argv) != 2 or argv[1] not in ('scannet', 'synthetic'):
    raise app.UsageError(_USAGE)
  if argv[1] == 'scannet':
    if not _SRC.value:
      raise app.UsageError('prepare scannet needs --src=<folder in the ScanNet posed-images layout>.\n' + _USAGE)
    path = builders.prepare_scannet(_SRC.value, _DATA_DIR.value or '~/tensorflow_datasets',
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
