"""A hand-written policy on the held-out starts of time_to_solve.py, for comparison.

    python benchmarks/fixed_policies.py [--record NAME]

"Push in the direction the car is moving" (full thrust) needs no learning. It prints its greedy
mean return over the 1,000 held-out starts on MountainCar-v0 (choosing every step, and holding
each action for 2, 4 and 8 steps: ACTION_REPEAT) and on MountainCarContinuous-v0.
"""
import argparse
import os
import sys

import torch

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path[:0] = [HERE, os.path.join(HERE, '..')]
import main  # noqa: E402
import record  # noqa: E402
from time_to_solve import HELDOUT_EPISODES, HELDOUT_SEED  # noqa: E402


class PushWithVelocity(main.Policy):
    def __init__(self, continuous):
        super().__init__()
        self.continuous = continuous

    def distribution(self, x):
        push_right = x[:, 1] >= 0
        if self.continuous:   # a Normal of width ~0 around +-1: its mode is the action
            mean = torch.where(push_right, 1.0, -1.0).unsqueeze(1)
            return torch.distributions.Normal(mean, 1e-6)
        return torch.distributions.Categorical(probs=torch.nn.functional.one_hot(push_right.long() * 2, 3).float())


def heldout_score(env_id, continuous, action_repeat=1):
    policy = PushWithVelocity(continuous)
    policy.action_repeat = action_repeat
    return main.evaluate_policy(policy, env_id, HELDOUT_EPISODES, HELDOUT_SEED)


def main_benchmark(argv):
    """Prints each score; with --record NAME, writes them as the table of that record."""
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument('--record', metavar='NAME', help='write the scores to benchmarks/results/NAME.json')
    record_name = parser.parse_args(argv).record
    runs = [('MountainCar-v0', False, k) for k in (1, 2, 4, 8)] + [('MountainCarContinuous-v0', True, 1)]
    rows = []
    for env_id, continuous, k in runs:
        result = heldout_score(env_id, continuous, k)
        print(f"{env_id}, ACTION_REPEAT={k}: push with the velocity, greedy mean return "
              f"{result['mean']:.2f} +- {result['std']:.2f} over {HELDOUT_EPISODES} held-out starts, "
              f"success {result['success']:.1%}")
        rows.append([env_id, '1 env step' if k == 1 and not continuous else str(k),
                     f"{result['mean']:.2f} +- {result['std']:.2f}", f"{result['success']:.1%}"])
    if record_name:
        record.save(record_name, record.command('fixed_policies.py', argv),
                    ['env', 'each action held for', 'held-out mean', 'success'], rows)
        print(f"recorded in benchmarks/results/{record_name}.json")


if __name__ == '__main__':
    main_benchmark(sys.argv[1:])
