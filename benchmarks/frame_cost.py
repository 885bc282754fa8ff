"""What a step costs when the policy sees frames (POLICY=cnn), against the state alone.

    python benchmarks/frame_cost.py

Medians over 5 runs of 2,000 steps each (random actions), in microseconds per step: the env
alone, the env with its rgb_array frame rendered, the frames env of make_env(frames=True)
(render, gray, 8x smaller, stacked), and one forward pass of the policy for 4 envs (the
default NUM_ENVS), CNN on frames against the MLP on states.
"""
import os
import statistics
import sys
import time

import numpy as np
import torch

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
os.environ.setdefault('SDL_VIDEODRIVER', 'dummy')
import main  # noqa: E402

STEPS, RUNS = 2000, 5


def per_step(make, step):
    times = []
    for run in range(RUNS):
        env = make()
        env.reset(seed=run)
        rng = np.random.default_rng(run)
        start = time.perf_counter()
        for _ in range(STEPS):
            step(env, int(rng.integers(3)))
        times.append((time.perf_counter() - start) / STEPS * 1e6)
        env.close()
    return statistics.median(times)


def step_and_render(env, action):
    env.step(action)
    env.render()


@torch.inference_mode()
def forward(policy, x):
    times = []
    for _ in range(RUNS):
        start = time.perf_counter()
        for _ in range(STEPS):
            policy(x)
        times.append((time.perf_counter() - start) / STEPS * 1e6)
    return statistics.median(times)


def main_():
    torch.set_num_threads(1)
    plain = per_step(lambda: main.make_env('MountainCar-v0'), lambda env, a: env.step(a))
    rendered = per_step(lambda: main.make_env('MountainCar-v0', render_mode='rgb_array'), step_and_render)
    frames = per_step(lambda: main.make_env('MountainCar-v0', frames=True), lambda env, a: env.step(a))
    shape = main.make_env('MountainCar-v0', frames=True).observation_space.shape
    cnn = forward(main.CNNPolicyNetwork(shape, 3), torch.zeros(4, *shape, dtype=torch.uint8))
    mlp = forward(main.PolicyNetwork(2, 3), torch.zeros(4, 2))
    print(f"env step:                          {plain:8.1f} us")
    print(f"env step + rgb_array render:       {rendered:8.1f} us")
    print(f"frames env step (render, gray, 8x smaller, {shape[0]} stacked): {frames:8.1f} us")
    print(f"policy forward, 4 envs: CNN {cnn:8.1f} us, MLP {mlp:8.1f} us")
    print(f"a frames step costs {frames / plain:.0f}x a state step, before the policy")


if __name__ == '__main__':
    main_()
