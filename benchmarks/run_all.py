"""Runs every benchmark, each in its own process, and writes benchmarks/RESULTS.md (plus the raw JSON lines).

  .venv/bin/python benchmarks/run_all.py            # everything at the real sizes (~16 min on 2 cores)
  .venv/bin/python benchmarks/run_all.py --quick    # a smoke run: synthetic sizes, 1 timed run each (minutes)
  .venv/bin/python benchmarks/run_all.py --only=lifting,nerf   # rerun some components, keep the other records
  .venv/bin/python benchmarks/run_all.py --report_only          # rewrite RESULTS.md from the records

Each component runs in a fresh subprocess (benchmarks/components.py), so its peak RSS is its own. The figures of the
PyTorch original (2 CPU threads, float32, median of 5) are fixed numbers from the performance issue; the ratio
column is original / ours (above 1: we are faster). The JSON lines go to benchmarks/results.jsonl (or --jsonl);
each record carries the invocation that made it and its subprocess's wall time, from which the report's header
says how and when every figure was measured.
"""

import argparse
import json
import os
import subprocess
import sys
import time

HERE = os.path.dirname(os.path.abspath(__file__))
REPO = os.path.dirname(HERE)
sys.path.insert(0, HERE)

import common  # noqa: E402

SCANNET = 'configs/scannet.py'
SYNTHETIC = 'configs/synthetic.py'

# The original (torch, 2 CPU threads, float32): seconds, and peak memory in GB where it was reported.
ORIGINAL = {
    ('backbone', 40, 'fwd'): 6.7, ('backbone', 40, 'fwd_bwd'): 17.0,
    ('lifting', 20, 'fwd'): 0.63, ('lifting', 40, 'fwd'): 1.24, ('lifting', 100, 'fwd'): 4.45,
    ('lifting', 20, 'fwd_bwd'): 4.9, ('lifting', 40, 'fwd_bwd'): 15.0,
    ('opacity', 40, 'fwd'): 0.93, ('opacity', 40, 'fwd_bwd'): 3.1,
    ('nerf', 40, 'fwd'): 3.0, ('nerf', 40, 'fwd_bwd'): 7.1,
    ('neck_head', 40, 'fwd'): 1.8, ('neck_head', 40, 'fwd_bwd'): 5.5,
    ('step', 40, 'step'): 51.5,   # "about 48-55 s"
}
ORIGINAL_MEMORY_GB = {('lifting', 20, 'fwd'): 2.0, ('lifting', 40, 'fwd'): 3.5, ('lifting', 100, 'fwd'): 8.3,
                      ('nerf', 40, 'fwd_bwd'): 3.9}


def plan(quick: bool) -> list[dict]:
  """The runs: component, config, views (0 = the config's), dtype, modes."""
  if quick:
    runs = [dict(component=c, config=SYNTHETIC) for c in ('backbone', 'lifting', 'opacity', 'neck_head')]
    # The nerf component times the per-point field (the synthetic default's context is part of the step).
    runs += [dict(component='nerf', config=SYNTHETIC, context_channels=0)]
    runs += [dict(component='lifting', config=SYNTHETIC, views=v) for v in (20, 40)]
    runs += [dict(component='step', config=SYNTHETIC)]
    return runs
  runs = [dict(component='backbone', config=SCANNET), dict(component='opacity', config=SCANNET),
          dict(component='neck_head', config=SCANNET)]
  runs += [dict(component='lifting', config=SCANNET, views=v) for v in (20, 40, 100, 200)]
  runs += [dict(component='nerf', config=SCANNET, views=v) for v in (20, 40, 100, 200)]
  # bfloat16 against float32, side by side at the synthetic sizes (the component and the whole step).
  runs += [dict(component=c, config=SYNTHETIC, dtype=t) for c in ('backbone', 'neck_head')
           for t in ('float32', 'bfloat16')]
  # Decoding + NMS: axis-aligned against oriented (best class / every class score) at both configs' sizes.
  runs += [dict(component='decode', config=c) for c in (SCANNET, 'configs/arkitscenes.py', SYNTHETIC,
                                                                     SYNTHETIC + ':oriented')]
  runs += [dict(component='step', config=SCANNET)]
  runs += [dict(component='step', config=SYNTHETIC), dict(component='step', config=SYNTHETIC, dtype='bfloat16')]
  return runs


