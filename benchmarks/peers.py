"""The published agents on MountainCar-v0, measured as first_threshold.py measures REINFORCE:
Stable-Baselines3's DQN, PPO and A2C and sb3-contrib's QR-DQN and TRPO, each with
rl-baselines3-zoo's MountainCar-v0 hyperparameters (written out below), scored on the same 1,000
held-out starts every 10,000 env steps, under either condition:

- the zoo's (--action-repeat 1 --train-time-limit 200, the defaults): an action every env step,
  training episodes of the standard 200 steps;
- REINFORCE's (--action-repeat 8 --train-time-limit 2000): each action held for 8 env steps
  (main.py's ActionRepeat: the held steps' rewards summed), training episodes cut at 2,000 env steps.

    python3 -m venv .venv-peers && .venv-peers/bin/pip install -r benchmarks/requirements-peers.txt
    .venv-peers/bin/python benchmarks/peers.py [--algos dqn,qrdqn,trpo,ppo,a2c] [--seeds 0,1,2,3,4]
        [--action-repeat 1] [--train-time-limit 200] [--every 10000] [--min-steps 300000]
        [--budget-scale 1.0] [--tuned STUDY_RECORD] [--threads 1] [--record NAME]

Budgets and checks count env steps under both conditions (an agent's step holding its action 8
env steps counts 8). Every agent trains to the longer of its zoo budget (DQN and QR-DQN 120k env
steps, TRPO 100k, PPO and A2C 1M) and --min-steps. Where the zoo's flags schedule by env steps
(DQN's and QR-DQN's exploration: from 1 to its final rate over the first fifth of the zoo's
budget), the schedule is the zoo's in env steps, whatever the budget and the hold. Each check
scores the agent's deterministic action, with the same hold, on the standard 200-step env, all
1,000 cars at once (plumbing/envs.py's MountainCarVector: gymnasium's numbers), on the
observations as the agent saw them in training (VecNormalize's, where the zoo normalizes).

For each agent and seed, the three measures of crossings.py: the first held-out -110, the first
held -110 (it and the next five checks at -110 or better), and the held-out mean at 50k, 100k
and 200k env steps; and the held-out mean at the end of its budget. --record NAME writes the
table and every check (benchmarks/peers_picture.py draws them), after every seed; run again, it
measures only the seeds the record does not hold under the same options. Its packages are in a venv of
its own, never the project's: the tests do not need them. --budget-scale shrinks every budget (a
quick check); --tuned STUDY_RECORD trains with the best flags a study of peer_study.py found
(its record) in place of the zoo's; --threads sets PyTorch's threads (1: one run per core).
"""
import argparse
import fcntl
import os
import sys

import gymnasium as gym
import numpy as np

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path[:0] = [HERE, os.path.join(HERE, '..')]
import crossings  # noqa: E402
import record  # noqa: E402
from plumbing.envs import ActionRepeat, MountainCarVector  # noqa: E402
from time_to_solve import HELDOUT_EPISODES, HELDOUT_SEED  # noqa: E402

THRESHOLD = -110.0
ALGOS = ('dqn', 'qrdqn', 'trpo', 'ppo', 'a2c')

# rl-baselines3-zoo's hyperparams/{dqn,qrdqn,ppo,a2c,trpo}.yml, MountainCar-v0 (normalize:
# VecNormalize of the observations and rewards; its gamma the agent's)
DQN_FLAGS = dict(learning_rate=4e-3, batch_size=128, buffer_size=10_000, learning_starts=1000,
                 gamma=0.98, target_update_interval=600, train_freq=16, gradient_steps=8,
                 exploration_fraction=0.2, exploration_final_eps=0.07)
ZOO = {
    'dqn': {'n_timesteps': 120_000, 'n_envs': 1, 'normalize': False,
            'kwargs': dict(DQN_FLAGS, policy_kwargs=dict(net_arch=[256, 256]))},
    'qrdqn': {'n_timesteps': 120_000, 'n_envs': 1, 'normalize': False,
              'kwargs': dict(DQN_FLAGS, policy_kwargs=dict(net_arch=[256, 256], n_quantiles=25))},
    'ppo': {'n_timesteps': 1_000_000, 'n_envs': 16, 'normalize': True,
            'kwargs': dict(n_steps=16, gae_lambda=0.98, gamma=0.99, n_epochs=4, ent_coef=0.0)},
    'a2c': {'n_timesteps': 1_000_000, 'n_envs': 16, 'normalize': True,
            'kwargs': dict(ent_coef=0.0)},
    'trpo': {'n_timesteps': 100_000, 'n_envs': 2, 'normalize': True,
             'kwargs': dict(n_steps=1024, n_critic_updates=20)},
}


def agent_class(name):
    if name in ('trpo', 'qrdqn'):
        import sb3_contrib
        return getattr(sb3_contrib, {'trpo': 'TRPO', 'qrdqn': 'QRDQN'}[name])
    import stable_baselines3
    return getattr(stable_baselines3, name.upper())


