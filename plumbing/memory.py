"""Memory: what the flags that size tensors and envs would need, reckoned before any work, against
what this machine has free.

Left to run, a HIDDEN_DIM of a billion ends in a page of PyTorch's allocator errors, and a
million envs in the OS's out-of-memory killer, after minutes. Each figure here is a lower bound
(the largest parts only), so a refusal is never wrong; a run just under the line can still fail.
"""
import contextlib
import ctypes
import os

import numpy as np
import torch

from plumbing.episodes import UPDATE_CHUNK
from plumbing.errors import UsageError

# Bytes that one env takes, measured with tests/test_memory.py's env_bytes: a car of the vector
# env (its random generator, mostly), a gymnasium env, a gymnasium env that renders its frames
# (pygame's 600x400 picture and its copies), and a car of the vector env with its frames.
ENV_BYTES = {'vector': 1_000, 'gymnasium': 3_000, 'frames': 2_000_000, 'vector_frames': 14_000}
FLOAT_BYTES = 4
# Copies of each weight that training keeps: the weights, their gradient and Adam's two moments;
# the policy also has its running average (POLICY_AVERAGE).
POLICY_COPIES, VALUE_COPIES = 5, 4
# Activations an update keeps for its backward pass, per step of a chunk and hidden unit: a
# network's two hidden layers, before and after ReLU, for the policy and the value network.
ACTIVATIONS_PER_UNIT = 8
GIB = 2 ** 30


def check_memory(config, build_networks, make_env, evaluated_class=None):
    """Refuses a flag whose value would need more memory than is free, before any work, in one
    line that names the flag and the figure. build_networks(config, env, device) and
    make_env(env_id, frames): main.py's.
    evaluated_class: the policy class of the checkpoint that TRAIN=False evaluates (None: this
    run trains, and the flags build the networks)."""
    free = free_memory()
    if free is None:
        return                # a platform that does not say: the run finds out
    frames = (config['POLICY'] == 'cnn' if evaluated_class is None
              else evaluated_class == 'CNNPolicyNetwork')
    needs = {}
    if evaluated_class is None:
        numbers = network_sizes(config, build_networks, make_env)
        needs['HIDDEN_DIM'] = (network_bytes(config, *numbers),
                               "the networks (weights, gradients, Adam's moments, an update's activations)")
        needs['NUM_ENVS'] = (config['NUM_ENVS'] * training_env_bytes(config, frames, make_env),
                             "the training envs" + (" and their episodes' frames" if frames else ""))
        needs['CONFIRM_EPISODES'] = (config['CONFIRM_EPISODES'] * ENV_BYTES[validation_env(config)],
                                     "the envs of a confirmation (stepped all at once)")
    needs['EVAL_EPISODES'] = (config['EVAL_EPISODES'] * ENV_BYTES['frames' if frames else 'gymnasium'],
                              "the envs of an evaluation (stepped all at once)")
    for flag, (need, what) in needs.items():
        if need > free:
            amount = ("more than any machine has" if need == float('inf')
                      else f"at least {need / GIB:,.1f} GiB")
            raise UsageError(f"{flag}={config[flag]}: {what} would need {amount} of memory, and "
                             f"{free / GIB:,.1f} GiB are free here; use a smaller {flag}")


def network_sizes(config, build_networks, make_env):
    """The numbers in the policy and the value network that config builds, counted on PyTorch's
    meta device (shapes only, no memory)."""
    env = make_env(config['ENV_ID'], frames=config['POLICY'] == 'cnn')
    try:
        with torch.device('meta'):
            networks = build_networks(config, env, torch.device('meta'))
    except RuntimeError:      # "Storage size calculation overflowed": more than 2^63 numbers
        return float('inf'), float('inf')
    finally:
        env.close()
    return tuple(sum(p.numel() for p in network.parameters()) for network in networks)


def network_bytes(config, policy_numbers, value_numbers):
    weights = POLICY_COPIES * policy_numbers + VALUE_COPIES * value_numbers
    activations = UPDATE_CHUNK * config['HIDDEN_DIM'] * ACTIVATIONS_PER_UNIT
    return FLOAT_BYTES * (weights + activations)


def training_env_bytes(config, frames, make_env):
    """One training env, and for POLICY='cnn' the frames of the episode it is in the middle of
    (up to TRAIN_TIME_LIMIT env steps, a frame stack per action)."""
    kind = validation_env(config)           # the training envs are of the same kind
    if not frames:
        return ENV_BYTES[kind]
    limit = config['TRAIN_TIME_LIMIT'] or 0      # no limit: the episodes' frames are not bounded
    env = make_env(config['ENV_ID'], frames=True)
    frame_bytes = int(np.prod(env.observation_space.shape))     # a stack of uint8 frames
    env.close()
    return ENV_BYTES[kind] + limit // config['ACTION_REPEAT'] * frame_bytes


def validation_env(config):
    """The kind of env that training, validations and confirmations step (make_envs' choice)."""
    frames = config['POLICY'] == 'cnn'
    if config['VECTOR_ENV'] and config['ENV_ID'] == 'MountainCar-v0':
        return 'vector_frames' if frames else 'vector'
    return 'frames' if frames else 'gymnasium'


def free_memory():
    """Bytes of memory free for this run: Linux's MemAvailable, else the machine's whole memory
    (macOS), or Windows' available physical memory; None where none of them can be read."""
    with contextlib.suppress(OSError, ValueError):
        with open('/proc/meminfo') as f:
            for line in f:
                if line.startswith('MemAvailable:'):
                    return int(line.split()[1]) * 1024
    if os.name == 'nt':
        return windows_available_memory()
    with contextlib.suppress(AttributeError, OSError, ValueError):
        return os.sysconf('SC_PAGE_SIZE') * os.sysconf('SC_PHYS_PAGES')
    return None


def windows_available_memory():
    class MemoryStatus(ctypes.Structure):      # MEMORYSTATUSEX of the Windows API
        _fields_ = [('length', ctypes.c_ulong), ('load', ctypes.c_ulong),
                    ('total_physical', ctypes.c_ulonglong), ('available_physical', ctypes.c_ulonglong),
                    ('total_page_file', ctypes.c_ulonglong), ('available_page_file', ctypes.c_ulonglong),
                    ('total_virtual', ctypes.c_ulonglong), ('available_virtual', ctypes.c_ulonglong),
                    ('available_extended_virtual', ctypes.c_ulonglong)]
    status = MemoryStatus(length=ctypes.sizeof(MemoryStatus))
    if not ctypes.windll.kernel32.GlobalMemoryStatusEx(ctypes.byref(status)):
        return None
    return status.available_physical
