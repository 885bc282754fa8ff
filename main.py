"""REINFORCE on MountainCar-v0: a working reproduction of the article
"Policy Gradient Methods in Reinforcement Learning" (PyTorch, Gymnasium, Optuna, imageio).

Run:   python main.py                      (train, evaluate, save model/model.pth and a video)
       python main.py --help               (every flag, its value and what it does)
       python main.py TRAIN=False          (load model/model.pth and evaluate it)
       python main.py FINETUNE=True        (run or join the Optuna study, then train with its best)

On a 2-core CPU the car learns to cross the mountain by the Gym criterion (a greedy mean return
>= -110 on the standard 200-step env) in seconds, and stops at a confirmed -99.5 in under a
minute. The file follows the article's sections, each a `# %%` cell (a notebook in VS Code,
PyCharm, Spyder or jupytext). The algorithm, its loop, schedule and stop rule are here, each
departure from the article with its reason; the env a default run steps is gymnasium's equations,
stepped by plumbing/envs.py (named in 4.5); plumbing/ holds the rest (flags, files, logs, study).
"""

import contextlib
import copy
import os
import random
import time
from dataclasses import dataclass

# Read once, when torch loads OpenMP: a thread of the update that waits for another sleeps rather
# than spins, or beside a busy process it holds the core the other needs (benchmarks: busy_machine).
os.environ.setdefault('OMP_WAIT_POLICY', 'PASSIVE')
import gymnasium as gym
import numpy as np
import optuna
import torch
import torch.nn as nn
import torch.optim as optim
from torch.distributions import Categorical, Independent, Normal

# What a real run needs besides the article: plumbing/__init__.py says which module holds what.
from plumbing import (checkpoints, command_line, errors, files, policy_picture, preflight, progress,
                      training_log)
from plumbing import study as studies
from plumbing.cpu import choose_device, onednn, torch_threads
from plumbing.envs import ActionRepeat, action_dim, gym_make, make_envs, observed, reward_threshold, wrapper
from plumbing.episodes import EpisodeRecorder, chunks, recent_steps
from plumbing.training_run import TrainingRun


# %% 4.1 Setting up the environment and hyperparameters: the flags
# Edit them here, or override any of them for one run:  python main.py NAME=value ...
# Paths are relative to the working directory (the article's, to main.py's folder).
# This cell comes first, as in the article's own listing; the sections of 3 follow.

# The article's flags
TRAIN = True                  # True: train a policy; False: load MODEL_PATH and evaluate it
FINETUNE = False              # True: run (or join) the Optuna study (4.4) first, save PARAMS_PATH
SAVE_MODEL = True             # True: write the checkpoint to MODEL_PATH during and after training
SAVE_VIDEO = True             # True: record one greedy episode to VIDEO_PATH (article: False)
RENDER_MODE = None            # None: no window; 'human': show greedy episodes (article: 'rgb_array')
TRAINING_EPISODES = 100_000   # most training episodes (article: 1,000); a run stops far sooner
FINETUNE_TRIALS = 40          # trials of the study, counted across all its workers (article: 100)
GAMMA = 0.9971                # discount per env step: an action held k steps, gamma^k (article: 0.99)
LEARNING_RATE = 2.76e-3       # Adam learning rate of the policy network (article: 1e-3)
# What its code fixed: the env, the network, the device, the seed
ENV_ID = 'MountainCar-v0'     # the Gymnasium env; 'MountainCarContinuous-v0': the Gaussian policy
POLICY = 'mlp'                # 'mlp': feed-forward (4.2); 'lstm', 'cnn': recurrent, convolutional
HIDDEN_DIM = 128              # units in each hidden layer (the article: 128)
DEVICE = 'auto'               # 'auto' (cpu; for POLICY='cnn', cuda if any), 'cpu', 'cuda', 'mps'
SEED = 0                      # seeds python, numpy, torch, the action sampler and the training envs
# Why REINFORCE works here (README: How it works has the rest, each measured)
ACTION_REPEAT = 8             # each action is held for this many env steps (article: 1)
TRAIN_TIME_LIMIT = 2_000      # env steps before a training episode is cut off; None: never (article)
NUM_ENVS = 4                  # environments stepped side by side, one batched forward pass
BASELINE = True               # True: subtract a learned value baseline V(s) from the return
ENTROPY_COEF = 0.0421         # weight of the entropy bonus that keeps the policy exploring
STOP_RETURN = -99.5           # stop once an evaluation averages at least this; None: never


# %% The rest of the flags: REINFORCE's other changes, and the run's settings
# Still flags, edited and overridden as those above; a reader of the article need not touch them.

# REINFORCE's other changes, each measured (README: How it works)
EPISODES_PER_UPDATE = 8       # update once this many episodes have finished (the article: 1) ...
UPDATE_STEPS = 256            # ... or once the finished ones hold this many env steps; None: no cap
BOOTSTRAP_CUT = True          # True: a cut episode's return ends with V(s_T) of the cut; False: 0
MAX_LAG = None                # learn only from steps sampled <= this many updates ago; None: all
VALUE_LEARNING_RATE = 8.48e-3  # Adam learning rate of the value network
VALUE_UPDATES = 2             # steps that fit the value network to each batch's returns
LR_HALF_LIFE = 100_000        # env steps in which the policy's learning rate halves; None: constant
LR_FLOOR = 0.5                # the halving stops at this fraction of LEARNING_RATE; 0: it never stops
MAX_GRAD_NORM = 2.0           # clip the policy gradient's norm to this before its step; None: never
ADAM_BETA1 = 0.5              # Adam's beta_1 for both networks: how long its average of gradients is
RETURN_SCALE = 100.0          # the value network predicts G / RETURN_SCALE (of order 1, not 100)
NORMALIZE_ADVANTAGES = True   # True: scale the advantages of a batch to mean 0, std 1
POLICY_AVERAGE = 0.0251       # evaluate and save avg <- avg + this * (theta - avg); 1: no average
SUCCESS_GUARD = True          # True: a batch where no episode reached the goal trains only H(pi)
SCALE_OBS = True              # True: the network maps position and velocity to [-1, 1]
HIDE_VELOCITY = False         # True: the policy sees the position only (POLICY='lstm'; V sees all)
INIT_STD = 1.0                # Gaussian policy (continuous actions): sigma before training

# The run: threads, budgets, evaluations and the stop rule's details, seeds, files, the study
THREADS = 2                   # CPU threads of PyTorch in an update (a run depends on it, as on SEED)
VECTOR_ENV = True             # True: MountainCar-v0's cars stepped by plumbing/envs.py (same numbers)
MAX_ENV_STEPS = 20_000_000    # most environment steps of training
MAX_TRAIN_SECONDS = 540.0     # most seconds of training, checked after each update (< 10 min)
CONFIRM_EPISODES = 1000       # greedy episodes, on fresh seeds, that must confirm STOP_RETURN
EVAL_INTERVAL = 50_000        # evaluate (and print a line) every this many env steps
EVAL_EPISODES = 100           # greedy episodes in each evaluation, on seeds never trained on
EVAL_GIVE_UP = True           # True: an evaluation ends once it can no longer pass (same verdict)
VALIDATION_SEED = 1_000_000   # first seed of the evaluations' range (the study's: its last 1,000)
TEST_SEED = 2_000_000         # first seed of the final evaluation of a run
MODEL_PATH = 'model/model.pth'  # checkpoint written by training, read by TRAIN=False and RESUME
RESUME = False                # True: continue training from the checkpoint at MODEL_PATH
LOG_PATH = 'model/training_log.csv'  # a row per update (returns, entropy, baseline fit); None: none
CURVE_PATH = 'model/learning_curve.png'  # the learning curve, drawn from the log; None: none
PICTURE_PATH = 'model/policy.png'  # after training: greedy action and V(s) over the states; None: none
VIDEO_PATH = 'model/video.mp4'  # where SAVE_VIDEO writes the mp4 (a path ending in .gif: a GIF)
PARAMS_PATH = 'params.pkl'    # tuned flags: written by FINETUNE, read by LOAD_PARAMS
LOAD_PARAMS = False           # True: train with the tuned flags in PARAMS_PATH
STORAGE = 'model/study-held.log'   # a path ending in .log: a journal file; or postgresql://user:pw@host/db
STUDY_NAME = 'reinforce'      # the study's name in STORAGE (a rerun continues it)
FINETUNE_STEPS = 1_000_000    # most env steps of training for each seed of a trial (to its stop)
FINETUNE_SEEDS = 5            # training seeds per trial; its score is the mean over them
FINETUNE_SEED = 100           # the trials' first training seed (apart from SEED=0..4)
HEARTBEAT_SECONDS = 120.0     # a running trial silent this long lost its worker: run it again

