"""Nothing lost: two runs on one folder (a lock beside each file a run writes), path flags that
name a folder, a FIFO or a device where a file is wanted, and videos the writer cannot encode."""
import csv
import os
import signal
import stat
import subprocess
import sys
import time

import imageio.v2 as imageio
import numpy as np
import pytest
import torch

import main
from conftest import ROOT, TINY, main_in_process
from plumbing import files

# A run that trains until it is stopped (or for a minute), checkpointing every 2,000 env steps
LONG = [*TINY, 'TRAINING_EPISODES=1000000', 'MAX_TRAIN_SECONDS=60', 'SAVE_VIDEO=False']


def start(args, cwd):
    """`python main.py args` started in cwd, in the background."""
    env = {**os.environ, 'SDL_VIDEODRIVER': 'dummy', 'PYTHONUNBUFFERED': '1'}
    return subprocess.Popen([sys.executable, os.path.join(ROOT, 'main.py'), *args], cwd=cwd,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env,
                            # a shell that starts the tests in the background ignores SIGINT
                            preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))


def wait_for_its_first_checkpoint(process, model):
    """Waits until the run holds its files and has saved a checkpoint (it is training)."""
    deadline = time.time() + 120
    while not model.exists():
        assert process.poll() is None, process.communicate()
        assert time.time() < deadline
        time.sleep(0.05)


def test_a_second_run_on_the_same_files_is_refused_and_the_first_keeps_its_own(tmp_path):
    model = tmp_path / 'model' / 'model.pth'
    first = start([*LONG, 'SEED=1'], tmp_path)
    wait_for_its_first_checkpoint(first, model)
    second = main_in_process([*LONG, 'SEED=2'], tmp_path)              # the default MODEL_PATH, LOG_PATH, ...
    assert second.returncode == 2
    assert second.stderr == (f"main.py: error: MODEL_PATH=model/model.pth: another run (process "
                             f"{first.pid}) is writing it; wait for it to end, or give this run "
                             f"another MODEL_PATH\n")
    assert 'Training on' not in second.stdout
    # so are a RESUME of the same checkpoint and a run that would write only the same log
    for args in (['RESUME=True'], ['SAVE_MODEL=False', 'CURVE_PATH=None']):
        refused = main_in_process([*LONG, *args], tmp_path)
        assert refused.returncode == 2 and str(first.pid) in refused.stderr, refused.stderr
    # reading is never blocked: the last whole checkpoint loads, and evaluates
    main.load_policy(str(model))
    shown = main_in_process(['TRAIN=False', 'EVAL_EPISODES=3', 'SAVE_VIDEO=False'], tmp_path)
    assert shown.returncode == 0, shown.stderr
    first.send_signal(signal.SIGINT)                          # the first run stops, saving
    assert first.wait(timeout=120) == 130
    checkpoint = torch.load(model, weights_only=True)
    assert checkpoint['config']['SEED'] == 1
    with open(tmp_path / 'model' / 'training_log.csv') as f:
        rows = list(csv.DictReader(f))
    assert [int(r['updates']) for r in rows] == list(range(1, checkpoint['updates'] + 1))
    assert (tmp_path / 'model' / 'learning_curve.png').stat().st_size > 0
    # the locks are gone with their run: the next one trains
    assert not [name for name in os.listdir(tmp_path / 'model') if name.endswith('.lock')]
    assert main_in_process([*TINY, 'SEED=2', 'SAVE_VIDEO=False'], tmp_path).returncode == 0


def test_a_killed_run_leaves_nothing_that_refuses_the_next(tmp_path):
    model = tmp_path / 'model' / 'model.pth'
    killed = start(LONG, tmp_path)
    wait_for_its_first_checkpoint(killed, model)
    killed.send_signal(signal.SIGKILL)
    killed.wait(timeout=60)
    assert (tmp_path / 'model' / '.model.pth.lock').exists()   # left behind, held by nobody
    result = main_in_process([*TINY, 'SAVE_VIDEO=False', 'RESUME=True', 'TRAINING_EPISODES=100'], tmp_path)
    assert result.returncode == 0, result.stderr
    assert not (tmp_path / 'model' / '.model.pth.lock').exists()


