"""The published agents on MountainCar-v0, measured here as first_threshold.py measures REINFORCE:
Stable-Baselines3's DQN, PPO and A2C and sb3-contrib's TRPO, each with rl-baselines3-zoo's
MountainCar-v0 hyperparameters (written out below), scored on the same 1,000 held-out starts
every 10,000 env steps.

    python3 -m venv .venv-peers && .venv-peers/bin/pip install -r benchmarks/requirements-peers.txt
    .venv-peers/bin/python benchmarks/peers.py [--seeds 0,1,2] [--algos dqn,ppo,a2c,trpo]
                                               [--every 10000] [--budget-scale 1.0] [--threads 2]

For each agent and seed: the env steps and seconds of training (evaluations not counted) to the
first held-out greedy mean of -110 or better, and the held-out mean at the zoo's budget (DQN
120k env steps, TRPO 100k, PPO and A2C 1M). Its packages are in a venv of its own, never in the
project's: the tests do not need them. --budget-scale shrinks every budget (a quick check);
--threads sets PyTorch's threads (1, with `taskset -c 1`: one core, beside other work on the other).
"""
import argparse
import os
import statistics
import sys
import time

import numpy as np

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path[:0] = [HERE, os.path.join(HERE, '..')]
from plumbing.envs import MountainCarVector  # noqa: E402

HELDOUT_SEED, HELDOUT_EPISODES = 3_000_000, 1000     # as time_to_solve.py's
THRESHOLD = -110.0

# rl-baselines3-zoo's hyperparams/{dqn,ppo,a2c,trpo}.yml, MountainCar-v0 (normalize: VecNormalize
# of the observations and rewards; its default gamma follows the agent's)
ZOO = {
    'dqn': {'n_timesteps': 120_000, 'n_envs': 1, 'normalize': False,
            'kwargs': dict(learning_rate=4e-3, batch_size=128, buffer_size=10_000,
                           learning_starts=1000, gamma=0.98, target_update_interval=600,
                           train_freq=16, gradient_steps=8, exploration_fraction=0.2,
                           exploration_final_eps=0.07, policy_kwargs=dict(net_arch=[256, 256]))},
    'ppo': {'n_timesteps': 1_000_000, 'n_envs': 16, 'normalize': True,
            'kwargs': dict(n_steps=16, gae_lambda=0.98, gamma=0.99, n_epochs=4, ent_coef=0.0)},
    'a2c': {'n_timesteps': 1_000_000, 'n_envs': 16, 'normalize': True,
            'kwargs': dict(ent_coef=0.0)},
    'trpo': {'n_timesteps': 100_000, 'n_envs': 2, 'normalize': True,
             'kwargs': dict(n_steps=1024, n_critic_updates=20)},
}


def agent_class(name):
    if name == 'trpo':
        from sb3_contrib import TRPO
        return TRPO
    import stable_baselines3
    return getattr(stable_baselines3, name.upper())


def heldout_mean(model, normalizer):
    """The greedy mean return on the held-out starts: gymnasium's MountainCar-v0 to the bit, its
    200-step limit, all 1,000 cars at once (plumbing/envs.py's MountainCarVector), each action
    the agent's deterministic one on the observation as it saw them in training."""
    cars = MountainCarVector(HELDOUT_EPISODES)
    observations = cars.reset(range(HELDOUT_SEED, HELDOUT_SEED + HELDOUT_EPISODES))
    returns = np.zeros(HELDOUT_EPISODES)
    running = np.arange(HELDOUT_EPISODES)
    while running.size:
        seen = observations if normalizer is None else normalizer.normalize_obs(observations)
        actions, _ = model.predict(seen, deterministic=True)
        observations[running], rewards, terminated, truncated, _ = cars.step(actions[running], running)
        returns[running] += rewards
        running = running[~(terminated | truncated)]
    return float(returns.mean())


def run_one(name, seed, every, budget_scale):
    """Trains one agent on one seed, evaluated every `every` env steps; its figures."""
    from stable_baselines3.common.callbacks import BaseCallback
    from stable_baselines3.common.env_util import make_vec_env
    from stable_baselines3.common.vec_env import VecNormalize
    zoo = ZOO[name]
    budget = int(zoo['n_timesteps'] * budget_scale)
    envs = make_vec_env('MountainCar-v0', n_envs=zoo['n_envs'], seed=seed)
    if zoo['normalize']:
        envs = VecNormalize(envs, gamma=zoo['kwargs'].get('gamma', 0.99))
    model = agent_class(name)('MlpPolicy', envs, seed=seed, device='cpu', verbose=0, **zoo['kwargs'])
    record = {'first': None, 'evaluations': []}

    class Evaluate(BaseCallback):
        def _on_training_start(self):
            self.next, self.evaluating, self.started = every, 0.0, time.perf_counter()

        def _on_step(self):
            if self.num_timesteps >= self.next:
                start = time.perf_counter()
                score = heldout_mean(self.model, envs if zoo['normalize'] else None)
                self.evaluating += time.perf_counter() - start
                seconds = time.perf_counter() - self.started - self.evaluating
                record['evaluations'].append((self.num_timesteps, score))
                if score >= THRESHOLD and record['first'] is None:
                    record['first'] = (self.num_timesteps, seconds)
                self.next += every
            return True

    model.learn(total_timesteps=budget, callback=Evaluate())
    record['final'] = heldout_mean(model, envs if zoo['normalize'] else None)
    record['budget'] = budget
    return record


def main():
    parser = argparse.ArgumentParser()
    parser.add_argument('--seeds', default='0,1,2')
    parser.add_argument('--algos', default='dqn,ppo,a2c,trpo')
    parser.add_argument('--every', type=int, default=10_000)
    parser.add_argument('--budget-scale', type=float, default=1.0)
    parser.add_argument('--threads', type=int, default=2)
    args = parser.parse_args()
    import torch
    torch.set_num_threads(args.threads)
    seeds = [int(s) for s in args.seeds.split(',')]
    print("| agent | seed | env steps to the first held-out mean >= -110 | seconds of training "
          "there | held-out mean at the zoo's budget |")
    print("|---|---|---|---|---|")
    for name in args.algos.split(','):
        firsts = []
        for seed in seeds:
            r = run_one(name, seed, args.every, args.budget_scale)
            first = (f"{r['first'][0]:,} | {r['first'][1]:.0f}" if r['first']
                     else f"none in {r['budget']:,} | -")
            firsts.append(r['first'][0] if r['first'] else float('inf'))
            print(f"| {name.upper()} | {seed} | {first} | {r['final']:.2f} ({r['budget']:,}) |",
                  flush=True)
        median = statistics.median(firsts)
        print(f"| {name.upper()} | median | {median:,.0f} | | |" if median != float('inf')
              else f"| {name.upper()} | median | none | | |", flush=True)


if __name__ == '__main__':
    main()
