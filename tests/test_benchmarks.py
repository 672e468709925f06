"""The benchmark tooling runs (one component of the tiny config, in a subprocess as run_all does) and its report
computes the ratios to the original's figures correctly. No timings are asserted."""

import json
import os
import subprocess
import sys

import pytest

from tests import helpers

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, os.path.join(REPO, 'benchmarks'))

import common  # noqa: E402
import run_all  # noqa: E402


def test_components_lifting_record(tmp_path):
  out = tmp_path / 'records.jsonl'
  env = helpers.subprocess_env(1)
  proc = subprocess.run([sys.executable, 'benchmarks/components.py', '--component=lifting',
                         '--config=configs/synthetic.py:tiny', '--repeats=2', '--warmup=0', f'--out={out}'],
                        cwd=REPO, env=env, capture_output=True, text=True, check=False, timeout=600)
  assert proc.returncode == 0, proc.stderr[-3000:]
  records = [json.loads(line) for line in out.read_text().splitlines()]
  assert [r['mode'] for r in records] == ['fwd', 'fwd_bwd']
  for r in records:
    assert r['component'] == 'lifting' and len(r['times_s']) == 2
    assert r['min_s'] <= r['median_s'] <= r['max_s']
    assert r['memory_analysis']['temp_bytes'] >= 0 and r['compile_s'] > 0
    assert r['views'] == 4 and r['machine']['backend'] == 'cpu'


def _record(component, views, mode, median, temp=1 << 30, rss=2 << 30, dtype='float32', io=None):
  return dict(component=component, config=run_all.SCANNET, dtype=dtype, views=views, mode=mode, median_s=median,
              min_s=median * 0.9, max_s=median * 1.1, compile_s=3.0, peak_rss_bytes=rss,
              memory_analysis={'temp_bytes': temp}, io_bytes=io)


def test_report_ratios_and_scaling():
  records = [_record('lifting', 20, 'fwd', 0.315), _record('lifting', 100, 'fwd', 1.0, temp=3 << 28, rss=3 << 30),
             _record('nerf', 40, 'fwd_bwd', 7.1 / 4), _record('neck_head', 40, 'fwd', 1.0, dtype='bfloat16')]
  rows = run_all.table(records).splitlines()[2:]
  assert '| 0.63 | 2.00x |' in rows[0]             # original 0.63 s / ours 0.315 s
  assert '| 4.45 | 4.45x |' in rows[1]
  assert '| 7.1 | 4.00x |' in rows[2]
  assert '| bfloat16 |' in rows[3] and 'x |' not in rows[3].split('|')[8]   # no ratio for another dtype
  scaling = run_all.scaling_table(records)
  assert 'RSS 1.50x, temp 0.75x' in scaling        # V=100 over V=20
  records[0]['io_bytes'], records[1]['io_bytes'] = 1 << 30, 2 << 30
  assert 'RSS - in/out 1.00x' in run_all.scaling_table(records)   # (3 - 2) / (2 - 1) GiB


def test_io_bytes_counts_arguments_and_outputs():
  import jax.numpy as jnp  # pylint: disable=import-outside-toplevel
  x, y = jnp.zeros((4, 5), jnp.float32), jnp.zeros((3,), jnp.int8)
  # arguments 80 + 3 bytes; outputs: a [4, 5, 2] bfloat16 (80 bytes) and a float32 scalar (4 bytes)
  assert common.io_bytes(lambda a, b: (jnp.stack([a, a], -1).astype(jnp.bfloat16), jnp.sum(b) * 1.0), (x, y)) == 167


def test_provenance_from_the_records_stamps():
  full = {'args': '', 'started': '2026-12-15 12:51'}
  rerun = {'args': '--only=lifting', 'started': '2026-12-15 13:20'}
  records = [dict(_record('backbone', 40, mode, 1.0), invocation=full, run_wall_s=120.0) for mode in ('fwd', 'fwd_bwd')]
  records += [dict(_record('lifting', v, 'fwd', 0.1), invocation=rerun, run_wall_s=90.0) for v in (20, 40)]
  # The backbone's two records come from one 120 s subprocess; the two lifting runs took 90 s each.
  assert run_all.provenance(records) == ('`python benchmarks/run_all.py` on 2026-12-15 12:51 (2 min), then '
                                         '`python benchmarks/run_all.py --only=lifting` on 2026-12-15 13:20 (3 min)')


def test_only_reruns_the_named_components_and_keeps_the_others(tmp_path, monkeypatch):
  jsonl, out = tmp_path / 'r.jsonl', tmp_path / 'R.md'
  old = [dict(_record('backbone', 40, 'fwd', 1.0), invocation={'args': '', 'started': 'then'}, run_wall_s=1.0),
         dict(_record('lifting', 20, 'fwd', 9.0), invocation={'args': '', 'started': 'then'}, run_wall_s=1.0)]
  jsonl.write_text(''.join(json.dumps(r) + '\n' for r in old))
  ran = []

  def fake_run_one(spec, repeats, warmup, path, invocation):
    ran.append(spec['component'])
    record = dict(_record(spec['component'], spec['views'], 'fwd', 0.5), invocation=invocation, run_wall_s=2.0)
    with open(path, 'a') as f:
      f.write(json.dumps(record) + '\n')
    return [record]

  monkeypatch.setattr(run_all, 'run_one', fake_run_one)
  monkeypatch.setattr(sys, 'argv', ['run_all.py', '--only=lifting', f'--jsonl={jsonl}', f'--out={out}'])
  run_all.main()
  records = [json.loads(line) for line in jsonl.read_text().splitlines()]
  assert ran == ['lifting'] * 4                            # V = 20, 40, 100, 200
  assert [r['component'] for r in records] == ['backbone'] + ['lifting'] * 4
  assert records[0]['median_s'] == 1.0 and all(r['median_s'] == 0.5 for r in records[1:])
  assert not (tmp_path / 'r.jsonl.tmp').exists()
  assert '--only=lifting' in out.read_text()


@pytest.mark.parametrize('quick', [True, False])
def test_plan_covers_the_issue_sizes(quick):
  specs = run_all.plan(quick)
  components = {'backbone', 'lifting', 'opacity', 'nerf', 'neck_head', 'step'}
  assert {s['component'] for s in specs} == (components if quick else components | {'decode'})
  if not quick:
    # Decoding: axis-aligned and oriented at both the ScanNet-scale and synthetic sizes.
    assert sorted(s['config'] for s in specs if s['component'] == 'decode') == sorted(
        ['configs/scannet.py', 'configs/arkitscenes.py', 'configs/synthetic.py', 'configs/synthetic.py:oriented'])
    for component in ('lifting', 'nerf'):
      assert sorted(s['views'] for s in specs if s['component'] == component) == [20, 40, 100, 200]
