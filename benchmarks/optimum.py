"""The best return there is on each held-out start, and how far a trained policy is from it.

    python benchmarks/optimum.py [MODEL_PATH] [--repeat 8] [--episodes 1000] [--cell 1e-3 1e-4]
                                 [--record NAME]

MountainCar-v0 is deterministic once it has started, so the best that any policy can do from a
start is the shortest sequence of actions that takes the car to the flag. This finds it
breadth-first: every sequence of actions, each held for --repeat env steps (ACTION_REPEAT), one
decision at a time, keeping one car of those that land in the same small cell of (position,
velocity) (its own state, not the cell's centre). The first sequence to reach the flag is
replayed on gymnasium's env (through main.py's ActionRepeat), and the replay's return is the figure.
Merging cars can only lose sequences, so every figure is reached by a real sequence; that none
better was lost is checked by a finer --cell giving the same figures.

Given a checkpoint (MODEL_PATH), it also plays the policy greedily on the same starts, as
heldout.py does, and reports how many steps it loses to the best, start by start.
"""
import argparse
import math
import os
import sys

import gymnasium as gym
import numpy as np

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path[:0] = [HERE, os.path.join(HERE, '..')]
import main  # noqa: E402
import record  # noqa: E402
from main import ActionRepeat  # noqa: E402
from plumbing.envs import car_step  # noqa: E402
from time_to_solve import HELDOUT_EPISODES, HELDOUT_SEED  # noqa: E402

ENV_ID = 'MountainCar-v0'
CELL = (1e-3, 1e-4)   # (position, velocity): a thousandth of each range, about


def one_per_cell(position, velocity, cell):
    """Indices of one car in each occupied (position, velocity) cell."""
    rows = np.floor(position / cell[0]).astype(np.int64)
    columns = np.floor(velocity / cell[1]).astype(np.int64)
    _, keep = np.unique(rows * 10 ** 9 + columns, return_index=True)
    return keep


def shortest_actions(car, start, repeat, cell=CELL, limit=200):
    """The actions (one per decision) of the shortest way found from start = (position,
    velocity) to the flag within `limit` env steps, or None if there is none."""
    position, velocity = np.array([start[0]]), np.array([start[1]])
    history = []   # for each decision: the parent and the action of every car kept
    for decision in range(math.ceil(limit / repeat)):
        parent = np.tile(np.arange(len(position)), 3)
        action = np.repeat(np.arange(3), len(position))
        p, v = position[parent], velocity[parent]
        for step in range(repeat):
            if decision * repeat + step >= limit:
                return None
            p, v, arrived = car_step(car, p, v, action)
            if arrived.any():
                return actions_to(history, int(np.argmax(arrived)), parent, action)
        keep = one_per_cell(p, v, cell)
        history.append((parent[keep], action[keep]))
        position, velocity = p[keep], v[keep]
    return None


def actions_to(history, car_index, parent, action):
    """The actions that led to car `car_index` of the last decision, first to last."""
    actions, index = [int(action[car_index])], int(parent[car_index])
    for parents, chosen in reversed(history):
        actions.append(int(chosen[index]))
        index = int(parents[index])
    return actions[::-1]


def replay(env, seed, actions):
    """The return of the actions from the start of `seed` on env (an ActionRepeat of
    gymnasium's, so -200 at most)."""
    env.reset(seed=seed)
    total = 0.0
    for a in actions:
        _, reward, terminated, truncated, _ = env.step(a)
        total += reward
        if terminated or truncated:
            break
    return total


def best_returns(n_episodes, repeat, cell=CELL, first_seed=HELDOUT_SEED):
    """The best return found for each start (seeds first_seed, first_seed + 1, ...)."""
    env = ActionRepeat(gym.make(ENV_ID), repeat)
    returns = []
    for seed in range(first_seed, first_seed + n_episodes):
        env.reset(seed=seed)
        actions = shortest_actions(env.unwrapped, env.unwrapped.state, repeat, cell)
        returns.append(-200.0 if actions is None else replay(env, seed, actions))
    env.close()
    return np.array(returns)


def policy_returns(path, n_episodes):
    """The checkpoint's greedy return on each held-out start, and the ACTION_REPEAT it acts with."""
    policy = main.load_policy(path)
    result = main.evaluate_policy(policy, ENV_ID, n_episodes, HELDOUT_SEED)
    return np.array(result['returns']), policy.action_repeat


def figures(best, played):
    """The rows of the record: the best returns, and how far the played ones are behind them."""
    rows = [['the best return, mean over the starts', f"{best.mean():.2f}"],
            ['the best return, range', f"{best.min():.0f} .. {best.max():.0f}"]]
    if played is not None:
        lost = best - played       # steps behind the best (a step costs -1)
        rows += [['the policy: greedy mean return', f"{played.mean():.2f}"],
                 ['the policy: steps a start behind the best, mean', f"{lost.mean():.2f}"],
                 ['the policy: steps behind, median', f"{np.median(lost):.0f}"],
                 ['the policy: steps behind, at most', f"{lost.max():.0f}"],
                 ['the policy: starts at the best', f"{np.mean(lost == 0):.1%}"],
                 ['the policy: starts within 2 steps of it', f"{np.mean(lost <= 2):.1%}"],
                 ['the policy: starts more than 10 steps behind', f"{np.mean(lost > 10):.1%}"],
                 ['the policy: starts better than the best found (a search that lost its best)',
                  f"{np.sum(lost < 0)}"]]
    return rows


def main_benchmark(argv):
    parser = argparse.ArgumentParser()
    parser.add_argument('model_path', nargs='?', help='a checkpoint to compare (optional)')
    parser.add_argument('--repeat', type=int, help="ACTION_REPEAT (default: the checkpoint's, or 8)")
    parser.add_argument('--episodes', type=int, default=HELDOUT_EPISODES)
    parser.add_argument('--cell', type=float, nargs=2, default=CELL, metavar=('POSITION', 'VELOCITY'))
    parser.add_argument('--record', metavar='NAME', help='write the figures to benchmarks/results/NAME.json')
    args = parser.parse_args(argv)
    played = None
    repeat = args.repeat or main.ACTION_REPEAT
    if args.model_path:
        played, policy_repeat = policy_returns(args.model_path, args.episodes)
        repeat = args.repeat or policy_repeat
    best = best_returns(args.episodes, repeat, tuple(args.cell))
    print(f"{ENV_ID}, ACTION_REPEAT={repeat}, cells of {args.cell[0]:g} x {args.cell[1]:g}, "
          f"{args.episodes} held-out starts:")
    rows = figures(best, played)
    for what, value in rows:
        print(f"  {what}: {value}")
    if args.record:
        record.save(args.record, record.command('optimum.py', argv), ['what', 'value'], rows)
        print(f"recorded in benchmarks/results/{args.record}.json")


if __name__ == '__main__':
    main_benchmark(sys.argv[1:])
