"""main.py as its reader meets it: the file's own lines are the flags of a run, its cells run as a
notebook, and the package beside it never reaches back into it."""
import ast
import os
import re
import subprocess
import sys

import jupytext
import torch

import main
from conftest import ROOT, load_main, main_in_process
from plumbing import files
from plumbing.command_line import flag_origin_lines

# A tiny run, written as main.py's own lines (no command-line flags)
TINY_LINES = {'TRAIN_TIME_LIMIT': '300', 'NUM_ENVS': '4', 'TRAINING_EPISODES': '16', 'EVAL_EPISODES': '3', 'CONFIRM_EPISODES': '5',
              'EVAL_INTERVAL': '2000', 'STOP_RETURN': 'None', 'SAVE_VIDEO': 'False'}


# What the POLICY=lstm variant sets: NAME -> value
LSTM = {name: changed for name, (_, changed) in main.VARIANTS[('POLICY', 'lstm')].items()}


def edited(source, lines):
    """source with the flags' lines `NAME = value  # comment` set to the given values."""
    for name, value in lines.items():
        source, n = re.subn(rf"^{name} = \S+(\s+#)", rf"{name} = {value}\1", source, flags=re.M)
        assert n == 1, name
    return source


def copy_of_main(folder, lines):
    """main.py with its flags' lines edited, in folder, imported as a module of its own (the
    package it imports is the repository's)."""
    with open(os.path.join(ROOT, 'main.py'), encoding='utf-8') as f:
        (folder / 'main.py').write_text(edited(f.read(), lines), encoding='utf-8')
    return load_main(folder / 'main.py', f'edited_main_{folder.name}')


def run_python(args, cwd):
    env = {**os.environ, 'SDL_VIDEODRIVER': 'dummy', 'PYTHONUNBUFFERED': '1'}
    return subprocess.run([sys.executable, *args], cwd=cwd, capture_output=True, text=True,
                          env=env, timeout=600)


def test_an_edit_of_main_py_trains_with_the_edited_values_and_says_so(tmp_path):
    # LR_HALF_LIFE edited too: the checkpoint's learning rate is then the edited one, undecayed
    edited_main = copy_of_main(tmp_path, {**TINY_LINES, 'POLICY': "'lstm'", 'LEARNING_RATE': '1e-3',
                                          'LR_HALF_LIFE': 'None'})
    result = main_in_process([], tmp_path, edited_main)
    assert result.returncode == 0, result.stderr
    assert 'Training with lr=0.001, ' in result.stdout
    assert ("main.py's own line, over the POLICY=lstm variant: LEARNING_RATE=0.001 "
            f"(the variant's: {LSTM['LEARNING_RATE']:.4g})") in result.stdout
    # the lines nobody edited take the variant's values, and the run says which
    assert f"the POLICY=lstm variant: GAMMA={LSTM['GAMMA']:.4g}, " in result.stdout
    checkpoint = torch.load(tmp_path / 'model' / 'model.pth', weights_only=True)
    assert checkpoint['policy_class'] == 'RNNPolicyNetwork'
    assert checkpoint['config']['LEARNING_RATE'] == 1e-3
    assert [g['lr'] for g in checkpoint['optimizer']['param_groups']] == [1e-3]
    assert checkpoint['config']['VALUE_LEARNING_RATE'] == LSTM['VALUE_LEARNING_RATE'] != main.VALUE_LEARNING_RATE
    assert checkpoint['config']['GAMMA'] == LSTM['GAMMA'] != main.GAMMA
    assert checkpoint['config']['TRAIN_TIME_LIMIT'] == 300 != main.TRAIN_TIME_LIMIT   # edited


def test_a_variant_chosen_in_the_file_applies_to_the_lines_left_alone(tmp_path):
    config = copy_of_main(tmp_path, {'POLICY': "'lstm'"}).parse_flags([])
    assert (config['LEARNING_RATE'], config['LR_HALF_LIFE'], config.origins['LEARNING_RATE']) == \
        (LSTM['LEARNING_RATE'], LSTM['LR_HALF_LIFE'], 'the POLICY=lstm variant')


