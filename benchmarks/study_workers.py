"""Wall time of one Optuna study run by 1 worker and by 2 workers sharing a journal file.

    python benchmarks/study_workers.py [--trials 6] [--steps 300000] [--seeds 1] [--record NAME]
                                       [NAME=value ...]

The same study (a fresh journal in a temporary folder, the same SEED, so the same TPE draws for
the same trial numbers) is run twice: by one `python main.py FINETUNE=True TRAIN=False`, then by
two started together on one STORAGE. Each worker runs with THREADS=1, as on a 2-core machine two
workers should. It prints the wall time, the trials by state, and trials per minute. The trials
are shorter than the real study's (--steps per seed), so that both runs take minutes.
"""
import argparse
import os
import subprocess
import sys
import tempfile
import time

import optuna

HERE = os.path.dirname(os.path.abspath(__file__))
ROOT = os.path.join(HERE, '..')
sys.path[:0] = [HERE, ROOT]
import record  # noqa: E402
from plumbing.study import counted_trials, make_storage  # noqa: E402


def run_study(n_workers, flags, folder):
    args = [sys.executable, os.path.join(ROOT, 'main.py'), 'FINETUNE=True', 'TRAIN=False',
            'THREADS=1', f'STORAGE={folder}/study.log', f'PARAMS_PATH={folder}/params.pkl',
            f'MODEL_PATH={folder}/model.pth', *flags]
    start = time.perf_counter()
    workers = [subprocess.Popen(args, cwd=folder, stdout=subprocess.DEVNULL) for _ in range(n_workers)]
    if any(w.wait() != 0 for w in workers):
        sys.exit(f"a worker failed (flags {flags})")
    seconds = time.perf_counter() - start
    study = optuna.load_study(study_name='reinforce', storage=make_storage(f'{folder}/study.log'))
    counts = {state: sum(t.state.name == state for t in counted_trials(study))
              for state in ('COMPLETE', 'PRUNED', 'FAIL')}
    return seconds, counts


def main_benchmark(argv):
    parser = argparse.ArgumentParser()
    parser.add_argument('--trials', type=int, default=6)
    parser.add_argument('--steps', type=int, default=300_000)
    parser.add_argument('--seeds', type=int, default=1)
    parser.add_argument('--record', metavar='NAME', help='write the table to benchmarks/results/NAME.json')
    parser.add_argument('flags', nargs='*', help='NAME=value flags for main.py')
    args = parser.parse_args(argv)
    flags = [f'FINETUNE_TRIALS={args.trials}', f'FINETUNE_STEPS={args.steps}',
             f'FINETUNE_SEEDS={args.seeds}', *args.flags]
    print(f"study of {args.trials} trials of {args.seeds} x {args.steps:,} steps")
    columns = ['workers', 'wall seconds', 'complete / pruned / failed', 'trials a minute', 'speed-up']
    print(' | '.join(columns))
    rows, one_worker = [], None
    for n_workers in (1, 2):
        with tempfile.TemporaryDirectory() as folder:
            seconds, counts = run_study(n_workers, flags, folder)
        one_worker = one_worker or seconds
        rows.append([n_workers, f"{seconds:.0f}", f"{counts['COMPLETE']} / {counts['PRUNED']} / {counts['FAIL']}",
                     f"{args.trials / seconds * 60:.2f}", f"{one_worker / seconds:.2f}x"])
        print(' | '.join(str(cell) for cell in rows[-1]), flush=True)
    if args.record:
        record.save(args.record, record.command('study_workers.py', argv), columns, rows)
        print(f"recorded in benchmarks/results/{args.record}.json")


if __name__ == '__main__':
    main_benchmark(sys.argv[1:])