def run_one(spec: dict, repeats: int, warmup: int, jsonl: str, invocation: dict) -> list[dict]:
  """Runs one spec in a fresh process; appends its records, stamped with `invocation` and the wall time."""
  cmd = [sys.executable, os.path.join(HERE, 'components.py'), f'--component={spec["component"]}',
         f'--config={spec["config"]}', f'--repeats={repeats}', f'--warmup={warmup}']
  if spec.get('views'):
    cmd.append(f'--views={spec["views"]}')
  if spec.get('dtype'):
    cmd.append(f'--dtype={spec["dtype"]}')
  if 'context_channels' in spec:
    cmd.append(f'--context_channels={spec["context_channels"]}')
  print('$', ' '.join(cmd[1:]), flush=True)
  start = time.perf_counter()
  proc = subprocess.run(cmd, cwd=REPO, capture_output=True, text=True, check=False)
  records = []
  for line in proc.stdout.splitlines():
    if line.startswith('{'):
      records.append(json.loads(line))
  if proc.returncode != 0:
    records.append(dict(spec, mode='error', error=proc.stderr[-2000:], returncode=proc.returncode))
  wall_s = round(time.perf_counter() - start, 1)
  for record in records:
    record.update(invocation=invocation, run_wall_s=wall_s)
  with open(jsonl, 'a') as f:
    for record in records:
      f.write(json.dumps(record) + '\n')
  print(f'  done in {wall_s:.0f} s: {len(records)} records', flush=True)
  return records


def load(jsonl: str) -> list[dict]:
  with open(jsonl) as f:
    return [json.loads(line) for line in f if line.strip()]


def provenance(records: list[dict]) -> str:
  """'`run_all.py` on DATE (N min), then `run_all.py --only=...` on DATE (N min)': from the records' stamps."""
  invocations = {}   # started -> [args, seconds], in the order the records hold them
  seen_runs = set()
  for r in records:
    inv = r.get('invocation')
    if not inv:
      continue
    entry = invocations.setdefault(inv['started'], [inv['args'], 0.0])
    run = (inv['started'], r.get('component'), r.get('config'), r.get('views'), r.get('dtype'))
    if run not in seen_runs:   # a subprocess's wall time is on each of its records
      seen_runs.add(run)
      entry[1] += r.get('run_wall_s') or 0.0
  parts = [f'`python benchmarks/run_all.py{" " + args if args else ""}` on {started} ({seconds / 60:.0f} min)'
           for started, (args, seconds) in invocations.items()]
  return ', then '.join(parts) if parts else '`python benchmarks/run_all.py`'


def _gib(value) -> str:
  return '' if value is None else f'{value / common.GIB:.2f}'


def _temp(record) -> int | None:
  memory = record.get('memory_analysis') or {}
  return memory.get('temp_bytes')


def table(records: list[dict]) -> str:
  lines = ['| component | config | dtype | views | mode | median s (min-max) | original s | original / ours | '
           'compile s | peak RSS GiB | XLA temp GiB |', '|' + '---|' * 11]
  for r in records:
    if r.get('mode') == 'error':
      lines.append(f'| {r["component"]} | {r["config"]} | {r.get("dtype", "")} | {r.get("views", "")} | error | '
                   f'exit {r["returncode"]} | | | | | |')
      continue
    if 'skipped' in r:
      lines.append(f'| {r["component"]} | {r["config"]} | {r["dtype"]} | {r["views"]} | {r["mode"]} | skipped: '
                   f'{r["skipped"]} | | | {r["compile_s"]} | | {_gib(_temp(r))} |')
      continue
    original = ORIGINAL.get((r['component'], r['views'], r['mode'])) if r['config'] == SCANNET else None
    if r['dtype'] != 'float32':
      original = None
    ratio = f'{original / r["median_s"]:.2f}x' if original else ''
    lines.append(
        f'| {r["component"]} | {os.path.basename(r["config"])} | {r["dtype"]} | {r["views"]} | {r["mode"]} | '
        f'{r["median_s"]:.3f} ({r["min_s"]:.3f}-{r["max_s"]:.3f}) | {original or ""} | {ratio} | '
        f'{r["compile_s"]:.1f} | {_gib(r.get("peak_rss_bytes"))} | {_gib(_temp(r))} |')
  return '\n'.join(lines)


