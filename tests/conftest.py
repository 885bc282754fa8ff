import contextlib
import importlib.util
import io
import os
import shutil
import subprocess
import sys
from dataclasses import dataclass

import pytest
from hypothesis import settings

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)
os.environ.setdefault('SDL_VIDEODRIVER', 'dummy')
# pytest -n auto runs a test on every core, each update of a run on THREADS=2 of them: PyTorch's
# threads that wait for a taken core sleep rather than spin (else a run beside another takes
# several times as long). Read when torch is first imported, after this.
os.environ.setdefault('OMP_WAIT_POLICY', 'PASSIVE')

# Hypothesis draws the same examples on every run (derandomize: the seed comes from the test),
# keeps no database of them in the repository, and sets no deadline (an example is a run of
# main.py: a second or two). Each property test says how many examples it draws.
settings.register_profile('project', derandomize=True, database=None, deadline=None,
                          print_blob=False)
settings.load_profile('project')

# Small budgets for end-to-end runs: short training episodes, few evaluation episodes.
TINY = ['TRAIN_TIME_LIMIT=300', 'NUM_ENVS=4', 'EPISODES_PER_UPDATE=4', 'TRAINING_EPISODES=16',
        'EVAL_EPISODES=3', 'CONFIRM_EPISODES=5', 'EVAL_INTERVAL=2000', 'STOP_RETURN=None']


def run_main(args, cwd, script='main.py'):
    """Runs `python main.py args...` (or another script of the repo) in cwd, in a process of its
    own; returns the CompletedProcess. For what is about a process (signals, locks, a terminal,
    a script's own start); main_in_process does the rest without Python's start-up."""
    env = {**os.environ, 'SDL_VIDEODRIVER': 'dummy', 'PYTHONUNBUFFERED': '1'}
    return subprocess.run([sys.executable, os.path.join(ROOT, script), *args], cwd=cwd,
                          capture_output=True, text=True, env=env, timeout=600)


@dataclass
class Ran:
    """What a run of main.main returned and printed, as a CompletedProcess has it."""
    returncode: int
    stdout: str
    stderr: str


def main_in_process(args, cwd, main=None):
    """main.main(args) in this process, in the folder cwd: what `python main.py args...` prints
    and its exit status, without the seconds of a new Python importing torch and gymnasium.
    main: another copy of main.py, imported (load_main); the repository's by default."""
    if main is None:
        import main
    out, err = io.StringIO(), io.StringIO()
    previous = os.getcwd()
    os.chdir(cwd)
    try:
        with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
            status = main.main([str(arg) for arg in args])
    finally:
        os.chdir(previous)
    return Ran(status, out.getvalue(), err.getvalue())


def load_main(path, name):
    """The copy of main.py at path, imported as the module name (beside the repository's)."""
    spec = importlib.util.spec_from_file_location(name, path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


@pytest.fixture
def tiny():
    return list(TINY)


# The flags of the tiny run whose checkpoint tests share (tiny_model)
TINY_RUN = [*TINY, 'SAVE_VIDEO=False', 'CURVE_PATH=None']


@pytest.fixture(scope='session')
def trained_tiny(tmp_path_factory):
    """The checkpoint and log of a tiny run (TINY_RUN), trained once per test process."""
    folder = tmp_path_factory.mktemp('tiny-run')
    ran = main_in_process([*TINY_RUN, 'MODEL_PATH=m.pth', 'LOG_PATH=log.csv'], folder)
    assert ran.returncode == 0, ran.stderr
    return folder


@pytest.fixture
def tiny_model(trained_tiny, tmp_path):
    """A copy of the tiny run's checkpoint, tmp_path/m.pth, for a test to read or resume."""
    shutil.copy(trained_tiny / 'm.pth', tmp_path / 'm.pth')
    return tmp_path / 'm.pth'
