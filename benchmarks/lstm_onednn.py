"""What oneDNN does to the LSTM policy's speed on the CPU, with and without it, side by side.

    python benchmarks/lstm_onednn.py [--rounds 7] [--steps 8000] [--length 5000] [--record NAME]

PyTorch's CPU LSTM hands each call to oneDNN (torch.backends.mkldnn) when it is enabled, as it
is by default. RNNPolicyNetwork.step turns it off for its one-step calls; the update keeps it.
This times, in alternating rounds in one process (so that the machine's drift hits both alike),
medians in microseconds per env step, POLICY=lstm HIDE_VELOCITY=True, one thread:
  collection   REINFORCE.collect_episodes on 4 envs, as main.py runs it, and with oneDNN on
  update       REINFORCE.update_policy on 4 episodes of 5,000 steps, with oneDNN on, as main.py
               runs it, and off
"""
import argparse
import contextlib
import os
import statistics
import sys
import time

import numpy as np
import torch

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), '..'))
import main  # noqa: E402
import record  # noqa: E402

FLAGS = ['POLICY=lstm', 'HIDE_VELOCITY=True', 'SAVE_MODEL=False', 'THREADS=1']


@contextlib.contextmanager
def steps_with_onednn(on):
    """Runs RNNPolicyNetwork.step with oneDNN on (main.py's own choice left out) if on."""
    original = main.onednn
    if on:
        main.onednn = lambda enabled: contextlib.nullcontext()
    try:
        yield
    finally:
        main.onednn = original


def collection_cost(trainer, steps, onednn_on):
    with steps_with_onednn(onednn_on):
        start = time.perf_counter()
        trainer.collect_episodes(10 ** 9, max_env_steps=trainer.env_steps + steps)
    return (time.perf_counter() - start) / steps * 1e6


def batch_of_episodes(n=4, length=5000):
    rng = np.random.default_rng(0)
    return [main.Episode(rng.uniform(-1, 0.5, (length, 2)).astype(np.float32),
                         rng.integers(0, 3, length), -np.ones(length, np.float32), False,
                         final_observation=np.zeros(2, np.float32),
                         sampled_by=np.zeros(length, np.int32), env_steps=length)
            for _ in range(n)]


def update_cost(trainer, episodes, onednn_on):
    with main.onednn(enabled=onednn_on):
        start = time.perf_counter()
        trainer.update_policy(episodes)
    return (time.perf_counter() - start) / sum(len(e.rewards) for e in episodes) * 1e6


def main_benchmark():
    parser = argparse.ArgumentParser()
    parser.add_argument('--rounds', type=int, default=7)
    parser.add_argument('--steps', type=int, default=8000)
    parser.add_argument('--length', type=int, default=5000, help="steps of each of the update's 4 episodes")
    parser.add_argument('--record', metavar='NAME', help='write the table to benchmarks/results/NAME.json')
    args = parser.parse_args()
    torch.set_num_threads(1)
    config = main.parse_flags(FLAGS)
    trainers = {on: main.build_trainer(config, torch.device('cpu')) for on in (False, True)}
    episodes = batch_of_episodes(length=args.length)
    collection = {False: [], True: []}
    update = {False: [], True: []}
    for _ in range(args.rounds):
        for on in (False, True):
            collection[on].append(collection_cost(trainers[on], args.steps, on))
            update[on].append(update_cost(trainers[on], episodes, on))
    c = {on: statistics.median(t) for on, t in collection.items()}
    u = {on: statistics.median(t) for on, t in update.items()}
    print(f"us per env step, medians of {args.rounds} alternating rounds ({' '.join(FLAGS)}):")
    print(f"  collection, 4 envs ({args.steps:,} steps a round): oneDNN off (main.py) "
          f"{c[False]:6.1f}, on {c[True]:6.1f}: x{c[True] / c[False]:.2f}")
    print(f"  update, 4 episodes of {args.length:,} steps: oneDNN on (main.py) {u[True]:6.1f}, "
          f"off {u[False]:6.1f}: x{u[False] / u[True]:.2f}")
    if args.record:
        record.save(args.record, record.command('lstm_onednn.py', sys.argv[1:]),
                    [f'part (us per env step, medians of {args.rounds} rounds)', 'as main.py runs it',
                     'the other way', "main.py's gain"],
                    [['collection, 4 envs: oneDNN off', f"{c[False]:.1f}", f"{c[True]:.1f} (on)",
                      f"{c[True] / c[False]:.2f}x"],
                     [f'update, 4 episodes of {args.length:,} steps: oneDNN on', f"{u[True]:.1f}",
                      f"{u[False]:.1f} (off)", f"{u[False] / u[True]:.2f}x"]])


if __name__ == '__main__':
    main_benchmark()