def _beyond_io(record) -> int | None:
  """Peak RSS less the bytes of the inputs and outputs themselves (the runtime's own ~0.4 GiB included)."""
  if record.get('peak_rss_bytes') is None or record.get('io_bytes') is None:
    return None
  return record['peak_rss_bytes'] - record['io_bytes']


def scaling_table(records: list[dict]) -> str:
  lines = ['| component | mode | ' + ' | '.join(f'V={v}' for v in (20, 40, 100, 200)) + ' | V=100 / V=20 |',
           '|' + '---|' * 7]
  for component in ('lifting', 'nerf'):
    for mode in ('fwd', 'fwd_bwd'):
      by_views = {r['views']: r for r in records if r.get('component') == component and r.get('mode') == mode
                  and r.get('config') == SCANNET and r.get('dtype') == 'float32' and 'median_s' in r}
      if not by_views:
        continue
      cells = []
      for v in (20, 40, 100, 200):
        r = by_views.get(v)
        cells.append('' if r is None else
                     f'{r["median_s"]:.2f} s, RSS {_gib(r.get("peak_rss_bytes"))}, in/out {_gib(r.get("io_bytes"))}'
                     f', temp {_gib(_temp(r))} GiB')
      ratio = ''
      if 20 in by_views and 100 in by_views and by_views[20].get('peak_rss_bytes'):
        ratio = (f'RSS {by_views[100]["peak_rss_bytes"] / by_views[20]["peak_rss_bytes"]:.2f}x, temp '
                 f'{(_temp(by_views[100]) or 0) / max(_temp(by_views[20]) or 1, 1):.2f}x')
        beyond = [_beyond_io(by_views[v]) for v in (20, 100)]
        if None not in beyond:
          ratio += f', RSS - in/out {beyond[1] / beyond[0]:.2f}x'
      lines.append(f'| {component} | {mode} | ' + ' | '.join(cells) + f' | {ratio} |')
  return '\n'.join(lines)


def step_summary(records: list[dict]) -> str:
  """The full step beside the sum of the components' forward + backward, ours and the original's."""
  def find(component, views, mode):
    for r in records:
      if (r.get('component'), r.get('views'), r.get('mode'), r.get('config'), r.get('dtype')) == (
          component, views, mode, SCANNET, 'float32') and 'median_s' in r:
        return r
    return None
  parts = [('backbone', 40), ('lifting', 40), ('opacity', 40), ('nerf', 40), ('neck_head', 40)]
  ours = [find(c, v, 'fwd_bwd') for c, v in parts]
  step = find('step', 40, 'step')
  original_sum = sum(ORIGINAL[(c, v, 'fwd_bwd')] for c, v in parts)
  lines = []
  if all(ours):
    lines.append(f'Sum of the components\' forward + backward at 40 views: ours {sum(r["median_s"] for r in ours):.1f} '
                 f's, the original\'s {original_sum:.1f} s.')
  if step:
    memory = step.get('memory_analysis') or {}
    lines.append(f'The whole step (40 source + 10 target views at 320 x 240, one device): {step["median_s"]:.1f} s '
                 f'(the original: about 48-55 s; ratio to 51.5 s: {51.5 / step["median_s"]:.2f}x), peak RSS '
                 f'{_gib(step.get("process_peak_rss_bytes"))} GiB of the machine\'s 24, XLA total '
                 f'{_gib(memory.get("total_bytes"))} GiB.')
  return ' '.join(lines) or 'not measured'


