"""Renders every table of README.md and benchmarks/README.md, and every figure they quote from one,
from the record (benchmarks/results/*.json, written by the benchmarks: benchmarks/record.py).

    python benchmarks/report.py            # rewrites the documents from the record
    python benchmarks/report.py --check    # exit 1, naming the place, where a document differs

In a document, a table is the record's between two markers, and a quoted figure a cell of one:

    <!-- record NAME -->               the table of benchmarks/results/NAME.json
    ...                                (rendered: edit the record, or rerun its command)
    <!-- /record -->
    <!-- cell NAME ROW COLUMN -->450,158<!-- /cell -->
                                       the cell of record NAME in the COLUMN-th column (from 1) of
                                       the row whose first cell is ROW (a/b: first two cells), or
                                       with ROW=N:text whose N-th cell is text ('~': a space)
"""
import argparse
import os
import re
import sys

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from record import ROOT, load  # noqa: E402

DOCUMENTS = ('README.md', os.path.join('benchmarks', 'README.md'))
TABLE = re.compile(r'(<!-- record (\S+) -->\n)(.*?)(<!-- /record -->)', re.S)
CELL = re.compile(r'(<!-- cell (\S+) (\S+) (\d+) -->)(.*?)(<!-- /cell -->)')


def loaded(name):
    """The record NAME, or a one-line exit naming the command that writes it."""
    try:
        return load(name)
    except FileNotFoundError:
        raise SystemExit(f"report.py: a document quotes record {name}, and benchmarks/results/{name}.json "
                         f"is missing: run its benchmark with --record {name}")


def table(record):
    """The record's table in Markdown, with a line that says what measured it."""
    lines = ['| ' + ' | '.join(record['columns']) + ' |', '|' + '---|' * len(record['columns'])]
    lines += ['| ' + ' | '.join(row) + ' |' for row in record['rows']]
    raw = record.get('raw_env_steps_per_second')
    source = (f"<sub>`{record['command']}` at {record['commit']}, {record['date']}"
              + (f"; raw env {raw:,.0f} steps/s in the same run" if raw else "") + "</sub>")
    return '\n'.join(lines) + '\n\n' + source + '\n'


def cell(name, row, column):
    """The cell of record name in the given column of the row that ROW names: 'text', the row
    whose first cell is text; 'a/b', whose first two cells are a and b; or 'N:text', whose N-th
    cell is text ('~' stands for a space)."""
    record = loaded(name)
    if ':' in row and row.split(':')[0].isdigit():
        k, label = row.split(':', 1)
        matches = [r for r in record['rows'] if r[int(k) - 1] == label.replace('~', ' ')]
    else:
        labels = row.replace('~', ' ').split('/')
        matches = [r for r in record['rows'] if r[:len(labels)] == labels]
    if len(matches) != 1:
        raise SystemExit(f"report.py: record {name} has {len(matches)} rows '{row}'")
    if not 1 <= int(column) <= len(matches[0]):
        raise SystemExit(f"report.py: record {name}'s row '{row}' has no column {column} (it has "
                         f"{len(matches[0])}): rerun its benchmark, or quote another column")
    return matches[0][int(column) - 1]


def rendered(text):
    """text with every record's table and every quoted cell as the record has them."""
    text = TABLE.sub(lambda m: m[1] + table(loaded(m[2])) + m[4], text)
    return CELL.sub(lambda m: m[1] + cell(m[2], m[3], m[4]) + m[6], text)


def first_difference(old, new):
    """The line (from 1) where old and new first differ."""
    for number, (a, b) in enumerate(zip(old.splitlines(), new.splitlines()), start=1):
        if a != b:
            return number
    return min(len(old.splitlines()), len(new.splitlines())) + 1


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument('--check', action='store_true', help='change nothing; exit 1 where a document differs')
    parser.add_argument('--root', default=ROOT, help='the folder that holds the documents')
    args = parser.parse_args(argv)
    differ = []
    for name in DOCUMENTS:
        path = os.path.join(args.root, name)
        with open(path, encoding='utf-8') as f:
            old = f.read()
        new = rendered(old)
        if new == old:
            continue
        if args.check:
            differ.append(f"{name}:{first_difference(old, new)}: differs from what the record renders "
                          f"(python benchmarks/report.py rewrites it)")
        else:
            with open(path, 'w', encoding='utf-8') as f:
                f.write(new)
            print(f"rendered {name}")
    for line in differ:
        print(line, file=sys.stderr)
    return 1 if differ else 0


if __name__ == '__main__':
    sys.exit(main())
