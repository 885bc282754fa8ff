"""VECTOR_ENV: MountainCarVector, the numpy MountainCar-v0, against gymnasium's envs to the bit."""
import numpy as np
import pytest
import torch

import main
from plumbing.envs import FEW_CARS, GymnasiumEnvs, MountainCarFrames, MountainCarVector, car_step, car_step_one
from test_runs import PushWithVelocity, interrupted_and_resumed, params_of, tiny_trainer


def both_kinds(n, repeat, limit):
    return [main.make_envs(n, main.make_env, 'MountainCar-v0', action_repeat=repeat, vector=vector,
                           max_episode_steps=limit) for vector in (True, False)]


def test_car_step_lands_every_car_on_the_bits_of_gymnasiums_step():
    """The physics of MountainCarVector (arrays, and one car) and of benchmarks/optimum.py's search."""
    env = main.gym.make('MountainCar-v0')
    env.reset(seed=0)
    car = env.unwrapped
    rng = np.random.default_rng(0)
    # anywhere on the track, at the left wall and at full speed included
    starts = np.column_stack([rng.uniform(-1.25, 0.6, 3000), rng.uniform(-0.08, 0.08, 3000)])
    starts[:100, 0] = car.min_position
    actions = rng.integers(0, 3, len(starts))
    position, velocity, at_goal = car_step(car, starts[:, 0], starts[:, 1], actions)
    for (p, v), a, p_next, v_next, arrived in zip(starts, actions, position, velocity, at_goal):
        car.state = np.array([p, v])
        terminated = car.step(int(a))[2]
        assert (p_next, v_next) == tuple(car.state) and arrived == terminated
        assert car_step_one(car, float(p), float(v), int(a)) == (p_next, v_next, terminated)
    assert at_goal.sum() > 10     # starts near the flag, some of them reaching it