def original_memory() -> str:
  """'2.0 / 3.5 / 8.3 GB at 20 / 40 / 100 views in lifting fwd, ...' from ORIGINAL_MEMORY_GB."""
  groups = {}
  for (component, views, mode), gb in ORIGINAL_MEMORY_GB.items():
    groups.setdefault((component, mode), []).append((views, gb))
  return ', '.join(f'{" / ".join(str(gb) for _, gb in items)} GB at {" / ".join(str(v) for v, _ in items)} views '
                   f'in {component} {mode}' for (component, mode), items in groups.items())


def main():
  parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
  parser.add_argument('--quick', action='store_true', help='synthetic sizes, 1 timed run, no warm-up')
  parser.add_argument('--out', default=os.path.join(HERE, 'RESULTS.md'))
  parser.add_argument('--jsonl', default=os.path.join(HERE, 'results.jsonl'))
  parser.add_argument('--only', default='',
                      help='comma-separated components to rerun; their old records in --jsonl are replaced and '
                      'the others kept')
  parser.add_argument('--report_only', action='store_true',
                      help='rewrite RESULTS.md from the records already in --jsonl, running nothing')
  args = parser.parse_args()
  repeats, warmup = (1, 0) if args.quick else (5, 1)
  invocation = {'args': ' '.join(sys.argv[1:]), 'started': time.strftime('%Y-%m-%d %H:%M')}
  if args.report_only:
    records = load(args.jsonl)
  else:
    specs = plan(args.quick)
    if args.only:
      only = set(args.only.split(','))
      unknown = only - {spec['component'] for spec in specs}
      if unknown:
        parser.error(f'--only: unknown components {sorted(unknown)}')
      specs = [spec for spec in specs if spec['component'] in only]
      records = [r for r in load(args.jsonl) if r.get('component') not in only]
    else:
      records = []
    # The new records go to a temporary file beside the kept ones; an interrupted run leaves --jsonl as it was.
    tmp = args.jsonl + '.tmp'
    with open(tmp, 'w') as f:
      f.writelines(json.dumps(r) + '\n' for r in records)
    for spec in specs:
      records += run_one(spec, repeats, warmup, tmp, invocation)
    os.replace(tmp, args.jsonl)
  timed = [r for r in records if 'repeats' in r]
  if timed:
    repeats, warmup = timed[0]['repeats'], timed[0]['warmup']
  machine = common.machine()
  loads = [r.get('load1_before') for r in records if r.get('load1_before') is not None]
  text = [
      '# Benchmark results', '',
      f'Measured by {provenance(records)}. Machine: `{json.dumps(machine)}`.',
      f'1-minute load average before the runs: {min(loads):.2f}-{max(loads):.2f}.' if loads else '',
      '', f'Median of {repeats} timed runs after {warmup} warm-up; compile time apart. Peak RSS is the process\'s '
      'high-water mark during the timed runs (inputs included). "XLA temp" is the compiled `memory_analysis()` '
      'temporary buffer size. The original\'s figures (torch, 2 threads, float32) come from the performance issue; '
      'original / ours above 1 means faster here.', '', table(records), '',
      '## The whole training step against its components (configs/scannet.py, float32)', '',
      step_summary(records), '',
      '## Memory in the number of source views (configs/scannet.py sizes)', '',
      f'The original peaks at {original_memory()}. "in/out" is the size of the '
      'inputs and outputs themselves (the V views\' feature maps, and their gradient in fwd_bwd), which grow with V in '
      'any implementation; "RSS - in/out" is what the computation holds beyond them (the runtime\'s ~0.4 GiB '
      'included).', '', scaling_table(records), '',
      f'Raw records: `{os.path.relpath(args.jsonl, REPO)}`.', '']
  tmp = args.out + '.tmp'
  with open(tmp, 'w') as f:
    f.write('\n'.join(text))
  os.replace(tmp, args.out)
  print(f'wrote {args.out}: {provenance(records)}')


if __name__ == '__main__':
  main()
