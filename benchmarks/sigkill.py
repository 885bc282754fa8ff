"""Kills a training run with SIGKILL at random moments, many times, and checks what it leaves.

    python benchmarks/sigkill.py [KILLS] [--record NAME]          (KILLS: default 50)

Each round starts `python main.py` (RESUME=True after the first round, so the run goes on
from its checkpoint), waits until training is under way, then a random 0 to 1.5 s, and kills
it. The run checkpoints every 1,000 env steps (HIDDEN_DIM=512: a 2 MB checkpoint, so that
some kills land during a write). After every kill it checks that the model loads with
main.load_policy, that the training log reads back, and it counts the temporary files left;
the next round's start must remove those (remove_stale_temporaries). Prints one line a kill
and a summary; exits 1 if any check failed.
"""
import argparse
import glob
import os
import random
import signal
import subprocess
import sys
import tempfile
import time

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)
import main  # noqa: E402
sys.path.insert(0, os.path.join(ROOT, 'benchmarks'))
import record  # noqa: E402
from plumbing import checkpoints  # noqa: E402
from plumbing.training_log import read_training_log  # noqa: E402

FLAGS = ['TRAIN_TIME_LIMIT=1000', 'EVAL_INTERVAL=1000', 'EVAL_EPISODES=2', 'STOP_RETURN=None',
         'HIDDEN_DIM=512', 'TRAINING_EPISODES=1000000', 'SAVE_VIDEO=False']


def start(folder, resume):
    return subprocess.Popen([sys.executable, os.path.join(ROOT, 'main.py'), *FLAGS,
                             f'RESUME={resume}'], cwd=folder, stdout=subprocess.PIPE,
                            stderr=subprocess.STDOUT, text=True,
                            env={**os.environ, 'PYTHONUNBUFFERED': '1', 'SDL_VIDEODRIVER': 'dummy'})


def start_training(folder, resume):
    """A started run, once it is training (it prints its first line), or None if it ended first."""
    process = start(folder, resume)
    for line in process.stdout:
        if line.startswith('steps '):
            return process
    process.wait()
    return None


def temporaries(folder):
    return sorted(os.path.basename(p) for p in glob.glob(os.path.join(folder, 'model', '.*.tmp*')))


def main_(kills, record_name=None, argv=()):
    rng = random.Random(0)
    failures, mid_write, removed = [], 0, 0
    with tempfile.TemporaryDirectory() as folder:
        left_before = []
        for k in range(kills):
            process = start_training(folder, resume=k > 0)
            if process is None:
                failures.append(f"kill {k}: the run ended before training")
                continue
            # the previous round's temporary files are gone now that this run has started
            removed += sum(name not in temporaries(folder) for name in left_before)
            if any(name in temporaries(folder) for name in left_before):
                failures.append(f"kill {k}: stale temporaries still there: {left_before}")
            time.sleep(rng.uniform(0, 1.5))
            process.send_signal(signal.SIGKILL)
            process.wait()
            process.stdout.close()
            left_before = temporaries(folder)
            mid_write += bool(left_before)
            try:
                checkpoint = checkpoints.read(os.path.join(folder, 'model', 'model.pth'))
                main.load_policy(os.path.join(folder, 'model', 'model.pth'))
                rows = read_training_log(os.path.join(folder, 'model', 'training_log.csv'),
                                              checkpoint['env_steps'])
                status = f"loads: {checkpoint['env_steps']:,} steps, {len(rows)} log rows"
            except Exception as e:   # what this benchmark looks for
                status = f"FAILED: {type(e).__name__}: {e}"
                failures.append(f"kill {k}: {status}")
            print(f"kill {k + 1:2d}: {status}; temporaries left: {left_before or 'none'}", flush=True)
        process = start_training(folder, resume=True)   # one more start cleans the last kill's
        removed += sum(name not in temporaries(folder) for name in left_before)
        if process is not None:
            process.send_signal(signal.SIGTERM)
            process.wait()
            process.stdout.close()
    print(f"\n{kills} kills: the model loaded after {kills - len(failures)}; {mid_write} kills left a "
          f"temporary file (killed mid-write), {removed} of them removed by the next start")
    for failure in failures:
        print(failure)
    if record_name:
        record.save(record_name, record.command('sigkill.py', argv),
                    ['kills', 'the model loaded after', 'kills that left a temporary (mid-write)',
                     'of them removed by the next start', 'checks failed'],
                    [[kills, kills - len(failures), mid_write, removed, len(failures)]])
        print(f"recorded in benchmarks/results/{record_name}.json")
    return 1 if failures else 0


if __name__ == '__main__':
    parser = argparse.ArgumentParser()
    parser.add_argument('kills', nargs='?', type=int, default=50)
    parser.add_argument('--record', metavar='NAME', help='write the counts to benchmarks/results/NAME.json')
    arguments = parser.parse_args()
    sys.exit(main_(arguments.kills, arguments.record, sys.argv[1:]))
