"""A step of the vector env for n cars, in numpy arrays and in Python floats, side by side.

    python benchmarks/few_cars.py [--calls 5000] [--cars 1,2,4,8,16,24,32,64] [--record NAME]

MountainCarVector steps up to plumbing.envs.FEW_CARS cars car by car in Python floats, and
more in numpy arrays (the same bits either way: tests/test_envs.py). For each n this times
--calls steps of the agent (each action held for main.py's ACTION_REPEAT env steps, random
actions, the training time limit of the defaults) both ways, alternating, and prints the
microseconds per call and env steps per second: where floats stop being sooner is FEW_CARS.
"""
import argparse
import os
import sys

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), '..'))
import main  # noqa: E402
import record  # noqa: E402
from plumbing import envs  # noqa: E402
from throughput import worker_vector  # noqa: E402


def seconds_per_call(n, calls, few_cars):
    """Steps n cars about `calls` times with FEW_CARS set to few_cars: throughput.py's vector
    worker; returns (seconds per call, env steps per second)."""
    saved, envs.FEW_CARS = envs.FEW_CARS, few_cars
    try:
        run = worker_vector(calls * n * main.ACTION_REPEAT, cars=n)
    finally:
        envs.FEW_CARS = saved
    return run['seconds'] / run['calls'], run['steps'] / run['seconds']


def main_benchmark(argv):
    parser = argparse.ArgumentParser()
    parser.add_argument('--calls', type=int, default=5000)
    parser.add_argument('--cars', default='1,2,4,8,16,24,32,64')
    parser.add_argument('--record', metavar='NAME', help='write the table to benchmarks/results/NAME.json')
    args = parser.parse_args(argv)
    print(f"FEW_CARS = {envs.FEW_CARS}; {args.calls:,} steps of the agent, each action held for "
          f"{main.ACTION_REPEAT} env steps\n")
    print("cars | arrays: us per call | env steps/s | floats: us per call | env steps/s | floats sooner by")
    print("---|---|---|---|---|---")
    rows = []
    for n in (int(c) for c in args.cars.split(',')):
        arrays = seconds_per_call(n, args.calls, few_cars=0)
        floats = seconds_per_call(n, args.calls, few_cars=n)
        rows.append([str(n), *(cell for s, rate in (arrays, floats) for cell in (f"{s * 1e6:.1f}", f"{rate:,.0f}")),
                     f"{arrays[0] / floats[0]:.2f}x"])
        print(' | '.join(rows[-1]))
    if args.record:
        record.save(args.record, record.command('few_cars.py', argv),
                    ['cars', 'arrays: us per call', 'env steps/s', 'floats: us per call', 'env steps/s',
                     'floats sooner by'], rows)


if __name__ == '__main__':
    main_benchmark(sys.argv[1:])