def test_a_study_worker_studies_beside_a_run_then_is_refused_its_training(tiny, tmp_path):
    model = tmp_path / 'model.pth'
    model.write_bytes(b'a run is writing this')
    with files.held_for_writing({'MODEL_PATH': str(model)}):      # held by this process
        result = main_in_process([*tiny, 'FINETUNE=True', 'FINETUNE_TRIALS=1', 'FINETUNE_SEEDS=1',
                           'FINETUNE_STEPS=3000', f'STORAGE={tmp_path}/study.log',
                           f'PARAMS_PATH={tmp_path}/params.pkl', f'MODEL_PATH={model}',
                           'SAVE_VIDEO=False', 'LOG_PATH=None', 'CURVE_PATH=None'], tmp_path)
    assert result.returncode == 2
    assert f"MODEL_PATH={model}: another run (process {os.getpid()}) is writing it" in result.stderr
    assert 'The study holds its 1 trials' in result.stdout and (tmp_path / 'params.pkl').exists()
    assert model.read_bytes() == b'a run is writing this'


@pytest.mark.parametrize('flag, folder', [('MODEL_PATH', 'model'), ('LOG_PATH', 'model'),
                                          ('CURVE_PATH', 'model'), ('VIDEO_PATH', 'model'),
                                          ('PARAMS_PATH', 'model'), ('STORAGE', 'study.log')])
def test_a_path_flag_that_names_a_folder_is_refused_before_any_work(tiny, tmp_path, flag, folder):
    (tmp_path / folder).mkdir()
    study = ['FINETUNE=True', 'TRAIN=False'] if flag in ('PARAMS_PATH', 'STORAGE') else []
    result = main_in_process([*tiny, *study, f'{flag}={folder}'], tmp_path)
    assert result.returncode == 2
    assert result.stderr == (f"main.py: error: {flag}={folder}: is a folder; give the path of a "
                             f"file (in it, or elsewhere)\n")
    assert 'Training on' not in result.stdout and 'Optimizing' not in result.stdout
    assert os.listdir(tmp_path) == [folder] and os.listdir(tmp_path / folder) == []


def test_a_folder_to_evaluate_is_named_as_a_folder(tmp_path):
    result = main_in_process(['TRAIN=False', f'MODEL_PATH={tmp_path}'], tmp_path)
    assert result.returncode == 2 and 'MODEL_PATH=' in result.stderr and 'is a folder' in result.stderr
    assert 'no such file' not in result.stderr


@pytest.mark.parametrize('flag', ['MODEL_PATH', 'LOG_PATH', 'CURVE_PATH', 'VIDEO_PATH', 'PARAMS_PATH', 'STORAGE'])
def test_a_path_flag_that_names_a_fifo_is_refused_before_any_work_and_left_as_it_is(tiny, tmp_path, flag):
    # a FIFO stands for every file that is not a regular one (/dev/null, /dev/full, a socket):
    # a whole-or-nothing write would rename its temporary file over it
    fifo = tmp_path / ('study.log' if flag == 'STORAGE' else 'out.mp4')
    os.mkfifo(fifo)
    study = ['FINETUNE=True', 'TRAIN=False'] if flag in ('PARAMS_PATH', 'STORAGE') else []
    result = main_in_process([*tiny, *study, f'{flag}={fifo}'], tmp_path)
    assert result.returncode == 2
    assert result.stderr == (f"main.py: error: {flag}={fifo}: is not a regular file (a device, a "
                             f"FIFO or a socket); give the path of a file\n")
    assert 'Training on' not in result.stdout and 'Optimizing' not in result.stdout
    assert os.listdir(tmp_path) == [fifo.name] and stat.S_ISFIFO(os.lstat(fifo).st_mode)


@pytest.mark.parametrize('path', ['model/car.webm', 'model/car', 'model/car.mp4.bak'])
def test_a_video_path_the_writer_cannot_encode_is_refused_before_any_work(tiny, tmp_path, path):
    result = main_in_process([*tiny, f'VIDEO_PATH={path}'], tmp_path)
    assert result.returncode == 2 and result.stderr.startswith(f"main.py: error: VIDEO_PATH={path}: a video is written as")
    assert len(result.stderr.splitlines()) == 1 and os.listdir(tmp_path) == []
    # with SAVE_VIDEO=False no video is written, and VIDEO_PATH is not read
    assert main_in_process([*tiny, f'VIDEO_PATH={path}', 'SAVE_VIDEO=False', 'MAX_ENV_STEPS=500'],
                           tmp_path).returncode == 0


@pytest.mark.parametrize('path', ['model/car.mkv', 'model/car.GIF'])
def test_every_video_suffix_it_accepts_is_written(tmp_path, path):
    frames = [np.full((400, 600, 3), i, dtype=np.uint8) for i in range(0, 250, 50)]
    files.write_video(str(tmp_path / path), frames, fps=30)
    assert len(imageio.mimread(tmp_path / path)) in (len(frames), len(frames[::2]))   # a GIF: every other
