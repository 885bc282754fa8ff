"""The default run with the actions chosen by NumpyPolicyNetwork (main.py) and by the policy
network's own torch forward pass, side by side.

    python benchmarks/actor_speed.py [--pairs 3] [NAME=value ...]

Runs the default configuration (no video; model, log and curve under /tmp) --pairs times each
way, alternating which comes first, so that this machine's drift over minutes hits both alike.
Both ways give the same run to the step (the same env steps and evaluations; see
tests/test_policies.py), so the seconds of training are the only difference. Prints each
run, the median seconds of each way and the median of the pairs' ratios (numpy / torch).
Extra NAME=value arguments are passed to main.py.
"""
import argparse
import os
import statistics
import sys
import tempfile

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), '..'))
import main  # noqa: E402

NUMPY_ACTOR = main.collection_actor


def torch_actor(policy_network, device):
    return policy_network


def one_run(actor, flags):
    folder = tempfile.mkdtemp(prefix='actor_speed_')
    config = main.parse_flags(['SAVE_VIDEO=False', f'MODEL_PATH={folder}/model.pth',
                               f'LOG_PATH={folder}/training_log.csv',
                               f'CURVE_PATH={folder}/learning_curve.png', *flags])
    main.collection_actor = actor
    try:
        summary = main.run(config)
    finally:
        main.collection_actor = NUMPY_ACTOR
    return summary['train_seconds'], summary['env_steps'], summary['history'][-1]['mean']


def main_benchmark():
    parser = argparse.ArgumentParser()
    parser.add_argument('--pairs', type=int, default=3)
    parser.add_argument('flags', nargs='*', help='NAME=value flags for main.py')
    args = parser.parse_args()
    ways = {'numpy': NUMPY_ACTOR, 'torch': torch_actor}
    seconds = {way: [] for way in ways}
    lines = []
    for pair in range(args.pairs):
        order = ('torch', 'numpy') if pair % 2 == 0 else ('numpy', 'torch')
        for way in order:
            s, steps, last_eval = one_run(ways[way], args.flags)
            seconds[way].append(s)
            lines.append(f"pair {pair + 1}, {way} forward: {steps:,} env steps, {s:.1f} s of training, "
                         f"last evaluation {last_eval:.2f}")
    print()
    print('\n'.join(lines))
    ratios = [n / t for n, t in zip(seconds['numpy'], seconds['torch'])]
    for way in ways:
        print(f"{way} forward: median {statistics.median(seconds[way]):.1f} s of training "
              f"({', '.join(f'{s:.1f}' for s in seconds[way])})")
    print(f"numpy / torch, median of {args.pairs} pairs: {statistics.median(ratios):.2f} "
          f"({', '.join(f'{r:.2f}' for r in ratios)})")


if __name__ == '__main__':
    main_benchmark()
