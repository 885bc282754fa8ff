"""Episodes as a run handles them: one in progress, recorded step by step as packed numbers; a
batch of finished ones laid end to end, in chunks that bound the memory of an update; and the
mask of MAX_LAG, over the steps that too old a policy sampled."""
import array

import numpy as np
import torch

# Steps per forward/backward pass in an update: bounds the memory an update needs.
UPDATE_CHUNK = 4096


def chunks(lengths, device):
    """The steps of whole episodes laid end to end, in groups of at most UPDATE_CHUNK steps (a
    longer episode is a group of its own): each group's indices, its episodes' lengths, and its
    share of all the steps, n_k / N. The weights make the groups' mean losses add up to the
    batch's: sum_k (n_k / N) * (1 / n_k) sum_{t in k} l_t = (1 / N) sum_t l_t."""
    groups = [[]]
    for length in lengths:
        if groups[-1] and sum(groups[-1]) + length > UPDATE_CHUNK:
            groups.append([])
        groups[-1].append(length)
    n, start = sum(lengths), 0
    for group in groups:
        size = sum(group)
        yield torch.arange(start, start + size, device=device), group, size / n
        start += size


def recent_steps(episodes, updates, max_lag):
    """MAX_LAG: 1 for each step sampled by a policy at most max_lag updates older than this one,
    0 for older ones, which then add nothing to the gradient: REINFORCE assumes that pi itself
    chose every a_t, but a long episode goes on through many updates."""
    lag = updates - torch.from_numpy(np.concatenate([e.sampled_by for e in episodes]))
    return (lag <= max_lag).float()


class EpisodeRecorder:
    """The steps of one episode in progress, kept as packed numbers (float32 features, or uint8
    pixels; no Python object per step), so that an episode of tens of thousands of steps costs
    kilobytes, not megabytes."""
    RECORDED = ('observations', 'actions', 'rewards', 'sampled_by')

    def __init__(self, observation_space, continuous=False, action_repeat=1):
        self.observation_space = observation_space
        self.continuous = continuous
        self.action_repeat = action_repeat
        # a state is float32 features; a stack of frames (POLICY='cnn'), uint8 pixels
        self.observations = array.array('B' if observation_space.dtype == np.uint8 else 'f')
        self.actions = array.array('f' if continuous else 'q')
        self.rewards = array.array('f')
        self.sampled_by = array.array('i')
        # a discrete action is one int; a continuous one, a list of floats
        self.add_action = self.actions.extend if continuous else self.actions.append

    def add(self, observation, action, reward, sampled_by):
        self.observations.frombytes(observation.tobytes())   # the features or pixels, as they are
        self.add_action(action)
        self.rewards.append(reward)
        self.sampled_by.append(sampled_by)

    def finish(self, last_env_steps):
        """The episode's arrays, as main.Episode takes them; it ended last_env_steps into its
        last action's ACTION_REPEAT."""
        if self.continuous:
            actions = np.frombuffer(self.actions, dtype=np.float32).reshape(len(self.rewards), -1)
        else:
            actions = np.frombuffer(self.actions, dtype=np.int64)
        return {'observations': np.frombuffer(self.observations, dtype=self.observation_space.dtype)
                .reshape(-1, *self.observation_space.shape),
                'actions': actions,
                'rewards': np.frombuffer(self.rewards, dtype=np.float32),
                'sampled_by': np.frombuffer(self.sampled_by, dtype=np.int32),
                'env_steps': (len(self.rewards) - 1) * self.action_repeat + last_env_steps}

    def state(self):
        """The steps so far, as tensors a checkpoint can hold."""
        return {name: torch.from_numpy(np.array(getattr(self, name))) for name in self.RECORDED}

    def restore(self, saved):
        for name in self.RECORDED:
            getattr(self, name).frombytes(saved[name].numpy().tobytes())
