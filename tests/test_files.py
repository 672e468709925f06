"""Files written whole or not at all (nerfdet_jax.files): the target appears only complete, a failed write leaves
neither a partial target nor its temporary file, and an existing target survives a failed rewrite."""

import os

import pytest

from nerfdet_jax import files


class _Figure:
  """Stands in for a matplotlib figure: records the layout call and the path written, writes `payload` and can fail
  half-way through, after writing part of it."""

  def __init__(self, payload: bytes, fail: bool = False):
    self.payload, self.fail, self.laid_out, self.written = payload, fail, False, []

  def tight_layout(self):
    self.laid_out = True

  def savefig(self, path, dpi):
    self.written.append((path, dpi))
    with open(path, 'wb') as f:
      f.write(self.payload[:2])
      if self.fail:
        raise OSError('disk full')
      f.write(self.payload[2:])


def test_save_figure_atomic_writes_through_a_temporary_name_with_the_same_extension(tmp_path):
  target = tmp_path / 'new' / 'plots' / 'curves.png'
  figure = _Figure(b'\x89PNG-bytes')
  files.save_figure_atomic(figure, str(target), dpi=64)
  assert figure.laid_out
  assert target.read_bytes() == b'\x89PNG-bytes'
  (written, dpi), = figure.written
  assert dpi == 64 and written != str(target) and written.endswith('.png')  # the format follows the extension
  assert os.path.dirname(written) == str(target.parent)                     # the rename stays on one filesystem
  assert sorted(os.listdir(target.parent)) == ['curves.png']


def test_save_figure_atomic_keeps_the_old_file_when_the_write_fails(tmp_path):
  target = tmp_path / 'curves.png'
  target.write_bytes(b'old figure')
  with pytest.raises(OSError, match='disk full'):
    files.save_figure_atomic(_Figure(b'new figure', fail=True), str(target))
  assert target.read_bytes() == b'old figure'
  assert sorted(os.listdir(tmp_path)) == ['curves.png']


def test_write_text_atomic_replaces_whole_and_leaves_nothing_on_failure(tmp_path):
  target = tmp_path / 'note.json'
  files.write_text_atomic(str(target), 'first')
  files.write_text_atomic(str(target), 'second')
  assert target.read_text() == 'second'

  with pytest.raises(TypeError):
    files.write_text_atomic(str(target), object())     # f.write rejects a non-str, after the temporary is opened
  assert target.read_text() == 'second'
  assert sorted(os.listdir(tmp_path)) == ['note.json']