# Every name above in capitals is a flag; nothing below is.
FLAGS = command_line.flag_names(globals())

# The variants: another ENV_ID or POLICY was measured with other values of some flags, written FLAG: (its
# value above, the variant's). A variant sets a flag only while its line above holds the first value, so an
# edit of yours always wins; a run prints what set each flag. The Gaussian and the CNN turn off five flags the
# studies tuned (LEVERS_OFF: one fit of V, Adam's beta_1, no clipping, decay or floor) and take their batches.
LEVERS_OFF = {'VALUE_UPDATES': (2, 1), 'ADAM_BETA1': (0.5, 0.9), 'MAX_GRAD_NORM': (2.0, None),
              'LR_HALF_LIFE': (100_000, None), 'LR_FLOOR': (0.5, 0.0)}
EIGHT_ENVS = {**LEVERS_OFF, 'GAMMA': (0.9971, 0.998), 'ENTROPY_COEF': (0.0421, 0.0483),
              'POLICY_AVERAGE': (0.0251, 0.0821), 'NUM_ENVS': (4, 8), 'EPISODES_PER_UPDATE': (8, 4),
              'UPDATE_STEPS': (256, 512), 'TRAIN_TIME_LIMIT': (2_000, 5_000)}
FOUR_ENVS_HOLDING_4 = {**LEVERS_OFF, 'GAMMA': (0.9971, 0.9964), 'LEARNING_RATE': (2.76e-3, 1.26e-3),
                       'VALUE_LEARNING_RATE': (8.48e-3, 1.15e-3), 'ENTROPY_COEF': (0.0421, 0.0074),
                       'POLICY_AVERAGE': (0.0251, 0.61), 'UPDATE_STEPS': (256, 1024),
                       'TRAIN_TIME_LIMIT': (2_000, 10_000), 'ACTION_REPEAT': (8, 4)}
VARIANTS = {
    # the Gaussian: an energy cost, +100 at the flag: no evaluation may give up; a stop at a confirmed 95
    # (threshold 90). Noise costs energy: a wide sigma and an entropy bonus teach full thrust, safe but dear;
    # a narrow one, held 2 steps to explore, a small learning rate and gamma ~1 (no discount) keep a gentle push
    ('ENV_ID', 'MountainCarContinuous-v0'): {
        **FOUR_ENVS_HOLDING_4, 'ACTION_REPEAT': (8, 2), 'STOP_RETURN': (-99.5, 95.0), 'INIT_STD': (1.0, 0.5),
        'ENTROPY_COEF': (0.0421, 0.001), 'GAMMA': (0.9971, 0.9999), 'LEARNING_RATE': (2.76e-3, 5e-4),
        'CONFIRM_EPISODES': (1000, 500), 'EVAL_GIVE_UP': (True, False)},
    # the LSTM: the default's hold, batches, entropy bonus and clipping, a stop at a confirmed -100; the
    # gamma, V's rate and fit, beta_1 and average of FOUR_ENVS_HOLDING_4; a rate of 6e-4 halving per 1M, no floor
    ('POLICY', 'lstm'): {'VALUE_UPDATES': (2, 1), 'ADAM_BETA1': (0.5, 0.9), 'GAMMA': (0.9971, 0.9964),
                         'VALUE_LEARNING_RATE': (8.48e-3, 1.15e-3), 'POLICY_AVERAGE': (0.0251, 0.61),
                         'LEARNING_RATE': (2.76e-3, 6e-4), 'LR_HALF_LIFE': (100_000, 1_000_000),
                         'LR_FLOOR': (0.5, 0.0), 'STOP_RETURN': (-99.5, -100.0), 'THREADS': (2, 1)},
    # the CNN: smaller learning rates; 4x EIGHT_ENVS's entropy bonus (with less, some seeds froze on one action)
    ('POLICY', 'cnn'): {**EIGHT_ENVS, 'ENTROPY_COEF': (0.0421, 0.2), 'LEARNING_RATE': (2.76e-3, 5e-4),
                        'VALUE_LEARNING_RATE': (8.48e-3, 5e-4), 'MAX_ENV_STEPS': (20_000_000, 6_000_000),
                        'STOP_RETURN': (-99.5, -100.0), 'THREADS': (2, 1)},   # one thread, as measured
}


# %% 3.1 / 4.2 The policy network, and the value network that serves as its baseline


def init_weights(m):
    """3.1.3: Xavier (Glorot) uniform weights and zero biases for every linear layer."""
    if isinstance(m, nn.Linear):
        nn.init.xavier_uniform_(m.weight)
        nn.init.constant_(m.bias, 0)


class ObservationScaler(nn.Module):
    """Maps each observation feature from [low, high] to [-1, 1] (with no bounds: leaves it).
    Position spans 1.8 but velocity only 0.14: unscaled, the network barely sees velocity, which
    decides which way to push. The bounds are buffers: a loaded model takes raw observations."""

    def __init__(self, state_dim, low=None, high=None, hide_velocity=False):
        super().__init__()
        low, high = (-np.ones(state_dim), np.ones(state_dim)) if low is None else (low, high)
        self.register_buffer('center', torch.as_tensor((high + low) / 2, dtype=torch.float32))
        self.register_buffer('half_range', torch.as_tensor((high - low) / 2, dtype=torch.float32))
        # HIDE_VELOCITY zeroes MountainCar's second feature, the velocity (as Stable-Baselines3's
        # "NoVel" envs do); the checkpoint records the flag, so a loaded model sees the same.
        keep = torch.tensor([1.0] + [0.0 if hide_velocity else 1.0] * (state_dim - 1))
        self.register_buffer('keep', keep, persistent=False)

    def forward(self, x):
        return (x - self.center) / self.half_range * self.keep


class Policy(nn.Module):
    """What REINFORCE and the evaluation ask of a policy network: distribution(states), pi(.|s) as a
    torch distribution (log_prob, entropy, mode); sample(states, rng); greedy(states); start(n) before
    stepping n envs and forget(i) when env i starts anew (a feed-forward policy: both do nothing)."""
    frames = False          # True: it sees rendered frames, not states
    action_repeat = 1       # the env steps it holds each action for (ACTION_REPEAT), in every episode
    env_id = None           # the env it is trained on (build_networks and load_policy set both)

    def start(self, n_envs):
        pass

    def forget(self, env_index):
        pass

    def greedy(self, x):
        return self.distribution(x).mode


