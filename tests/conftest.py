import os
import subprocess
import sys

import pytest

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)
os.environ.setdefault('SDL_VIDEODRIVER', 'dummy')

# Small budgets for end-to-end runs: short training episodes, few evaluation episodes.
TINY = ['TRAIN_TIME_LIMIT=300', 'NUM_ENVS=4', 'EPISODES_PER_UPDATE=4', 'TRAINING_EPISODES=16',
        'EVAL_EPISODES=3', 'CONFIRM_EPISODES=5', 'EVAL_INTERVAL=2000', 'STOP_RETURN=None']


def run_main(args, cwd, script='main.py'):
    """Runs `python main.py args...` (or another script of the repo) in cwd; returns the
    CompletedProcess."""
    env = {**os.environ, 'SDL_VIDEODRIVER': 'dummy', 'PYTHONUNBUFFERED': '1'}
    return subprocess.run([sys.executable, os.path.join(ROOT, script), *args], cwd=cwd,
                          capture_output=True, text=True, env=env, timeout=600)


@pytest.fixture
def tiny():
    return list(TINY)
