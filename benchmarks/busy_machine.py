"""Each network's run alone, and beside one busy single-threaded process, side by side.

    python benchmarks/busy_machine.py [--networks mlp,gaussian,lstm,cnn] [--waits PASSIVE]
                                      [--raw-steps 200000] [--record NAME] [NAME=value ...]

For each network (its variant, SEED=0, no video), main.py's whole process is timed alone, then
while another process spins on one core (`while True: pass`), one after the other. PyTorch's
update runs on THREADS threads (2; the LSTM's and the CNN's, 1), which meet at the end of every
parallel piece of work: with OpenMP's active wait a thread that arrives first spins, holding a
core the busy process needs, while the thread it waits for has none. main.py sets
OMP_WAIT_POLICY=PASSIVE (the waiting thread sleeps); --waits ACTIVE measures OpenMP's own default
beside it. The run is the same run either way (the same env steps): only its seconds change.
Before each run alone the raw env is timed (random actions, no learning), so that its seconds read
as raw env steps on any machine.
"""
import argparse
import os
import statistics
import subprocess
import sys

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, HERE)
import record  # noqa: E402
from time_to_solve import RAW_STEPS, raw_steps_per_second  # noqa: E402
from whole_run import whole_run  # noqa: E402

NETWORKS = {'mlp': [], 'gaussian': ['ENV_ID=MountainCarContinuous-v0'],
            'lstm': ['POLICY=lstm', 'HIDE_VELOCITY=True'], 'cnn': ['POLICY=cnn']}


def timed_run(flags, wait, busy):
    """Seconds of main.py's whole process with flags (whole_run.py's, SEED=0, no video or files
    but the model), and its env steps; busy: beside a process that spins on one core."""
    spinner = subprocess.Popen([sys.executable, '-c', 'while True: pass']) if busy else None
    try:
        run = whole_run(0, ['SAVE_VIDEO=False', 'LOG_PATH=None', 'CURVE_PATH=None', 'PICTURE_PATH=None', *flags],
                        {'OMP_WAIT_POLICY': wait})
    finally:
        if spinner is not None:
            spinner.kill()
            spinner.wait()
    return run['seconds'], f"{run['steps']:,}"


def main_benchmark(argv):
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument('--networks', default='mlp,gaussian,lstm,cnn')
    parser.add_argument('--waits', default='PASSIVE', help="OMP_WAIT_POLICY values (main.py's: PASSIVE)")
    parser.add_argument('--raw-steps', type=int, default=RAW_STEPS, help='steps of each timing of the raw env')
    parser.add_argument('--record', metavar='NAME', help='write the table to benchmarks/results/NAME.json')
    args, extra = parser.parse_known_args(argv)
    columns = ['network', 'OMP_WAIT_POLICY', 'seconds alone', 'beside a busy process', 'ratio', 'env steps',
               'raw env steps/s before it']
    print(' | '.join(columns))
    rows, raw_rates = [], []
    for network in args.networks.split(','):
        for wait in args.waits.split(','):
            raw_rates.append(raw_steps_per_second(args.raw_steps))
            alone, steps = timed_run([*NETWORKS[network], *extra], wait, busy=False)
            busy, busy_steps = timed_run([*NETWORKS[network], *extra], wait, busy=True)
            assert busy_steps == steps, (network, wait, steps, busy_steps)     # the same run
            rows.append([network, wait, f"{alone:.1f}", f"{busy:.1f}", f"{busy / alone:.2f}x", steps,
                         f"{raw_rates[-1]:,.0f}"])
            print(' | '.join(rows[-1]), flush=True)
    if args.record:
        record.save(args.record, record.command('busy_machine.py', argv), columns, rows,
                    raw_rate=statistics.median(raw_rates))
        print(f"recorded in benchmarks/results/{args.record}.json")


if __name__ == '__main__':
    main_benchmark(sys.argv[1:])
