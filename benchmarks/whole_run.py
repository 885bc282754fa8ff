"""The whole run as a user starts it: `python main.py` for each seed, its process timed from start
to exit (imports, training, the confirmation, the test, the picture and the video).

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
COLUMNS = ['seed', 'env steps of training', 'seconds, the whole process', 'raw env steps/s before it',
           'the whole process in raw env steps']


def whole_run(seed, flags):
    """Seconds of `python main.py SEED=seed flags...` from start to exit, and its env steps."""
    folder = tempfile.mkdtemp(prefix=f'whole_run_{seed}_')
    paths = [f'MODEL_PATH={folder}/model.pth', f'LOG_PATH={folder}/training_log.csv',
             f'CURVE_PATH={folder}/learning_curve.png', f'PICTURE_PATH={folder}/policy.png',
             f'VIDEO_PATH={folder}/video.mp4']
    start = time.perf_counter()
    out = subprocess.run([sys.executable, MAIN, f'SEED={seed}', *paths, *flags], cwd=folder,
                         env={**os.environ, 'SDL_VIDEODRIVER': 'dummy'}, capture_output=True, text=True)
    seconds = time.perf_counter() - start
    if out.returncode != 0:
        sys.exit(f"whole_run.py: python main.py SEED={seed} failed:\n{out.stderr[-2000:]}")
    return seconds, int(re.search(r'([\d,]+) env steps in ', out.stdout)[1].replace(',', ''))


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
        seconds, steps = whole_run(seed, flags)
        runs.append((seed, steps, seconds, raw))
        print(f"seed {seed}: {steps:,} env steps, {seconds:.1f} s whole, raw env {raw:,.0f} steps/s "
              f"({seconds * raw / 1e6:.2f}M raw env steps)", flush=True)
    rows = [[str(seed), f"{steps:,}", f"{seconds:.1f}", f"{raw:,.0f}", f"{seconds * raw / 1e6:.2f}M"]
            for seed, steps, seconds, raw in runs]
    rows.append(['median', f"{statistics.median(r[1] for r in runs):,.0f}",
                 f"{statistics.median(r[2] for r in runs):.1f}", f"{statistics.median(r[3] for r in runs):,.0f}",
                 f"{statistics.median(r[2] * r[3] for r in runs) / 1e6:.2f}M"])
    print(f"median: {rows[-1][2]} s whole, {rows[-1][4]} raw env steps")
    if options.record:
        record.save(options.record, record.command('whole_run.py', argv), COLUMNS, rows,
                    raw_rate=statistics.median(r[3] for r in runs))
        print(f"recorded in benchmarks/results/{options.record}.json")


if __name__ == '__main__':
    main_benchmark(sys.argv[1:])
