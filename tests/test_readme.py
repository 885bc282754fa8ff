"""README.md is the lesson, and its figures and the record's tables are rendered from the record
(benchmarks/results/*.json, benchmarks/report.py): no figure is typed by hand in two places."""
import os
import re
import shutil
import subprocess
import sys

import pytest

from conftest import ROOT

sys.path.insert(0, os.path.join(ROOT, 'benchmarks'))
import report  # noqa: E402

with open(os.path.join(ROOT, 'README.md'), encoding='utf-8') as f:
    README = f.read()


def test_the_readme_is_a_lesson_its_first_screen_short_and_the_update_early():
    lines = README.splitlines()
    assert len(lines) <= 300
    first_screen = re.sub(r'`[^`]*`|\(.*?\)|\[.*?\]', '', '\n'.join(lines[:20]))   # commands, links
    assert len(re.findall(r'\d[\d,.]*', first_screen)) <= 5, first_screen
    update = next(i for i, line in enumerate(lines) if line.startswith('    loss = -mean_t'))
    assert update < 120


def test_the_documents_are_what_the_record_renders():
    result = subprocess.run([sys.executable, os.path.join(ROOT, 'benchmarks', 'report.py'), '--check'],
                            capture_output=True, text=True)
    assert result.returncode == 0, result.stderr


def documents_copy(tmp_path):
    for name in report.DOCUMENTS:
        os.makedirs(tmp_path / os.path.dirname(name), exist_ok=True)
        shutil.copy(os.path.join(ROOT, name), tmp_path / name)


def figures(text):
    """(offset, figure) of every figure in the rendered tables and quoted cells of text."""
    found = []
    for block in report.TABLE.finditer(text):
        for row in re.finditer(r'^\|.*\|$', block[3], flags=re.M):
            for number in re.finditer(r'-?\d[\d,.]*', row[0]):
                found.append((block.start(3) + row.start() + number.start(), number[0]))
    for quoted in report.CELL.finditer(text):
        found.append((quoted.start(5), quoted[5]))
    return found


@pytest.mark.parametrize('name', report.DOCUMENTS)
def test_a_figure_edited_by_hand_is_found_and_named(tmp_path, name):
    documents_copy(tmp_path)
    text = (tmp_path / name).read_text(encoding='utf-8')
    found = figures(text)
    assert len(found) > (20 if name == 'README.md' else 300)
    for offset, figure in found[::max(1, len(found) // 12)]:       # a dozen, spread over the text
        edited = text[:offset] + ('7' if figure[0] != '7' else '8') + text[offset + 1:]
        (tmp_path / name).write_text(edited, encoding='utf-8')
        result = subprocess.run([sys.executable, os.path.join(ROOT, 'benchmarks', 'report.py'), '--check',
                                 '--root', str(tmp_path)], capture_output=True, text=True)
        line = edited[:offset].count('\n') + 1
        assert result.returncode == 1 and f"{name}:{line}: differs from what the record renders" in result.stderr
        (tmp_path / name).write_text(text, encoding='utf-8')


def test_every_figure_of_the_results_tables_is_quoted_from_the_record():
    results = README.split('## Results')[1].split('## Using it')[0]
    tables = [t.splitlines()[2:] for t in re.findall(r'(?:^\|.*\|\n)+', results, flags=re.M)]   # less headers
    results_table, race = tables
    assert len(results_table) <= 10
    # the Results table's figures are its last column; the race's, every column but its conditions
    quoted = [row.split(' | ')[-1] for row in results_table] + [c for row in race for c in row.split(' | ')[1:]]
    for figures in quoted:
        typed = re.sub(r'<!-- cell .*? -->.*?<!-- /cell -->|threshold -?\d+', '', figures)
        assert re.search(r'<!-- cell ', figures) and not re.search(r'\d', typed), figures
