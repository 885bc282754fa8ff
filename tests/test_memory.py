"""Memory: flags that size tensors or envs beyond what is free are refused before any work, in
one line with the figure; the figures are lower bounds of what the networks and envs take."""
import os
import subprocess
import sys

import pytest
import torch

import main
from plumbing.errors import UsageError
from conftest import ROOT, main_in_process
from plumbing import memory, preflight

GIB = 2 ** 30


@pytest.mark.parametrize('study', [[], ['FINETUNE=True', 'TRAIN=False']], ids=['run', 'study'])
def test_a_network_that_cannot_fit_is_refused_in_one_line_before_any_work(tmp_path, study):
    result = main_in_process(['HIDDEN_DIM=1000000000', *study], tmp_path)
    assert result.returncode == 2
    assert result.stderr.startswith("main.py: error: HIDDEN_DIM=1000000000: the networks ")
    assert 'GiB of memory' in result.stderr and len(result.stderr.splitlines()) == 1
    assert 'Training on' not in result.stdout and 'Optimizing' not in result.stdout
    assert os.listdir(tmp_path) == []


@pytest.mark.parametrize('flags, refused', [
    (['HIDDEN_DIM=100000'], 'HIDDEN_DIM'),                         # 10^10 weights a layer
    (['HIDDEN_DIM=100000000000'], 'HIDDEN_DIM'),                   # past what int64 counts
    (['POLICY=cnn', 'NUM_ENVS=10000'], 'NUM_ENVS'),                # 10,000 rendering envs
    (['POLICY=cnn', 'EVAL_EPISODES=10000'], 'EVAL_EPISODES'),
    (['EVAL_EPISODES=10000000'], 'EVAL_EPISODES'),                 # gymnasium envs, 10 million
    (['CONFIRM_EPISODES=10000000'], 'CONFIRM_EPISODES'),           # cars of the vector env
    (['TRAIN=False', 'EVAL_EPISODES=10000000'], 'EVAL_EPISODES'),
])
def test_each_flag_that_sizes_memory_is_refused_past_what_is_free(tmp_path, monkeypatch, flags, refused):
    monkeypatch.setattr(memory, 'free_memory', lambda: 8 * GIB)
    config = main.parse_flags(flags)
    evaluated = 'PolicyNetwork' if not config['TRAIN'] else None
    with pytest.raises(UsageError, match=rf"^{refused}=\d+: .* of memory, and 8.0 GiB are "
                                              rf"free here; use a smaller {refused}$"):
        memory.check_memory(config, main.build_networks, main.make_env, evaluated)


@pytest.mark.parametrize('variant', [[], ['POLICY=lstm'], ['POLICY=cnn'],
                                     ['ENV_ID=MountainCarContinuous-v0']])
def test_the_defaults_and_the_variants_fit_in_a_laptop(monkeypatch, variant):
    monkeypatch.setattr(memory, 'free_memory', lambda: 4 * GIB)
    memory.check_memory(main.parse_flags(variant), main.build_networks, main.make_env)


def test_the_networks_are_counted_without_being_made():
    config = main.parse_flags(['HIDDEN_DIM=64'])
    envs = main.make_training_envs(config)
    policy, value = main.build_networks(config, envs, torch.device('cpu'))
    envs.close()
    assert memory.network_sizes(config, main.build_networks, main.make_env) == \
        (sum(p.numel() for p in policy.parameters()), sum(p.numel() for p in value.parameters()))
    huge = main.parse_flags(['HIDDEN_DIM=1000000000'])
    assert memory.network_sizes(huge, main.build_networks, main.make_env)[0] > 10 ** 18


def test_free_memory_is_what_the_machine_says():
    free = memory.free_memory()
    assert free is not None and 2 ** 26 < free
    if os.path.exists('/proc/meminfo'):
        with open('/proc/meminfo') as f:
            total = int(next(line for line in f if line.startswith('MemTotal:')).split()[1]) * 1024
        assert free <= total


# Bytes an env takes: the growth of the process's resident memory over n envs, reset and
# stepped, in a fresh interpreter (Linux's /proc/self/statm)
ENV_BYTES_SCRIPT = """
import os, sys
import numpy as np
from main import make_env
from plumbing.envs import make_envs
def resident():
    with open('/proc/self/statm') as f:
        return int(f.read().split()[1]) * os.sysconf('SC_PAGE_SIZE')
kind, env_id, n = sys.argv[1], sys.argv[2], int(sys.argv[3])
kwargs = {'vector': dict(vector=True), 'gymnasium': {}, 'frames': dict(frames=True),
          'vector_frames': dict(vector=True, frames=True)}[kind]
kwargs.update(make_env=make_env, env_id=env_id)
make_envs(1, **kwargs).close()     # what the first env loads (modules, pygame) is not a cost per env
before = resident()
envs = make_envs(n, **kwargs)
envs.reset(range(n))
envs.step(np.ones((n, 1), dtype=np.float32) if 'Continuous' in env_id else np.ones(n, dtype=np.int64))
print((resident() - before) / n)
"""


def env_bytes(kind, env_id, n):
    out = subprocess.run([sys.executable, '-c', ENV_BYTES_SCRIPT, kind, env_id, str(n)], cwd=ROOT,
                         capture_output=True, text=True, check=True,
                         env={**os.environ, 'SDL_VIDEODRIVER': 'dummy'}).stdout
    return float(out.split()[-1])


@pytest.mark.skipif(not os.path.exists('/proc/self/statm'), reason='measures Linux resident memory')
@pytest.mark.parametrize('kind, env_id, n', [('vector', 'MountainCar-v0', 100_000),
                                             ('gymnasium', 'MountainCar-v0', 5_000),
                                             ('gymnasium', 'MountainCarContinuous-v0', 5_000),
                                             ('frames', 'MountainCar-v0', 50),
                                             ('vector_frames', 'MountainCar-v0', 20_000)])
def test_an_envs_bytes_are_a_lower_bound_of_what_it_takes(kind, env_id, n):
    measured = env_bytes(kind, env_id, n)
    assert memory.ENV_BYTES[kind] <= measured <= 3 * memory.ENV_BYTES[kind], measured


def check_before_any_work(config):
    preflight.check_before_any_work(config, main.load_params, main.build_networks, main.make_env,
                                    main.build_trainer)


def test_a_checkpoint_to_evaluate_is_also_checked(tiny_model, monkeypatch):
    model = tiny_model
    monkeypatch.setattr(memory, 'free_memory', lambda: 1 * GIB)
    config = main.parse_flags(['TRAIN=False', f'MODEL_PATH={model}', 'EVAL_EPISODES=1000000'])
    with pytest.raises(UsageError, match='^EVAL_EPISODES=1000000: '):
        check_before_any_work(config)
    # a HIDDEN_DIM that the evaluated checkpoint does not use is not asked
    config = main.parse_flags(['TRAIN=False', f'MODEL_PATH={model}', 'HIDDEN_DIM=1000000000'])
    check_before_any_work(config)
