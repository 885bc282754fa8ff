"""The environments behind one interface: gymnasium's envs (GymnasiumEnvs, with the frames that
POLICY='cnn' sees, each action held by ActionRepeat), and MountainCar-v0's cars as numpy arrays
(the vector env, which holds its cars' actions the same way), their frames looked up in a table
of gymnasium's own.

make_envs(n, make_env, ...) gives either a MountainCarVector or a GymnasiumEnvs of main.py's
make_env; both have reset(seeds), step(actions, which=None) -> observations, rewards,
terminated, truncated, env steps, reset_one(i), state(i) / restore(i, saved) for checkpoints,
and close().
"""
import functools
import math
import os

import gymnasium as gym
import numpy as np
import torch

# POLICY='cnn' sees this many of the env's last rendered frames, stacked.
FRAME_STACK = 2


def gym_make(env_id, frames=False, **kwargs):
    """gym.make(env_id, **kwargs), with render_mode='rgb_array' for frames=True; rgb_array frames
    need no window, so SDL's dummy driver stops pygame looking for a display."""
    if frames:
        kwargs['render_mode'] = 'rgb_array'
    if kwargs.get('render_mode') == 'rgb_array':
        os.environ.setdefault('SDL_VIDEODRIVER', 'dummy')
    return gym.make(env_id, **kwargs)


def observed(env, frames=False):
    """env as a policy sees it: frames=True, its last FRAME_STACK rendered frames, gray and small
    (FrameObservation); for continuous actions, each action clipped to the action space (a
    Gaussian's sample can fall outside it, and MountainCarContinuous charges its energy penalty
    on the action as given)."""
    if frames:
        return gym.wrappers.FrameStackObservation(FrameObservation(env), FRAME_STACK)
    if isinstance(env.action_space, gym.spaces.Box):
        return gym.wrappers.ClipAction(env)
    return env


