"""The flag parser: NAME=value typed by the default, --help, and refusals with exit status 2."""
import os
import re
import subprocess
import sys

import pytest

import main
from plumbing.errors import UsageError
from plumbing.command_line import flag_comments
from conftest import ROOT, main_in_process, run_main


def test_defaults_are_the_flags_at_the_top_of_the_file():
    config = main.parse_flags([])
    assert config['TRAIN'] is True and config['FINETUNE'] is False
    assert config['GAMMA'] == main.GAMMA and config['MODEL_PATH'] == 'model/model.pth'
    assert 'POLICY_CLASSES' not in config and 'VARIANTS' not in config and 'FLAGS' not in config


def test_values_are_typed_by_the_default():
    config = main.parse_flags(['TRAIN=False', 'GAMMA=1', 'LEARNING_RATE=3e-4', 'NUM_ENVS=16',
                               'MODEL_PATH=/tmp/x.pth', 'TRAIN_TIME_LIMIT=None', 'STOP_RETURN=-90',
                               'RENDER_MODE=human', 'MAX_ENV_STEPS=1_000', 'SAVE_VIDEO=false'])
    assert config['TRAIN'] is False and config['SAVE_VIDEO'] is False
    assert config['GAMMA'] == 1.0 and isinstance(config['GAMMA'], float)
    assert config['LEARNING_RATE'] == 3e-4
    assert config['NUM_ENVS'] == 16 and isinstance(config['NUM_ENVS'], int)
    assert config['MODEL_PATH'] == '/tmp/x.pth'
    assert config['TRAIN_TIME_LIMIT'] is None and config['STOP_RETURN'] == -90.0
    assert config['RENDER_MODE'] == 'human' and config['MAX_ENV_STEPS'] == 1000
    assert main.parse_flags(['RENDER_MODE=None', 'TRAIN_TIME_LIMIT=200'])['TRAIN_TIME_LIMIT'] == 200


@pytest.mark.parametrize('arg, words', [
    ('FOO=1', 'unknown flag'),
    ('TRAIN', 'NAME=value'),
    ('GAMMA=abc', 'GAMMA=abc'),
    ('NUM_ENVS=2.5', 'NUM_ENVS'),
    ('TRAIN=maybe', 'True or False'),
    ('GAMMA=None', 'GAMMA'),
    ('GAMMA=1.5', '(0, 1]'),
    ('NUM_ENVS=0', 'at least 1'),
    ('THREADS=0', 'THREADS=0: must be at least 1'),
    ('DEVICE=tpu', 'DEVICE'),
    ('RENDER_MODE=rgb', 'RENDER_MODE'),
    ('ENV_ID=NoSuchEnv-v9', 'ENV_ID'),
    ('TRAIN_TIME_LIMIT=0', 'TRAIN_TIME_LIMIT'),
    ('MAX_LAG=-1', 'MAX_LAG=-1: must be at least 0'),
    ('MAX_LAG=2.5', 'MAX_LAG'),
    ('ACTION_REPEAT=0', 'ACTION_REPEAT=0: must be at least 1'),
    ('VALUE_UPDATES=0', 'VALUE_UPDATES=0: must be at least 1'),
    ('LR_HALF_LIFE=0', 'LR_HALF_LIFE=0.0: must be > 0 env steps, or None'),
    ('LR_FLOOR=1.5', 'LR_FLOOR=1.5: must be in [0, 1]'),
    ('LR_FLOOR=-0.1', 'LR_FLOOR=-0.1: must be in [0, 1]'),
    ('MAX_GRAD_NORM=-1', 'MAX_GRAD_NORM=-1.0: must be > 0, or None'),
    ('ADAM_BETA1=1', 'ADAM_BETA1=1.0: must be in [0, 1)'),
    ('ENTROPY_COEF=inf', 'ENTROPY_COEF=inf: must be a finite number'),
    ('LEARNING_RATE=nan', 'LEARNING_RATE=nan: must be a finite number'),
    ('SEED=4294967296', 'SEED=4294967296: must be in 0 .. 2^32 - 1'),
    ('THREADS=65', 'THREADS=65: must be at most 64'),
    ('ACTION_REPEAT=1001', 'ACTION_REPEAT=1001: must be at most 1,000'),
    ('VALUE_UPDATES=101', 'VALUE_UPDATES=101: must be at most 100'),
    ('TEST_SEED=-1', 'TEST_SEED=-1: must be >= 0'),
])
def test_bad_flags_are_refused(arg, words):
    with pytest.raises(UsageError, match=None) as error:
        main.parse_flags([arg])
    assert words in str(error.value)


