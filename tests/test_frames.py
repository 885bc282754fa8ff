"""The CNN's frames from the frame table are gymnasium's own, within a stated tolerance: each
frame against gymnasium's render made gray and small the same way, and the vector env's stacked
frames against gymnasium's frames env, step by step.

The tolerance, on the 0..255 gray scale of a 75x50 frame: a mean difference per pixel of at most
0.05, and at most 64 on any one pixel (pygame draws the wheels at whole pixels, so where a wheel
crosses a pixel's edge one pixel can jump; measured: mean 0.016, largest 48)."""
import numpy as np
import pytest

import main
from plumbing.envs import FRAME_STACK, frame_table, gym_make, make_envs, small_gray

MEAN_TOLERANCE, LARGEST_TOLERANCE = 0.05, 64


def gymnasium_frames(positions):
    env = gym_make('MountainCar-v0', frames=True).unwrapped
    env.reset(seed=0)
    frames = []
    for position in positions:
        env.state = np.array([position, 0.0])
        frames.append(small_gray(env.render()))
    env.close()
    return np.stack(frames).astype(np.int16)


def test_the_tables_frames_are_gymnasiums_within_the_tolerance():
    table = frame_table('MountainCar-v0')
    car = gym_make('MountainCar-v0').unwrapped
    edges = [car.min_position, car.max_position, car.goal_position, -0.5, -np.pi / 6,
             car.min_position + 1e-9, car.max_position - 1e-9]
    bin_width = (car.max_position - car.min_position) / (table.BINS - 1)
    halfway = car.min_position + bin_width * (np.arange(0, table.BINS - 1, 97) + 0.5)   # worst place
    positions = np.concatenate([edges, halfway,
                                np.random.default_rng(0).uniform(car.min_position, car.max_position, 300)])
    difference = np.abs(table(positions).astype(np.int16) - gymnasium_frames(positions))
    assert difference.mean() <= MEAN_TOLERANCE
    assert difference.max() <= LARGEST_TOLERANCE
    assert table(positions).shape == (len(positions), 50, 75)
    # the edges are drawn exactly: their bins are theirs
    assert (difference[:2] == 0).all()


@pytest.mark.parametrize('repeat', [1, 4])
def test_the_vector_envs_frames_step_as_gymnasiums_frames_env(repeat):
    n, limit = 4, 100
    vector, gymnasium = (make_envs(n, main.make_env, 'MountainCar-v0', frames=True, action_repeat=repeat,
                                   vector=v, max_episode_steps=limit) for v in (True, False))
    assert vector.observation_space == gymnasium.observation_space
    a, b = vector.reset(range(n)), gymnasium.reset(range(n))
    assert (a[:, 0] == a[:, 1]).all()          # the reset frame stands in for the one before it
    differences, rng, resets = [np.abs(a.astype(int) - b)], np.random.default_rng(repeat), 0
    for _ in range(150):
        actions = rng.integers(0, 3, n)
        before = a
        a, *rest_a = vector.step(actions)
        b, *rest_b = gymnasium.step(actions)
        for x, y in zip(rest_a, rest_b):       # rewards, terminated, truncated, env steps
            assert (x == y).all()
        assert (a[:, 0] == before[:, -1]).all()   # the stack rolls: oldest first
        differences.append(np.abs(a.astype(int) - b))
        for i in np.flatnonzero(rest_a[1] | rest_a[2]):
            a[i], b[i] = vector.reset_one(i), gymnasium.reset_one(i)
            resets += 1
    differences = np.stack(differences)
    assert resets >= n                          # every car's episode ended, and began anew
    assert differences.mean() <= MEAN_TOLERANCE and differences.max() <= LARGEST_TOLERANCE
    assert a.shape == (n, FRAME_STACK, 50, 75) and a.dtype == np.uint8
    vector.close()
    gymnasium.close()


def test_the_cnn_trains_on_the_table_and_is_tested_on_gymnasiums_frames(tiny):
    config = main.parse_flags([*tiny, 'POLICY=cnn', 'TRAINING_EPISODES=8', 'EVAL_INTERVAL=100000'])
    trainer = main.build_trainer(config, 'cpu')
    assert type(trainer.envs).__name__ == 'MountainCarFrames'
    trainer.train(config['TRAINING_EPISODES'], config['MAX_ENV_STEPS'], 1e9, save_model=False, quiet=True)
    assert trainer.updates > 0
    # the final evaluation (vector=False) renders gymnasium's own frames
    result = main.evaluate_policy(trainer.average_policy, 'MountainCar-v0', 2, 2_000_000)
    assert result['complete'] and len(result['returns']) == 2
