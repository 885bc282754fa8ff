"""The whole run as a user starts it: `python main.py` for each seed, its process timed from start
to exit (imports, training, the confirmation, the test, the picture and the video), and split
where its printed lines say: before training, training (to the stop), and after the stop.

    python benchmarks/whole_run.py [SEEDS=0,1,2,3,4] [--raw-steps 200000] [--record NAME] [NAME=value ...]

time_to_solve.py counts the seconds of training only; a user waits for the whole process. Each
seed runs in an empty folder of its own (its model, log, curve, picture and video there), with
the NAME=value flags given. Before each seed the raw env is timed (random actions, no learning),
so that a time reads as raw env steps on any machine: seconds x raw steps/s.
"""
import argparse
import os
import re
import statistics
import subprocess
import sys
import tempfile
import time

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, HERE)
import record  # noqa: E402
from time_to_solve import RAW_STEPS, int_list_arg, raw_steps_per_second  # noqa: E402

MAIN = os.path.join(HERE, '..', 'main.py')
COLUMNS = ['seed', 'env steps of training', 'seconds, the whole process', 'before training', 'training',
           'after the stop', 'raw env steps/s before it', 'the whole process in raw env steps']


def whole_run(seed, flags, environment=()):
    """Seconds of `python main.py SEED=seed flags...` from start to exit, split where its lines
    say (before 'Training on', training to 'Stopping' or, at a budget, 'Saved model', and after),
    and its env steps; environment: variables to set for it (busy_machine's OMP_WAIT_POLICY)."""
    folder = tempfile.mkdtemp(prefix=f'whole_run_{seed}_')
    paths = [f'MODEL_PATH={folder}/model.pth', f'LOG_PATH={folder}/training_log.csv',
             f'CURVE_PATH={folder}/learning_curve.png', f'PICTURE_PATH={folder}/policy.png',
             f'VIDEO_PATH={folder}/video.mp4']
    env = {**os.environ, **dict(environment), 'SDL_VIDEODRIVER': 'dummy', 'PYTHONUNBUFFERED': '1'}   # lines as printed
    start, marks, lines = time.perf_counter(), {}, []
    # stderr to a file: a pipe nobody reads while stdout is read could fill and stall the run
    with open(os.path.join(folder, 'stderr.txt'), 'w+') as errors, \
            subprocess.Popen([sys.executable, MAIN, f'SEED={seed}', *paths, *flags], cwd=folder, env=env,
                             stdout=subprocess.PIPE, stderr=errors, text=True) as run:
        for line in run.stdout:
            lines.append(line)
            for mark in ('Training on', 'Stopping', 'Saved model'):
                if line.startswith(mark):
                    marks.setdefault(mark, time.perf_counter() - start)
        run.wait()
        seconds = time.perf_counter() - start
        if run.returncode != 0:
            errors.seek(0)
            sys.exit(f"whole_run.py: python main.py SEED={seed} failed:\n{errors.read()[-2000:]}")
    stopped = marks.get('Stopping', marks['Saved model'])
    steps = int(re.search(r'([\d,]+) env steps in ', ''.join(lines))[1].replace(',', ''))
    return {'seconds': seconds, 'steps': steps, 'before': marks['Training on'],
            'training': stopped - marks['Training on'], 'after': seconds - stopped}


def row_cells(run, whole=None):
    """A row of the table; whole: the raw env steps (a median's is the median of the runs')."""
    whole = run['seconds'] * run['raw'] if whole is None else whole
    return [str(run['seed']), f"{run['steps']:,.0f}", f"{run['seconds']:.1f}", f"{run['before']:.1f}",
            f"{run['training']:.1f}", f"{run['after']:.1f}", f"{run['raw']:,.0f}", f"{whole / 1e6:.2f}M"]


def main_benchmark(argv):
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter,
                                     epilog="NAME=value arguments are main.py's flags (python main.py --help)")
    parser.add_argument('--raw-steps', type=int, default=RAW_STEPS, help='steps of each timing of the raw env')
    parser.add_argument('--record', metavar='NAME', help='write the table to benchmarks/results/NAME.json')
    options, rest = parser.parse_known_args(argv)
    seeds, flags = int_list_arg(rest, 'SEEDS', [0, 1, 2, 3, 4])
    runs = []
    for seed in seeds:
        raw = raw_steps_per_second(options.raw_steps)
        run = {**whole_run(seed, flags), 'seed': seed, 'raw': raw}
        runs.append(run)
        print(f"seed {seed}: {run['steps']:,} env steps, {run['seconds']:.1f} s whole ({run['before']:.1f} "
              f"before training, {run['training']:.1f} training, {run['after']:.1f} after the stop), raw env "
              f"{raw:,.0f} steps/s ({run['seconds'] * raw / 1e6:.2f}M raw env steps)", flush=True)
    rows = [row_cells(run) for run in runs]
    median = {key: statistics.median(run[key] for run in runs)
              for key in ('steps', 'seconds', 'before', 'training', 'after', 'raw')}
    median['seed'] = 'median'
    rows.append(row_cells(median, whole=statistics.median(run['seconds'] * run['raw'] for run in runs)))
    print(f"median: {rows[-1][2]} s whole, {rows[-1][-1]} raw env steps")
    if options.record:
        record.save(options.record, record.command('whole_run.py', argv), COLUMNS, rows, raw_rate=median['raw'])
        print(f"recorded in benchmarks/results/{options.record}.json")


if __name__ == '__main__':
    main_benchmark(sys.argv[1:])