def test_every_variant_is_written_against_the_values_of_the_lines_above_it():
    # else a variant would silently leave that flag as it is
    for (flag, value), changes in main.VARIANTS.items():
        assert flag in main.FLAGS and value != main.default_config()[flag]
        for name, (written_against, changed) in changes.items():
            assert main.default_config()[name] == written_against, (flag, value, name)
            assert changed != written_against, (flag, value, name)


def test_the_command_line_wins_over_a_variant_and_the_run_says_where_each_flag_came_from(tiny, tmp_path):
    args = [*tiny, 'POLICY=lstm', 'HIDE_VELOCITY=True', 'VALUE_LEARNING_RATE=0.01', 'SAVE_VIDEO=False',
            f'MODEL_PATH={tmp_path}/m.pth', 'TRAINING_EPISODES=4']
    config = main.parse_flags(args)
    assert config['VALUE_LEARNING_RATE'] == 0.01 and config['LEARNING_RATE'] == LSTM['LEARNING_RATE']
    result = main_in_process(args, tmp_path)
    assert result.returncode == 0, result.stderr
    lines = result.stdout.splitlines()
    start = lines.index("Flags not as main.py's lines set them:")
    by_origin = dict(line.strip().split(': ', 1) for line in lines[start + 1:start + 3])
    assert 'VALUE_LEARNING_RATE=0.01' in by_origin['the command line']
    assert 'HIDE_VELOCITY=True' in by_origin['the command line']
    assert f"LEARNING_RATE={LSTM['LEARNING_RATE']:.4g}" in by_origin['the POLICY=lstm variant']
    assert 'VALUE_LEARNING_RATE' not in by_origin['the POLICY=lstm variant']
    # a run with every flag as main.py's lines set it says nothing of the kind
    assert flag_origin_lines(main.parse_flags([]), main.default_config()) == []


def test_a_run_says_which_flags_a_params_file_set(tiny, tmp_path):
    params = tmp_path / 'params.pkl'
    files.save_params_file(str(params), {'LEARNING_RATE': 0.002, 'GAMMA': 0.99})
    result = main_in_process([*tiny, 'LOAD_PARAMS=True', f'PARAMS_PATH={params}',
                              f'MODEL_PATH={tmp_path}/m.pth', 'SAVE_VIDEO=False'], tmp_path)
    assert result.returncode == 0, result.stderr
    assert f"Training with the tuned flags from {params}: LEARNING_RATE=0.002, GAMMA=0.99" in result.stdout
    summary = result.stdout.split('Summary:\n')[1].splitlines()[0]
    assert re.search(r"LOAD_PARAMS=True[^;]* \(the command line\)", summary)
    assert re.search(rf"; (GAMMA=0.99, LEARNING_RATE=0.002|LEARNING_RATE=0.002, GAMMA=0.99) \({re.escape(str(params))}\)",
                     summary)


