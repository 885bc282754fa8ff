"""REINFORCE on MountainCar-v0: a working reproduction of the article
"Policy Gradient Methods in Reinforcement Learning" (PyTorch, Gymnasium, Optuna, imageio).

Run:   python main.py                      (train, evaluate, save model/model.pth and a video)
       python main.py --help               (every flag, its default and what it does)
       python main.py TRAIN=False          (load model/model.pth and evaluate it)
       python main.py FINETUNE=True        (run or join the Optuna study, then train with its best)

With the default flags a laptop CPU teaches the car to cross the mountain by the Gym criterion
(a greedy mean return >= -110 on the standard 200-step env) in a few seconds, and a run
stops once a stricter mark is confirmed, in about a quarter of a minute. The file follows
the article's sections in order; every place where it departs from the article's code says why,
and README.md lists them all.
"""

import array
import contextlib
import copy
import csv
import io
import json
import os
import pickle
import random
import re
import shutil
import signal
import sys
import threading
import time
import warnings
from dataclasses import dataclass

import gymnasium as gym
import numpy as np
import optuna
import optuna.storages.journal
import torch
import torch.nn as nn
import torch.optim as optim
from optuna.trial import TrialState
from torch.distributions import Categorical, Independent, Normal


# ==========================================================================================
# 4.1 Setting up the environment and hyperparameters: the flags
# Edit them here, or override any of them for one run:  python main.py NAME=value ...
# ==========================================================================================

# The article's flags. Where a default differs from the article's: SAVE_VIDEO (article: False)
# so that a run shows its car; RENDER_MODE (article: 'rgb_array', which showed nothing); the
# episodes are a cap (article: 1,000, the length of a run; ours stops at STOP_RETURN); 40 trials
# (article: 100) of 2 x 500k env steps each, about 2 minutes with two workers here;
# GAMMA (article: 0.99, which sees ~100 steps ahead, while early episodes last thousands) and
# LEARNING_RATE (article: 1e-3) are the Optuna study's.
TRAIN = True                  # True: train a policy; False: load MODEL_PATH and evaluate it
FINETUNE = False              # True: run (or join) the Optuna study (4.4) first, save PARAMS_PATH
SAVE_MODEL = True             # True: write the checkpoint to MODEL_PATH during and after training
SAVE_VIDEO = True             # True: record one greedy episode of the trained car to VIDEO_PATH
RENDER_MODE = None            # None: no window; 'human': show greedy episodes in a window
TRAINING_EPISODES = 100_000   # most training episodes in a run (the run usually stops sooner)
FINETUNE_TRIALS = 40          # trials of the study, counted across all its workers
GAMMA = 0.998                 # discount factor gamma in G_t = r_t + gamma * G_{t+1}
LEARNING_RATE = 1.06e-3       # Adam learning rate of the policy network

# What a real run needs. Paths are relative to the working directory, as for any command-line
# tool (the article's were relative to main.py's folder, and its params file model/params.pkl).
SEED = 0                      # seeds python, numpy, torch, the action sampler and the training envs
DEVICE = 'auto'               # 'auto' (cpu; for POLICY='cnn', cuda if any), 'cpu', 'cuda', 'mps'
THREADS = 2                   # CPU threads of PyTorch in an update (a run depends on it, as on SEED)
VECTOR_ENV = True             # True: MountainCar-v0's cars as numpy arrays, all at once (same numbers)
ENV_ID = 'MountainCar-v0'     # the Gymnasium environment
MODEL_PATH = 'model/model.pth'  # checkpoint written by training, read by TRAIN=False and RESUME
PARAMS_PATH = 'params.pkl'    # tuned hyperparameters: written by FINETUNE, read by LOAD_PARAMS
VIDEO_PATH = 'model/video.mp4'  # where SAVE_VIDEO writes the mp4 (a path ending in .gif: a GIF)
LOG_PATH = 'model/training_log.csv'  # a row per update (returns, entropy, baseline fit); None: none
CURVE_PATH = 'model/learning_curve.png'  # the learning curve, drawn from the log; None: none
LOAD_PARAMS = False           # True: train with the tuned flags in PARAMS_PATH
RESUME = False                # True: continue training from the checkpoint at MODEL_PATH
EVAL_EPISODES = 100           # greedy episodes in each evaluation, on seeds never trained on

# Budgets: training stops at whichever comes first
MAX_ENV_STEPS = 20_000_000    # most environment steps of training
MAX_TRAIN_SECONDS = 540.0     # most seconds of training, checked after each update (< 10 min)
# The stop: the best there is over the held-out starts, each action held for 8 steps, is about
# -98.6 (benchmarks/optimum.py); a confirmed -100 ends within a step or two of it (README).
STOP_RETURN = -100.0          # stop once an evaluation averages at least this; None: never
CONFIRM_EPISODES = 1000       # greedy episodes, on fresh seeds, that must confirm STOP_RETURN
EVAL_INTERVAL = 50_000        # evaluate (and print a line) every this many env steps
EVAL_GIVE_UP = True           # True: an evaluation ends once it can no longer pass (same verdict)

# What makes REINFORCE work on MountainCar (each is measured in README.md). The values of the
# flags that the Optuna study tunes (Optimizer.SEARCH_SPACE) are its best trial's, rounded.
TRAIN_TIME_LIMIT = 5_000      # steps before a training episode is cut off; None: never (article)
ACTION_REPEAT = 8             # each action is held for this many env steps; 1: a new one every step
BOOTSTRAP_CUT = True          # True: a cut episode's return ends with V(s_T) of the cut; False: 0
NUM_ENVS = 8                  # environments stepped side by side, one batched forward pass
EPISODES_PER_UPDATE = 4       # update once this many episodes have finished (the article: 1) ...
UPDATE_STEPS = 512            # ... or once the finished ones hold this many env steps; None: no cap
MAX_LAG = None                # learn only from steps sampled <= this many updates ago; None: all
BASELINE = True               # True: subtract a learned value baseline V(s) from the return
VALUE_LEARNING_RATE = 9.82e-4  # Adam learning rate of the value network
RETURN_SCALE = 100.0          # the value network predicts G / RETURN_SCALE (keeps it near 1)
NORMALIZE_ADVANTAGES = True   # True: scale the advantages of a batch to mean 0, std 1
ENTROPY_COEF = 0.0483         # weight of the entropy bonus that keeps the policy exploring
POLICY_AVERAGE = 0.0821       # evaluate and save avg <- avg + this * (theta - avg); 1: theta itself
SUCCESS_GUARD = True          # True: a batch where no episode reached the goal trains only H(pi)
SCALE_OBS = True              # True: the network maps position and velocity to [-1, 1]
HIDDEN_DIM = 128              # units in each hidden layer (the article: 128)
POLICY = 'mlp'                # 'mlp': feed-forward; 'lstm': recurrent (3.1.1), for HIDE_VELOCITY
HIDE_VELOCITY = False         # True: the networks see the position only (a partially observed task)
INIT_STD = 1.0                # Gaussian policy (continuous actions): sigma before training

# The Optuna study (FINETUNE=True)
STORAGE = 'model/study.log'   # a path ending in .log: a journal file; or postgresql://user:pw@host/db
STUDY_NAME = 'reinforce'      # the study's name in STORAGE (a rerun continues it)
FINETUNE_STEPS = 500_000      # env steps of training for each seed of a trial (all of them run)
FINETUNE_SEEDS = 2            # training seeds per trial; its score is the mean over them
FINETUNE_SEED = 100           # the trials' first training seed (apart from the SEED=0..4 we compare on)
HEARTBEAT_SECONDS = 120.0     # a running trial silent this long lost its worker: run it again

# Seeds of the evaluation episodes: far from the training seeds (SEED * 1000 + env index)
VALIDATION_SEED = 1_000_000   # periodic evaluations during training and Optuna's objective
TEST_SEED = 2_000_000         # the final evaluation of a run

# Every name above in capitals is a flag: `python main.py NAME=value` overrides it for one run,
# and `python main.py --help` lists it with the comment on its line. Nothing below is a flag.
FLAGS = [name for name in globals() if name.isupper()]

# The flags above are for the feed-forward policy on MountainCar-v0. For another ENV_ID or POLICY
# these replace them, unless given on the command line. Each variant keeps the flags it was
# measured with: the first Optuna study's (FIRST_STUDY below; the second study tuned the
# feed-forward policy's flags above), changed where its entry says. MountainCarContinuous-v0
# (the Gaussian policy): its rewards are not all -1, so an evaluation cannot give up early; its
# best policies score ~94, so stop at 93 (threshold 90); it was measured choosing an action
# every step and confirming on 500 episodes, and keeps both. POLICY='cnn': each of its steps
# renders a frame (~2.3 ms), so it trains for 20 minutes and evaluates on fewer episodes; at the
# MLP's learning rates it collapsed onto one action within minutes; with these and each action
# held for 4 steps, it solved the task from the frames within 20 minutes on 2 seeds of 2
# (README: the CNN). POLICY='lstm': the same collapse; with these (smaller steps, a bigger
# entropy bonus, twice the episodes an update) and each action held for 4 steps it solved the
# task with the velocity hidden on 7 seeds of 7, in 37 s to 5 minutes (README: the LSTM). Both
# keep the stop rule they were first measured with (-105, confirmed on 500 episodes).
FIRST_STUDY = {'GAMMA': 0.9964, 'LEARNING_RATE': 1.26e-3, 'VALUE_LEARNING_RATE': 1.15e-3,
               'ENTROPY_COEF': 0.0074, 'POLICY_AVERAGE': 0.61, 'NUM_ENVS': 4,
               'EPISODES_PER_UPDATE': 8, 'UPDATE_STEPS': 1024, 'TRAIN_TIME_LIMIT': 10_000,
               'ACTION_REPEAT': 4}
EARLIER_STOP_RULE = {'STOP_RETURN': -105.0, 'CONFIRM_EPISODES': 500}
VARIANT_DEFAULTS = {
    ('ENV_ID', 'MountainCarContinuous-v0'): {**FIRST_STUDY, 'ACTION_REPEAT': 1,
                                             'CONFIRM_EPISODES': 500, 'STOP_RETURN': 93.0,
                                             'EVAL_GIVE_UP': False},
    ('POLICY', 'lstm'): {**FIRST_STUDY, **EARLIER_STOP_RULE, 'MAX_TRAIN_SECONDS': 1200.0,
                         'LEARNING_RATE': 6e-4, 'ENTROPY_COEF': 0.02, 'EPISODES_PER_UPDATE': 16,
                         'UPDATE_STEPS': 4096},
    ('POLICY', 'cnn'): {**FIRST_STUDY, **EARLIER_STOP_RULE, 'MAX_TRAIN_SECONDS': 1200.0,
                        'EVAL_EPISODES': 20, 'LEARNING_RATE': 2.5e-4,
                        'VALUE_LEARNING_RATE': 2.5e-4},
}
ENV_IDS = ('MountainCar-v0', 'MountainCarContinuous-v0')

# Seeds VALIDATION_SEED, VALIDATION_SEED + 1, ... up to this many: a run's evaluations draw
# fresh ones each time (a 20M-step run uses under 100,000), and no other range may start in it.
VALIDATION_SEEDS = 1_000_000

# Flags whose default is None, with the type of the value they take otherwise
OPTIONAL_FLAGS = {'RENDER_MODE': str, 'TRAIN_TIME_LIMIT': int, 'STOP_RETURN': float,
                  'UPDATE_STEPS': int, 'MAX_LAG': int, 'LOG_PATH': str, 'CURVE_PATH': str}
RENDER_MODES = (None, 'human')
POLICIES = ('mlp', 'lstm', 'cnn')
DEVICES = ('auto', 'cpu', 'cuda', 'mps')
# POLICY='cnn' sees this many of the env's last rendered frames, stacked.
FRAME_STACK = 2
# Steps per forward/backward pass in an update: bounds the memory an update needs.
UPDATE_CHUNK = 4096


# ==========================================================================================
# 3.1 / 4.2 The policy network, and the value network that serves as its baseline
# ==========================================================================================


def init_weights(m):
    """3.1.3: Xavier (Glorot) uniform weights and zero biases for every linear layer."""
    if isinstance(m, nn.Linear):
        nn.init.xavier_uniform_(m.weight)
        nn.init.constant_(m.bias, 0)


class ObservationScaler(nn.Module):
    """Maps each observation feature from [low, high] to [-1, 1].

    Position spans 1.8 but velocity only 0.14: unscaled, the network barely sees velocity, the
    feature that decides which way to push. The bounds are buffers, so they are saved in the
    state_dict and a loaded model takes raw observations.
    """

    def __init__(self, low, high, hide_velocity=False):
        super().__init__()
        self.register_buffer('center', torch.as_tensor((high + low) / 2, dtype=torch.float32))
        self.register_buffer('half_range', torch.as_tensor((high - low) / 2, dtype=torch.float32))
        # HIDE_VELOCITY zeroes MountainCar's second feature, the velocity (as Stable-Baselines3's
        # "NoVel" envs do); the checkpoint records the flag, so a loaded model sees the same.
        keep = torch.ones(len(low))
        keep[1:] = 0.0 if hide_velocity else 1.0
        self.register_buffer('keep', keep, persistent=False)

    def forward(self, x):
        return (x - self.center) / self.half_range * self.keep


