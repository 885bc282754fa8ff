"""The held-out score of any checkpoint: its greedy mean return on the 1,000 held-out starts.

    python benchmarks/heldout.py [MODEL_PATH] [--episodes 1000] [--record NAME]

The starts are time_to_solve.py's (seeds 3,000,000 on: no training episode and no evaluation of
a run uses them). The policy acts as it was trained (its env, observations and ACTION_REPEAT,
from the checkpoint). Episodes run 100 at a time, so that a CNN's rendering envs stay few.
"""
import argparse
import os
import sys

import numpy as np

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path[:0] = [HERE, os.path.join(HERE, '..')]
import main  # noqa: E402
import record  # noqa: E402
from plumbing import checkpoints  # noqa: E402
from time_to_solve import HELDOUT_EPISODES, HELDOUT_SEED  # noqa: E402

GROUP = 100


def heldout(path, n_episodes=HELDOUT_EPISODES):
    checkpoint = checkpoints.read(path)
    policy = checkpoints.policy_from(checkpoint, path, main.POLICY_CLASSES)
    env_id = checkpoint['config']['ENV_ID']
    returns, reached = [], []
    for first in range(0, n_episodes, GROUP):
        result = main.evaluate_policy(policy, env_id, min(GROUP, n_episodes - first),
                                      HELDOUT_SEED + first)
        returns += result['returns']
        reached.append(result['success'] * len(result['returns']))
    return type(policy).__name__, env_id, np.array(returns), sum(reached) / len(returns)


def main_benchmark(argv):
    parser = argparse.ArgumentParser()
    parser.add_argument('model_path', nargs='?', default='model/model.pth')
    parser.add_argument('--episodes', type=int, default=HELDOUT_EPISODES)
    parser.add_argument('--record', metavar='NAME', help='write the score to benchmarks/results/NAME.json')
    args = parser.parse_args(argv)
    name, env_id, returns, success = heldout(args.model_path, args.episodes)
    print(f"{args.model_path} ({name} on {env_id}): greedy mean return {returns.mean():.2f} "
          f"+- {returns.std():.2f} over {len(returns)} held-out starts, success {success:.1%}")
    if args.record:
        record.save(args.record, record.command('heldout.py', argv),
                    ['checkpoint', 'policy', 'env', 'held-out starts', 'greedy mean return', 'std', 'success'],
                    [[args.model_path, name, env_id, f"{len(returns):,}", f"{returns.mean():.2f}",
                      f"{returns.std():.2f}", f"{success:.1%}"]])
        print(f"recorded in benchmarks/results/{args.record}.json")


if __name__ == '__main__':
    main_benchmark(sys.argv[1:])
