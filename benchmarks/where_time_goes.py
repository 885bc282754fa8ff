"""Where a training step's time goes: microseconds per env step, by part.

    python benchmarks/where_time_goes.py [--rounds 15] [--steps 16000] [--batch 32] [--late-repeats 200]
                                         [--record NAME] [NAME=value ...]

The collector is timed three ways, in alternating rounds in one process (so that the machine's
drift hits all of them alike), and the differences give each part's cost:
  full                 REINFORCE.collect_episodes as main.py runs it (default flags)
  no forward pass      the same with uniformly random actions instead of the policy's
  no forward, no record  and with nothing recorded
The update is timed on a batch of 32 episodes of 5,000 steps, with 1 and 2 torch threads, and
on a late batch of the flags (EPISODES_PER_UPDATE episodes of ~105 env steps), whose time is
mostly what an update costs whatever its size.
Times are wall-clock (CPU time would count a second thread's spinning), medians over the rounds.
"""
import argparse
import os
import statistics
import sys
import time

import numpy as np
import torch

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), '..'))
import main  # noqa: E402
import record  # noqa: E402


class RandomActions(main.REINFORCE):
    def sample_actions(self, observations):
        return self.rng.integers(0, 3, len(observations))


class NothingRecorded(main.EpisodeRecorder):
    def add(self, observation, action, reward, sampled_by):
        pass


class RandomActionsNothingRecorded(RandomActions):
    def new_recorder(self):
        return NothingRecorded(self.envs.observation_space, self.continuous)


def collector_costs(rounds, steps, flags):
    config = main.parse_flags(['SAVE_MODEL=False', *flags])
    trainers = {}
    for name, cls in [('full', main.REINFORCE),
                      ('no forward pass', RandomActions),
                      ('no forward, no record', RandomActionsNothingRecorded)]:
        trainer = main.build_trainer(config, torch.device('cpu'))
        trainer.__class__ = cls
        trainers[name] = trainer
    times = {name: [] for name in trainers}
    for _ in range(rounds):
        for name, trainer in trainers.items():
            start = time.perf_counter()
            trainer.collect_episodes(10 ** 9, max_env_steps=trainer.env_steps + steps)
            times[name].append((time.perf_counter() - start) / steps * 1e6)
    return {name: statistics.median(t) for name, t in times.items()}


def random_episodes(n, rows, terminated, reward, env_steps):
    """n episodes of `rows` steps each, with random states and actions and the same reward."""
    rng = np.random.default_rng(0)
    return [main.Episode(rng.uniform(-1, 0.5, (rows, 2)).astype(np.float32),
                         rng.integers(0, 3, rows), np.full(rows, reward, np.float32), terminated,
                         final_observation=np.zeros(2, np.float32),
                         sampled_by=np.zeros(rows, np.int32), env_steps=env_steps)
            for _ in range(n)]


def median_update_seconds(trainer, episodes, threads, repeats, warmup):
    seconds = []
    with main.torch_threads(threads):      # as REINFORCE.train runs an update
        for _ in range(warmup):
            trainer.update_policy(episodes)
        for _ in range(repeats):
            start = time.perf_counter()
            trainer.update_policy(episodes)
            seconds.append(time.perf_counter() - start)
    return statistics.median(seconds)


def update_cost(threads, n_episodes=32, repeats=3):
    """us per row on a big batch: n_episodes episodes of 5,000 rows, all cut by the time limit."""
    trainer = main.build_trainer(main.parse_flags([]), torch.device('cpu'))
    episodes = random_episodes(n_episodes, 5000, False, -1.0, 5000)
    return median_update_seconds(trainer, episodes, threads, repeats, warmup=1) / (n_episodes * 5000) * 1e6


def late_update_ms(threads, flags, repeats):
    """ms per update on a late batch of the flags: EPISODES_PER_UPDATE episodes of ~105 env
    steps (ACTION_REPEAT of them a row), where an update's fixed costs are most of it."""
    config = main.parse_flags(['SAVE_MODEL=False', *flags])
    trainer = main.build_trainer(config, torch.device('cpu'))
    rows = -(-105 // config['ACTION_REPEAT'])
    episodes = random_episodes(config['EPISODES_PER_UPDATE'], rows, True,
                               -float(config['ACTION_REPEAT']), 105)
    ms = median_update_seconds(trainer, episodes, threads, repeats, warmup=20) * 1e3
    return ms, len(episodes), rows


def main_benchmark():
    parser = argparse.ArgumentParser()
    parser.add_argument('--rounds', type=int, default=15)
    parser.add_argument('--steps', type=int, default=16_000)
    parser.add_argument('--batch', type=int, default=32, help='episodes of 5,000 rows in the big batch')
    parser.add_argument('--late-repeats', type=int, default=200, help='updates timed on the late batch')
    parser.add_argument('--record', metavar='NAME', help='write the tables to benchmarks/results/NAME-collection.json, NAME-update.json')
    parser.add_argument('flags', nargs='*', help='NAME=value flags for main.py')
    args = parser.parse_args()
    c = collector_costs(args.rounds, args.steps, args.flags)
    print(f"collection, us per env step (median of {args.rounds} rounds of {args.steps:,} steps):")
    for name, value in c.items():
        print(f"  {name:<24} {value:6.2f}")
    print(f"  => forward pass and sampling {c['full'] - c['no forward pass']:5.2f}, "
          f"recording {c['no forward pass'] - c['no forward, no record']:5.2f}, "
          f"env.step and the loop {c['no forward, no record']:5.2f}")
    big, late = {}, {}
    for threads in (1, 2):
        big[threads] = update_cost(threads, args.batch)
        print(f"update, us per batch step, THREADS={threads}: {big[threads]:5.2f}")
    for threads in (1, 2):
        late[threads], n, rows = late_update_ms(threads, args.flags, args.late_repeats)
        print(f"update of a late batch ({n} episodes of {rows} rows), ms, THREADS={threads}: {late[threads]:5.2f}")
    if args.record:
        command = record.command('where_time_goes.py', sys.argv[1:])
        record.save(f'{args.record}-collection', command, ['part', 'us per env step'], [
            ['collection, all of it', f"{c['full']:.2f}"],
            ["the env's step and the loop", f"{c['no forward, no record']:.2f}"],
            ['the forward pass and sampling', f"{c['full'] - c['no forward pass']:.2f}"],
            ['recording the steps', f"{c['no forward pass'] - c['no forward, no record']:.2f}"]])
        record.save(f'{args.record}-update', command, ['update', 'THREADS=1', 'THREADS=2'], [
            [f'us per batch step ({args.batch} episodes of 5,000 steps)', f"{big[1]:.2f}", f"{big[2]:.2f}"],
            [f'ms for a late batch ({n} episodes of {rows} actions)', f"{late[1]:.2f}", f"{late[2]:.2f}"]])


if __name__ == '__main__':
    main_benchmark()