class FrameObservation(gym.ObservationWrapper):
    """The observation is the env's own rendered frame (600x400 RGB), in gray and 8 times
    smaller (see small_gray). FrameStackObservation then stacks the last FRAME_STACK of them."""

    def __init__(self, env):
        super().__init__(env)
        shape = (env.unwrapped.screen_height // BLOCK, env.unwrapped.screen_width // BLOCK)
        self.observation_space = gym.spaces.Box(0, 255, shape, dtype=np.uint8)

    def observation(self, observation):
        return small_gray(self.env.render())


# The side of the square of screen pixels that one pixel of a frame averages
BLOCK = 8


def small_gray(frame):
    """A rendered frame (H x W x 3) as the CNN sees it: one channel (the track and the car are
    gray), each pixel the mean of a BLOCK x BLOCK square (so a move of a fraction of a pixel still
    changes it), inverted so that the background is 0 and the car, the track and the flag bright."""
    gray = frame[..., 1].astype(np.uint16)
    h, w = gray.shape[0] // BLOCK, gray.shape[1] // BLOCK
    rows = gray.reshape(h, BLOCK, w * BLOCK).sum(axis=1)    # the sum of each band of rows ...
    blocks = rows.reshape(h, w, BLOCK).sum(axis=2)          # ... and of columns in each band
    return 255 - (blocks // BLOCK ** 2).astype(np.uint8)


class FrameTable:
    """MountainCar-v0's frames at the network's size for the price of a lookup: gymnasium's own
    render, made small and gray by small_gray, drawn once for each of BINS positions from the
    left wall to the right end. The picture depends on the car's position alone (the track and
    the flag never move; the car is drawn at pos, turned by cos(3 pos)), so a position's frame is
    its nearest bin's, half a screen pixel away at most (tests/test_frames.py: how close)."""
    BINS = 1200

    def __init__(self, env_id):
        env = gym_make(env_id, frames=True).unwrapped
        env.reset(seed=0)
        self.low, self.high = env.min_position, env.max_position
        self.frames = np.stack([self.drawn(env, position)
                                for position in np.linspace(self.low, self.high, self.BINS)])
        env.close()

    @staticmethod
    def drawn(env, position):
        env.state = np.array([position, 0.0])
        return small_gray(env.render())

    def __call__(self, positions):
        """The frames of cars at positions (an array): (n, H, W) uint8."""
        bins = np.rint((positions - self.low) / (self.high - self.low) * (self.BINS - 1))
        return self.frames[bins.astype(np.int64)]


@functools.cache
def frame_table(env_id):
    """The FrameTable of env_id, drawn once in a process (1,200 renders)."""
    return FrameTable(env_id)


class ActionRepeat(gym.Wrapper):
    """ACTION_REPEAT (README: How it works): one step of the agent is `repeat` steps of the env
    with the same action, fewer where the episode ends first; r_t is the sum of their rewards, and
    info['env_steps'] says how many (the article acted every env step; the time limit and reward
    still count env steps). film: a list that, when given, gets each env step's frame (the video).
    It holds the action of gymnasium's envs (main.py's make_env): the final evaluation's, the
    video's, and with VECTOR_ENV=False training's; MountainCarVector holds its cars' the same way."""

    def __init__(self, env, repeat):
        super().__init__(env)
        self.repeat, self.film = repeat, None

    def step(self, action):
        total = 0.0
        for env_steps in range(1, self.repeat + 1):
            observation, reward, terminated, truncated, info = self.env.step(action)
            total += reward                       # r_t: the held steps' rewards, summed
            if self.film is not None:
                self.film.append(self.env.render())
            if terminated or truncated:
                break
        return observation, total, terminated, truncated, {**info, 'env_steps': env_steps}


def make_envs(n, make_env, env_id, frames=False, action_repeat=1, vector=False, **kwargs):
    """n envs of env_id behind one interface: with vector=True, MountainCar-v0's cars as numpy
    arrays (MountainCarVector: gymnasium's physics, and the action hold of ActionRepeat, for all
    cars at once; with frames=True, MountainCarFrames, whose frames come
    from a FrameTable); else n gymnasium envs of make_env (main.py's)."""
    if vector and env_id == MountainCarVector.ENV_ID and not kwargs.get('render_mode'):
        cars = MountainCarFrames if frames else MountainCarVector
        return cars(n, kwargs.get('max_episode_steps'), action_repeat)
    return GymnasiumEnvs([make_env(env_id, frames, action_repeat, **kwargs) for _ in range(n)])


def reward_threshold(env_id):
    """The greedy mean return at which gymnasium counts env_id as solved (-110 for MountainCar-v0)."""
    return gym.spec(env_id).reward_threshold


def action_dim(action_space):
    return action_space.shape[0] if isinstance(action_space, gym.spaces.Box) else int(action_space.n)


class GymnasiumEnvs:
    """Gymnasium envs, stepped one after another: any env, its rendered frames included."""

    def __init__(self, envs):
        self.envs = envs
        self.observation_space, self.action_space = envs[0].observation_space, envs[0].action_space

    def __len__(self):
        return len(self.envs)

    def reset(self, seeds):
        """Starts every env on its seed; returns their observations."""
        return np.stack([env.reset(seed=seed)[0] for env, seed in zip(self.envs, seeds)])

    def reset_one(self, i):
        """Starts env i's next episode (its generator draws the start); returns its observation."""
        return self.envs[i].reset()[0]

    def step(self, actions, which=None):
        """One step of the agent (ActionRepeat's env steps) in envs `which` (default: all), one
        action each: their observations, rewards, terminated, truncated, and env steps taken."""
        which = range(len(self.envs)) if which is None else which
        # plain ints (or lists of floats) step gymnasium's envs faster than numpy scalars
        steps = [self.envs[i].step(action) for i, action in zip(which, actions.tolist())]
        observations, rewards, terminated, truncated, infos = zip(*steps)
        return (np.stack(observations), np.array(rewards), np.array(terminated),
                np.array(truncated), np.array([info['env_steps'] for info in infos]))

    def state(self, i):
        return env_state(self.envs[i])

    def restore(self, i, saved):
        restore_env_state(self.envs[i], saved)

    def close(self):
        for env in self.envs:
            env.close()


# Up to this many cars, a step in Python floats, car by car, is sooner than one in numpy arrays,
# whose fixed cost per call, not the physics, is most of a step of a few cars (benchmarks/few_cars.py)
FEW_CARS = 16


class MountainCarVector:
    """VECTOR_ENV: MountainCar-v0's cars stepped together, as gymnasium's env steps one:
    gymnasium's own physics (MountainCarEnv.step, its constants read from it), the floats added
    in its order so that every car lands on the bits gymnasium's env gives, with its time limit,
    ActionRepeat's hold (each action held for action_repeat env steps) and each car's own
    generator for its starts, seeded as gymnasium seeds it (tests/test_envs.py checks all of it
    against gymnasium's envs). Up to FEW_CARS cars (training's) step car by car in Python floats
    (step_one), more (an evaluation's hundreds) in numpy arrays, all at once. A run is the same to
    the last bit either way, and its collection takes a fraction of the time: each gymnasium step
    is a few Python calls through its wrappers, and those calls, not the physics, were most of
    a training step (benchmarks/README.md: where_time_goes). Gymnasium's CartPole has such a
    vector env of its own; MountainCar has none. POLICY='cnn' steps MountainCarFrames; the video
    needs gymnasium's env."""
    ENV_ID = 'MountainCar-v0'

    def __init__(self, n, max_episode_steps=None, action_repeat=1):
        self.car = gym.make(self.ENV_ID).unwrapped     # for its constants and spaces only
        self.observation_space, self.action_space = self.car.observation_space, self.car.action_space
        if max_episode_steps is None:
            max_episode_steps = gym.spec(self.ENV_ID).max_episode_steps
        self.time_limit = None if max_episode_steps == -1 else max_episode_steps
        self.repeat = action_repeat
        self.position, self.velocity = np.zeros(n), np.zeros(n)
        self.elapsed_steps = np.zeros(n, dtype=np.int64)    # as gymnasium's TimeLimit counts them
        self.rngs = [None] * n

    def __len__(self):
        return len(self.position)

    def reset(self, seeds):
        for i, seed in enumerate(seeds):
            self.rngs[i] = gym.utils.seeding.np_random(seed)[0]   # as env.reset(seed=seed) seeds
        return np.stack([self.reset_one(i) for i in range(len(self))])

    def reset_one(self, i):
        # MountainCarEnv.reset: at rest, somewhere in the valley
        self.position[i], self.velocity[i] = self.rngs[i].uniform(low=-0.6, high=-0.4), 0.0
        self.elapsed_steps[i] = 0
        return self.observations([i])[0]

    def observations(self, which):
        return np.stack([self.position[which], self.velocity[which]], axis=1).astype(np.float32)

    def step(self, actions, which=None):
        """As GymnasiumEnvs.step: one step of the agent for cars `which` (default: all)."""
        which = np.arange(len(self)) if which is None else np.asarray(which)
        actions = np.asarray(actions)
        if len(which) <= FEW_CARS:
            cars = [self.step_one(i, action) for i, action in zip(which.tolist(), actions.tolist())]
            terminated, truncated, env_steps = (np.array(x) for x in zip(*cars))
        else:
            terminated, truncated, env_steps = self.step_arrays(which, actions)
        # every env step's reward is -1
        return self.observations(which), -env_steps.astype(np.float64), terminated, truncated, env_steps

    def step_arrays(self, which, actions):
        """One step of the agent for cars `which`, all at once in numpy arrays: their terminated,
        truncated and env steps (their positions, velocities and step counts stored)."""
        position, velocity = self.position[which], self.velocity[which]
        elapsed = self.elapsed_steps[which]
        running = np.ones(len(which), dtype=bool)      # cars whose episode has not ended
        terminated, truncated = np.zeros_like(running), np.zeros_like(running)
        env_steps = np.zeros(len(which), dtype=np.int64)
        for _ in range(self.repeat):
            moved_position, moved_velocity, at_goal = car_step(self.car, position, velocity, actions)
            position = np.where(running, moved_position, position)   # an ended car stays put
            velocity = np.where(running, moved_velocity, velocity)
            env_steps += running
            elapsed += running
            terminated |= running & at_goal
            if self.time_limit is not None:
                truncated |= running & (elapsed >= self.time_limit)
            running &= ~(terminated | truncated)
            if not running.any():
                break
        self.position[which], self.velocity[which], self.elapsed_steps[which] = position, velocity, elapsed
        return terminated, truncated, env_steps

    def step_one(self, i, action):
        """The same for car i alone, in Python floats (car_step_one: the same bits as in arrays)."""
        position, velocity = float(self.position[i]), float(self.velocity[i])
        elapsed, env_steps = int(self.elapsed_steps[i]), 0
        terminated = truncated = False
        while env_steps < self.repeat and not (terminated or truncated):
            position, velocity, terminated = car_step_one(self.car, position, velocity, action)
            env_steps, elapsed = env_steps + 1, elapsed + 1
            truncated = self.time_limit is not None and elapsed >= self.time_limit
        self.position[i], self.velocity[i], self.elapsed_steps[i] = position, velocity, elapsed
        return terminated, truncated, env_steps

    def state(self, i):
        """The dict env_state gives for a gymnasium env: a checkpoint holds the same either way."""
        return {'state': torch.tensor([self.position[i], self.velocity[i]], dtype=torch.float64),
                'elapsed_steps': None if self.time_limit is None else int(self.elapsed_steps[i]),
                'rng': self.rngs[i].bit_generator.state}

    def restore(self, i, saved):
        self.position[i], self.velocity[i] = saved['state'].tolist()
        self.elapsed_steps[i] = saved['elapsed_steps'] or 0
        self.rngs[i] = np.random.Generator(np.random.PCG64())
        self.rngs[i].bit_generator.state = saved['rng']

    def close(self):
        self.car.close()


class MountainCarFrames(MountainCarVector):
    """POLICY='cnn' on the vector env: each car observes its last FRAME_STACK frames, oldest
    first, the reset frame standing in for those before it, as gymnasium's env in FrameObservation
    and FrameStackObservation observes them; the frames come from the FrameTable, not pygame."""

    def __init__(self, n, max_episode_steps=None, action_repeat=1):
        super().__init__(n, max_episode_steps, action_repeat)
        self.table = frame_table(self.ENV_ID)
        shape = (FRAME_STACK, *self.table.frames.shape[1:])
        self.observation_space = gym.spaces.Box(0, 255, shape, dtype=np.uint8)
        self.stacks = np.zeros((n, *shape), dtype=np.uint8)

    def reset_one(self, i):
        super().reset_one(i)
        self.stacks[i] = self.table(self.position[[i]])      # the reset frame, FRAME_STACK times
        return self.stacks[i].copy()

    def step(self, actions, which=None):
        which = np.arange(len(self)) if which is None else np.asarray(which)
        _, rewards, terminated, truncated, env_steps = super().step(actions, which)
        newest = self.table(self.position[which])[:, None]
        self.stacks[which] = np.concatenate([self.stacks[which, 1:], newest], axis=1)
        return self.stacks[which].copy(), rewards, terminated, truncated, env_steps


def car_step(car, position, velocity, action):
    """MountainCarEnv.step for arrays of cars (car: the env, for its constants): the new
    positions and velocities, and which cars reached the flag (gymnasium's `terminated`). Its
    floats are added in the same order, so that a car lands on the same bits. np.cos where
    gymnasium calls math.cos: the same bits on this project's machine (tests/test_envs.py checks
    3,000 states); a platform whose numpy rounds a cosine otherwise fails that test."""
    velocity = velocity + ((action - 1) * car.force + np.cos(3 * position) * (-car.gravity))
    velocity = np.clip(velocity, -car.max_speed, car.max_speed)
    position = np.clip(position + velocity, car.min_position, car.max_position)
    velocity = np.where((position == car.min_position) & (velocity < 0), 0.0, velocity)
    return position, velocity, (position >= car.goal_position) & (velocity >= car.goal_velocity)


def car_step_one(car, position, velocity, action):
    """car_step for one car in floats: MountainCarEnv.step's own lines (math.cos, and min/max for
    np.clip), so the same bits as gymnasium's env and as car_step (tests/test_envs.py)."""
    velocity += (action - 1) * car.force + math.cos(3 * position) * (-car.gravity)
    velocity = min(max(velocity, -car.max_speed), car.max_speed)
    position = min(max(position + velocity, car.min_position), car.max_position)
    if position == car.min_position and velocity < 0:
        velocity = 0.0
    return position, velocity, position >= car.goal_position and velocity >= car.goal_velocity


def env_state(env):
    """A MountainCar env's state (position, velocity), its time limit's step count, and the
    random generator its next reset draws from."""
    limit = wrapper(env, gym.wrappers.TimeLimit)   # None where TRAIN_TIME_LIMIT=None
    return {'state': torch.from_numpy(np.array(env.unwrapped.state, dtype=np.float64)),
            'elapsed_steps': None if limit is None else limit._elapsed_steps,
            'rng': env.unwrapped.np_random.bit_generator.state}


def restore_env_state(env, saved):
    env.reset()          # gymnasium steps an env only after a reset; then its state is put back
    env.unwrapped.state = saved['state'].numpy().copy()
    if saved['elapsed_steps'] is not None:
        wrapper(env, gym.wrappers.TimeLimit)._elapsed_steps = saved['elapsed_steps']
    env.unwrapped.np_random.bit_generator.state = saved['rng']


def wrapper(env, cls):
    """The wrapper of class cls in env's stack of wrappers, or None."""
    while isinstance(env, gym.Wrapper):
        if isinstance(env, cls):
            return env
        env = env.env
    return None