def make_scaler(state_dim, obs_low=None, obs_high=None, hide_velocity=False):
    """The scaler for the given bounds; with no bounds, one that leaves observations as they are."""
    if obs_low is None:
        obs_low, obs_high = -np.ones(state_dim), np.ones(state_dim)
    return ObservationScaler(np.asarray(obs_low), np.asarray(obs_high), hide_velocity)


class Policy(nn.Module):
    """What REINFORCE and the evaluation ask of a policy network, besides distribution() and
    sample(): start(n) before stepping n envs, forget(i) when env i starts a new episode, and
    greedy(states). A feed-forward policy remembers nothing, so the first two do nothing.
    frames: whether it sees the env's rendered frames rather than its state. action_repeat: the
    env steps it holds each action for (ACTION_REPEAT), in training and in every evaluation."""
    frames = False
    action_repeat = 1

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
        self.scale = make_scaler(state_dim, obs_low, obs_high, hide_velocity)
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
        # pi(a|s) = softmax(f(s; theta))_a
        return torch.softmax(self.logits(x), dim=-1)

    # Every policy network has the next two methods, so that REINFORCE never asks which it has.
    def distribution(self, x, lengths=None):
        """pi(.|s) as a torch distribution: REINFORCE uses its log_prob and entropy, and the
        greedy evaluation its mode (here the most probable action). lengths (of the episodes
        that x lays end to end) matter to a recurrent policy only."""
        # From the logits, log pi is log_softmax(f): the article's torch.log(softmax(f)) gives
        # -inf once a probability rounds to 0. validate_args=False: NaN logits (a diverged
        # update) reach the loss, where check_finite names the step and the cure.
        return Categorical(logits=self.logits(x), validate_args=False)

    def sample(self, x, rng):
        """a ~ pi(.|s) for a batch of states, as a numpy array: the collection loop's one call."""
        return sample_categorical(self(x).cpu().numpy(), rng)


def sample_categorical(action_probs, rng):
    """a ~ Categorical(action_probs) for every row, by inverse-CDF sampling with u ~ U(0, 1): a is
    the first action with P(A <= a) >= u, that is the number of actions before it whose
    cumulative probability is below u. The last action's cumulative probability (1, up to
    rounding) is left out, so rounding can never give an action past the last. The article
    called torch.multinomial once per step; on a batch of a few states numpy is faster."""
    u = rng.random((len(action_probs), 1))
    return (action_probs.cumsum(axis=1)[:, :-1] < u).sum(axis=1)


class ValueNetwork(nn.Module):
    """V(s; w) ~ E[G_t | s_t = s] / RETURN_SCALE: the baseline b(s) of REINFORCE with baseline.

    Not in the article. Subtracting any b(s) leaves the policy gradient unbiased, because
    E[grad log pi(a|s) * b(s)] = b(s) * grad sum_a pi(a|s) = 0, and a good one (the expected
    return) removes most of the variance: what is left says whether an action did better or
    worse than usual from that state.
    """

    def __init__(self, state_dim, hidden_dim=128, obs_low=None, obs_high=None):
        super().__init__()
        self.scale = make_scaler(state_dim, obs_low, obs_high)
        self.fc1 = nn.Linear(state_dim, hidden_dim)
        self.fc2 = nn.Linear(hidden_dim, hidden_dim)
        self.fc3 = nn.Linear(hidden_dim, 1)
        self.apply(init_weights)

    def forward(self, x):
        x = torch.relu(self.fc1(self.scale(x)))
        x = torch.relu(self.fc2(x))
        return self.fc3(x).squeeze(-1)


# ==========================================================================================
# 3.1.1 / 3.1.2 The article's other policy networks (the default run uses none of them)
# Each gives REINFORCE what PolicyNetwork gives: distribution() and sample().
# ==========================================================================================


class ContinuousPolicyNetwork(PolicyNetwork):
    """3.1.2: the Gaussian policy of 2.1.1, for continuous actions (MountainCarContinuous-v0):
    pi(a|s) = N(a; mu(s; theta), sigma^2), mu from PolicyNetwork's 3-layer MLP (its output is
    the mean here, not scores), log sigma one learned number per action dimension (it does not
    depend on s). The env receives a clipped to its bounds (the ClipAction wrapper); the
    log-probability is of the sample a itself."""

    def __init__(self, state_dim, action_dim, hidden_dim=128, obs_low=None, obs_high=None,
                 init_std=1.0, hide_velocity=False):
        super().__init__(state_dim, action_dim, hidden_dim, obs_low, obs_high, hide_velocity)
        self.log_std = nn.Parameter(torch.full((action_dim,), float(np.log(init_std))))

    def mean(self, x):
        """mu(s; theta): the MLP's output"""
        return self.logits(x)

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
    """3.1.1: pi(a_t|s_1..s_t; theta), an LSTM between two linear layers. Its memory (h, c)
    carries what the observations so far say: with HIDE_VELOCITY, where the car is going.

    While envs are stepped, self.memory holds one row of (h, c) per env (start, forget); the
    update runs the LSTM over each whole episode from an empty memory. The article's LSTM read
    the raw observation; here a linear layer first turns the scaled one into 128 features."""

    def __init__(self, state_dim, action_dim, hidden_dim=128, obs_low=None, obs_high=None,
                 hide_velocity=False):
        super().__init__()
        self.scale = make_scaler(state_dim, obs_low, obs_high, hide_velocity)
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
        # On the CPU, PyTorch hands an LSTM call to oneDNN, whose set-up (~100 us a call) pays
        # for itself over the update's episodes of thousands of steps, but made a call for one
        # step three times slower than PyTorch's own loop (README: the LSTM).
        with onednn(enabled=False):
            logits, self.memory = self.logits(x.unsqueeze(0), self.memory)
        return Categorical(logits=logits.squeeze(0), validate_args=False)

    def sample(self, x, rng):
        return sample_categorical(self.step(x).probs.cpu().numpy(), rng)

    def greedy(self, x):
        return self.step(x).mode


class CNNPolicyNetwork(PolicyNetwork):
    """3.1.1: pi(a|frames; theta), a convolutional network over the env's own rendered frames,
    the last FRAME_STACK of them, gray and 8 times smaller (make_env(frames=True)): one frame
    shows where the car is, only two show where it is going. Its distribution and sample are
    PolicyNetwork's; only the layers before the logits differ. It is smaller than the article's
    (the Atari network: three convolutions of 32, 64, 64 filters and 512 units, 2.4M
    multiply-adds a frame here, against 0.7M): the CPU that runs it also renders every frame."""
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


# ==========================================================================================
# 3.2 The reward function: discounted rewards
# ==========================================================================================


def compute_discounted_rewards(rewards, gamma, final_value=0.0):
    """3.2.2: the return G_t = sum_k gamma^k r_{t+k} for every step, in one backward pass.

    The article's update_policy summed the series afresh at every step, O(T^2): minutes for
    one long early episode. The recurrence below is O(T). final_value is G_T, what the episode
    would still have earned after its last step: 0 at the goal, V(s_T) where a time limit cut it.
    """
    returns = np.empty(len(rewards), dtype=np.float32)
    cumulative_reward = final_value
    for t in reversed(range(len(rewards))):
        cumulative_reward = rewards[t] + gamma * cumulative_reward  # G_t = r_t + gamma * G_{t+1}
        returns[t] = cumulative_reward
    return returns


# ==========================================================================================
# 3.3 / 4.3 The REINFORCE algorithm
# ==========================================================================================


@dataclass
class Episode:
    """One finished episode: observations s_t, actions a_t, rewards r_t, and how it ended. A
    step t is one action, held for ACTION_REPEAT env steps, and r_t the sum of their rewards."""
    observations: np.ndarray  # (T, state_dim) float32, or (T, *frame_shape) uint8 frames
    actions: np.ndarray       # (T,) int64, or (T, action_dim) float32 for continuous actions
    rewards: np.ndarray       # (T,) float32
    terminated: bool          # True: reached the goal; False: cut off by the time limit
    final_observation: np.ndarray  # s_T, the observation after the last step
    sampled_by: np.ndarray    # (T,) int32: the updates made before step t, i.e. the policy that chose a_t
    env_steps: int            # the env's steps: T x ACTION_REPEAT, less where the last action ended it


def reinforce_loss(policy_network, observations, actions, advantages, entropy_coef, lengths=None):
    """The loss whose gradient is minus the REINFORCE estimate (3.3.1), and the mean entropy.

    loss = -mean_t[ log pi(a_t|s_t) * A_t ] - beta * H,  with  H = -sum_a pi(a|s) log pi(a|s)
    """
    pi = policy_network.distribution(observations, lengths)
    log_prob = pi.log_prob(actions)            # log pi(a_t|s_t)
    entropy = pi.entropy().mean()
    # The article summed over the steps; the mean keeps the step size the same whether a batch
    # holds thousands of steps (early) or a few hundred (late).
    return -(log_prob * advantages).mean() - entropy_coef * entropy, entropy


