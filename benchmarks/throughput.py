"""Throughput and memory, side by side in one run on this machine.

    python benchmarks/throughput.py [--steps 1000000] [--common-steps 20000] [--long-steps 1500000]
                                    [--repeats 5] [--raw-steps 200000] [--record NAME]

Each measurement runs in a fresh subprocess (so peak RSS is its own), one after another:
  raw      gymnasium's MountainCar-v0 with random actions: the ceiling (every "x raw" is of it)
  vector   MountainCarVector (VECTOR_ENV, plumbing/envs.py) with random actions: NUM_ENVS cars, each action
           held for ACTION_REPEAT env steps, as the defaults step them: the ceiling of the default collection
  ours     main.py's training (collection and updates), default flags, --steps env steps
           (--repeats runs, each between two raw ones: see the ratio line)
  THREADS=1  the same with one thread in the update (collection always runs on one)
  ours@N   the same, on the first --common-steps steps only
  article  the article's loop (benchmarks/article_reinforce.py) on the same --common-steps steps;
           its O(T^2) return sum makes longer runs take hours
  long     main.py's training with TRAIN_TIME_LIMIT=None (episodes of tens of thousands of steps),
           --long-steps steps, for peak memory
  short    main.py's training with TRAIN_TIME_LIMIT=1000, --long-steps steps, for comparison
and prints steps per second, ratios to the raw rate, and peak RSS.
"""
import argparse
import json
import os
import resource
import subprocess
import sys
import time

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, os.path.join(HERE, '..'))
import record  # noqa: E402


def peak_rss_mb():
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024   # Linux reports KiB


def worker_raw(steps, extra=(), seed=0):
    import gymnasium as gym
    import numpy as np
    env = gym.make('MountainCar-v0')
    env.reset(seed=seed)
    actions = np.random.default_rng(seed).integers(0, 3, steps).tolist()
    start = time.perf_counter()
    for action in actions:
        _, _, terminated, truncated, _ = env.step(action)
        if terminated or truncated:
            env.reset()
    return {'steps': steps, 'seconds': time.perf_counter() - start}