def test_help_lists_every_flag_with_its_default_and_comment(tmp_path):
    result = main_in_process(['--help'], tmp_path)
    assert result.returncode == 0
    for name, value in main.default_config().items():
        line = next(l for l in result.stdout.splitlines() if l.strip().startswith(name + '='))
        assert repr(value) in line
        assert len(line.split(None, 1)[1]) > 5, f"{name} has no comment"
    assert os.listdir(tmp_path) == []


def test_bad_input_exits_2_with_one_line_before_any_work(tmp_path):
    result = run_main(['LEARNING_RATE=fast'], tmp_path)
    assert result.returncode == 2
    assert result.stderr.strip().count('\n') == 0
    assert 'LEARNING_RATE=fast' in result.stderr
    assert result.stdout == ''
    assert os.listdir(tmp_path) == []


def test_unavailable_device_is_refused():
    import torch
    if torch.cuda.is_available():
        pytest.skip('this machine has CUDA')
    with pytest.raises(UsageError, match='DEVICE=cuda'):
        main.choose_device('cuda')
    assert main.choose_device('auto')[0].type == 'cpu'


def test_the_records_flag_table_matches_the_flags():
    with open(os.path.join(ROOT, 'benchmarks', 'README.md')) as f:
        rows = re.findall(r'^\| `([A-Z][A-Z0-9_]*)` \| `(.*?)` \| (.*) \|$', f.read(), re.MULTILINE)
    comments = flag_comments(os.path.join(ROOT, 'main.py'), main.FLAGS)
    assert [name for name, _, _ in rows] == list(comments)
    for name, default, comment in rows:
        assert default == repr(main.default_config()[name]), name
        assert comment == comments[name], name


@pytest.mark.parametrize('flags, names', [
    (['SEED=1000'], 'SEED=1000 and VALIDATION_SEED=1000000'),
    (['SEED=2000'], 'SEED=2000 and TEST_SEED=2000000'),
    (['FINETUNE_SEED=999'], 'FINETUNE_SEED=999 and VALIDATION_SEED=1000000'),
    (['TEST_SEED=1500000'], 'VALIDATION_SEED=1000000 and TEST_SEED=1500000'),
])
def test_overlapping_seed_ranges_are_refused(flags, names):
    with pytest.raises(UsageError, match=names):
        main.parse_flags(flags)


def test_the_default_seed_ranges_are_apart():
    for seed in (0, 4, 100, 999):   # 100: the study's first training seed, allowed
        main.parse_flags([f'SEED={seed}'])


def test_render_mode_human_without_a_display_is_refused_before_any_work(tmp_path):
    env = {k: v for k, v in os.environ.items() if k not in ('DISPLAY', 'WAYLAND_DISPLAY')}
    result = subprocess.run([sys.executable, os.path.join(ROOT, 'main.py'), 'RENDER_MODE=human'],
                            cwd=tmp_path, capture_output=True, text=True, env=env, timeout=120)
    assert result.returncode == 2
    assert result.stderr.startswith('main.py: error: RENDER_MODE=human: no display here')
    assert len(result.stderr.strip().splitlines()) == 1 and os.listdir(tmp_path) == []