class PolicyNetwork(Policy):
    """4.2: pi(a|s; theta), a 3-layer MLP from a raw observation to action probabilities.
    (The article's also took the device and moved itself there; build_networks does that.)"""

    def __init__(self, state_dim, action_dim, hidden_dim=128, obs_low=None, obs_high=None,
                 hide_velocity=False):
        super().__init__()
        self.scale = ObservationScaler(state_dim, obs_low, obs_high, hide_velocity)
        self.fc1 = nn.Linear(state_dim, hidden_dim)
        self.fc2 = nn.Linear(hidden_dim, hidden_dim)
        self.fc3 = nn.Linear(hidden_dim, action_dim)
        self.apply(init_weights)

    def logits(self, x):
        """f(s; theta), the scores that softmax turns into probabilities."""
        x = torch.relu(self.fc1(self.scale(x)))
        x = torch.relu(self.fc2(x))
        return self.fc3(x)

    def forward(self, x):
        return torch.softmax(self.logits(x), dim=-1)     # pi(a|s) = softmax(f(s; theta))_a

    def distribution(self, x, lengths=None):
        """pi(.|s) for a batch of states. lengths (of the episodes that x lays end to end)
        matter to a recurrent policy only."""
        # From the logits, log pi is log_softmax(f): the article's torch.log(softmax(f)) gives
        # -inf once a probability rounds to 0. validate_args=False: NaN logits (a diverged
        # update) reach the loss, where check_finite names the step and the cure.
        return Categorical(logits=self.logits(x), validate_args=False)

    def sample(self, x, rng):
        """a ~ pi(.|s) for a batch of states, as a numpy array: the collection loop's one call."""
        return sample_categorical(self(x).cpu().numpy(), rng)


def sample_categorical(action_probs, rng):
    """a ~ Categorical(action_probs) for every row, by inverse-CDF sampling: with u ~ U(0, 1), a is
    the number of actions whose cumulative probability is below u (the last, 1, left out). The
    article called torch.multinomial once per step; numpy is faster."""
    u = rng.random((len(action_probs), 1))
    return (action_probs.cumsum(axis=1)[:, :-1] < u).sum(axis=1)


class ValueNetwork(nn.Module):
    """V(s; w) ~ E[G_t | s_t = s] / RETURN_SCALE: the baseline b(s) of REINFORCE with baseline,
    not in the article. Any b(s) leaves the policy gradient unbiased, as E[grad log pi(a|s) b(s)]
    = b(s) grad sum_a pi(a|s) = 0, and a good one (the expected return) removes most of its
    variance: what is left says whether an action did better or worse than usual from there."""

    def __init__(self, state_dim, hidden_dim=128, obs_low=None, obs_high=None):
        super().__init__()
        self.scale = ObservationScaler(state_dim, obs_low, obs_high)
        self.fc1 = nn.Linear(state_dim, hidden_dim)
        self.fc2 = nn.Linear(hidden_dim, hidden_dim)
        self.fc3 = nn.Linear(hidden_dim, 1)
        self.apply(init_weights)

    def forward(self, x):
        x = torch.relu(self.fc1(self.scale(x)))
        x = torch.relu(self.fc2(x))
        return self.fc3(x).squeeze(-1)


# %% 3.1.1 / 3.1.2 The article's other policy networks (the default run uses none of them)
# Each gives REINFORCE what PolicyNetwork gives: distribution() and sample().


class ContinuousPolicyNetwork(PolicyNetwork):
    """3.1.2: the Gaussian policy of 2.1.1, for continuous actions (MountainCarContinuous-v0):
    pi(a|s) = N(a; mu(s; theta), sigma^2), mu PolicyNetwork's MLP (its output is the mean, not
    scores), log sigma a learned number per action dimension, not depending on s. The env gets
    a clipped to its bounds (ClipAction); the log-probability is of the sample a itself."""

    def __init__(self, state_dim, action_dim, hidden_dim=128, obs_low=None, obs_high=None,
                 init_std=1.0, hide_velocity=False):
        super().__init__(state_dim, action_dim, hidden_dim, obs_low, obs_high, hide_velocity)
        self.log_std = nn.Parameter(torch.full((action_dim,), float(np.log(init_std))))

    def mean(self, x):
        return self.logits(x)             # mu(s; theta), the MLP's output

    def forward(self, x):
        return self.mean(x)

    def distribution(self, x, lengths=None):
        # Independent(..., 1): an action vector's log-probability is the sum over its dimensions
        return Independent(Normal(self.mean(x), self.log_std.exp(), validate_args=False), 1,
                           validate_args=False)

    def sample(self, x, rng):
        mean = self.mean(x).cpu().numpy()
        std = self.log_std.exp().cpu().numpy()
        return (mean + std * rng.standard_normal(mean.shape)).astype(np.float32)   # a = mu + sigma z


class RNNPolicyNetwork(Policy):
    """3.1.1: pi(a_t|s_1..s_t; theta), an LSTM between two linear layers; its memory (h, c)
    carries what the observations so far say (with HIDE_VELOCITY, where the car is going). While
    envs are stepped, self.memory holds a row per env; the update runs the LSTM over each whole
    episode from an empty memory. (The article's LSTM read the raw observation, not features.)"""

    def __init__(self, state_dim, action_dim, hidden_dim=128, obs_low=None, obs_high=None,
                 hide_velocity=False):
        super().__init__()
        self.scale = ObservationScaler(state_dim, obs_low, obs_high, hide_velocity)
        self.fc1 = nn.Linear(state_dim, hidden_dim)
        self.lstm = nn.LSTM(hidden_dim, hidden_dim)
        self.fc2 = nn.Linear(hidden_dim, action_dim)
        self.apply(init_weights)
        self.memory = None

    def logits(self, x, memory=None):
        """x: (T, B, state_dim), T steps of B episodes; the logits of every step, and the memory
        after the last."""
        y, memory = self.lstm(torch.relu(self.fc1(self.scale(x))), memory)
        return self.fc2(y), memory

    def distribution(self, x, lengths=None):
        lengths = [len(x)] if lengths is None else lengths
        episodes = torch.split(x, lengths)       # each from an empty memory, step by step
        return Categorical(logits=torch.cat([self.logits(e.unsqueeze(1))[0].squeeze(1)
                                             for e in episodes]), validate_args=False)

    @torch.inference_mode()
    def start(self, n_envs):
        h = torch.zeros(1, n_envs, self.lstm.hidden_size, device=self.fc1.weight.device)
        self.memory = (h, h.clone())

    @torch.inference_mode()
    def forget(self, env_index):
        for m in self.memory:
            m[:, env_index] = 0.0

    def step(self, x):
        """pi(.|s_1..s_t) for one step of every env, carrying the memory forward."""
        # oneDNN's set-up (~100 us a call) pays off over an update's long episodes, not over one
        # step, where PyTorch's own loop is faster (benchmarks/README.md: lstm_onednn).
        with onednn(enabled=False):
            logits, self.memory = self.logits(x.unsqueeze(0), self.memory)
        return Categorical(logits=logits.squeeze(0), validate_args=False)

    def sample(self, x, rng):
        return sample_categorical(self.step(x).probs.cpu().numpy(), rng)

    def greedy(self, x):
        return self.step(x).mode


class CNNPolicyNetwork(PolicyNetwork):
    """3.1.1: pi(a|frames; theta), a convolutional network over the env's last two frames, gray
    and 8 times smaller (plumbing/envs.py; in training, gymnasium's own frames from a table): one
    shows where the car is, two where it is going. Smaller than the article's (the Atari network's
    32, 64, 64 filters and 512 units) for a CPU: a fraction of its multiply-adds a frame."""
    frames = True

    def __init__(self, frame_shape, action_dim, hidden_dim=128):
        Policy.__init__(self)    # not PolicyNetwork's layers: these
        self.encoder = frame_encoder(frame_shape, hidden_dim)
        self.fc = nn.Linear(hidden_dim, action_dim)
        self.apply(init_weights)

    def logits(self, x):
        return self.fc(self.encoder(x.float() / 255))