class REINFORCE:
    """4.3: Monte-Carlo policy gradient (Williams, 1992), with a learned baseline.

    Each update uses the episodes finished since the last one: EPISODES_PER_UPDATE of them, or
    fewer once they hold UPDATE_STEPS steps (early episodes last thousands of steps):
        grad J(theta) ~ mean over steps of  grad log pi(a_t|s_t) * (G_t - b(s_t))
    """

    def __init__(self, envs, policy_network, value_network, config, device):
        self.envs = envs
        self.policy_network = policy_network
        # The policy that evaluations score and the checkpoint saves: a running average of the
        # trained weights (Polyak averaging). Each noisy update moves the greedy policy; the
        # average moves less (README: How it works, 10).
        self.average_policy = copy.deepcopy(policy_network)
        self.value_network = value_network
        self.config = config
        self.device = device
        # GAMMA discounts one env step; a step of the agent holds ACTION_REPEAT of them, so its
        # discount is gamma^k: the returns look as far ahead in env steps whatever k is.
        self.gamma = config['GAMMA'] ** config['ACTION_REPEAT']
        # Each trainer builds its own Adam (the article passed one in, and Optuna's trials then
        # shared one network and its optimizer's moments). foreach=True: each step of Adam's math
        # is one call for all the weights, not one per tensor (the same numbers, a little sooner;
        # on the CPU PyTorch's default is one per tensor).
        self.optimizer = optim.Adam(policy_network.parameters(), lr=config['LEARNING_RATE'],
                                    foreach=True)
        self.value_optimizer = optim.Adam(value_network.parameters(),
                                          lr=config['VALUE_LEARNING_RATE'], foreach=True)
        self.continuous = isinstance(envs.action_space, gym.spaces.Box)
        self.episode = 0           # finished training episodes so far
        self.env_steps = 0         # training env steps so far
        self.updates = 0           # policy updates so far
        self.history = []          # one dict per evaluation
        self.rng = np.random.default_rng(config['SEED'])  # draws the training actions
        self.validation_episodes = 0  # validation seeds used so far
        self.observations = None   # the current observation of every env
        self.recorders = None      # the episode in progress in every env
        # The article's __init__ also loaded MODEL_PATH whenever it existed, so that every run
        # silently went on from the last one; here that is RESUME=True (load_checkpoint).

    # --- the training loop -------------------------------------------------------------------

    def train(self, max_episodes, max_env_steps, max_seconds, save_model=True, quiet=False,
              on_evaluation=None, log=None):
        """Collect, update, evaluate, checkpoint; stop at a budget or once STOP_RETURN is met.

        on_evaluation(record), if given, is called after every evaluation (the Optuna trial
        reports to its pruner there); log, a TrainingLog, gets a row per update.

        The article printed a line per episode, saved every 5 episodes and called gc.collect()
        after each; late in a run hundreds of episodes end every second, which would flood the
        screen and the disk, and nothing here makes garbage that needs the collector. A line and
        a checkpoint come with each evaluation instead, every EVAL_INTERVAL env steps."""
        config = self.config
        start = time.perf_counter()
        next_eval = self.next_evaluation_step()
        threshold = reward_threshold(config['ENV_ID'])
        # An evaluation may give up below the lower of the two marks, so that the log still
        # shows when the env's threshold was first reached.
        stop = config['STOP_RETURN']
        pass_mark = threshold if stop is None else min(threshold, stop)
        recent = []                 # episodes finished since the last printed line
        stats = {'entropy': float('nan'), 'lag': float('nan')}
        last_line = (start, self.env_steps)
        self.progress = Progress(min(max_env_steps, config['MAX_ENV_STEPS']), self.env_steps, quiet)
        with self.progress, ctrl_c_deferred(self.progress) as ctrl_c:
            while True:
                # A Ctrl-C stops the run here, between two updates: the checkpoint is then the
                # whole state of the run, and RESUME=True goes on as if nothing had happened.
                if ctrl_c:
                    if save_model:
                        self.save_checkpoint(config['MODEL_PATH'])
                        self.progress.print(f"Interrupted: saved the checkpoint to "
                                            f"{config['MODEL_PATH']}")
                    raise KeyboardInterrupt
                # Collect: run the policy until enough episodes have finished ...
                episodes = self.collect_episodes(config['EPISODES_PER_UPDATE'], config['UPDATE_STEPS'],
                                                 max_env_steps)
                self.episode += len(episodes)
                recent += episodes
                # ... and update it on them.
                if episodes:
                    # Only the update is big enough to gain from more threads; the per-step
                    # forward passes run on one, or a second thread would spin between them.
                    with torch_threads(config['THREADS']):
                        stats = self.update_policy(episodes)
                seconds = time.perf_counter() - start
                out_of_budget = (self.episode >= max_episodes or self.env_steps >= max_env_steps
                                 or seconds >= max_seconds)
                # Evaluate at the first update after every EVAL_INTERVAL steps, and at the end.
                evaluating = self.env_steps >= next_eval or out_of_budget
                result = self.validate(pass_mark=pass_mark) if evaluating else None
                if log is not None and episodes:
                    log.add_update(self, episodes, stats, seconds, result)
                self.progress.update(self.env_steps, **({} if result is None else {
                    'eval': f"{result['mean']:.1f}", 'success': f"{result['success']:.0%}"}))
                if not evaluating:
                    continue     # back to collecting
                next_eval = self.next_evaluation_step()
                record = {'episode': self.episode, 'env_steps': self.env_steps,
                          'seconds': seconds, 'updates': self.updates, **result}
                self.history.append(record)
                if on_evaluation is not None:
                    on_evaluation(record)
                rate = (self.env_steps - last_line[1]) / (time.perf_counter() - last_line[0])
                self.print_evaluation(record, recent, rate, stats, threshold)
                recent, last_line = [], (time.perf_counter(), self.env_steps)
                stopping = self.reached_stop_return(result)
                # Checkpoint after the confirmation, so that it knows the seeds that one used.
                if save_model:
                    self.save_checkpoint(config['MODEL_PATH'])
                if log is not None:
                    log.save()
                if stopping:
                    break
                if out_of_budget:
                    self.progress.print("Stopping: the training budget is spent "
                                        "(TRAINING_EPISODES, MAX_ENV_STEPS or MAX_TRAIN_SECONDS)")
                    break
        return self.history

    def print_evaluation(self, record, recent, steps_per_second, stats, threshold):
        """The progress line of an evaluation, and a note the first time it reaches threshold."""
        self.progress.print(progress_line(record, recent, steps_per_second, stats))
        if threshold is not None and record['mean'] >= threshold and \
                all(r['mean'] < threshold for r in self.history[:-1]):
            self.progress.print(f"  first evaluation at or above the env's threshold ({threshold:g}) "
                                f"after {record['env_steps']:,} steps, {record['seconds']:.1f} s")

    def next_evaluation_step(self):
        """The next multiple of EVAL_INTERVAL: runs with other batch sizes evaluate at the same
        points (the first update after each), which is where an Optuna pruner compares them."""
        return (self.env_steps // self.config['EVAL_INTERVAL'] + 1) * self.config['EVAL_INTERVAL']

    def validate(self, n_episodes=None, pass_mark=None):
        """A greedy evaluation on the next n_episodes (EVAL_EPISODES) validation seeds: fresh
        ones each time. With EVAL_GIVE_UP, it ends once its mean can no longer reach pass_mark."""
        n_episodes = n_episodes or self.config['EVAL_EPISODES']
        first_seed = self.config['VALIDATION_SEED'] + self.validation_episodes
        self.validation_episodes += n_episodes
        if not self.config['EVAL_GIVE_UP']:
            pass_mark = None
        return evaluate_policy(self.average_policy, self.config['ENV_ID'], n_episodes,
                               first_seed, self.device, pass_mark, vector=self.config['VECTOR_ENV'])

    def reached_stop_return(self, result):
        stop = self.config['STOP_RETURN']
        if stop is None or result['mean'] < stop:
            return False
        # The best of many noisy evaluations overstates the policy: confirm on fresh seeds, on
        # more of them (100 greedy returns have a standard error of about 1.1; 1,000, about 0.35).
        # A run may try many confirmations, and the one that passes tends to be a lucky one:
        # hence a stop half a point above -105 and 1,000 episodes, where a saved policy still
        # scores -105 or better on starts it never saw (README: Time to solve).
        confirmation = self.validate(self.config['CONFIRM_EPISODES'], pass_mark=stop)
        verdict = 'Stopping' if confirmation['mean'] >= stop else 'Not confirmed, going on'
        found = (f"{confirmation['mean']:.1f}" if confirmation['complete']
                 else f"below {confirmation['mean']:.1f}, given up")
        self.progress.print(f"{verdict}: evaluation {result['mean']:.1f} reached STOP_RETURN "
                            f"({stop:g}); on {self.config['CONFIRM_EPISODES']} fresh seeds {found}")
        return confirmation['mean'] >= stop

    # --- collecting episodes -----------------------------------------------------------------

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

    def collect_episodes(self, n_episodes, max_steps=None, max_env_steps=float('inf')):
        """Steps all envs in lockstep until n_episodes have finished, or fewer that hold
        max_steps steps in all, and returns them.

        Returns fewer once the step budget max_env_steps is spent (Monte Carlo needs whole
        episodes, so the unfinished ones are never used for an update).

        Each env starts a new episode as soon as its last one ends, so no env waits for the
        slowest (early episodes are long-tailed: a random walk takes 45k steps on average).
        Episodes still running when the batch is full carry on into the next batch; their
        first steps were sampled by a policy one or more updates older (the progress line's
        lag), a departure from strict on-policy sampling that we accept to keep every env busy.
        """
        if self.observations is None:
            self.start_envs()
        finished, finished_steps = [], 0
        while (len(finished) < n_episodes and (max_steps is None or finished_steps < max_steps)
               and self.env_steps < max_env_steps):
            actions = self.sample_actions(self.observations)
            # one step of the agent in every env, each action held for ACTION_REPEAT env steps
            next_observations, rewards, terminated, truncated, env_steps = self.envs.step(actions)
            self.env_steps += int(env_steps.sum())
            for i, (action, recorder) in enumerate(zip(actions.tolist(), self.recorders)):
                recorder.add(self.observations[i], action, rewards[i], self.updates)
                # The article ended episodes on `terminated` only; `truncated` ends them too.
                if terminated[i] or truncated[i]:
                    final_observation = next_observations[i].copy()   # s_T; the row gets s_0 below
                    finished.append(recorder.finish(bool(terminated[i]), final_observation,
                                                    int(env_steps[i])))
                    finished_steps += finished[-1].env_steps
                    self.recorders[i] = self.new_recorder()
                    self.policy_network.forget(i)   # a recurrent policy's memory of env i
                    next_observations[i] = self.envs.reset_one(i)
            self.observations = next_observations
        return finished

    # --- the update --------------------------------------------------------------------------

    def update_policy(self, episodes):
        """One gradient step of the policy (and of the baseline) on a batch of episodes."""
        # The batch laid end to end, and G_t for every step (3.2)
        observations = torch.from_numpy(np.concatenate([e.observations for e in episodes]))
        actions = torch.from_numpy(np.concatenate([e.actions for e in episodes]))
        final_values = self.final_values(episodes)
        returns = torch.from_numpy(np.concatenate(
            [compute_discounted_rewards(e.rewards.tolist(), self.gamma, v)
             for e, v in zip(episodes, final_values)]))
        observations, actions, returns = (x.to(self.device) for x in (observations, actions, returns))

        # The baseline b(s_t) (and its gradient), then A_t = G_t - b(s_t)
        self.optimizer.zero_grad()
        self.value_optimizer.zero_grad()
        lengths = [len(e.rewards) for e in episodes]
        baseline, value_loss = self.fit_baseline(observations, returns, lengths)
        advantages = self.compute_advantages(returns, baseline)
        if self.config['SUCCESS_GUARD'] and not any(e.terminated for e in episodes):
            # Every episode was cut before the goal: the returns differ only by noise, which
            # standardising would blow up to full-size steps that push pi anywhere (a run drifted
            # off uniform that way and never reached the goal again). The entropy bonus alone
            # pulls pi back toward uniform, whose random walk does reach the goal.
            advantages = torch.zeros_like(advantages)
        if self.config['MAX_LAG'] is not None:
            advantages = advantages * self.recent_steps(episodes).to(self.device)
        # The article kept the autograd graph of every step of an episode alive until its end.
        # We recompute log pi(a_t|s_t) here in chunks: memory no longer grows with episode length,
        # and the gradients add up to those of the whole batch.
        entropy, loss = 0.0, 0.0
        for chunk, chunk_lengths, weight in chunks(lengths, self.device):
            policy_loss, chunk_entropy = reinforce_loss(self.policy_network, observations[chunk],
                                                        actions[chunk], advantages[chunk],
                                                        self.config['ENTROPY_COEF'], chunk_lengths)
            (policy_loss * weight).backward()
            entropy += chunk_entropy.item() * weight
            loss += policy_loss.item() * weight
        # theta <- theta - lr * Adam(grad loss): a step up the estimated policy gradient
        self.check_finite('policy loss', loss)
        self.optimizer.step()
        self.update_average_policy()
        if self.config['BASELINE']:
            self.value_optimizer.step()
        # The lag: how many updates older than this one the policy was that began each episode.
        lag = np.mean([self.updates - e.sampled_by[0] for e in episodes])
        self.updates += 1
        return {'entropy': entropy, 'lag': lag, 'value_loss': value_loss,
                'explained_variance': explained_variance(returns, baseline, self.config['BASELINE'])}

    def recent_steps(self, episodes):
        """1 for each step that a policy at most MAX_LAG updates older than this one sampled, 0
        for older steps, which then add nothing to the gradient. REINFORCE's estimate assumes that
        pi itself chose every a_t, but an episode goes on through many updates (early ones last
        thousands of steps): with 16 envs its first steps were 16 updates old, and no seed of five
        learned; with MAX_LAG=4, four did (README: Bounding the lag)."""
        lag = self.updates - torch.from_numpy(np.concatenate([e.sampled_by for e in episodes]))
        return (lag <= self.config['MAX_LAG']).float()

    @torch.no_grad()
    def final_values(self, episodes):
        """G_T of every episode: 0 where it reached the goal (nothing more to earn), and where
        the training time limit cut it, V(s_T), the return expected from the state it was cut
        in. A time limit is not the end of the task: counting the missing tail as 0 made the
        last few hundred steps before every cut look nearly free, and early on most are cut."""
        values = [0.0] * len(episodes)
        cut = [i for i, e in enumerate(episodes) if not e.terminated]
        if self.config['BOOTSTRAP_CUT'] and self.config['BASELINE'] and cut:
            states = torch.from_numpy(np.stack([episodes[i].final_observation for i in cut]))
            v = self.value_network(states.to(self.device)) * self.config['RETURN_SCALE']
            for i, value in zip(cut, v.tolist()):
                values[i] = value
        return values

    def fit_baseline(self, observations, returns, lengths):
        """b(s_t) = V(s_t) * RETURN_SCALE for every step (zero without a baseline), and the
        gradient of the least-squares loss mean_t (V(s_t) - G_t / RETURN_SCALE)^2, and that loss."""
        baseline, total_loss = torch.zeros_like(returns), float('nan')
        if self.config['BASELINE']:
            total_loss = 0.0
            for chunk, _, weight in chunks(lengths, self.device):
                value = self.value_network(observations[chunk])
                value_loss = ((value - returns[chunk] / self.config['RETURN_SCALE']) ** 2).mean()
                self.check_finite('value loss', value_loss.item())
                (value_loss * weight).backward()
                baseline[chunk] = value.detach() * self.config['RETURN_SCALE']
                total_loss += value_loss.item() * weight
        return baseline, total_loss

    def compute_advantages(self, returns, baseline):
        advantages = returns - baseline   # A_t = G_t - b(s_t)
        if self.config['NORMALIZE_ADVANTAGES'] and len(advantages) > 1:
            # A_t <- (A_t - mean(A)) / std(A), across the whole batch: the article standardised
            # within one episode, which for MountainCar's constant -1 rewards leaves a signal
            # that depends only on the time step t. The 1e-8 (the article: 1e-9; either is lost
            # in float32 beside a real std) only guards against a batch whose A_t are all equal.
            advantages = (advantages - advantages.mean()) / (advantages.std() + 1e-8)
        return advantages

    @torch.no_grad()
    def update_average_policy(self):
        for average, theta in zip(self.average_policy.parameters(), self.policy_network.parameters()):
            average.lerp_(theta, self.config['POLICY_AVERAGE'])   # avg <- avg + w * (theta - avg)

    def check_finite(self, what, value):
        """Stops the run before NaN or inf losses or weights can reach the checkpoint."""
        if isinstance(value, nn.Module):
            finite = all(torch.isfinite(p).all() for p in value.parameters())
        else:
            finite = np.isfinite(value)
        if not finite:
            raise TrainingDiverged(
                f"training diverged at env step {self.env_steps:,}: "
                f"the {what} became NaN or inf; a lower LEARNING_RATE or VALUE_LEARNING_RATE "
                f"usually cures it (MODEL_PATH keeps the last good checkpoint)")

    # --- checkpoints -------------------------------------------------------------------------

    def checkpoint(self):
        return {
            'model': self.average_policy.state_dict(),
            'training_model': self.policy_network.state_dict(),
            'value_model': self.value_network.state_dict(),
            'optimizer': self.optimizer.state_dict(),
            'value_optimizer': self.value_optimizer.state_dict(),
            'episode': self.episode,
            'env_steps': self.env_steps,
            'updates': self.updates,
            'policy_class': type(self.policy_network).__name__,
            'network': policy_args(self.config, self.envs)[1],
            'config': plain_config(self.config),
            # what a resumed run needs to go on exactly as this one would have (see resume_state)
            'validation_episodes': self.validation_episodes,
            'history': self.history,
            'resume_state': resume_state(self),
        }

    def save_checkpoint(self, path):
        # A finite loss can still give an inf gradient: the weights are checked here, before
        # they could replace the last good checkpoint (a NaN loss stops the next update).
        self.check_finite('policy weights', self.policy_network)
        self.check_finite('value weights', self.value_network)
        atomic_write(path, lambda f: torch.save(self.checkpoint(), f))

    def load_checkpoint(self, path):
        checkpoint = read_checkpoint(path)
        trained = checkpoint.get('policy_class', 'PolicyNetwork')
        if trained != type(self.policy_network).__name__:
            raise UsageError(f"RESUME: {path} holds a {trained}, the flags make a "
                             f"{type(self.policy_network).__name__}; give the POLICY and ENV_ID it "
                             f"was trained with, or start afresh with RESUME=False")
        if checkpoint['network']['hidden_dim'] != self.config['HIDDEN_DIM']:
            raise UsageError(f"RESUME: {path} has HIDDEN_DIM={checkpoint['network']['hidden_dim']}; "
                             f"run with that HIDDEN_DIM or start afresh with RESUME=False")
        self.policy_network.load_state_dict(checkpoint['training_model'])
        self.average_policy.load_state_dict(checkpoint['model'])
        self.value_network.load_state_dict(checkpoint['value_model'])
        self.optimizer.load_state_dict(checkpoint['optimizer'])
        self.value_optimizer.load_state_dict(checkpoint['value_optimizer'])
        # Adam's moment estimates continue; its learning rates are the flags' (load_state_dict
        # would restore the checkpoint's, and a changed LEARNING_RATE would be silently ignored).
        for optimizer, lr in ((self.optimizer, self.config['LEARNING_RATE']),
                              (self.value_optimizer, self.config['VALUE_LEARNING_RATE'])):
            for group in optimizer.param_groups:
                group['lr'] = lr
        self.episode = checkpoint['episode']
        self.env_steps = checkpoint['env_steps']
        self.updates = checkpoint['updates']
        # later evaluations draw validation seeds after those already used
        self.validation_episodes = checkpoint.get('validation_episodes', 0)
        self.history = checkpoint.get('history', [])
        restore_resume_state(self, checkpoint.get('resume_state'))


class EpisodeRecorder:
    """The steps of one episode in progress, kept as packed numbers (float32 features, or uint8
    pixels; no Python object per step), so that an episode of tens of thousands of steps costs
    kilobytes, not megabytes."""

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

    def finish(self, terminated, final_observation, last_env_steps):
        """The episode, which ended last_env_steps into its last action's ACTION_REPEAT."""
        if self.continuous:
            actions = np.frombuffer(self.actions, dtype=np.float32).reshape(len(self.rewards), -1)
        else:
            actions = np.frombuffer(self.actions, dtype=np.int64)
        return Episode(
            observations=np.frombuffer(self.observations, dtype=self.observation_space.dtype)
            .reshape(-1, *self.observation_space.shape),
            actions=actions,
            rewards=np.frombuffer(self.rewards, dtype=np.float32),
            terminated=terminated,
            final_observation=final_observation,
            sampled_by=np.frombuffer(self.sampled_by, dtype=np.int32),
            env_steps=(len(self.rewards) - 1) * self.action_repeat + last_env_steps,
        )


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


def explained_variance(returns, baseline, has_baseline=True):
    """1 - Var(G - b) / Var(G): the share of the returns' variance that the baseline explains
    (1: all of it, 0: no better than their mean, below 0: worse)."""
    if not has_baseline or len(returns) < 2 or returns.var() == 0:
        return float('nan')
    return float(1 - (returns - baseline).var() / returns.var())


def episode_means(episodes):
    """The mean return and length (env steps) of finished episodes, and the share that
    reached the goal."""
    if not episodes:
        return float('nan'), float('nan'), float('nan')
    return (float(np.mean([e.rewards.sum() for e in episodes])),
            float(np.mean([e.env_steps for e in episodes])),
            float(np.mean([e.terminated for e in episodes])))


def progress_line(record, episodes, steps_per_second, stats):
    mean_return, length, success = episode_means(episodes)
    return (f"steps {record['env_steps']:>10,} | episodes {record['episode']:>6,} | "
            f"return {mean_return:8.1f} | length {length:7.0f} | "
            f"success {success:4.0%} | entropy {stats['entropy']:4.2f} | lag {stats['lag']:4.1f} | "
            f"{steps_per_second:7,.0f} steps/s | {record['seconds']:6.1f} s | "
            + (f"eval {record['mean']:7.1f} +- {record['std']:5.1f} ({record['success']:4.0%})"
               if record['complete'] else f"eval below {record['mean']:.1f}, given up"))


# ==========================================================================================
# Evaluation and video: the standard env (200-step limit, its own reward), greedy actions
# ==========================================================================================


@torch.inference_mode()
def greedy_actions(policy_network, observations, device):
    """The mode of pi(.|s): the most probable action, or the Gaussian's mean."""
    states = torch.as_tensor(observations, dtype=torch.float32, device=device)
    return policy_network.greedy(states).cpu().numpy()


def evaluate_policy(policy_network, env_id, n_episodes, first_seed, device='cpu', pass_mark=None,
                    progress=None, vector=False):
    """Greedy returns of n_episodes episodes, on seeds first_seed, first_seed + 1, ...

    The envs are the unmodified env (its 200-step limit and reward), stepped side by side:
    gymnasium's own, or with vector=True (VECTOR_ENV) a MountainCarVector, the same numbers.
    With a pass_mark, it gives up as soon as the mean return can no longer reach it: every
    reward of MountainCar-v0 is -1, so a return so far is at least the final one, and once
    their mean is below pass_mark no remaining step can lift it back. An untrained policy's
    evaluation then ends after 111 steps instead of 200, with the same pass or fail.
    progress, a Progress, if given, counts the steps of the longest episode.
    """
    envs = make_envs(n_episodes, env_id, policy_network.frames, policy_network.action_repeat, vector)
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


def reward_threshold(env_id):
    return gym.spec(env_id).reward_threshold


def record_video(policy_network, env_id, path, seed, device='cpu'):
    """Writes one greedy episode as an mp4 (or a GIF) with imageio; returns its number of frames.

    The article's VideoRecorder is gone from Gymnasium 1.x; we render rgb_array frames.
    """
    env = make_env(env_id, policy_network.frames, policy_network.action_repeat,
                   render_mode='rgb_array')
    observation, _ = env.reset(seed=seed)
    policy_network.start(1)
    frames = [env.render()]
    wrapper(env, ActionRepeat).film = frames    # every env step's frame, not only each action's
    done = False
    while not done:
        action = greedy_actions(policy_network, observation[None], device)[0]
        observation, _, terminated, truncated, _ = env.step(action)
        done = terminated or truncated
    fps = env.metadata.get('render_fps', 30)
    env.close()
    import imageio.v2 as imageio  # imported here: only a run that records needs ffmpeg

    def write(tmp_path):
        if path.endswith('.gif'):     # for the README: every other frame, half size, looping
            imageio.mimwrite(tmp_path, [f[::2, ::2] for f in frames[::2]], duration=2000 / fps, loop=0)
        else:   # macro_block_size=1 keeps the 600x400 frames as they are (ffmpeg would resize them)
            imageio.mimwrite(tmp_path, frames, fps=fps, macro_block_size=1)
    atomic_write(path, write, by_name=True)
    return len(frames)


def show_policy(policy_network, env_id, n_episodes, first_seed, device='cpu'):
    """RENDER_MODE='human': greedy episodes in a window."""
    env = make_env(env_id, action_repeat=policy_network.action_repeat, render_mode='human')
    for k in range(n_episodes):
        observation, _ = env.reset(seed=first_seed + k)
        policy_network.start(1)
        done, total = False, 0.0
        while not done:
            action = greedy_actions(policy_network, observation[None], device)[0]
            observation, reward, terminated, truncated, _ = env.step(action)
            total += reward
            done = terminated or truncated
        print(f"Shown episode {k}: return {total:.0f}")
    env.close()


# ==========================================================================================
# 4.4 Optimizing hyperparameters with Optuna
# ==========================================================================================


class Optimizer:
    """4.4: an Optuna study of the flags that matter most, shared by any number of workers.

    The article reused one network for every trial, so each trial started where the last one
    stopped, and ran its trials in one process with in-memory storage, lost if the process died.
    Here every trial trains fresh networks, and the study lives in STORAGE: a rerun continues it,
    and every `python main.py FINETUNE=True` started on the same STORAGE is one more worker.

    A trial's score is what we want of the tuned agent: its greedy mean return on validation
    seeds after FINETUNE_STEPS env steps of training, averaged over FINETUNE_SEEDS training seeds
    (one seed's luck is worth a few points). Every trial spends the same budget, so their scores,
    and their evaluations along the way, compare like with like.
    """

    # The search space: (low, high) for a number drawn on a log scale, or a list of the values to
    # try. Every default lies inside, so the first trial of a new study can be the defaults.
    SEARCH_SPACE = {
        'LEARNING_RATE': (1e-4, 1e-2),         # above 1e-2 the policy diverges
        'GAMMA': (0.99, 0.999),                # below 0.99 it sees ~100 steps ahead, the task's length
        'VALUE_LEARNING_RATE': (3e-4, 3e-2),
        'ENTROPY_COEF': (1e-3, 5e-2),
        'POLICY_AVERAGE': (0.01, 1.0),
        'NUM_ENVS': [4, 8, 16, 32],
        'EPISODES_PER_UPDATE': [1, 2, 4, 8, 16],
        'UPDATE_STEPS': [512, 1024, 2048, 4096, 8192],
        'TRAIN_TIME_LIMIT': [2000, 5000, 10000],
        'ACTION_REPEAT': [1, 2, 4, 8],
    }
    # The pruner stops a trial whose evaluation is below the median of the earlier trials'
    # evaluations at the same step. Median rather than successive halving: every trial has the
    # same budget and reports at the same steps, which is what the median rule compares, and it
    # needs no resource schedule. No pruning before 5 trials have finished (a median of fewer
    # is noise), nor in the first third of a trial's first seed (early evaluations are all -200).
    PRUNE_AFTER_TRIALS = 5
    PRUNE_AFTER_FRACTION = 1 / 3

    def __init__(self, config, device):
        self.config = config
        self.device = device
        self.started = time.time()
        self.finished_at_start = 0
        self.reported = set()       # (trial number, step) of every value handed to the pruner

    def suggest_flags(self, trial):
        """The tuned flags' values for this trial."""
        # suggest_float(..., log=True): the article's log-uniform and uniform calls are deprecated.
        return {name: trial.suggest_categorical(name, space) if isinstance(space, list)
                else trial.suggest_float(name, *space, log=True)
                for name, space in self.SEARCH_SPACE.items()}

    def objective(self, trial):
        # The sampler's random draws depend on SEED and the trial's number only: workers started
        # together draw different flags, and a study with one worker is the same on every rerun.
        trial.study.sampler = optuna.samplers.TPESampler(seed=self.config['SEED'] * 100_000
                                                         + trial.number)
        refuse_past_the_budget(trial, self.config['FINETUNE_TRIALS'])
        # Every trial spends its whole budget (no STOP_RETURN) and evaluates in full (no
        # EVAL_GIVE_UP: a given-up evaluation is only a bound, and the pruner compares values).
        # The article trained each trial for 100 episodes; ours, FINETUNE_STEPS env steps per
        # seed, the same work for every trial (episodes shrink from thousands of steps to ~110).
        config = {**self.config, **self.suggest_flags(trial), 'STOP_RETURN': None,
                  'EVAL_GIVE_UP': False}
        scores = []
        for k in range(config['FINETUNE_SEEDS']):
            trainer = build_trainer({**config, 'SEED': config['FINETUNE_SEED'] + k}, self.device)
            try:
                trainer.train(config['TRAINING_EPISODES'], config['FINETUNE_STEPS'],
                              config['MAX_TRAIN_SECONDS'], save_model=False, quiet=True,
                              on_evaluation=lambda record: self.report(trial, k, record))
            except TrainingDiverged as e:
                trial.set_user_attr('failure', str(e))
                raise
            finally:
                trainer.envs.close()
            # on CONFIRM_EPISODES validation seeds: the same ones for every trial
            scores.append(trainer.validate(config['CONFIRM_EPISODES'])['mean'])
        trial.set_user_attr('scores', scores)
        return float(np.mean(scores))

    def report(self, trial, seed_index, record):
        """Hands an evaluation to the pruner. The steps of a trial's k-th seed come after those
        of its earlier seeds; steps are rounded down to the evaluation interval, so that trials
        with different batch sizes are compared at the same step."""
        interval = self.config['EVAL_INTERVAL']
        step = seed_index * self.config['FINETUNE_STEPS'] + record['env_steps'] // interval * interval
        if (trial.number, step) not in self.reported:    # the last one can share its step
            trial.report(record['mean'], step)
            self.reported.add((trial.number, step))
        trial.set_user_attr('heartbeat', time.time())   # see rerun_lost_trials
        if trial.should_prune():
            raise optuna.TrialPruned(f"pruned at step {step:,}")

    def optimize(self, n_trials=100, save_params=True):
        """Runs trials until the study holds n_trials (this worker's and every other's), then
        saves the best flags to PARAMS_PATH and the study's plots, and returns the flags."""
        config = self.config
        optuna.logging.set_verbosity(optuna.logging.ERROR)   # print_trial prints one line a trial
        study = open_study(config)
        self.finished_at_start = len(finished_trials(study))
        print(f"Optimizing hyperparameters: study '{config['STUDY_NAME']}' in {config['STORAGE']}, "
              f"{n_trials} trials of {config['FINETUNE_SEEDS']} x {config['FINETUNE_STEPS']:,} "
              f"steps; {len(counted_trials(study))} there already", flush=True)
        self.progress = Progress(n_trials, len(finished_trials(study)), quiet=False, unit='trial')
        with self.progress:
            while True:
                rerun_lost_trials(study, config['HEARTBEAT_SECONDS'])
                # A queued trial (a lost one queued again) counts toward the budget, so the
                # study is full only once no trial is left waiting to run.
                waiting = study.get_trials(deepcopy=False, states=(TrialState.WAITING,))
                if len(counted_trials(study)) >= n_trials and not waiting:
                    break
                study.optimize(self.objective, n_trials=1, catch=(TrainingDiverged, StudyFull),
                               callbacks=[lambda study, trial: self.print_trial(study, trial, n_trials)])
        running = [t.number for t in study.get_trials(states=(TrialState.RUNNING,))]
        print(f"The study holds its {n_trials} trials"
              + (f"; trials {running} are still running in other workers" if running else ""))
        if not any(t.state == TrialState.COMPLETE for t in study.trials):
            raise UsageError(f"STORAGE={config['STORAGE']}: no trial of study "
                             f"'{config['STUDY_NAME']}' completed (all pruned or failed)")
        best = study.best_trial
        print(f"Best trial {best.number}: greedy mean return {best.value:.1f}; "
              + format_flags(best.params))
        if save_params:
            save_params_file(config['PARAMS_PATH'], best.params)
            print(f"Saved its flags to {config['PARAMS_PATH']}")
            for path in save_study_plots(study, config):
                print(f"Saved {path}")
        return dict(best.params)

    def print_trial(self, study, trial, n_trials):
        """One line per trial: its flags, its outcome, the best so far, and the pace."""
        if trial.user_attrs.get('failure') == StudyFull.reason:
            return
        if trial.state == TrialState.COMPLETE:
            outcome = f"greedy mean return {trial.value:.1f}"
        elif trial.state == TrialState.PRUNED:
            outcome = f"pruned at step {max(trial.intermediate_values, default=0):,}"
        else:
            outcome = f"FAILED ({trial.user_attrs.get('failure', 'an error')})"
        finished = len(finished_trials(study))
        per_minute = (finished - self.finished_at_start) / max(time.time() - self.started, 1) * 60
        complete = [t for t in study.trials if t.state == TrialState.COMPLETE]
        best = max(complete, key=lambda t: t.value) if complete else None
        label = ' (the flags as given)' if trial.user_attrs.get('the flags as given') else ''
        self.progress.print(
            f"Trial {trial.number}{label}: {outcome} | {format_flags(trial.params)}\n"
            f"  {finished} of {n_trials} trials done"
            + (f", best {best.value:.1f} (trial {best.number})" if best else "")
            + (f", {per_minute:.2f} trials/min, about {(n_trials - finished) / per_minute:.0f} min "
               f"left" if per_minute > 0 else ""))
        self.progress.update(finished, **({'best': f"{best.value:.1f}"} if best else {}))


def choose_hyperparameters(config, tuned_params=None):
    """The config of the training run: the tuned flags of the study just run or of PARAMS_PATH
    (LOAD_PARAMS=True) in place of the flags' own values, or the flags as they are. (These were
    the branches of the article's optimize(), which loaded the params only when TRAIN=False.)"""
    if tuned_params is not None:
        params, source = tuned_params, 'the study just run'
    elif config['LOAD_PARAMS']:
        params, source = load_params(config['PARAMS_PATH'], config), config['PARAMS_PATH']
    else:
        print(f"Training with lr={config['LEARNING_RATE']:.3g}, gamma={config['GAMMA']:.5g} "
              f"(from the flags)")
        return config
    print(f"Training with the tuned flags from {source}: {format_flags(params)}")
    return {**config, **params}


# ==========================================================================================
# 4.5 Running the training process
# ==========================================================================================


def run(config):
    """Does what the flags ask, and returns a summary dict (the benchmarks read it)."""
    device, why = choose_device(config['DEVICE'], config['POLICY'])
    print(f"Device: {device} ({why})")
    check_before_any_work(config)
    tuned = None
    if config['FINETUNE']:
        tuned = Optimizer(config, device).optimize(config['FINETUNE_TRIALS'])
        if not config['TRAIN']:
            print(f"TRAIN=False: tuning only. Train with the tuned values: "
                  f"python main.py LOAD_PARAMS=True PARAMS_PATH={config['PARAMS_PATH']}")
            return {'config': plain_config(config), 'tuned': tuned}
    summary = {'config': plain_config(config)}
    if config['TRAIN']:
        config = choose_hyperparameters(config, tuned)
        policy = train_policy(config, device, summary)
    else:
        config, policy = load_trained_policy(config, device)
    evaluate_and_film(policy, config, device, summary)
    return summary


def train_policy(config, device, summary):
    """A REINFORCE run (or the rest of one, RESUME=True); returns the policy it trained."""
    trainer = build_trainer(config, device)
    if config['RESUME']:
        trainer.load_checkpoint(config['MODEL_PATH'])
        print(f"Resuming from {config['MODEL_PATH']}: {trainer.episode:,} episodes, "
              f"{trainer.env_steps:,} steps")
    print(f"Training on {config['NUM_ENVS']} x {config['ENV_ID']} "
          f"(training time limit {config['TRAIN_TIME_LIMIT']} steps, each action held for "
          f"{config['ACTION_REPEAT']} steps), an update per {config['EPISODES_PER_UPDATE']} episodes"
          + (f" or {config['UPDATE_STEPS']:,} steps" if config['UPDATE_STEPS'] else ""))
    started, steps_before = time.perf_counter(), trainer.env_steps
    with open_training_log(config, trainer) as log:
        summary['history'] = trainer.train(config['TRAINING_EPISODES'], config['MAX_ENV_STEPS'],
                                           config['MAX_TRAIN_SECONDS'],
                                           save_model=config['SAVE_MODEL'], log=log)
    summary['train_seconds'] = time.perf_counter() - started
    summary['env_steps'] = trainer.env_steps
    summary['env_steps_this_run'] = trainer.env_steps - steps_before
    trainer.envs.close()
    if config['SAVE_MODEL']:
        print(f"Saved model to {config['MODEL_PATH']}")
    return trainer.average_policy.eval()


def load_trained_policy(config, device):
    """TRAIN=False: the policy at MODEL_PATH, and the config with the env it was trained on
    (whatever ENV_ID says now)."""
    checkpoint = read_checkpoint(config['MODEL_PATH'])
    policy = policy_from_checkpoint(checkpoint, config['MODEL_PATH']).to(device)
    trained_on = checkpoint['config'].get('ENV_ID', config['ENV_ID'])
    print(f"Loaded model from {config['MODEL_PATH']} ({type(policy).__name__} on {trained_on})")
    return {**config, 'ENV_ID': trained_on}, policy


def evaluate_and_film(policy, config, device, summary):
    """The final evaluation on the test seeds, its verdict, the video, and the summary."""
    # a bar over the episodes' steps on a terminal: 100 episodes of a CNN render 20,000 frames
    with Progress(gym.spec(config['ENV_ID']).max_episode_steps, 0, quiet=False) as progress:
        result = evaluate_policy(policy, config['ENV_ID'], config['EVAL_EPISODES'],
                                 config['TEST_SEED'], device, progress=progress)
    summary['evaluation'] = result
    threshold = reward_threshold(config['ENV_ID'])
    verdict = ("meets" if result['mean'] >= threshold else "does NOT meet")
    print(f"Evaluation: greedy mean return {result['mean']:.2f} +- {result['std']:.2f} over "
          f"{config['EVAL_EPISODES']} episodes (seeds {config['TEST_SEED']}..."
          f"{config['TEST_SEED'] + config['EVAL_EPISODES'] - 1}), success {result['success']:.0%}: "
          f"{verdict} the {config['ENV_ID']} threshold of {threshold:g}")
    if config['RENDER_MODE'] == 'human':
        show_policy(policy, config['ENV_ID'], 3, config['TEST_SEED'], device)
    if config['SAVE_VIDEO']:
        frames = record_video(policy, config['ENV_ID'], config['VIDEO_PATH'], config['TEST_SEED'], device)
        summary['video_frames'] = frames
        print(f"Saved video of one greedy episode ({frames} frames) to {config['VIDEO_PATH']}")
    print_summary(config, summary, type(policy).__name__, verdict, threshold)


def open_training_log(config, trainer):
    """The TrainingLog at LOG_PATH (continued where the checkpoint stopped, with RESUME), or
    none (LOG_PATH=None)."""
    if config['LOG_PATH'] is None:
        return contextlib.nullcontext(None)
    return TrainingLog(config['LOG_PATH'], config['CURVE_PATH'], config['ENV_ID'],
                       resume_at_step=trainer.env_steps if config['RESUME'] else None)


def files_written(config):
    """The flags naming the files this run writes (the study's own files aside)."""
    writes = {'MODEL_PATH': config['TRAIN'] and config['SAVE_MODEL'],
              'LOG_PATH': config['TRAIN'] and config['LOG_PATH'] is not None,
              'CURVE_PATH': config['TRAIN'] and config['CURVE_PATH'] is not None,
              'VIDEO_PATH': config['SAVE_VIDEO'], 'PARAMS_PATH': config['FINETUNE']}
    return [flag for flag, on in writes.items() if on]


def print_summary(config, summary, policy_name, verdict, threshold):
    """The run in a few lines: what was trained, how long, how well, and the files written."""
    defaults = default_config()
    changed = [f"{k}={v:.4g}" if isinstance(v, float) else f"{k}={v}"
               for k, v in config.items() if k in defaults and v != defaults[k]]
    files = [config[flag] for flag in files_written(config)]
    result = summary['evaluation']
    print("Summary:")
    print(f"  {'trained' if config['TRAIN'] else 'evaluated'} {policy_name} on {config['ENV_ID']}; "
          f"flags changed: {', '.join(changed) or 'none'}")
    if config['TRAIN']:
        resumed = summary['env_steps'] - summary['env_steps_this_run']
        print(f"  {summary['env_steps_this_run']:,} env steps in {summary['train_seconds']:.0f} s of "
              f"training" + (f", {summary['env_steps']:,} with the run it resumed" if resumed else ""))
    print(f"  greedy mean return {result['mean']:.2f} over {len(result['returns'])} test episodes: "
          f"{verdict} the threshold of {threshold:g}")
    print(f"  files written: {', '.join(files) or 'none'}")


def main(argv=None):
    argv = sys.argv[1:] if argv is None else argv
    if any(a in ('-h', '--help', 'help') for a in argv):
        print(help_text())
        return 0
    try:
        run(parse_flags(argv))
    except UsageError as e:
        print(f"main.py: error: {e}", file=sys.stderr)
        return 2
    except TrainingDiverged as e:
        print(f"main.py: error: {e}", file=sys.stderr)
        return 3
    except KeyboardInterrupt:
        return 130
    return 0


# ==========================================================================================
# Plumbing: flags, devices, envs (the vector env, the ActionRepeat wrapper), files, signals,
# the study's storage.
# Nothing below is reinforcement learning; a first read can stop here.
# ==========================================================================================


class UsageError(Exception):
    """Bad input from the user: main() prints it on one line and exits with status 2."""


class TrainingDiverged(Exception):
    """A loss or a weight became NaN or inf: main() prints it on one line and exits with status 3;
    an Optuna trial that raises it is marked FAIL and the study goes on."""


def flag_comments():
    """NAME -> the comment on the flag's line at the top of this file, for every flag."""
    with open(__file__, encoding='utf-8') as f:
        source = f.read()
    return {name: re.search(rf"^{name} = .*?# (.*)$", source, flags=re.M)[1] for name in FLAGS}


def default_config():
    """The flags as defined at the top of this file, as a dict NAME -> value."""
    return {name: globals()[name] for name in FLAGS}


def parse_value(name, text, default):
    """Turns the text of NAME=text into the type of the flag's default."""
    kind = OPTIONAL_FLAGS.get(name, type(default))
    if text == 'None' and (name in OPTIONAL_FLAGS or default is None):
        return None
    try:
        if kind is bool:
            if text.lower() in ('true', '1', 'yes'):
                return True
            if text.lower() in ('false', '0', 'no'):
                return False
            raise ValueError
        if kind is int:
            return int(text.replace('_', ''))
        if kind is float:
            return float(text.replace('_', ''))
        return text.strip("'\"")
    except ValueError:
        example = {bool: 'True or False', int: 'an integer', float: 'a number'}[kind]
        raise UsageError(f"{name}={text}: expected {example}"
                         + (" or None" if name in OPTIONAL_FLAGS else "")) from None


def parse_flags(argv):
    """The config for this run: the defaults, overridden by NAME=value arguments."""
    config, given = default_config(), {}
    for arg in argv:
        name, sep, text = arg.partition('=')
        if not sep:
            raise UsageError(f"'{arg}': flags are given as NAME=value, e.g. TRAIN=False "
                             "(python main.py --help lists them)")
        if name not in config:
            raise UsageError(f"unknown flag '{name}' (python main.py --help lists the flags)")
        given[name] = parse_value(name, text, config[name])
    for (flag, value), defaults in VARIANT_DEFAULTS.items():
        if given.get(flag, config[flag]) == value:
            config.update(defaults)
    config.update(given)
    check_config(config)
    return config


def check_config(config):
    """Refuses values that would fail later, before any work is done."""
    def require(ok, message):
        if not ok:
            raise UsageError(message)
    require(config['RENDER_MODE'] in RENDER_MODES,
            f"RENDER_MODE={config['RENDER_MODE']}: use None or 'human'")
    require(config['DEVICE'] in DEVICES, f"DEVICE={config['DEVICE']}: use one of {', '.join(DEVICES)}")
    require(0 < config['GAMMA'] <= 1, f"GAMMA={config['GAMMA']}: must be in (0, 1]")
    require(0 < config['POLICY_AVERAGE'] <= 1,
            f"POLICY_AVERAGE={config['POLICY_AVERAGE']}: must be in (0, 1]")
    for name in ('LEARNING_RATE', 'VALUE_LEARNING_RATE', 'RETURN_SCALE'):
        require(config[name] > 0, f"{name}={config[name]}: must be > 0")
    for name in ('THREADS', 'NUM_ENVS', 'EPISODES_PER_UPDATE', 'ACTION_REPEAT', 'EVAL_EPISODES',
                 'CONFIRM_EPISODES', 'EVAL_INTERVAL', 'HIDDEN_DIM', 'TRAINING_EPISODES',
                 'MAX_ENV_STEPS', 'FINETUNE_TRIALS', 'FINETUNE_STEPS', 'FINETUNE_SEEDS'):
        require(config[name] >= 1, f"{name}={config[name]}: must be at least 1")
    require(config['ENTROPY_COEF'] >= 0, f"ENTROPY_COEF={config['ENTROPY_COEF']}: must be >= 0")
    require(config['MAX_TRAIN_SECONDS'] > 0, f"MAX_TRAIN_SECONDS={config['MAX_TRAIN_SECONDS']}: must be > 0")
    require(config['TRAIN_TIME_LIMIT'] is None or config['TRAIN_TIME_LIMIT'] >= 1,
            f"TRAIN_TIME_LIMIT={config['TRAIN_TIME_LIMIT']}: must be at least 1, or None")
    require(config['UPDATE_STEPS'] is None or config['UPDATE_STEPS'] >= 1,
            f"UPDATE_STEPS={config['UPDATE_STEPS']}: must be at least 1, or None")
    require(config['MAX_LAG'] is None or config['MAX_LAG'] >= 0,
            f"MAX_LAG={config['MAX_LAG']}: must be at least 0 (0: this policy's steps only), or None")
    require(config['SEED'] >= 0, f"SEED={config['SEED']}: must be >= 0")
    require(config['FINETUNE_SEED'] >= 0, f"FINETUNE_SEED={config['FINETUNE_SEED']}: must be >= 0")
    require(config['HEARTBEAT_SECONDS'] > 0,
            f"HEARTBEAT_SECONDS={config['HEARTBEAT_SECONDS']}: must be > 0")
    require(config['STORAGE'].endswith('.log') or '://' in config['STORAGE'],
            f"STORAGE={hide_password(config['STORAGE'])}: use a path ending in .log (a journal file) "
            "or a database URL such as postgresql://user:password@host/db")
    try:
        gym.spec(config['ENV_ID'])
    except gym.error.Error:
        raise UsageError(f"ENV_ID={config['ENV_ID']}: not a registered Gymnasium env") from None
    require(config['ENV_ID'] in ENV_IDS, f"ENV_ID={config['ENV_ID']}: use one of {', '.join(ENV_IDS)}")
    require(not config['EVAL_GIVE_UP'] or config['ENV_ID'] == 'MountainCar-v0',
            "EVAL_GIVE_UP=True needs MountainCar-v0, where every reward is -1; use EVAL_GIVE_UP=False")
    require(config['CURVE_PATH'] is None or config['LOG_PATH'] is not None,
            f"CURVE_PATH={config['CURVE_PATH']}: the curve is drawn from the training log; "
            "give a LOG_PATH, or CURVE_PATH=None")
    require(config['INIT_STD'] > 0, f"INIT_STD={config['INIT_STD']}: must be > 0")
    require(config['POLICY'] in POLICIES, f"POLICY={config['POLICY']}: use one of {', '.join(POLICIES)}")
    require(config['POLICY'] != 'cnn' or not config['HIDE_VELOCITY'],
            "HIDE_VELOCITY=True: for a policy that sees states; POLICY=cnn sees frames, use POLICY=lstm")
    require(config['POLICY'] != 'cnn' or config['RENDER_MODE'] is None,
            "RENDER_MODE=human: POLICY=cnn renders its frames off-screen; watch the video at VIDEO_PATH")
    require(config['POLICY'] == 'mlp' or config['ENV_ID'] == 'MountainCar-v0',
            f"POLICY={config['POLICY']}: written for MountainCar-v0's discrete actions; use POLICY=mlp")
    check_seed_ranges(config)


def check_before_any_work(config):
    """Refuses, before any work, what check_config cannot see: a missing display, files this run
    will read that are not what they should be, and files it will write that cannot be."""
    if config['RENDER_MODE'] == 'human' and not has_display():
        raise UsageError("RENDER_MODE=human: no display here (no DISPLAY or WAYLAND_DISPLAY, or "
                         "SDL_VIDEODRIVER=dummy); use RENDER_MODE=None and watch the video at VIDEO_PATH")
    if (not config['TRAIN'] and not config['FINETUNE']) or config['RESUME']:
        checkpoint = read_checkpoint(config['MODEL_PATH'])
        if config['RENDER_MODE'] == 'human' and checkpoint.get('policy_class') == 'CNNPolicyNetwork':
            raise UsageError("RENDER_MODE=human: a CNNPolicyNetwork renders its frames off-screen; "
                             "watch the video at VIDEO_PATH")
    if config['LOAD_PARAMS'] and not config['FINETUNE']:
        load_params(config['PARAMS_PATH'], config)
    for flag in files_written(config):
        check_writable(flag, config[flag])
        remove_stale_temporaries(config[flag])


def check_seed_ranges(config):
    """Training, validation and test episodes must never share a seed: an evaluation on a seed
    that training used is not held out. Training env i of seed s starts from s * 1000 + i."""
    last_study_seed = config['FINETUNE_SEED'] + config['FINETUNE_SEEDS'] - 1
    ranges = {'SEED': (config['SEED'] * 1000, config['SEED'] * 1000 + config['NUM_ENVS']),
              'FINETUNE_SEED': (config['FINETUNE_SEED'] * 1000,
                                last_study_seed * 1000 + max(Optimizer.SEARCH_SPACE['NUM_ENVS'])),
              'VALIDATION_SEED': (config['VALIDATION_SEED'],
                                  config['VALIDATION_SEED'] + VALIDATION_SEEDS),
              'TEST_SEED': (config['TEST_SEED'], config['TEST_SEED'] + config['EVAL_EPISODES'])}
    names = list(ranges)
    for i, a in enumerate(names):
        for b in names[i + 1:]:
            if (a, b) == ('SEED', 'FINETUNE_SEED'):
                continue        # two training ranges may share seeds: nothing is evaluated on them
            (a_low, a_high), (b_low, b_high) = ranges[a], ranges[b]
            if a_low < b_high and b_low < a_high:
                raise UsageError(f"{a}={config[a]} and {b}={config[b]}: their episodes' seeds "
                                 f"overlap ({a_low:,}..{a_high - 1:,} and {b_low:,}..{b_high - 1:,}); "
                                 f"choose values whose ranges are apart")


def help_text():
    comments = flag_comments()
    lines = ["usage: python main.py [NAME=value ...]", "",
             "Trains REINFORCE on MountainCar-v0 (see README.md). Flags, with their defaults:"]
    for name, value in default_config().items():
        lines.append(f"  {name + '=' + repr(value):<34} {comments.get(name, '')}")
    lines.append("Defaults that differ for another env or policy (unless given):")
    for (flag, value), defaults in VARIANT_DEFAULTS.items():
        lines.append(f"  {flag}={value}: " + ", ".join(f"{k}={v!r}" for k, v in defaults.items()))
    return "\n".join(lines)


def plain_config(config):
    """The config as plain Python types, as torch.load(weights_only=True) reads them."""
    return {k: v for k, v in config.items() if v is None or isinstance(v, (bool, int, float, str))}


def choose_device(name, policy='mlp'):
    """The device, and why it was chosen."""
    if name == 'auto':
        if policy == 'cnn' and torch.cuda.is_available():
            return torch.device('cuda'), "auto: the CNN's convolutions over frames run faster on a GPU"
        if policy == 'cnn':
            return torch.device('cpu'), "auto: no CUDA device here for the CNN"
        # The other policies are 128-unit MLPs (or an LSTM) fed a few states per step: on a GPU
        # each step would add a host-device copy and a kernel launch per layer, costing more than
        # the arithmetic it moves (Stable-Baselines3 warns of the same for its MLP policies).
        return torch.device('cpu'), "auto: small MLPs run fastest on the CPU; DEVICE=cuda or mps to override"
    if name == 'cuda' and not torch.cuda.is_available():
        raise UsageError("DEVICE=cuda: no CUDA device here; use DEVICE=auto or DEVICE=cpu")
    if name == 'mps' and not torch.backends.mps.is_available():
        raise UsageError("DEVICE=mps: no Apple MPS device here; use DEVICE=auto or DEVICE=cpu")
    return torch.device(name), "DEVICE=" + name


def has_display():
    """Whether a window can open: pygame on Linux needs an X or Wayland display."""
    if os.environ.get('SDL_VIDEODRIVER') in ('dummy', 'offscreen'):
        return False
    if sys.platform.startswith('linux'):
        return bool(os.environ.get('DISPLAY') or os.environ.get('WAYLAND_DISPLAY'))
    return True


def seed_everything(seed):
    random.seed(seed)
    np.random.seed(seed)
    torch.manual_seed(seed)


def make_env(env_id, frames=False, action_repeat=1, **kwargs):
    """gym.make, each action held for action_repeat steps (ActionRepeat), and for continuous
    actions a wrapper that clips them to the action space: a Gaussian's sample can fall outside
    it, and MountainCarContinuous charges its energy penalty on the action as given.
    frames=True: the observations are the env's rendered frames (POLICY='cnn'), see
    FrameObservation."""
    if frames:
        kwargs['render_mode'] = 'rgb_array'
    if kwargs.get('render_mode') == 'rgb_array':
        # rgb_array frames need no window: SDL's dummy driver stops pygame looking for a display
        os.environ.setdefault('SDL_VIDEODRIVER', 'dummy')
    env = ActionRepeat(gym.make(env_id, **kwargs), action_repeat)
    if frames:
        return gym.wrappers.FrameStackObservation(FrameObservation(env), FRAME_STACK)
    if isinstance(env.action_space, gym.spaces.Box):
        env = gym.wrappers.ClipAction(env)
    return env


class ActionRepeat(gym.Wrapper):
    """One step of the agent is `repeat` steps of the env with the same action (fewer if the
    episode ends first), their rewards summed; info['env_steps'] says how many it took.

    ACTION_REPEAT (the article: a new action every step). MountainCar's car moves little in a
    step and good policies push the same way for dozens of steps, so holding each action for 8
    loses little (benchmarks/fixed_policies.py) and turns an episode of ~105 steps into ~14
    actions: an eighth of the forward passes and of the rows an update learns from, and a
    return whose credit reaches back over an eighth of the steps. It is frame skipping, as
    DQN's Atari agents acted on every 4th frame. The env itself is untouched: its time limit
    and reward count every env step, so a return is still the sum of the env's rewards (README:
    How it works, 11). film: a list that, when given, gets each env step's rendered frame (a
    video shows all of them).
    """

    def __init__(self, env, repeat):
        super().__init__(env)
        self.repeat = repeat
        self.film = None

    def step(self, action):
        total = 0.0
        for steps in range(1, self.repeat + 1):
            observation, reward, terminated, truncated, info = self.env.step(action)
            total += reward
            if self.film is not None:
                self.film.append(self.env.render())
            if terminated or truncated:
                break
        return observation, total, terminated, truncated, {**info, 'env_steps': steps}


class FrameObservation(gym.ObservationWrapper):
    """The observation is the env's own rendered frame (600x400 RGB), in gray and 8 times
    smaller (75x50, each pixel the mean of an 8x8 block, so a move of a fraction of a pixel
    still changes it), inverted so that the background is 0 and the car, the track and the
    flag are bright. FrameStackObservation then stacks the last FRAME_STACK of them."""
    BLOCK = 8

    def __init__(self, env):
        super().__init__(env)
        shape = (env.unwrapped.screen_height // self.BLOCK, env.unwrapped.screen_width // self.BLOCK)
        self.observation_space = gym.spaces.Box(0, 255, shape, dtype=np.uint8)

    def observation(self, observation):
        # the track and the car are gray: one channel will do
        gray = self.env.render()[..., 1].astype(np.uint16)
        h, w, b = *self.observation_space.shape, self.BLOCK
        rows = gray.reshape(h, b, w * b).sum(axis=1)        # the sum of each band of 8 rows ...
        blocks = rows.reshape(h, w, b).sum(axis=2)          # ... and of 8 columns in each band
        return 255 - (blocks // b ** 2).astype(np.uint8)


def make_envs(n, env_id, frames=False, action_repeat=1, vector=False, **kwargs):
    """n envs of env_id behind one interface (reset, step, reset_one): a MountainCarVector where
    vector=True and it can stand in for env_id, else n gymnasium envs (GymnasiumEnvs).
    kwargs go to gym.make: max_episode_steps (-1: no time limit), render_mode, ..."""
    if vector and env_id == MountainCarVector.ENV_ID and not frames and not kwargs.get('render_mode'):
        return MountainCarVector(n, kwargs.get('max_episode_steps'), action_repeat)
    return GymnasiumEnvs([make_env(env_id, frames, action_repeat, **kwargs) for _ in range(n)])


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


class MountainCarVector:
    """VECTOR_ENV: MountainCar-v0's cars as numpy arrays, all stepped by one array operation:
    gymnasium's own physics (MountainCarEnv.step, its constants read from it), the floats added
    in its order so that every car lands on the bits gymnasium's env gives, with its time limit,
    ActionRepeat's held actions and each car's own generator for its starts, seeded as gymnasium
    seeds it (tests/test_envs.py checks all of it against gymnasium's envs). A run is the same to
    the last bit either way, and its collection takes a third of the time: each gymnasium step
    is a few Python calls through its wrappers, and those calls, not the physics, were most of
    a training step (README: Throughput). Gymnasium's CartPole has such a vector env of its
    own; MountainCar has none. The rendered frames of POLICY='cnn' and the video need
    gymnasium's env."""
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
        # every env step's reward is -1
        return self.observations(which), -env_steps.astype(np.float64), terminated, truncated, env_steps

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


def make_training_envs(config):
    # TRAIN_TIME_LIMIT replaces the 200-step limit during training only: within 200 steps a
    # random policy almost never reaches the flag, so nearly every return is -200 and there is
    # next to nothing to learn from.
    limit = config['TRAIN_TIME_LIMIT']
    # Gymnasium's passive env checker validates an env's API on its first steps, then only adds
    # a wrapper call to every step: off for the training envs (faster), on for evaluation.
    return make_envs(config['NUM_ENVS'], config['ENV_ID'], frames=config['POLICY'] == 'cnn',
                     action_repeat=config['ACTION_REPEAT'], vector=config['VECTOR_ENV'],
                     max_episode_steps=-1 if limit is None else limit, disable_env_checker=True)


def action_dim(action_space):
    return action_space.shape[0] if isinstance(action_space, gym.spaces.Box) else int(action_space.n)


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
    policy.action_repeat = config['ACTION_REPEAT']
    return policy.to(device), value.to(device)


def build_trainer(config, device):
    seed_everything(config['SEED'])
    # Fixed thread counts, not the machine's: the count changes how float sums are split, and so
    # the whole run. One thread outside updates (see REINFORCE.train): with two everywhere, the
    # second spun on its core between calls (README: Throughput).
    torch.set_num_threads(1)
    envs = make_training_envs(config)
    policy, value = build_networks(config, envs, device)
    return REINFORCE(envs, policy, value, config, device)


# The best greedy mean return there is over MountainCar-v0's starts, about -97.7 (the figure
# issue 7 quotes; main.py does not compute it): a curve's ceiling, which an evaluation of 100
# starts can pass when its starts are easy ones. None where we know of none.
BEST_GREEDY_RETURN = {'MountainCar-v0': -97.7}


class TrainingLog:
    """LOG_PATH (model/training_log.csv): a row per update, and CURVE_PATH, the learning curve
    drawn from the rows at every checkpoint (at most every CURVE_SECONDS) and at the end. A
    resumed run keeps the rows up to its checkpoint and appends to them."""
    COLUMNS = ('env_steps', 'episodes', 'updates', 'seconds', 'return', 'length', 'success',
               'entropy', 'value_loss', 'explained_variance', 'lag',
               'eval_mean', 'eval_std', 'eval_success', 'eval_complete')
    CURVE_SECONDS = 30.0      # a drawing takes ~0.4 s (the first ~1.3 s): at most one every 30 s

    def __init__(self, path, curve_path, env_id, resume_at_step=None):
        self.path, self.curve_path, self.env_id = path, curve_path, env_id
        self.rows = read_training_log(path, resume_at_step) if resume_at_step is not None else []
        self.seconds_before = self.rows[-1]['seconds'] if self.rows else 0.0
        atomic_write(path, lambda f: f.write(csv_text(self.COLUMNS, self.rows).encode()))
        self.file = open(path, 'a', newline='', encoding='utf-8')
        self.writer = csv.DictWriter(self.file, self.COLUMNS)
        self.drawn_at = 0.0

    def add_update(self, trainer, episodes, stats, seconds, result):
        """The row of the update the trainer has just made on episodes (result: the evaluation
        that followed it, or None)."""
        mean_return, length, success = episode_means(episodes)
        row = {'env_steps': trainer.env_steps, 'episodes': trainer.episode, 'updates': trainer.updates,
               'seconds': round(seconds, 3), 'return': mean_return, 'length': length,
               'success': success,
               **{k: stats[k] for k in ('entropy', 'value_loss', 'explained_variance', 'lag')}}
        if result is not None:
            row.update(eval_mean=result['mean'], eval_std=result['std'],
                       eval_success=result['success'], eval_complete=result['complete'])
        self.add(row)

    def add(self, row):
        row = {**{c: '' for c in self.COLUMNS}, **row, 'seconds': self.seconds_before + row['seconds']}
        self.writer.writerow(csv_fields(row))
        self.rows.append(row)

    def save(self, force=False):
        self.file.flush()
        if self.curve_path and (force or time.perf_counter() - self.drawn_at >= self.CURVE_SECONDS):
            draw_learning_curve(self.rows, self.curve_path, self.env_id)
            self.drawn_at = time.perf_counter()

    def close(self):
        if not self.file.closed:
            self.save(force=True)
            self.file.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


def csv_text(columns, rows):
    out = io.StringIO()
    writer = csv.DictWriter(out, columns, lineterminator='\n')
    writer.writeheader()
    writer.writerows(csv_fields(row) for row in rows)
    return out.getvalue()


def csv_fields(row):
    """A row's numbers as text, with 6 significant digits."""
    return {k: f"{v:.6g}" if isinstance(v, (float, np.floating)) else v for k, v in row.items()}


def read_training_log(path, up_to_step):
    """The rows of a training log up to env step up_to_step (those a checkpoint there has seen),
    as numbers; a row cut short by a kill, or rows past the checkpoint, are left out."""
    if not os.path.isfile(path):
        return []
    with open(path, newline='', encoding='utf-8') as f:
        rows = list(csv.DictReader(f))
    kept = []
    for row in rows:
        if None in row.values() or not row['env_steps'].isdigit() or int(row['env_steps']) > up_to_step:
            break
        kept.append({k: int(v) if k in ('env_steps', 'episodes', 'updates') else
                     (v == 'True' if k == 'eval_complete' and v else float(v) if v else '')
                     for k, v in row.items()})
    return kept


def draw_learning_curve(rows, path, env_id):
    """The greedy evaluations, and the training episodes' return and length, against env steps."""
    import matplotlib                 # imported here: only a run that draws needs it
    matplotlib.use('Agg')             # no display
    import matplotlib.pyplot as plt
    steps = np.array([r['env_steps'] for r in rows])
    evaluated = [r for r in rows if r['eval_mean'] != '']
    figure, (top, middle, bottom) = plt.subplots(3, 1, figsize=(8, 8), sharex=True,
                                                 gridspec_kw={'height_ratios': [2, 1, 1]})
    complete = [r for r in evaluated if r['eval_complete']]
    given_up = [r for r in evaluated if not r['eval_complete']]
    # the mean only: the spread of single returns (the std, in the log) is ~10 on MountainCar,
    # wider than the changes the curve is there to show
    top.plot([r['env_steps'] for r in complete], [r['eval_mean'] for r in complete], 'o-',
             color='C0', markersize=3, label='greedy evaluation (mean return)')
    if given_up:
        top.plot([r['env_steps'] for r in given_up], [r['eval_mean'] for r in given_up], 'v',
                 color='C0', alpha=0.4, markersize=4, label='given up: somewhere below this')
    threshold = reward_threshold(env_id)
    if threshold is not None:
        top.axhline(threshold, color='C2', linestyle='--', label=f"the env's threshold ({threshold:g})")
    best = BEST_GREEDY_RETURN.get(env_id)
    if best is not None:
        top.axhline(best, color='C3', linestyle=':',
                    label=f"best mean over all starts (about {best:g})")
    top.set_ylabel('greedy return')
    top.set_title(f'REINFORCE on {env_id}')
    top.legend(loc='upper left', fontsize=8)     # the corner a rising curve leaves empty
    middle.plot(steps, [r['return'] for r in rows], color='C1', linewidth=0.8)
    middle.set_yscale('symlog', linthresh=100)    # early returns are -10,000, late ones -110
    middle.set_ylabel('training return')
    bottom.plot(steps, [r['length'] for r in rows], color='C4', linewidth=0.8)
    bottom.set_yscale('log')
    bottom.set_ylabel('training length')
    bottom.set_xlabel('env steps')
    for axes in (top, middle, bottom):
        axes.grid(alpha=0.3)
    atomic_write(path, lambda f: figure.savefig(f, format='png', dpi=80, bbox_inches='tight'))
    plt.close(figure)


class Progress:
    """What long work shows as it goes. On a terminal: a live tqdm bar (training: env steps
    against the budget, steps/s, the latest evaluation and its success rate; a study: trials,
    the best so far) under the lines it prints. Elsewhere (a log file, CI): the lines only.
    quiet: nothing at all."""

    def __init__(self, total, done, quiet, unit='step'):
        self.quiet, self.done = quiet, done
        self.bar = None
        if not quiet and sys.stdout.isatty():
            from tqdm import tqdm      # comes with optuna
            self.bar = tqdm(total=total, initial=done, unit=unit, unit_scale=unit == 'step',
                            dynamic_ncols=True, leave=False)

    def update(self, done, **figures):
        """done so far, and figures to show beside the bar (e.g. eval='-104.2')."""
        if self.bar is not None:
            if figures:
                self.bar.set_postfix(figures, refresh=False)
            self.bar.update(done - self.done)
        self.done = done

    def print(self, line):
        if self.quiet:
            return
        if self.bar is not None:
            self.bar.write(line)
        else:
            print(line, flush=True)

    def close(self):
        if self.bar is not None:
            self.bar.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


@contextlib.contextmanager
def ctrl_c_deferred(progress):
    """A first Ctrl-C (SIGINT) only sets a flag, which the training loop reads between two
    updates (it saves the checkpoint there and stops); a second one stops at once, and
    MODEL_PATH keeps the last checkpoint. Yields the flag, a list that is empty until then."""
    if threading.current_thread() is not threading.main_thread():
        yield []         # signals reach the main thread only
        return
    pressed = []

    def handler(signum, frame):
        if pressed:
            raise KeyboardInterrupt
        pressed.append(signum)
        progress.print("Ctrl-C: stopping after this update (Ctrl-C again: at once, without saving)")
    previous = signal.signal(signal.SIGINT, handler)
    try:
        yield pressed
    finally:
        signal.signal(signal.SIGINT, previous)


@contextlib.contextmanager
def ctrl_c_held_back():
    """Holds a Ctrl-C (SIGINT) back until the block is done, then delivers it."""
    if threading.current_thread() is not threading.main_thread():
        yield            # signals reach the main thread only
        return
    received = []
    previous = signal.signal(signal.SIGINT, lambda signum, frame: received.append(signum))
    try:
        yield
    finally:
        signal.signal(signal.SIGINT, previous)
        if received:
            signal.raise_signal(signal.SIGINT)


@contextlib.contextmanager
def torch_threads(n):
    """Lets PyTorch use n CPU threads inside the block, and one after it."""
    torch.set_num_threads(n)
    try:
        yield
    finally:
        torch.set_num_threads(1)


@contextlib.contextmanager
def onednn(enabled):
    """Lets PyTorch's CPU operations use oneDNN (formerly MKL-DNN) inside the block, or not."""
    before = torch.backends.mkldnn.enabled
    torch.backends.mkldnn.enabled = enabled
    try:
        yield
    finally:
        torch.backends.mkldnn.enabled = before


def check_writable(flag, path):
    """Refuses a path whose folder cannot be made or written, or a disk nearly full, without
    creating anything (atomic_write makes the folder when it first writes)."""
    folder = existing = os.path.dirname(os.path.abspath(path))
    while not os.path.exists(existing):
        existing = os.path.dirname(existing)
    if not (os.path.isdir(existing) and os.access(existing, os.W_OK | os.X_OK)):
        raise UsageError(f"{flag}={path}: cannot write in {folder} ({existing} is not a writable "
                         f"folder); choose another path")
    if shutil.disk_usage(existing).free < 16 * 2 ** 20:
        raise UsageError(f"{flag}={path}: the disk of {existing} has less than 16 MiB free")


def remove_stale_temporaries(path):
    """Removes the temporary files that atomic_write left next to path in a run killed while
    writing (SIGKILL, a power cut): each is named after its writer's process id, and is stale
    once that process is gone."""
    folder = os.path.dirname(os.path.abspath(path))
    root, ext = os.path.splitext(os.path.basename(path))
    temporary = re.compile(rf"\.{re.escape(root)}\.tmp(\d+){re.escape(ext)}")
    for name in os.listdir(folder) if os.path.isdir(folder) else []:
        match = temporary.fullmatch(name)
        if match and not process_running(int(match[1])):
            os.remove(os.path.join(folder, name))


def process_running(pid):
    if os.name == 'nt':
        return True       # os.kill(pid, 0) would end the process on Windows: keep its files
    try:
        os.kill(pid, 0)   # signal 0: only asks whether the process exists
    except ProcessLookupError:
        return False
    except PermissionError:
        return True       # it exists, and is someone else's
    return True


def atomic_write(path, write, by_name=False):
    """Writes path through a temporary file in the same folder, then renames it into place:
    a failed write never leaves a half-written file, nor harms the old one. Ctrl-C waits until
    the file is in place (torch.save interrupted midway fails with an error of its own)."""
    folder = os.path.dirname(os.path.abspath(path))
    os.makedirs(folder, exist_ok=True)
    root, ext = os.path.splitext(os.path.basename(path))
    tmp_path = os.path.join(folder, f".{root}.tmp{os.getpid()}{ext}")
    with ctrl_c_held_back():
        try:
            if by_name:
                write(tmp_path)
            else:
                with open(tmp_path, 'wb') as f:
                    write(f)
            os.replace(tmp_path, path)
        finally:
            if os.path.exists(tmp_path):
                os.remove(tmp_path)


def read_checkpoint(path):
    if not os.path.isfile(path):
        raise UsageError(f"MODEL_PATH={path}: no such file; train one first (TRAIN=True)")
    try:
        checkpoint = torch.load(path, map_location='cpu', weights_only=True)
        if not (isinstance(checkpoint, dict) and 'model' in checkpoint
                and 'hidden_dim' in checkpoint.get('network', {})):
            raise ValueError('missing the model or network entries')
    except Exception as e:  # any unreadable or foreign file is the user's input, not our bug
        raise UsageError(f"MODEL_PATH={path}: not a checkpoint written by main.py "
                         f"({type(e).__name__})") from None
    return checkpoint

POLICY_CLASSES = {cls.__name__: cls for cls in (PolicyNetwork, ContinuousPolicyNetwork,
                                                 RNNPolicyNetwork, CNNPolicyNetwork)}


def load_policy(path):
    """The policy network saved at path (whichever class was trained), in eval mode, on the CPU;
    it takes raw observations."""
    return policy_from_checkpoint(read_checkpoint(path), path)


def policy_from_checkpoint(checkpoint, path):
    name = checkpoint.get('policy_class', 'PolicyNetwork')
    if name not in POLICY_CLASSES:
        raise UsageError(f"MODEL_PATH={path}: an unknown policy network {name!r}")
    cls = POLICY_CLASSES[name]
    policy = cls(**checkpoint['network'])
    # it acts as it was trained to (a checkpoint from before ACTION_REPEAT acted every step)
    policy.action_repeat = checkpoint['config'].get('ACTION_REPEAT', 1)
    try:
        policy.load_state_dict(checkpoint['model'])
    except RuntimeError:
        raise UsageError(f"MODEL_PATH={path}: its weights do not fit a {cls.__name__}") from None
    return policy.eval()


class RefuseEveryClass(pickle.Unpickler):
    """A params file holds a dict of numbers; a pickle that names any class could run code."""

    def find_class(self, module, name):
        raise pickle.UnpicklingError(f"refused to load {module}.{name}")


def load_params(path, config):
    """The tuned flags in a params file, e.g. {'LEARNING_RATE': 0.001, 'NUM_ENVS': 8}, checked
    against config: each must be a flag, of the flag's type, and pass check_config."""
    if not os.path.isfile(path):
        raise UsageError(f"PARAMS_PATH={path}: no such file; write one with FINETUNE=True")
    try:
        with open(path, 'rb') as f:
            params = RefuseEveryClass(f).load()
    except Exception as e:
        raise UsageError(f"PARAMS_PATH={path}: not a params file ({e})") from None
    if not isinstance(params, dict):
        raise UsageError(f"PARAMS_PATH={path}: expected a dict of flag names and values")
    for name, value in params.items():
        kind = OPTIONAL_FLAGS.get(name, type(config.get(name)))
        if kind not in (int, float):
            raise UsageError(f"PARAMS_PATH={path}: {name!r} is not a numeric flag (a params file "
                             "maps flag names to values; write a new one with FINETUNE=True)")
        if isinstance(value, bool) or not isinstance(value, int if kind is int else (int, float)):
            raise UsageError(f"PARAMS_PATH={path}: {name}={value!r}: must be "
                             + ('an integer' if kind is int else 'a number'))
    try:
        check_config({**config, **params})
    except UsageError as e:
        raise UsageError(f"PARAMS_PATH={path}: {e}") from None
    return params


def save_params_file(path, params):
    """params as a plain dict of flag names and Python ints and floats."""
    plain = {name: int(v) if isinstance(v, (int, np.integer)) else float(v) for name, v in params.items()}
    atomic_write(path, lambda f: pickle.dump(plain, f))


def resume_state(trainer):
    """Everything else that the rest of a run depends on: every random generator, and each
    training env where it is, with the episode it is in the middle of (a resumed run finishes
    those episodes, as the uninterrupted run would). Left out for POLICY='cnn': its episodes in
    progress are frames, hundreds of MB; a resumed CNN run starts its envs afresh."""
    state = {'python': random.getstate(), 'numpy': numpy_global_state(), 'torch': torch.get_rng_state(),
             'actions': trainer.rng.bit_generator.state}
    if trainer.observations is not None and not trainer.policy_network.frames:
        state['envs'] = [trainer.envs.state(i) for i in range(len(trainer.envs))]
        state['episodes'] = [recorder_state(r) for r in trainer.recorders]
        state['observations'] = torch.from_numpy(trainer.observations.copy())
        memory = getattr(trainer.policy_network, 'memory', None)      # an LSTM's (h, c)
        state['memory'] = None if memory is None else list(memory)
    return state


def restore_resume_state(trainer, state):
    if state is None:
        return         # a checkpoint of an older main.py: the run goes on, not exactly
    random.setstate(state['python'])
    np.random.set_state(state['numpy'])
    torch.set_rng_state(state['torch'])
    trainer.rng.bit_generator.state = state['actions']
    if 'envs' not in state or 'sampled_by' not in state['episodes'][0]:
        return         # no envs saved (POLICY='cnn'), or an older main.py's: they start afresh
    for i, saved in enumerate(state['envs']):
        trainer.envs.restore(i, saved)
    trainer.recorders = [restore_recorder(saved, trainer) for saved in state['episodes']]
    trainer.observations = state['observations'].numpy().copy()
    if state['memory'] is not None:
        trainer.policy_network.memory = tuple(m.to(trainer.device) for m in state['memory'])


def numpy_global_state():
    kind, key, pos, has_gauss, gauss = np.random.get_state()
    return (kind, key.tolist(), pos, has_gauss, gauss)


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


RECORDED = ('observations', 'actions', 'rewards', 'sampled_by')


def recorder_state(recorder):
    return {name: torch.from_numpy(np.array(getattr(recorder, name))) for name in RECORDED}


def restore_recorder(saved, trainer):
    recorder = trainer.new_recorder()
    for name in RECORDED:
        getattr(recorder, name).frombytes(saved[name].numpy().tobytes())
    return recorder


class StudyFull(Exception):
    """Raised by a trial that started after the study already held FINETUNE_TRIALS trials."""
    reason = 'started past the budget of trials'


def refuse_past_the_budget(trial, n_trials):
    """Two workers that both see n_trials - 1 trials both start one: the later one stops here,
    so that the study ends with exactly n_trials (its FAIL does not count, see counted_trials)."""
    earlier = [t for t in counted_trials(trial.study) if t.number < trial.number]
    if len(earlier) >= n_trials:
        trial.set_user_attr('failure', StudyFull.reason)
        raise StudyFull(StudyFull.reason)


def counted_trials(study):
    """The trials that use up FINETUNE_TRIALS: finished, running or queued, and failed by
    divergence. A trial that failed otherwise (its worker was killed or interrupted) does not
    count, nor one started past the budget."""
    return [t for t in study.trials
            if t.state != TrialState.FAIL or 'diverged' in t.user_attrs.get('failure', '')]


def finished_trials(study):
    return [t for t in counted_trials(study) if t.state.is_finished()]


def rerun_lost_trials(study, heartbeat_seconds):
    """A worker killed by SIGKILL leaves its trial RUNNING for ever. Each trial records the time
    of its last evaluation (its heartbeat); one silent for heartbeat_seconds is marked FAIL and
    queued again with its flags, and the next free worker runs it. (Optuna's own heartbeat exists
    for database storages only; this one works the same on a journal file and on PostgreSQL.)"""
    for trial in study.get_trials(deepcopy=False, states=(TrialState.RUNNING,)):
        last_heard = trial.user_attrs.get('heartbeat', trial.datetime_start.timestamp())
        if time.time() - last_heard < heartbeat_seconds:
            continue
        try:
            study.tell(trial.number, state=TrialState.FAIL)
        except ValueError:
            continue          # another worker marked it first, and queues it again
        print(f"Trial {trial.number} was lost (no heartbeat for {heartbeat_seconds:g} s): "
              f"queued again with its flags", flush=True)
        study.enqueue_trial(trial.params, user_attrs={'rerun_of': trial.number})


def open_study(config):
    """The study STUDY_NAME in STORAGE, created if new with the flags as given as its first
    trial (so the study measures the defaults beside what it finds)."""
    pruner = optuna.pruners.MedianPruner(
        n_startup_trials=Optimizer.PRUNE_AFTER_TRIALS,
        n_warmup_steps=int(config['FINETUNE_STEPS'] * Optimizer.PRUNE_AFTER_FRACTION))
    storage = config['STORAGE']
    for attempt in range(3):
        try:
            backend = make_storage(storage)
            # reads it whole: a garbage file fails here, untouched
            names = [s.study_name for s in backend.get_all_studies()]
            if config['STUDY_NAME'] in names:     # loaded, not created again: create_study would
                study = optuna.load_study(study_name=config['STUDY_NAME'], storage=backend,
                                          pruner=pruner)    # append an entry to the journal
            else:
                study = optuna.create_study(study_name=config['STUDY_NAME'], storage=backend,
                                            direction='maximize', load_if_exists=True, pruner=pruner)
            trials = study.trials
            break
        except Exception as e:    # a storage that is not one is the user's input, not our bug
            error = f"{type(e).__name__}: {str(e).splitlines()[0] if str(e) else ''}"
            # Workers started together on a new database race to create its tables: the
            # loser's error goes away when it tries again. A journal file fails the same twice.
            if storage.endswith('.log') or attempt == 2:
                raise UsageError(f"STORAGE={hide_password(storage)}: cannot open the study "
                                 f"({error})") from None
            time.sleep(1)
    if not trials and in_search_space(config):
        study.enqueue_trial({name: config[name] for name in Optimizer.SEARCH_SPACE},
                            user_attrs={'the flags as given': True}, skip_if_exists=True)
    return study


def make_storage(storage):
    if storage.endswith('.log'):
        check_journal_file(storage)
        os.makedirs(os.path.dirname(os.path.abspath(storage)), exist_ok=True)
        return optuna.storages.JournalStorage(optuna.storages.journal.JournalFileBackend(storage))
    # SQLAlchemy reads postgresql:// as psycopg 3; the driver we install is psycopg2
    return optuna.storages.RDBStorage(re.sub(r'^postgresql://', 'postgresql+psycopg2://', storage))


def check_journal_file(path):
    """Optuna skips a journal's unreadable last line (a write cut short by a kill), so a file of
    one line of anything would pass for an empty journal, and the study would write into it."""
    if not os.path.isfile(path) or os.path.getsize(path) == 0:
        return
    with open(path, 'rb') as f:
        first_line = f.readline()
    try:
        is_journal = 'op_code' in json.loads(first_line)
    except (ValueError, TypeError):
        is_journal = False
    if not is_journal:
        raise ValueError("not an Optuna journal file (its first line is not a journal entry)")


def hide_password(url):
    return re.sub(r'(://[^:/@]*:)[^@]*@', r'\1***@', url)


def in_search_space(config):
    def inside(name, space):
        value = config[name]
        return value in space if isinstance(space, list) else space[0] <= value <= space[1]
    return all(inside(name, space) for name, space in Optimizer.SEARCH_SPACE.items())


def format_flags(flags):
    return ', '.join(f"{name}={value:.3g}" if isinstance(value, float) else f"{name}={value}"
                     for name, value in flags.items())


def save_study_plots(study, config):
    """The optimisation history and the flags' importances, as PNGs next to the study."""
    import matplotlib               # imported here: only a study needs it
    matplotlib.use('Agg')           # no display
    import matplotlib.pyplot as plt
    from optuna.visualization import matplotlib as plots
    storage = config['STORAGE']
    folder = os.path.dirname(storage) if storage.endswith('.log') else os.path.dirname(config['MODEL_PATH'])
    paths = []
    complete = [t for t in study.trials if t.state == TrialState.COMPLETE]
    for kind, plot in (('history', plots.plot_optimization_history),
                       ('importances', plots.plot_param_importances)):
        if kind == 'importances' and len(complete) < 2:
            continue        # importances need at least two finished trials
        with warnings.catch_warnings():
            warnings.simplefilter('ignore')   # the plots are "experimental"; few trials tie
            figure = plot(study).figure
        path = os.path.join(folder, f"{config['STUDY_NAME']}-{kind}.png")
        figure.set_size_inches(8, 5)
        atomic_write(path, lambda f: figure.savefig(f, format='png', dpi=100, bbox_inches='tight'))
        plt.close(figure)
        paths.append(path)
    return paths


if __name__ == "__main__":
    sys.exit(main())
