"""A hand-written policy on the held-out starts of time_to_solve.py, for comparison.

    python benchmarks/fixed_policies.py

"Push in the direction the car is moving" (full thrust) needs no learning. It prints its greedy
mean return over the 1,000 held-out starts on MountainCar-v0 and on MountainCarContinuous-v0.
"""
import os
import sys

import torch

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path[:0] = [HERE, os.path.join(HERE, '..')]
import main  # noqa: E402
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


if __name__ == '__main__':
    for env_id, continuous in (('MountainCar-v0', False), ('MountainCarContinuous-v0', True)):
        result = main.evaluate_policy(PushWithVelocity(continuous), env_id, HELDOUT_EPISODES, HELDOUT_SEED)
        print(f"{env_id}: push with the velocity, greedy mean return {result['mean']:.2f} "
              f"+- {result['std']:.2f} over {HELDOUT_EPISODES} held-out starts, success {result['success']:.1%}")