@pytest.mark.parametrize('n', [24, 8, 1], ids=['arrays-24-cars', 'floats-8-cars', 'floats-one-car'])
@pytest.mark.parametrize('repeat', [1, 8])
@pytest.mark.parametrize('limit', [-1, 150], ids=['no-time-limit', 'limit-150'])
def test_the_vector_env_steps_resets_and_saves_as_gymnasiums_envs_do(n, repeat, limit):
    # up to FEW_CARS cars step in floats (MountainCarVector.step_one), more in arrays: the same bits
    assert 8 <= FEW_CARS < 24
    vector, gymnasium = both_kinds(n, repeat, limit)
    assert isinstance(vector, MountainCarVector) and isinstance(gymnasium, GymnasiumEnvs)
    assert (vector.observation_space, vector.action_space) == \
        (gymnasium.observation_space, gymnasium.action_space)
    seeds = [17 * i + 3 for i in range(n)]
    observations = vector.reset(seeds)
    assert observations.tobytes() == gymnasium.reset(seeds).tobytes()
    rng = np.random.default_rng(0)
    seen = {'terminated': 0, 'truncated': 0, 'left wall': 0}
    for _ in range(4000 // repeat):
        # mostly push with the velocity (episodes that reach the flag, and hit the left wall),
        # sometimes a random action
        push = np.where(observations[:, 1] >= 0, 2, 0)
        actions = np.where(rng.random(n) < 0.8, push, rng.integers(0, 3, n))
        got, want = vector.step(actions), gymnasium.step(actions)
        for a, b in zip(got, want):    # observations, rewards, terminated, truncated, env steps
            assert a.shape == b.shape and a.tobytes() == b.astype(a.dtype).tobytes()
        observations, _, terminated, truncated, _ = got
        seen['terminated'] += terminated.sum()
        seen['truncated'] += truncated.sum()
        seen['left wall'] += (observations[:, 0] == np.float32(-1.2)).sum()
        for i in np.flatnonzero(terminated | truncated):
            observations[i] = vector.reset_one(i)
            assert observations[i].tobytes() == gymnasium.reset_one(i).tobytes()
    assert seen['terminated'] > 20 and seen['left wall'] > 0
    assert (seen['truncated'] > 0) == (limit != -1)
    # a checkpoint holds the same state either way, and either kind restores the other's
    for i in range(n):
        a, b = vector.state(i), gymnasium.state(i)
        assert torch.equal(a['state'], b['state']) and a['rng'] == b['rng']
        assert a['elapsed_steps'] == b['elapsed_steps']
    restored_vector, restored_gymnasium = both_kinds(n, repeat, limit)
    restored_gymnasium.reset(seeds)
    for i in range(n):
        restored_vector.restore(i, gymnasium.state(i))
        restored_gymnasium.restore(i, vector.state(i))
    actions = rng.integers(0, 3, n)
    for a, b, c in zip(vector.step(actions), restored_vector.step(actions),
                       restored_gymnasium.step(actions)):
        assert a.tobytes() == b.tobytes() == c.astype(a.dtype).tobytes()
    for envs in (vector, gymnasium, restored_vector, restored_gymnasium):
        envs.close()


def test_the_vector_env_steps_only_the_envs_it_is_given():
    vector, gymnasium = both_kinds(6, 4, None)
    for envs in (vector, gymnasium):
        envs.reset(range(6))
        envs.step(np.array([2, 0]), np.array([1, 4]))
    all_six = [envs.step(np.full(6, 2)) for envs in (vector, gymnasium)]
    assert all_six[0][0].tobytes() == all_six[1][0].tobytes()
    untouched, _ = both_kinds(6, 4, None)
    untouched.reset(range(6))
    moved = untouched.step(np.full(6, 2))[0]
    assert np.array_equal(moved[[0, 2, 3, 5]], all_six[0][0][[0, 2, 3, 5]])
    assert not np.array_equal(moved[[1, 4]], all_six[0][0][[1, 4]])


@pytest.mark.parametrize('repeat', [1, 4])
@pytest.mark.parametrize('pass_mark', [None, -119.0, -150.0])
def test_an_evaluation_is_the_same_on_either_env(repeat, pass_mark):
    policy = PushWithVelocity()
    policy.action_repeat = repeat
    on_gymnasium = main.evaluate_policy(policy, 'MountainCar-v0', 60, 7, pass_mark=pass_mark)
    assert main.evaluate_policy(policy, 'MountainCar-v0', 60, 7, pass_mark=pass_mark,
                                vector=True) == on_gymnasium


@pytest.mark.parametrize('variant', [[], ['ACTION_REPEAT=1'], ['POLICY=lstm', 'HIDE_VELOCITY=True']],
                         ids=['mlp', 'mlp-every-step', 'lstm'])
def test_a_run_is_the_same_with_either_env(tiny, variant):
    vector = tiny_trainer([*tiny, *variant, 'VECTOR_ENV=True'])
    gymnasium = tiny_trainer([*tiny, *variant, 'VECTOR_ENV=False'])
    assert isinstance(vector.envs, MountainCarVector)
    assert isinstance(gymnasium.envs, GymnasiumEnvs)
    assert (vector.env_steps, vector.episode, vector.updates) == \
        (gymnasium.env_steps, gymnasium.episode, gymnasium.updates) and vector.updates > 0
    assert torch.equal(params_of(vector.policy_network), params_of(gymnasium.policy_network))
    assert [(r['first_seed'], r['returns']) for r in vector.history] == \
        [(r['first_seed'], r['returns']) for r in gymnasium.history]


def test_a_checkpoint_of_one_env_resumes_on_the_other(tiny, tmp_path):
    path = str(tmp_path / 'm.pth')
    args = [*tiny, 'TRAINING_EPISODES=40', 'TRAIN_TIME_LIMIT=500', f'MODEL_PATH={path}']
    whole = tiny_trainer(args)
    resumed = interrupted_and_resumed(main.parse_flags([*args, 'VECTOR_ENV=False']), path,
                                      at_evaluation=2, resume_flags={'VECTOR_ENV': True})
    assert isinstance(resumed.envs, MountainCarVector)
    assert resumed.env_steps == whole.env_steps
    assert torch.equal(params_of(resumed.policy_network), params_of(whole.policy_network))


def test_the_cnn_trains_on_the_vector_envs_frames_and_other_envs_stay_gymnasiums(tiny):
    config = main.parse_flags([*tiny, 'ENV_ID=MountainCarContinuous-v0'])
    assert isinstance(main.make_training_envs(config), GymnasiumEnvs)
    config = main.parse_flags([*tiny, 'POLICY=cnn'])
    assert isinstance(main.make_training_envs(config), MountainCarFrames)
    config = main.parse_flags([*tiny, 'POLICY=cnn', 'VECTOR_ENV=False'])
    assert isinstance(main.make_training_envs(config), GymnasiumEnvs)
