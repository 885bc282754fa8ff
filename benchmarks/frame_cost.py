"""What the CNN's frames cost (POLICY=cnn): gymnasium's render against the frame table of the
vector env, per frame and in training, side by side in one run on this machine.

    python benchmarks/frame_cost.py [--steps 30000] [--repeats 3] [--frame-steps 2000] [--runs 5]
                                    [--record NAME]

Frames, medians of 5 runs of 2,000 steps with random actions, in microseconds:
  state        gymnasium's env step alone (no frame)
  render       gymnasium's env step and its rgb_array frame (pygame, 600x400)
  frames env   a step of make_env(frames=True): render, gray, 8x smaller, 2 stacked
  table        a step of MountainCarFrames for 8 cars, per car: the physics, a lookup in the
               FrameTable (gymnasium's own frames, drawn once), the stack
Training: main.py's training of the CNN variant (POLICY=cnn, its flags), --steps env steps,
--repeats runs each way, alternating: VECTOR_ENV=False (gymnasium's envs, every frame rendered
by pygame) and VECTOR_ENV=True (the table); env steps a second of training, medians.
"""
import argparse
import os
import statistics
import sys
import time

import numpy as np
import torch

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
os.environ.setdefault('SDL_VIDEODRIVER', 'dummy')
import main  # noqa: E402
import record  # noqa: E402
from plumbing.envs import MountainCarFrames, frame_table  # noqa: E402

def per_step(make, step, steps=2000, runs=5):
    times = []
    for run in range(runs):
        env = make()
        env.reset(seed=run)
        rng = np.random.default_rng(run)
        start = time.perf_counter()
        for _ in range(steps):
            step(env, int(rng.integers(3)))
        times.append((time.perf_counter() - start) / steps * 1e6)
        env.close()
    return statistics.median(times)


def step_and_render(env, action):
    env.step(action)
    env.render()


def table_step_per_car(n_cars=8, steps=2000, runs=5):
    times = []
    for run in range(runs):
        cars = MountainCarFrames(n_cars)
        cars.reset(range(n_cars))
        actions = np.random.default_rng(run).integers(0, 3, (steps, n_cars))
        start = time.perf_counter()
        for row in actions:
            _, _, terminated, truncated, _ = cars.step(row)
            for i in np.flatnonzero(terminated | truncated):
                cars.reset_one(i)
        times.append((time.perf_counter() - start) / steps / n_cars * 1e6)
    return statistics.median(times)


def training_rate(steps, vector):
    """Env steps a second of the CNN variant's training, for steps env steps (no evaluation)."""
    config = main.parse_flags(['POLICY=cnn', f'VECTOR_ENV={vector}', 'STOP_RETURN=None',
                               f'EVAL_INTERVAL={10 * steps}'])
    trainer = main.build_trainer(config, torch.device('cpu'))
    start = time.perf_counter()
    trainer.train(config['TRAINING_EPISODES'], steps, 1e9, save_model=False, quiet=True)
    seconds = time.perf_counter() - start
    trainer.envs.close()
    return trainer.env_steps / seconds


def main_():
    parser = argparse.ArgumentParser()
    parser.add_argument('--steps', type=int, default=30_000)
    parser.add_argument('--repeats', type=int, default=3)
    parser.add_argument('--frame-steps', type=int, default=2000, help='steps of each timing of a frame')
    parser.add_argument('--runs', type=int, default=5, help='timings of a frame, their median taken')
    parser.add_argument('--record', metavar='NAME', help='write the table to benchmarks/results/NAME.json')
    args = parser.parse_args()
    timing = {'steps': args.frame_steps, 'runs': args.runs}
    torch.set_num_threads(1)
    start = time.perf_counter()
    frame_table('MountainCar-v0')
    built = time.perf_counter() - start
    state = per_step(lambda: main.make_env('MountainCar-v0'), lambda env, a: env.step(a), **timing)
    rendered = per_step(lambda: main.make_env('MountainCar-v0', render_mode='rgb_array'), step_and_render, **timing)
    frames = per_step(lambda: main.make_env('MountainCar-v0', frames=True), lambda env, a: env.step(a), **timing)
    table = table_step_per_car(**timing)
    print(f"gymnasium's env step, no frame:                 {state:9.1f} us")
    print(f"the same and its rgb_array frame:               {rendered:9.1f} us")
    print(f"a step of the frames env (render, gray, small): {frames:9.1f} us")
    print(f"a step of MountainCarFrames, per car of 8:      {table:9.1f} us   "
          f"({frames / table:.0f}x less; the table drawn once, in {built:.1f} s)")
    rates = {False: [], True: []}
    for _ in range(args.repeats):
        for vector in (False, True):
            rates[vector].append(training_rate(args.steps, vector))
    old, new = statistics.median(rates[False]), statistics.median(rates[True])
    print(f"CNN training, {args.steps:,} env steps, median of {args.repeats}: rendered frames "
          f"{old:,.0f} env steps/s, the table {new:,.0f} env steps/s: {new / old:.1f}x")
    if args.record:
        record.save(args.record, record.command('frame_cost.py', sys.argv[1:]), ['what', 'us per step'], [
            ["gymnasium's env step, no frame", f"{state:,.1f}"],
            ['the same and its rgb_array frame (pygame, 600x400)', f"{rendered:,.1f}"],
            ['a step of the frames env (render, gray, 8x smaller, 2 stacked)', f"{frames:,.1f}"],
            ['a step of `MountainCarFrames` (physics, a lookup in the table, the stack), per car of 8',
             f"{table:,.1f} ({frames / table:.0f}x less)"]])


if __name__ == '__main__':
    main_()