def frame_encoder(frame_shape, hidden_dim):
    """Two convolutions and a linear layer, from a stack of frames (uint8, 0..255) to hidden_dim
    features: the convolutions find the car and how it moved between the frames."""
    conv = nn.Sequential(nn.Conv2d(frame_shape[0], 16, kernel_size=8, stride=4), nn.ReLU(),
                         nn.Conv2d(16, 32, kernel_size=4, stride=2), nn.ReLU(), nn.Flatten())
    n_features = conv(torch.zeros(1, *frame_shape)).shape[1]
    return nn.Sequential(conv, nn.Linear(n_features, hidden_dim), nn.ReLU())


class CNNValueNetwork(nn.Module):
    """V(frames; w): the baseline of CNNPolicyNetwork, from the same frames, with its own weights."""

    def __init__(self, frame_shape, hidden_dim=128):
        super().__init__()
        self.encoder = frame_encoder(frame_shape, hidden_dim)
        self.fc = nn.Linear(hidden_dim, 1)
        self.apply(init_weights)

    def forward(self, x):
        return self.fc(self.encoder(x.float() / 255)).squeeze(-1)


POLICY_CLASSES = {cls.__name__: cls for cls in (PolicyNetwork, ContinuousPolicyNetwork,
                                                 RNNPolicyNetwork, CNNPolicyNetwork)}


# %% 3.2 The reward function: discounted rewards


def compute_discounted_rewards(rewards, gamma, final_value=0.0):
    """3.2.2: G_t = sum_{j=0}^{T-1-t} gamma^j r_{t+j} + gamma^(T-t) G_T for every step t of an
    episode of T steps, in one backward pass, as 3.2.2 does (the article's 4.3 update_policy summed
    the series afresh at every step, O(T^2)). gamma: GAMMA^ACTION_REPEAT, one held action's (the
    env steps' rewards summed into r_t are not discounted among themselves); final_value: G_T, 0
    at the goal, V(s_T) * RETURN_SCALE at a cut."""
    returns = np.empty(len(rewards), dtype=np.float32)
    cumulative_reward = final_value
    for t in reversed(range(len(rewards))):
        cumulative_reward = rewards[t] + gamma * cumulative_reward  # G_t = r_t + gamma * G_{t+1}
        returns[t] = cumulative_reward
    return returns


# %% 3.3 / 4.3 The REINFORCE algorithm
# In update_policy and the collection, lines under "REINFORCE:" are Williams' algorithm; lines
# under "ADDED:" are what this project adds to make it work on MountainCar (README: How it works).


@dataclass
class Episode:
    """One finished episode: s_t, a_t, r_t and how it ended. A step t is one action, held for
    ACTION_REPEAT env steps, and r_t the sum of their rewards."""
    observations: np.ndarray  # (T, state_dim) float32, or (T, *frame_shape) uint8 frames
    actions: np.ndarray       # (T,) int64, or (T, action_dim) float32 for continuous actions
    rewards: np.ndarray       # (T,) float32
    terminated: bool          # True: reached the goal; False: cut off by the time limit
    final_observation: np.ndarray  # s_T, the observation after the last step
    sampled_by: np.ndarray    # (T,) int32: the updates made before step t, i.e. the policy that chose a_t
    env_steps: int            # the env's steps: T x ACTION_REPEAT, less where the last action ended it


def reinforce_loss(policy_network, observations, actions, advantages, entropy_coef, lengths=None):
    """The loss whose gradient is minus the REINFORCE estimate (3.3.1), and the mean entropy:
    loss = -mean_t[ log pi(a_t|s_t) * A_t ] - ENTROPY_COEF * mean_t H(pi(.|s_t)),  H = -sum_a pi(a|s)
    log pi(a|s) (the Gaussian's: its differential entropy)"""
    pi = policy_network.distribution(observations, lengths)
    log_prob = pi.log_prob(actions)            # log pi(a_t|s_t)
    entropy = pi.entropy().mean()
    # The article summed over the steps; the mean keeps the step size the same whether a batch
    # holds thousands of steps (early, long episodes) or a few hundred (late).
    return -(log_prob * advantages).mean() - entropy_coef * entropy, entropy


def compute_advantages(returns, baseline, normalize):
    """A_t = G_t - b(s_t); with normalize, standardised across the batch (the article did so within
    one episode: with MountainCar's -1 rewards, G_t there says only how many steps were left, early
    or late, not good or bad). The 1e-8 (the article: 1e-9, lost in float32 beside a real std)
    guards a batch of equal A_t."""
    advantages = returns - baseline
    if normalize and len(advantages) > 1:
        advantages = (advantages - advantages.mean()) / (advantages.std() + 1e-8)
    return advantages


@torch.no_grad()
def final_values(episodes, value_network, config, device):
    """G_T of every episode: 0 where it reached the goal, V(s_T) * RETURN_SCALE where the training
    time limit cut it (BOOTSTRAP_CUT, with BASELINE: else 0). A time limit is not the task's end:
    counting the missing tail as 0 makes the last few hundred steps before a cut look nearly free."""
    values = [0.0] * len(episodes)
    cut = [i for i, e in enumerate(episodes) if not e.terminated]
    if config['BOOTSTRAP_CUT'] and config['BASELINE'] and cut:
        states = torch.from_numpy(np.stack([episodes[i].final_observation for i in cut]))
        v = value_network(states.to(device)) * config['RETURN_SCALE']
        for i, value in zip(cut, v.tolist()):
            values[i] = value
    return values


@torch.no_grad()
def average_into(average, network, weight):
    """The running average of the network's weights that evaluations score (POLICY_AVERAGE)."""
    for a, theta in zip(average.parameters(), network.parameters()):
        a.lerp_(theta, weight)            # avg <- avg + w * (theta - avg)