def heldout_mean(model, normalizer, action_repeat, first_seed=HELDOUT_SEED, episodes=HELDOUT_EPISODES):
    """The greedy mean return on the held-out starts (or the episodes from first_seed on):
    gymnasium's MountainCar-v0 to the bit, its 200-step limit, each action held for action_repeat
    env steps, all the cars at once, each action the agent's deterministic one on the observation
    as it saw them in training."""
    cars = MountainCarVector(episodes, action_repeat=action_repeat)
    observations = cars.reset(range(first_seed, first_seed + episodes))
    returns = np.zeros(episodes)
    running = np.arange(episodes)
    while running.size:
        seen = observations if normalizer is None else normalizer.normalize_obs(observations)
        actions, _ = model.predict(seen, deterministic=True)
        observations[running], rewards, terminated, truncated, _ = cars.step(actions[running], running)
        returns[running] += rewards
        running = running[~(terminated | truncated)]
    return float(returns.mean())


def training_envs(zoo, seed, action_repeat, time_limit, gamma):
    """The zoo's vector of training envs, each one MountainCar-v0 cut at time_limit env steps,
    its actions held action_repeat env steps (ActionRepeat: info['env_steps'] says how many)."""
    from stable_baselines3.common.env_util import make_vec_env
    from stable_baselines3.common.vec_env import VecNormalize

    def make():
        return ActionRepeat(gym.make('MountainCar-v0', max_episode_steps=time_limit), action_repeat)
    envs = make_vec_env(make, n_envs=zoo['n_envs'], seed=seed)
    if zoo['normalize']:
        envs = VecNormalize(envs, gamma=gamma)       # the agent's gamma
    return envs


def exploration_in_env_steps(model, flags, zoo_budget, counter):
    """DQN's and QR-DQN's epsilon as the zoo schedules it, but by env steps: from 1 to its final
    rate over the first exploration_fraction of the zoo's budget, whatever this run's budget and hold."""
    fraction, final = flags['exploration_fraction'], flags['exploration_final_eps']
    end = fraction * zoo_budget
    model.exploration_schedule = lambda _progress: 1.0 + (final - 1.0) * min(1.0, counter['env_steps'] / end)


def agent_flags(zoo, tuned):
    """The zoo's flags, with a study's tuned ones (peer_study.py) in their place where given;
    net_arch, a network's hidden layers, goes into policy_kwargs."""
    flags = {**zoo['kwargs'], **{k: v for k, v in tuned.items() if k != 'net_arch'}}
    if 'net_arch' in tuned:          # '64,64': two hidden layers of 64
        net_arch = [int(width) for width in tuned['net_arch'].split(',')]
        flags['policy_kwargs'] = {**flags.get('policy_kwargs', {}), 'net_arch': net_arch}
    return flags


def run_one(name, seed, every, budget, action_repeat, time_limit, tuned=None,
            first_seed=HELDOUT_SEED, episodes=HELDOUT_EPISODES, on_check=None):
    """Trains one agent on one seed, checked every `every` env steps on the held-out starts (or
    the episodes from first_seed on): its (env steps, mean) checks, and its mean at the end of the
    budget. tuned: flags in place of the zoo's; on_check(env_steps, mean): False stops training."""
    from stable_baselines3.common.callbacks import BaseCallback
    zoo = ZOO[name]
    flags = agent_flags(zoo, tuned or {})
    envs = training_envs(zoo, seed, action_repeat, time_limit, flags.get('gamma', 0.99))
    normalizer = envs if zoo['normalize'] else None
    model = agent_class(name)('MlpPolicy', envs, seed=seed, device='cpu', verbose=0, **flags)
    counter, checks = {'env_steps': 0}, []
    if name in ('dqn', 'qrdqn'):
        exploration_in_env_steps(model, flags, zoo['n_timesteps'], counter)

    class Check(BaseCallback):
        def _on_training_start(self):
            self.next = every

        def _on_step(self):
            counter['env_steps'] += sum(info.get('env_steps', 1) for info in self.locals['infos'])
            going_on = True
            if counter['env_steps'] >= self.next:
                mean = heldout_mean(self.model, normalizer, action_repeat, first_seed, episodes)
                checks.append((counter['env_steps'], mean))
                self.next += every
                going_on = on_check is None or on_check(*checks[-1]) is not False
            return going_on and counter['env_steps'] < budget

    model.learn(total_timesteps=budget, callback=Check())   # agent steps never outrun env steps
    return checks, heldout_mean(model, normalizer, action_repeat, first_seed, episodes)


def agent_rows(label, runs, budget):
    """The table's rows of one agent: a row per seed, then the medians over its seeds (over the
    seeds that crossed, their number said where some did not)."""
    rows = []
    for seed, (checks, final) in runs.items():
        rows.append([label, str(seed),
                     crossings.steps_text(crossings.first_crossing(checks, THRESHOLD), budget),
                     crossings.steps_text(crossings.first_held(checks, THRESHOLD), budget),
                     *(crossings.score_text(crossings.mean_at(checks, s)) for s in crossings.MEANS_AT),
                     f"{final:.2f}"])
    medians = crossings.median_row((checks for checks, _ in runs.values()), THRESHOLD)
    final = crossings.median_score([final for _, final in runs.values()])
    return rows + [[label, 'median', *medians, final]]