def test_the_cells_run_in_a_notebook_as_python_main_py_does(tmp_path, monkeypatch, capsys):
    notebook = jupytext.read(os.path.join(ROOT, 'main.py'))
    titles = [cell.metadata.get('title', '') for cell in notebook.cells]
    for section in ('4.1', '3.1 / 4.2', '3.1.1', '3.2', '3.3 / 4.3', 'Evaluation', '4.4', '4.5', 'Run'):
        assert any(title.startswith(section) for title in titles), section
    # as a reader edits the flags, in the two cells that hold them
    first, rest = [i for i, title in enumerate(titles) if title.startswith(('4.1', 'The rest of the flags'))]
    assert rest == first + 1
    for name, value in TINY_LINES.items():
        [cell] = [notebook.cells[i] for i in (first, rest)
                  if re.search(rf"^{name} = ", notebook.cells[i].source, flags=re.M)]
        cell.source = edited(cell.source, {name: value})
    # the kernel's own arguments, which are not flags
    monkeypatch.setattr(sys, 'argv', ['/usr/lib/python3/ipykernel_launcher.py', '-f', '/tmp/kernel-1.json'])
    os.mkdir(tmp_path / 'notebook')
    monkeypatch.chdir(tmp_path / 'notebook')
    namespace = {'__name__': '__main__'}
    for i, cell in enumerate(notebook.cells):
        exec(compile(cell.source, f'<cell {i}>', 'exec'), namespace)     # no SystemExit
    out = capsys.readouterr().out
    # the edited cell is the notebook's main.py: its values are the run's own, not changes
    assert 'Summary:' in out and 'flags changed: none' in out and "Flags not as main.py" not in out
    in_notebook = torch.load(tmp_path / 'notebook' / 'model' / 'model.pth', weights_only=True)
    assert in_notebook['config']['EVAL_EPISODES'] == 3 and in_notebook['config']['STOP_RETURN'] is None
    # python main.py, with the same values given as flags, trains the same policy
    os.mkdir(tmp_path / 'script')
    flags = [f'{name}={value}' for name, value in TINY_LINES.items()]
    result = run_python([os.path.join(ROOT, 'main.py'), *flags], tmp_path / 'script')
    assert result.returncode == 0, result.stderr
    as_script = torch.load(tmp_path / 'script' / 'model' / 'model.pth', weights_only=True)
    assert as_script['env_steps'] == in_notebook['env_steps']
    assert all(torch.equal(as_script['model'][k], in_notebook['model'][k]) for k in as_script['model'])


def imports_of(path):
    """The top-level modules that the file at path imports, with plumbing's modules by name."""
    names = set()
    for node in ast.walk(ast.parse(open(path, encoding='utf-8').read())):
        if isinstance(node, ast.Import):
            names.update(alias.name for alias in node.names)
        elif isinstance(node, ast.ImportFrom) and node.module:
            names.add(node.module)
            if node.module == 'plumbing':
                names.update(f'plumbing.{alias.name}' for alias in node.names)
    return names


def test_the_package_never_imports_main_and_its_modules_form_no_circle():
    folder = os.path.join(ROOT, 'plumbing')
    modules = {f'plumbing.{name[:-3]}': os.path.join(folder, name)
               for name in os.listdir(folder) if name.endswith('.py') and name != '__init__.py'}
    graph = {}
    for module, path in modules.items():
        imported = imports_of(path)
        assert 'main' not in imported, module
        graph[module] = {name for name in imported if name in modules}

    def reaches(start, target, seen=()):
        return any(n == target or (n not in seen and reaches(n, target, (*seen, n))) for n in graph[start])
    assert not [m for m in graph if reaches(m, m)]
    for module, path in modules.items():       # each module says what it is for
        assert ast.get_docstring(ast.parse(open(path, encoding='utf-8').read())), module


def test_main_py_holds_the_article_in_its_order_and_names_no_issue():
    with open(os.path.join(ROOT, 'main.py'), encoding='utf-8') as f:
        source = f.read()
    assert len(source.splitlines()) <= 1000
    tree = ast.parse(source)
    [trainer] = [n for n in tree.body if isinstance(n, ast.ClassDef) and n.name == 'REINFORCE']
    assert trainer.end_lineno - trainer.lineno + 1 <= 200
    sections = [line[5:] for line in source.splitlines() if line.startswith('# %%')]
    order = ['4.1', 'The rest of the flags', '3.1 / 4.2', '3.1.1', '3.2', '3.3 / 4.3', 'Evaluation',
             '4.4', '4.5', 'Run']
    assert [next(s for s in order if line.startswith(s)) for line in sections] == order
    # the first cell holds the flags a reader of the article touches: at most 20
    first_cell = source.split('# %% 4.1')[1].split('# %%')[0]
    assert len(re.findall(r"^[A-Z_]+ = ", first_cell, flags=re.M)) <= 20
    for path in [os.path.join(ROOT, 'main.py')] + [os.path.join(ROOT, 'plumbing', n) for n in
                                                    os.listdir(os.path.join(ROOT, 'plumbing'))]:
        if path.endswith('.py'):
            text = open(path, encoding='utf-8').read()
            assert not re.search(r'issue \d|session \d|README: [^)\n]*\d+\)', text, flags=re.I), path