def worker_vector(steps, extra=(), seed=0, cars=None):
    """The vector env's cars (the defaults' NUM_ENVS) stepped with random actions until `steps`
    env steps, as the defaults step them (benchmarks/few_cars.py times other numbers of cars)."""
    import numpy as np
    import main
    from plumbing.envs import MountainCarVector
    envs = MountainCarVector(cars or main.NUM_ENVS, main.TRAIN_TIME_LIMIT, main.ACTION_REPEAT)
    envs.reset(range(len(envs)))
    actions = np.random.default_rng(seed).integers(0, 3, (steps // len(envs) + 1, len(envs)))
    done, calls, start = 0, 0, time.perf_counter()
    for row in actions:
        _, _, terminated, truncated, env_steps = envs.step(row)
        done, calls = done + int(env_steps.sum()), calls + 1
        for i in np.flatnonzero(terminated | truncated):
            envs.reset_one(i)
        if done >= steps:
            break
    return {'steps': done, 'seconds': time.perf_counter() - start, 'cars': len(envs), 'calls': calls}


def worker_ours(steps, extra=()):
    import torch
    import main
    config = main.parse_flags(['STOP_RETURN=None', f'EVAL_INTERVAL={10 * steps}', 'SAVE_MODEL=False', *extra])
    trainer = main.build_trainer(config, torch.device('cpu'))
    start = time.perf_counter()
    # one evaluation of EVAL_EPISODES runs when the budget is spent; the rate includes it
    trainer.train(10 ** 9, steps, 10 ** 9, save_model=False, quiet=True)
    seconds = time.perf_counter() - start
    return {'steps': trainer.env_steps, 'seconds': seconds, 'episodes': trainer.episode,
            'updates': trainer.updates, 'mean_episode_length': trainer.env_steps / max(trainer.episode, 1)}


def worker_article(steps, extra=(), seed=0):
    import torch
    import torch.optim as optim
    import gymnasium as gym
    import article_reinforce as article
    torch.manual_seed(seed)
    torch.set_num_threads(1)   # a second thread would spin between its per-step forward passes
    env = gym.make('MountainCar-v0')
    env.reset(seed=seed)
    policy = article.PolicyNetwork(2, 3, device=article.device)
    trainer = article.REINFORCE(env, policy, optim.Adam(policy.parameters(), lr=1e-3), gamma=0.99)
    start = time.perf_counter()
    done_steps, rewards = trainer.train(10 ** 6, steps)
    return {'steps': done_steps, 'seconds': time.perf_counter() - start, 'episodes': len(rewards)}


WORKERS = {'raw': worker_raw, 'vector': worker_vector, 'ours': worker_ours, 'article': worker_article}


def measure(kind, steps, extra=()):
    command = [sys.executable, __file__, '--worker', kind, '--steps', str(steps), '--', *extra]
    out = subprocess.run(command, capture_output=True, text=True, check=True, cwd=HERE)
    return json.loads(out.stdout.strip().splitlines()[-1])


def rate(result):
    return result['steps'] / result['seconds']


def median_run(results):
    return sorted(results, key=rate)[len(results) // 2]


def main_benchmark():
    parser = argparse.ArgumentParser()
    parser.add_argument('--steps', type=int, default=1_000_000)
    parser.add_argument('--common-steps', type=int, default=20_000)
    parser.add_argument('--long-steps', type=int, default=1_500_000)
    parser.add_argument('--repeats', type=int, default=5)
    parser.add_argument('--raw-steps', type=int, default=200_000, help='steps of each timing of the raw env')
    parser.add_argument('--worker', choices=sorted(WORKERS))
    parser.add_argument('--record', metavar='NAME', help='write the table to benchmarks/results/NAME.json')
    parser.add_argument('extra', nargs='*')
    args = parser.parse_args()
    if args.worker:
        result = WORKERS[args.worker](args.steps, args.extra)   # extra flags: for 'ours' only
        result['peak_rss_mb'] = peak_rss_mb()
        print(json.dumps(result))
        return

    # This shared machine's speed drifts by 10-20% over minutes. So main.py's run is measured
    # --repeats times, each between two measurements of the raw rate; a ratio divides main.py's
    # rate by the mean of the two raw rates around it (THREADS=1, one thread in the update, in
    # the same rounds). Shown: every ratio and their median, and the median run of each kind.
    raws, ours_runs, one_thread_runs, ratios, one_thread_ratios = [measure('raw', args.raw_steps)], [], [], [], []
    for _ in range(args.repeats):
        ours_runs.append(measure('ours', args.steps))
        one_thread_runs.append(measure('ours', args.steps, ['THREADS=1']))
        raws.append(measure('raw', args.raw_steps))
        raw_rate = (rate(raws[-2]) + rate(raws[-1])) / 2
        ratios.append(rate(ours_runs[-1]) / raw_rate)
        one_thread_ratios.append(rate(one_thread_runs[-1]) / raw_rate)
    # in the order they always ran: the vector env, then the two runs of the same steps
    vector = measure('vector', args.steps)
    ours_common, article_common = measure('ours', args.common_steps), measure('article', args.common_steps)
    rows = [
        ('raw env, random actions', median_run(raws)),
        (f'vector env (VECTOR_ENV), {vector["cars"]} cars, random actions', vector),
        (f'main.py training, {args.steps:,} steps', median_run(ours_runs)),
        (f'main.py training, THREADS=1, {args.steps:,} steps', median_run(one_thread_runs)),
        (f'main.py training, first {args.common_steps:,} steps', ours_common),
        (f'article loop, first {args.common_steps:,} steps', article_common),
        (f'main.py, TRAIN_TIME_LIMIT=None, {args.long_steps:,} steps',
         measure('ours', args.long_steps, ['TRAIN_TIME_LIMIT=None'])),
        (f'main.py, TRAIN_TIME_LIMIT=1000, {args.long_steps:,} steps',
         measure('ours', args.long_steps, ['TRAIN_TIME_LIMIT=1000'])),
    ]
    raw_rate = rate(rows[0][1])
    print(f"{'what':<48} {'steps':>10} {'seconds':>8} {'steps/s':>9} {'x raw':>6} {'peak RSS':>9}  notes")
    for name, r in rows:
        notes = ''
        if 'mean_episode_length' in r:
            notes = (f"{r['updates']} updates, {r['episodes']} episodes finished"
                     + (f", mean length {r['mean_episode_length']:,.0f} steps" if r['episodes'] else ''))
        elif 'episodes' in r:
            notes = f"{r['episodes']} episode(s)"
        print(f"{name:<48} {r['steps']:>10,} {r['seconds']:>8.1f} {rate(r):>9,.0f} {rate(r) / raw_rate:>6.2f} "
              f"{r['peak_rss_mb']:>6.0f} MB  {notes}")
    for name, values in (('main.py', ratios), ('main.py THREADS=1', one_thread_ratios)):
        values = sorted(values)
        print(f"{name} / raw env, {args.repeats} runs each between two raw ones: "
              + ', '.join(f'{r:.2f}x' for r in values) + f" (median {values[len(values) // 2]:.2f}x)")
    print(f"main.py / article on the same {args.common_steps:,} steps: "
          f"{rate(ours_common) / rate(article_common):.0f}x")
    if args.record:
        record.save(args.record, record.command('throughput.py', sys.argv[1:]),
                    ['what', 'env steps', 'seconds', 'steps/s', 'x raw', 'peak RSS'],
                    [[name, f"{r['steps']:,}", f"{r['seconds']:.1f}", f"{rate(r):,.0f}",
                      f"{rate(r) / raw_rate:.2f}", f"{r['peak_rss_mb']:.0f} MB"] for name, r in rows],
                    raw_rate=raw_rate)


if __name__ == '__main__':
    main_benchmark()