COLUMNS = ['agent', 'seed', 'first held-out -110', 'first held -110', 'held-out mean at 50k',
           'at 100k', 'at 200k', 'at the end of the budget']


def main_benchmark(argv):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument('--algos', default=','.join(ALGOS), help=f"any of {', '.join(ALGOS)}")
    parser.add_argument('--seeds', default='0,1,2,3,4')
    parser.add_argument('--action-repeat', type=int, default=1, help='env steps each action is held (REINFORCE: 8)')
    parser.add_argument('--train-time-limit', type=int, default=200,
                        help='env steps before a training episode is cut (REINFORCE: 2000)')
    parser.add_argument('--every', type=int, default=10_000, help='env steps between held-out checks')
    parser.add_argument('--min-steps', type=int, default=300_000, help="train to at least this (or the zoo's budget)")
    parser.add_argument('--budget-scale', type=float, default=1.0, help='shrink every budget (a quick check)')
    parser.add_argument('--tuned', metavar='STUDY_RECORD',
                        help="the best flags of peer_study.py's record STUDY_RECORD in place of the zoo's")
    parser.add_argument('--threads', type=int, default=1, help="PyTorch's threads")
    parser.add_argument('--record', metavar='NAME', help='write the table and the checks to benchmarks/results/NAME.json')
    args = parser.parse_args(argv)
    import torch
    torch.set_num_threads(args.threads)
    seeds = [int(s) for s in args.seeds.split(',')]
    print(f"each action held {args.action_repeat} env steps, training episodes cut at "
          f"{args.train_time_limit:,}; held-out checks every {args.every:,} env steps")
    print('| ' + ' | '.join(COLUMNS) + ' |', flush=True)
    tuned = record.load(args.tuned)['data'] if args.tuned else None
    for name in args.algos.split(','):
        if tuned and tuned['algo'] != name:
            raise SystemExit(f"peers.py: --tuned {args.tuned} tuned {tuned['algo']}, not {name}")
        budget = int(max(ZOO[name]['n_timesteps'], args.min_steps) * args.budget_scale)
        runs = recorded_runs(args, name.upper(), seeds)
        for seed in seeds:
            measured = seed not in runs
            if measured:
                runs[seed] = run_one(name, seed, args.every, budget, args.action_repeat, args.train_time_limit,
                                     tuned and tuned['best_flags'])
            print('| ' + ' | '.join(agent_rows(name.upper(), {seed: runs[seed]}, budget)[0]) + ' |', flush=True)
            if args.record and measured:   # after every seed run: a run stopped later keeps those it finished
                save_merged(args.record, args, agent_rows(name.upper(), runs, budget),
                            {name.upper(): {str(s): checks for s, (checks, _) in runs.items()}})
        print('| ' + ' | '.join(agent_rows(name.upper(), runs, budget)[-1]) + ' |', flush=True)
    if args.record:
        print(f"recorded in benchmarks/results/{args.record}.json")


def recorded_options(args):
    """What a record's runs were measured under: every option but the agents, the threads, the
    record, and --tuned where it is not given."""
    return {k: v for k, v in vars(args).items()
            if k not in ('algos', 'threads', 'record') and not (k == 'tuned' and v is None)}


def recorded_runs(args, label, seeds):
    """The seeds of this agent that record --record already holds under the same options: a run
    stopped part-way goes on from the seeds it finished, and measures each seed once."""
    old = record.load_measured(args.record, recorded_options(args))
    if not old:
        return {}
    finals = {row[1]: float(row[-1]) for row in old['rows'] if row[0] == label and row[1] != 'median'}
    checks = old['data']['checks'].get(label, {})
    return {seed: ([tuple(c) for c in checks[str(seed)]], finals[str(seed)])
            for seed in seeds if str(seed) in checks}


def save_merged(name, args, rows, checks):
    """Writes record NAME with these agents' rows; where NAME holds other agents measured with
    the same options (conditions, seeds, budgets), their rows stay, so that agents can run apart,
    one process per core, into one table. Its command then names every agent in it."""
    options = recorded_options(args)
    with open(os.path.join(record.RESULTS, f'.{name}.lock'), 'w') as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)          # two processes ending together write one by one
        old = record.load_measured(name, options)
        if old:
            mine = {row[0] for row in rows}
            checks = {**{a: c for a, c in old['data']['checks'].items() if a not in mine}, **checks}
            rows = [row for row in old['rows'] if row[0] not in mine] + rows
        order = {algo.upper(): i for i, algo in enumerate(ALGOS)}
        rows = sorted(rows, key=lambda row: order[row[0]])     # stable: seeds, then the median
        algos = ','.join(a for a in ALGOS if a.upper() in checks)
        command = ('.venv-peers/bin/python benchmarks/peers.py --algos ' + algos + ' ' +
                   ' '.join(f"--{k.replace('_', '-')} {v}" for k, v in options.items()))
        record.save(name, command, COLUMNS, rows, data={'options': options, 'checks': checks})


if __name__ == '__main__':
    main_benchmark(sys.argv[1:])
