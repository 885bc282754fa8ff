"""The record: each benchmark result as data, one file per result in benchmarks/results/NAME.json,
from which benchmarks/report.py renders every table of README.md and benchmarks/README.md.

A record holds the command that measured it, the commit it measured (with '+changes' where the
working tree differed), the date, the machine, the raw env's rate in the same run where seconds
are among the figures, and the table: its columns and rows, each cell as the document shows it.
"""
import datetime
import json
import os
import platform
import subprocess

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
RESULTS = os.path.join(ROOT, 'benchmarks', 'results')


# What a measurement runs: a change to anything else (the documents, the record, report.py) does
# not change what it measures
MEASURED = ('main.py', 'plumbing', 'requirements.txt', 'benchmarks/*.py', ':!benchmarks/report.py',
            ':!benchmarks/record.py')


def commit():
    """The commit the working tree is at, '+changes' where the code it measures (MEASURED)
    differs from it; None outside git."""
    def git(*args):
        return subprocess.run(['git', *args], cwd=ROOT, capture_output=True, text=True).stdout.strip()
    head = git('rev-parse', '--short', 'HEAD')
    if not head:
        return None
    return head + ('+changes' if git('status', '--porcelain', '--untracked-files=no', '--', *MEASURED) else '')


def machine():
    """The machine in a few words: its architecture, cores and CPU."""
    cpu = platform.processor()
    if os.path.exists('/proc/cpuinfo'):
        with open('/proc/cpuinfo') as f:
            cpu = next((line.split(':', 1)[1].strip() for line in f if line.startswith('model name')), cpu)
    return f"{platform.machine()}, {os.cpu_count()} cores, {cpu or platform.system()}"


def save(name, command, columns, rows, raw_rate=None, data=None):
    """Writes the record NAME: the table (columns, rows of cells as text) that command measured
    now, on this machine; raw_rate: the raw env's steps a second in the same run, if measured;
    data: what a picture is drawn from (for instance each run's checks), if any."""
    record = {'name': name, 'command': command, 'commit': commit(),
              'date': datetime.date.today().isoformat(), 'machine': machine(),
              'raw_env_steps_per_second': raw_rate, 'columns': list(columns),
              'rows': [[str(cell) for cell in row] for row in rows]}
    if data is not None:
        record['data'] = data
    os.makedirs(RESULTS, exist_ok=True)
    with open(os.path.join(RESULTS, f'{name}.json'), 'w', encoding='utf-8') as f:
        json.dump(record, f, indent=1, ensure_ascii=False)
        f.write('\n')
    return record


def command(script, argv):
    """The command line that measured a record: the script and argv, less --record NAME."""
    argv = list(argv)
    if '--record' in argv:
        i = argv.index('--record')
        del argv[i:i + 2]
    return ' '.join([f'python benchmarks/{script}', *argv])


def load(name):
    with open(os.path.join(RESULTS, f'{name}.json'), encoding='utf-8') as f:
        return json.load(f)


def load_measured(name, options):
    """The record NAME where its runs were measured under these options (its data's 'options'),
    so that a benchmark can go on from it; None where there is no such record (or no NAME)."""
    try:
        old = load(name) if name else None
    except FileNotFoundError:
        return None
    return old if old and old.get('data', {}).get('options') == options else None