class REINFORCE:
    """4.3: Monte-Carlo policy gradient (Williams, 1992), with a learned baseline. An update takes
    the episodes finished since the last (EPISODES_PER_UPDATE, fewer once they hold UPDATE_STEPS:
    with the defaults always the latter), one Adam step (norm clipped to MAX_GRAD_NORM) on the loss
        loss = -mean_t[log pi(a_t|s_t) A_t] - ENTROPY_COEF mean_t H(pi(.|s_t)),  A_t = (D_t - mean D)
        / (std D + 1e-8),  D_t = G_t - V(s_t) RETURN_SCALE,  G_t = r_t + gamma^k G_{t+1}  (G_T: 0 at
        the goal, V(s_T) RETURN_SCALE at a cut; A_t = 0 in a batch without a success),
    t an action held k = ACTION_REPEAT env steps, r_t their rewards' sum. With A_t = G_t, k = 1, no
    entropy, clipping, decay or averaging, and a sum for the mean, it is the article's estimate."""

    def __init__(self, envs, policy_network, value_network, config, device):
        self.envs, self.config, self.device = envs, config, device
        self.policy_network, self.value_network = policy_network, value_network
        # What evaluations score and the checkpoint saves: a running average of the weights (POLICY_AVERAGE)
        self.average_policy = copy.deepcopy(policy_network)
        # gamma^k, k = ACTION_REPEAT: the returns look as far ahead in env steps whatever k is
        self.gamma = config['GAMMA'] ** config['ACTION_REPEAT']
        # Two Adams of its own, pi's and V's (the article passed its Optuna wrapper as the optimizer)
        betas = (config['ADAM_BETA1'], 0.999)
        self.optimizer = optim.Adam(policy_network.parameters(), lr=config['LEARNING_RATE'],
                                    betas=betas, foreach=True)
        self.value_optimizer = optim.Adam(value_network.parameters(),
                                          lr=config['VALUE_LEARNING_RATE'], betas=betas, foreach=True)
        self.continuous = isinstance(envs.action_space, gym.spaces.Box)
        self.rng = np.random.default_rng(config['SEED'])   # draws the training actions
        self.episode = self.env_steps = self.updates = 0   # finished episodes, env steps, updates
        self.validation_episodes, self.history = 0, []     # validation seeds used, evaluations
        self.observations = self.recorders = None          # each env's state and episode so far
        self.pending = []          # finished episodes of the batch being collected

    def train(self, max_episodes, max_env_steps, max_seconds, save_model=True, quiet=False,
              on_evaluation=None, log=None):
        """Collect, update, evaluate, stop: until STOP_RETURN is confirmed or a budget is spent;
        returns the evaluations (the article: the mean training reward). A log row per update; a
        line and a checkpoint with each evaluation (TrainingRun: lines, log, checkpoints, Ctrl-C)."""
        config, interval = self.config, self.config['EVAL_INTERVAL']
        # at the first update past each multiple of EVAL_INTERVAL env steps, whatever the batch size
        next_evaluation = (self.env_steps // interval + 1) * interval
        with TrainingRun(self, max_env_steps, save_model, quiet, log, on_evaluation) as run:
            while True:
                run.stop_if_interrupted()     # Ctrl-C or SIGTERM stops the run here, between updates
                # Collect: run the policy until enough episodes have finished ...
                episodes = self.collect_episodes(config['EPISODES_PER_UPDATE'],
                                                 config['UPDATE_STEPS'], max_env_steps)
                self.episode += len(episodes)
                # ... update it on them (none, once the step budget ran out mid-batch) ...
                with torch_threads(config['THREADS']):
                    stats = self.update_policy(episodes) if episodes else None
                spent = (run.seconds() >= max_seconds or self.episode >= max_episodes   # a budget
                         or self.env_steps >= max_env_steps)
                # ... evaluate it at the first update past each EVAL_INTERVAL, and at the end ...
                result = confirmation = None
                if self.env_steps >= next_evaluation or spent:
                    next_evaluation = (self.env_steps // interval + 1) * interval
                    result = self.validate(pass_mark=run.pass_mark)
                    confirmation = self.confirm(result)    # ... and stop once fresh seeds confirm it
                solved = confirmation is not None and confirmation['mean'] >= config['STOP_RETURN']
                run.after_update(episodes, stats, result, confirmation, solved, spent)
                if solved or spent:
                    return self.history

    def confirm(self, result):
        """The stop rule's check of an evaluation at STOP_RETURN or above: CONFIRM_EPISODES more on
        fresh validation seeds (the best of many noisy evaluations overstates the policy). None: below."""
        stop = self.config['STOP_RETURN']
        if stop is None or result['mean'] < stop:
            return None
        return self.validate(self.config['CONFIRM_EPISODES'], pass_mark=stop)

    def validate(self, n_episodes=None, pass_mark=None):
        """A greedy evaluation on the next n_episodes (EVAL_EPISODES) validation seeds: fresh
        ones each time. With EVAL_GIVE_UP, it ends once its mean can no longer reach pass_mark."""
        n_episodes = n_episodes or self.config['EVAL_EPISODES']
        first_seed = self.config['VALIDATION_SEED'] + self.validation_episodes
        self.validation_episodes += n_episodes
        return evaluate_policy(self.average_policy, self.config['ENV_ID'], n_episodes, first_seed,
                               self.device, pass_mark if self.config['EVAL_GIVE_UP'] else None,
                               vector=self.config['VECTOR_ENV'])

    def collect_episodes(self, n_episodes, max_steps=None, max_env_steps=float('inf')):
        """Steps all envs in lockstep until n_episodes have finished (or fewer holding max_steps env steps)
        and returns them; each env starts anew as its episode ends, and episodes still running go on into
        the next batch (the lag). If max_env_steps runs out first: none, the finished kept in self.pending."""
        if self.observations is None:
            self.start_envs()
        finished = self.pending
        finished_steps = sum(e.env_steps for e in finished)
        while len(finished) < n_episodes and (max_steps is None or finished_steps < max_steps):
            if self.env_steps >= max_env_steps:
                return []
            # REINFORCE: a_t ~ pi(.|s_t), then the env's s_{t+1} and r_t. ADDED: in every env at
            # once, each action held for ACTION_REPEAT env steps (the training envs, in 4.5).
            actions = self.sample_actions(self.observations)
            next_observations, rewards, terminated, truncated, env_steps = self.envs.step(actions)
            self.env_steps += int(env_steps.sum())
            for i, (action, recorder) in enumerate(zip(actions.tolist(), self.recorders)):
                recorder.add(self.observations[i], action, rewards[i], self.updates)
                # REINFORCE: an episode ends at the goal (terminated). ADDED: or at the training
                # time limit (truncated), which the article ignored.
                if terminated[i] or truncated[i]:
                    final_observation = next_observations[i].copy()   # s_T; the row gets s_0 below
                    finished.append(Episode(**recorder.finish(int(env_steps[i])),
                                            terminated=bool(terminated[i]),
                                            final_observation=final_observation))
                    finished_steps += finished[-1].env_steps
                    self.recorders[i] = self.new_recorder()
                    self.policy_network.forget(i)   # a recurrent policy's memory of env i
                    next_observations[i] = self.envs.reset_one(i)
            self.observations = next_observations
        self.pending = []
        return finished

    def start_envs(self):
        seed = self.config['SEED']
        self.observations = self.envs.reset([seed * 1000 + i for i in range(len(self.envs))])
        self.recorders = [self.new_recorder() for _ in range(len(self.envs))]
        self.policy_network.start(len(self.envs))

    def new_recorder(self):
        return EpisodeRecorder(self.envs.observation_space, self.continuous,
                               self.config['ACTION_REPEAT'])

    @torch.inference_mode()   # no autograd bookkeeping: cheaper than no_grad on a batch of a few
    def sample_actions(self, observations):
        """a_t ~ pi(.|s_t) for every env at once: one forward pass for all of them."""
        return self.policy_network.sample(torch.from_numpy(observations).to(self.device), self.rng)

    def update_policy(self, episodes):
        """One gradient step of the policy, and VALUE_UPDATES of the baseline, on a batch of episodes."""
        config = self.config
        # REINFORCE: the batch end to end, G_t for every step (3.2). ADDED: G_T = V(s_T) * RETURN_SCALE at a cut
        observations = torch.from_numpy(np.concatenate([e.observations for e in episodes]))
        actions = torch.from_numpy(np.concatenate([e.actions for e in episodes]))
        ends = final_values(episodes, self.value_network, config, self.device)      # G_T
        returns = torch.from_numpy(np.concatenate([compute_discounted_rewards(
            e.rewards.tolist(), self.gamma, end) for e, end in zip(episodes, ends)]))
        observations, actions, returns = (x.to(self.device) for x in (observations, actions, returns))
        self.optimizer.zero_grad()
        # ADDED: the baseline b(s_t) (and V's fit to these G_t), then A_t = G_t - b(s_t), standardised
        lengths = [len(e.rewards) for e in episodes]
        baseline, value_loss = self.fit_baseline(observations, returns, lengths)
        advantages = compute_advantages(returns, baseline, config['NORMALIZE_ADVANTAGES'])
        if config['SUCCESS_GUARD'] and not any(e.terminated for e in episodes):
            # ADDED: every episode was cut before the goal: the returns differ only by noise, which
            # standardising would blow up. A_t = 0: pi's step follows the entropy bonus (and Adam's
            # momentum) toward uniform actions, whose random walk reaches the goal; V still learns.
            advantages = torch.zeros_like(advantages)
        if config['MAX_LAG'] is not None:     # ADDED: learn only from recent steps (MAX_LAG)
            advantages = advantages * recent_steps(episodes, self.updates, config['MAX_LAG']).to(self.device)
        # REINFORCE: the loss -mean_t log pi(a_t|s_t) A_t and its gradient. ADDED: the entropy
        # bonus; chunks of steps whose gradients add up to the batch's (the article kept every
        # step's graph alive until the end: memory grew with episode length).
        entropy, loss = 0.0, 0.0
        for chunk, chunk_lengths, weight in chunks(lengths, self.device):
            policy_loss, chunk_entropy = reinforce_loss(self.policy_network, observations[chunk],
                                                        actions[chunk], advantages[chunk],
                                                        config['ENTROPY_COEF'], chunk_lengths)
            (policy_loss * weight).backward()
            entropy += chunk_entropy.item() * weight
            loss += policy_loss.item() * weight
        # REINFORCE: theta <- theta - lr * Adam(grad loss), a step up the estimated gradient.
        # ADDED: lr = LEARNING_RATE * max(2^(-env steps / LR_HALF_LIFE), LR_FLOOR): big late steps undo a policy
        if config['LR_HALF_LIFE'] is not None:
            decay = max(0.5 ** (self.env_steps / config['LR_HALF_LIFE']), config['LR_FLOOR'])
            self.optimizer.param_groups[0]['lr'] = config['LEARNING_RATE'] * decay
        errors.check_finite('policy loss', loss, self.env_steps)
        if config['MAX_GRAD_NORM'] is not None:   # ADDED: a step no longer than MAX_GRAD_NORM
            nn.utils.clip_grad_norm_(self.policy_network.parameters(), config['MAX_GRAD_NORM'])
        self.optimizer.step()
        average_into(self.average_policy, self.policy_network, config['POLICY_AVERAGE'])   # ADDED
        lag = np.mean([self.updates - e.sampled_by[0] for e in episodes])   # updates since each began
        self.updates += 1
        return {'entropy': entropy, 'lag': lag, 'value_loss': value_loss,
                'explained_variance': training_log.explained_variance(returns, baseline, config['BASELINE'])}

    def fit_baseline(self, observations, returns, lengths):
        """b(s_t) = V(s_t) * RETURN_SCALE (zero without a baseline) from V before this batch; then
        VALUE_UPDATES Adam steps on mean_t (V(s_t) - G_t / RETURN_SCALE)^2. Returns b, the loss."""
        baseline, losses = torch.zeros_like(returns), []
        for _ in range(self.config['VALUE_UPDATES'] if self.config['BASELINE'] else 0):
            self.value_optimizer.zero_grad()
            losses.append(0.0)
            for chunk, _, weight in chunks(lengths, self.device):
                value = self.value_network(observations[chunk])
                value_loss = ((value - returns[chunk] / self.config['RETURN_SCALE']) ** 2).mean()
                errors.check_finite('value loss', value_loss.item(), self.env_steps)
                (value_loss * weight).backward()
                losses[-1] += value_loss.item() * weight
                if len(losses) == 1:        # the first pass: V as it was before this batch
                    baseline[chunk] = value.detach() * self.config['RETURN_SCALE']
            self.value_optimizer.step()
        return baseline, losses[0] if losses else float('nan')

    def save_checkpoint(self, path):
        """The whole state of the run, written whole (plumbing/checkpoints.py)."""
        checkpoints.save(self, path, network_args=policy_args(self.config, self.envs)[1])

    def load_checkpoint(self, path):
        """RESUME=True: the run saved at path, to go on exactly; the flags not as it was trained."""
        return checkpoints.load(self, path, Episode)


# %% Evaluation and the video: the standard env (200-step limit, its own reward), greedy held actions


@torch.inference_mode()
def greedy_actions(policy_network, observations, device):
    """The mode of pi(.|s): the most probable action, or the Gaussian's mean."""
    states = torch.as_tensor(observations, dtype=torch.float32, device=device)
    return policy_network.greedy(states).cpu().numpy()


def evaluate_policy(policy_network, env_id, n_episodes, first_seed, device='cpu', pass_mark=None,
                    progress=None, vector=False):
    """Greedy returns of n_episodes episodes of the standard env (its 200-step limit, its reward),
    each action held as in training, on seeds first_seed, first_seed + 1, ..., side by side
    (vector=True: the vector env, the same numbers). With a pass_mark, it gives up once the mean
    can no longer reach it: every reward of MountainCar-v0 is -1, so a return so far bounds the
    final one. progress: counts the steps."""
    envs = make_envs(n_episodes, make_env, env_id, policy_network.frames, policy_network.action_repeat, vector)
    observations = envs.reset(range(first_seed, first_seed + n_episodes))
    returns = np.zeros(n_episodes)
    reached_goal = np.zeros(n_episodes, dtype=bool)
    running = np.arange(n_episodes)     # the envs whose episode has not ended
    policy_network.start(n_episodes)
    while running.size and (pass_mark is None or returns.mean() >= pass_mark):
        # every env's row, so that a recurrent policy's memory rows stay those of its envs
        actions = greedy_actions(policy_network, observations, device)
        observations[running], rewards, terminated, truncated, _ = envs.step(actions[running], running)
        returns[running] += rewards
        ended = terminated | truncated
        reached_goal[running[ended]] = terminated[ended]
        running = running[~ended]
        if progress is not None:
            progress.update(progress.done + policy_network.action_repeat)
    envs.close()
    # complete=False: given up, and 'mean' is an upper bound of what the full evaluation scores
    return {'mean': float(returns.mean()), 'std': float(returns.std()),
            'success': float(reached_goal.mean()), 'returns': returns.tolist(),
            'first_seed': first_seed, 'complete': not running.size}


def load_policy(path):
    """The policy network saved at path (whichever class was trained), in eval mode, on the CPU;
    it takes raw observations."""
    return checkpoints.policy_from(checkpoints.read(path), path, POLICY_CLASSES)


def record_video(policy_network, env_id, path, seed, device='cpu'):
    """Writes one greedy episode, a frame per env step, as an mp4 (or a GIF) with imageio; returns
    its number of frames. The article's VideoRecorder, which filmed training, is gone from
    Gymnasium 1.x; here the trained policy is filmed from gymnasium's rgb_array frames."""
    env = make_env(env_id, policy_network.frames, policy_network.action_repeat, render_mode='rgb_array')
    frames = []                                  # every env step's frame, not each action's:
    wrapper(env, ActionRepeat).film = frames     # the hold appends each env step's, play_greedy the first
    progress.play_greedy(policy_network, env, seed, device, film=frames)
    env.close()
    files.write_video(path, frames, fps=env.metadata.get('render_fps', 30))
    return len(frames)


# %% 4.4 Optimizing hyperparameters with Optuna


class Optimizer:
    """4.4: the article's Optuna wrapper (not a torch optimizer: REINFORCE builds its own Adam).
    The article reused one network for every trial and kept its study in memory; here every trial
    trains fresh networks, and the study lives in STORAGE, shared by any number of workers. A trial
    scores (the article: the mean training reward) the env steps until the averaged policy scores
    -110 on fixed validation starts and holds it (the next 5 checks, or every check to a confirmed
    stop, -110 too), mean of FINETUNE_SEEDS seeds, if all reach STOP_RETURN."""

    # (low, high): drawn on a log scale; a list: the values to try. Every default lies inside.
    SEARCH_SPACE = {
        'LEARNING_RATE': (3e-4, 1e-2),         # above 1e-2 the policy diverges
        'GAMMA': (0.99, 0.999),                # the article's 0.99 sees ~1/(1-gamma) = 100 steps ahead
        'VALUE_LEARNING_RATE': (3e-4, 3e-2), 'ENTROPY_COEF': (1e-3, 5e-2), 'POLICY_AVERAGE': (0.01, 1.0),
        'NUM_ENVS': [1, 2, 4, 8, 16], 'EPISODES_PER_UPDATE': [1, 2, 4, 8],
        'UPDATE_STEPS': [128, 256, 512, 1024, 2048], 'TRAIN_TIME_LIMIT': [1000, 2000, 5000, 10000],
        'ACTION_REPEAT': [2, 4, 8], 'VALUE_UPDATES': [1, 2, 4, 8], 'ADAM_BETA1': [0.5, 0.7, 0.9],
        'HIDDEN_DIM': [32, 64, 128, 256], 'MAX_GRAD_NORM': [None, 0.5, 2.0],
        'LR_HALF_LIFE': [None, 100_000, 200_000, 400_000, 800_000],
    }
    CHECK_EVERY = 10_000      # env steps between two checks of a trial on the fixed starts

    def __init__(self, config, device):
        self.config, self.device = config, device

    def suggest_flags(self, trial):
        """The tuned flags' values for this trial (suggest_float: the article's log-uniform and
        uniform suggest calls are deprecated)."""
        return {name: trial.suggest_categorical(name, space) if isinstance(space, list)
                else trial.suggest_float(name, *space, log=True)
                for name, space in self.SEARCH_SPACE.items()}

    def objective(self, trial):
        # The sampler's random draws depend on SEED and the trial's number only: workers started
        # together draw different flags, and a study with one worker is the same on every rerun.
        trial.study.sampler = optuna.samplers.TPESampler(seed=self.config['SEED'] * 100_000 + trial.number)
        studies.refuse_past_the_budget(trial, self.config['FINETUNE_TRIALS'])
        # Each seed trains until its stop rule confirms STOP_RETURN or FINETUNE_STEPS are spent
        # (the article: 100 episodes, which shrink from thousands of steps to ~110).
        config = {**self.config, **self.suggest_flags(trial), 'EVAL_INTERVAL': self.CHECK_EVERY}
        seeds = []
        for k in range(config['FINETUNE_SEEDS']):
            trainer = build_trainer({**config, 'SEED': config['FINETUNE_SEED'] + k}, self.device)
            race = studies.HeldCrossing(trial, k, config, lambda: self.score(trainer.average_policy))
            with studies.noting_divergence(trial), contextlib.closing(trainer.envs):
                trainer.train(config['TRAINING_EPISODES'], config['FINETUNE_STEPS'],
                              config['MAX_TRAIN_SECONDS'], save_model=False, quiet=True,
                              on_evaluation=race.on_evaluation)
            seeds.append(race.result(trainer))    # its env steps to a held -110, how its run ended
        return studies.record_seeds(trial, seeds, config)     # the mean of the seeds' env steps

    def score(self, policy):
        """The greedy mean return on the study's fixed validation starts, in full."""
        first_seed, n_episodes = studies.fixed_starts(self.config)
        return evaluate_policy(policy, self.config['ENV_ID'], n_episodes, first_seed, self.device,
                               vector=self.config['VECTOR_ENV'])['mean']

    def optimize(self, n_trials=100, save_params=True):
        """Runs trials until the study holds n_trials (this worker's and every other's), then
        saves the best flags to PARAMS_PATH and the study's plots, and returns the flags."""
        config = self.config
        optuna.logging.set_verbosity(optuna.logging.ERROR)   # run_until_full prints a line a trial
        # STORAGE's study, shared; a median pruner stops a trial below the others at the same step
        study = studies.open_study(config, studies.make_pruner(), self.SEARCH_SPACE)
        studies.run_until_full(study, self.objective, n_trials, config)    # every worker's trials count
        best = studies.best_completed_trial(study, config)     # the article: study.best_params
        if save_params:
            files.save_params_file(config['PARAMS_PATH'], best.params)
            print(f"Saved its flags to {config['PARAMS_PATH']}")
            studies.save_study_plots(study, config)
        return dict(best.params)


def choose_hyperparameters(config, tuned_params=None):
    """The config of the training run: the tuned flags of the study just run or of PARAMS_PATH
    (LOAD_PARAMS=True) in place of the flags' own values, or the flags as they are. (These were
    the branches of the article's optimize(), which loaded the params only when TRAIN=False.)"""
    if tuned_params is not None:
        params, source = tuned_params, 'the study just run'
    elif config['LOAD_PARAMS']:
        params, source = load_params(config['PARAMS_PATH'], config), config['PARAMS_PATH']
    else:
        print(f"Training with lr={config['LEARNING_RATE']:.3g}, gamma={config['GAMMA']:.5g} (from the flags)")
        return config
    print(f"Training with the tuned flags from {source}: {command_line.format_flags(params)}")
    return config.updated(params, source)


def load_params(path, config):
    """The tuned flags in the params file at path, checked as flags are (plumbing/files.py)."""
    return files.load_params(path, config, check_flags, Optimizer.SEARCH_SPACE)


# %% 4.5 Running the training process: the device, the env, the networks, the trainer


def make_env(env_id, frames=False, action_repeat=1, **kwargs):
    """One env (the article: gym.make('MountainCar-v0', render_mode=RENDER_MODE)), each action held
    for action_repeat env steps (ADDED, ACTION_REPEAT: ActionRepeat sums their rewards into r_t; the
    article acted every env step). frames=True: it observes its own rendered frames (POLICY='cnn');
    a Gaussian's actions are clipped to the action space (plumbing/envs.py). kwargs: gym.make's."""
    return observed(ActionRepeat(gym_make(env_id, frames, **kwargs), action_repeat), frames)


def make_training_envs(config):
    """NUM_ENVS envs of ENV_ID (the article: env = gym.make('MountainCar-v0')). TRAIN_TIME_LIMIT
    replaces the 200-step limit in training only: in 200 steps a random policy almost never
    reaches the flag, so every return is -200. The env checker stays on in evaluations only.
    VECTOR_ENV=True steps MountainCarVector (plumbing/envs.py): gymnasium's own equations for each
    car, v <- clip(v + (a-1) force - cos(3p) gravity), p <- clip(p + v), v <- 0 at the left wall
    (car_step_one), held for ACTION_REPEAT steps as ActionRepeat holds an action: gymnasium's
    numbers to the bit, without its wrappers' Python calls (tests/test_envs.py; benchmarks/README.md)."""
    limit = config['TRAIN_TIME_LIMIT']
    return make_envs(config['NUM_ENVS'], make_env, config['ENV_ID'], frames=config['POLICY'] == 'cnn',
                     action_repeat=config['ACTION_REPEAT'], vector=config['VECTOR_ENV'],
                     max_episode_steps=-1 if limit is None else limit, disable_env_checker=True)


def policy_args(config, env):
    """The policy network's class and the arguments that build it again from a checkpoint (the
    observation bounds of the scaler are in its weights). env: an env, or the training envs."""
    args = {'action_dim': action_dim(env.action_space), 'hidden_dim': config['HIDDEN_DIM']}
    if config['POLICY'] == 'cnn':
        return CNNPolicyNetwork, {'frame_shape': env.observation_space.shape, **args}
    args = {'state_dim': env.observation_space.shape[0], **args,
            'hide_velocity': config['HIDE_VELOCITY']}
    if isinstance(env.action_space, gym.spaces.Box):
        return ContinuousPolicyNetwork, {**args, 'init_std': config['INIT_STD']}
    return (RNNPolicyNetwork if config['POLICY'] == 'lstm' else PolicyNetwork), args


def build_networks(config, env, device):
    """The policy network (the article: PolicyNetwork(state_dim, action_dim, device=device)) and
    the value network of its baseline, on device."""
    cls, args = policy_args(config, env)
    if cls is CNNPolicyNetwork:
        policy = cls(**args)
        value = CNNValueNetwork(args['frame_shape'], config['HIDDEN_DIM'])
    else:
        bounds = ((env.observation_space.low, env.observation_space.high) if config['SCALE_OBS']
                  else (None, None))
        policy = cls(**args, obs_low=bounds[0], obs_high=bounds[1])
        # The baseline sees the whole state even with HIDE_VELOCITY: any b(s_t) that does not
        # depend on a_t leaves the gradient unbiased, and it is used in training only, never to act.
        value = ValueNetwork(args['state_dim'], config['HIDDEN_DIM'], *bounds)
    policy.action_repeat, policy.env_id = config['ACTION_REPEAT'], config['ENV_ID']
    return policy.to(device), value.to(device)


def build_trainer(config, device):
    """The REINFORCE trainer of a run (the article: REINFORCE(env, policy_network, ...)), on
    fresh envs and networks, seeded by SEED."""
    random.seed(config['SEED'])     # python's, numpy's and torch's generators; the actions' and
    np.random.seed(config['SEED'])  # the envs' are seeded where they are made
    torch.manual_seed(config['SEED'])
    torch.set_num_threads(1)        # one thread outside updates (plumbing/cpu.py): it changes the run
    envs = make_training_envs(config)
    policy, value = build_networks(config, envs, device)
    return REINFORCE(envs, policy, value, config, device)


def run(config):
    """Does what the flags ask (config: from parse_flags); returns a summary (for benchmarks)."""
    for line in command_line.flag_origin_lines(config, default_config()):
        print(line)
    device, why = choose_device(config['DEVICE'], config['POLICY'])
    print(f"Device: {device} ({why})")
    preflight.check_before_any_work(config, load_params, build_networks, make_env, build_trainer)
    tuned = None
    if config['FINETUNE']:
        tuned = Optimizer(config, device).optimize(config['FINETUNE_TRIALS'])
        if not config['TRAIN']:
            print(f"TRAIN=False: tuning only. Train with the tuned values: "
                  f"python main.py LOAD_PARAMS=True PARAMS_PATH={config['PARAMS_PATH']}")
            return {'config': command_line.plain_config(config), 'tuned': tuned}
    summary = {'config': command_line.plain_config(config)}
    if config['TRAIN']:       # no second run may write this run's checkpoint, log or curve
        with files.held_for_writing(preflight.training_files(config)):
            config = choose_hyperparameters(config, tuned)
            policy = train_policy(config, device, summary)
    else:
        policy = load_policy(config['MODEL_PATH']).to(device)
        print(progress.loaded_line(config, policy))
        config = config.updated({'ENV_ID': policy.env_id}, config['MODEL_PATH'])   # trained on it
    evaluate_and_film(policy, config, device, summary)
    return summary


def train_policy(config, device, summary):
    """A REINFORCE run (or the rest of one, RESUME=True); returns the policy it trained."""
    trainer = build_trainer(config, device)
    if config['RESUME']:
        changed = trainer.load_checkpoint(config['MODEL_PATH'])     # the flags not as it was trained
        print(progress.resuming_line(config['MODEL_PATH'], trainer, changed))
    print(progress.training_line(config))
    started, steps_before = time.perf_counter(), trainer.env_steps
    with training_log.open_training_log(config, trainer.env_steps if config['RESUME'] else None) as log:
        summary['history'] = trainer.train(config['TRAINING_EPISODES'], config['MAX_ENV_STEPS'],
                                           config['MAX_TRAIN_SECONDS'], config['SAVE_MODEL'], log=log)
    summary.update(train_seconds=time.perf_counter() - started, env_steps=trainer.env_steps,
                   env_steps_this_run=trainer.env_steps - steps_before)
    trainer.envs.close()
    if config['SAVE_MODEL']:
        print(f"Saved model to {config['MODEL_PATH']}")
    if config['PICTURE_PATH'] is not None:     # what the car learned, over the states
        print(policy_picture.draw_after_training(trainer, config, make_env, device))
    return trainer.average_policy.eval()


def evaluate_and_film(policy, config, device, summary):
    """The final evaluation on the test seeds, its verdict, the video, and the summary."""
    # a bar over the episodes' steps on a terminal: 100 episodes of a CNN render 20,000 frames
    with progress.Progress(gym.spec(config['ENV_ID']).max_episode_steps, 0, quiet=False) as bar:
        result = evaluate_policy(policy, config['ENV_ID'], config['EVAL_EPISODES'],
                                 config['TEST_SEED'], device, progress=bar)
    summary['evaluation'] = result
    threshold = reward_threshold(config['ENV_ID'])
    print(progress.verdict_line(result, config, threshold))
    if config['RENDER_MODE'] == 'human':
        window = make_env(config['ENV_ID'], action_repeat=policy.action_repeat, render_mode='human')
        progress.show_episodes(policy, window, 3, config['TEST_SEED'], device)
    if config['SAVE_VIDEO']:
        frames = record_video(policy, config['ENV_ID'], config['VIDEO_PATH'], config['TEST_SEED'], device)
        summary['video_frames'] = frames
        print(f"Saved video of one greedy episode ({frames} frames) to {config['VIDEO_PATH']}")
    written = [config[flag] for flag in preflight.written_flags(config)]
    progress.print_summary(config, default_config(), summary, written, type(policy).__name__, threshold)


def default_config():
    """The flags as the lines at the top of this file set them (in a notebook: its cells)."""
    return {name: globals()[name] for name in FLAGS}


def check_flags(config):
    """Refuses flag values that would fail later (plumbing/command_line.py), before any work."""
    command_line.check_config(config, Optimizer.SEARCH_SPACE)


def parse_flags(argv):
    """The Config of a run: the flags above, then the variant's values (VARIANTS), then the
    NAME=value arguments of the command line; checked."""
    return command_line.parse_flags(argv, default_config(), VARIANTS, check_flags)


def main(argv=None):
    """`python main.py NAME=value ...` (argv None: sys.argv's, none in a notebook): the status."""
    argv = command_line.script_arguments(globals().get('__file__')) if argv is None else argv
    if any(a in ('-h', '--help', 'help') for a in argv):
        print(command_line.help_text(__file__, default_config(), VARIANTS))
        return 0
    with progress.sigterm_interrupts():   # SIGTERM (docker stop, timeout) stops it as Ctrl-C does
        return errors.exit_status(lambda: run(parse_flags(argv)))   # 0; 2, 3 errors; 130, 143 signals


# %% Run: what `python main.py` does (in a notebook: with the flags as its cells set them)
if __name__ == "__main__":
    status = main()
    if command_line.ran_as_script(globals().get('__file__')):    # a notebook's kernel goes on running
        errors.exit_process(status)
