"""Bad input, generated (Hypothesis) rather than listed: every flag given values of its type and
far outside it, RESUME with every flag changed, params files of any contents, and checkpoints cut
short, with bytes flipped, or with entries of the wrong shape, type, or missing. Each is refused
in one line with exit status 2 before any work, every file left as it was; or it is accepted and
runs on a tiny budget. Never a traceback, never a half-written file.

A run that is accepted may still diverge (a learning rate of 1e300): that is exit status 3, in
one line too, with the last good checkpoint kept (test_runs.py). The examples are the same on
every run (conftest.py's profile); each test says how many it draws."""
import hashlib
import io
import os
import pickle
import shutil
import stat
import tempfile

import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

import main
from plumbing import checkpoints
from plumbing.checkpoints import SAVED_STATE_FLAGS
from plumbing.command_line import OPTIONAL_FLAGS
from plumbing.files import PATH_FLAGS
from conftest import ROOT, TINY, main_in_process

# Every example runs main.py in a folder of its own on this budget: one update at most (4 envs'
# first episodes, cut at 300 env steps, end at 1,200), 3-episode evaluations, a study of one
# trial of one seed. Its paths are in the folder, where the files a run reads lie ready (FOLDER).
BASE = [*TINY, 'MAX_ENV_STEPS=1500', 'SAVE_VIDEO=False', 'CURVE_PATH=None',
        'MODEL_PATH=model/m.pth', 'LOG_PATH=model/log.csv', 'VIDEO_PATH=model/car.gif',
        'PARAMS_PATH=params.pkl', 'STORAGE=study.log', 'FINETUNE_TRIALS=1', 'FINETUNE_SEEDS=1',
        'FINETUNE_STEPS=2000']
# What a flag's value reads while it is the one drawn (a path flag's file is written only then)
WHEN_DRAWN = {'VIDEO_PATH': ['SAVE_VIDEO=True'], 'CURVE_PATH': []}

# Texts that are no value of any type, or are only at a stretch
JUNK = st.sampled_from(['', ' ', 'none', 'nan', 'inf', '-inf', '1e999', '0x10', '1__0', '١٢', 'é',
                        '🚗', '--', '=', '1.5', '-0', "'", 'True False']) | st.text(max_size=12)
HUGE = [2 ** 31, 2 ** 32, 2 ** 63, 10 ** 12, 10 ** 30, -10 ** 12]
INTS = st.integers(-5, 64) | st.sampled_from(HUGE)
FLOATS = st.floats(-2, 2) | st.floats(allow_nan=True, allow_infinity=True)
# A file's name: no folder in it (so that no example writes outside its own folder), any
# unicode, up to past what a file system takes
NAMES = st.text(st.characters(blacklist_characters='/\0'), min_size=1, max_size=300).filter(
    lambda name: name not in ('.', '..'))
PATHS = st.sampled_from(['', 'a_folder', 'a_folder/', 'a_file', 'a_fifo', 'a_file/x.pth',
                         'new_folder/x.pth', 'x.pth', 'x.log', 'x.mp4', 'x.webm', 'x.GIF']) | NAMES
CHOICES = {'RENDER_MODE': ['None', 'human', 'rgb_array'],
           'ENV_ID': ['MountainCar-v0', 'MountainCarContinuous-v0', 'CartPole-v1', 'NoSuchEnv-v9'],
           'POLICY': ['mlp', 'lstm', 'cnn', 'transformer'], 'DEVICE': ['auto', 'cpu', 'cuda', 'mps', 'tpu'],
           'STUDY_NAME': ['reinforce', 'another']}


def value_texts(name):
    """NAME=text for flag name: values of its type, values far outside it, and junk."""
    kind = OPTIONAL_FLAGS.get(name, type(main.default_config()[name]))
    if name in PATH_FLAGS:
        texts = PATHS | PATHS.map(lambda path: path + '.log')
    elif name in CHOICES:
        texts = st.sampled_from(CHOICES[name]) | JUNK
    elif kind is bool:
        texts = st.sampled_from(['True', 'False', 'true', '0', '1', 'yes', 'no', 'maybe']) | JUNK
    elif kind is int:
        texts = INTS.map(str) | FLOATS.map(repr) | JUNK
    else:
        texts = FLOATS.map(repr) | INTS.map(str) | JUNK
    return texts | st.just('None') if name in OPTIONAL_FLAGS else texts


def snapshot(folder):
    """Every file and folder under folder: its kind and, for a regular file, its contents' hash."""
    found = {}
    for top, folders, names in os.walk(folder):
        for name in folders + names:
            path = os.path.join(top, name)
            mode = os.lstat(path).st_mode
            digest = None
            if stat.S_ISREG(mode):
                with open(path, 'rb') as f:
                    digest = hashlib.sha256(f.read()).hexdigest()
            found[os.path.relpath(path, folder)] = (stat.S_IFMT(mode), digest)
    return found


@pytest.fixture(scope='module')
def base_checkpoint(tmp_path_factory):
    """A checkpoint of the BASE run, which RESUME=True with BASE's flags goes on from."""
    folder = tmp_path_factory.mktemp('base')
    ran = main_in_process(BASE, folder)
    assert ran.returncode == 0, ran.stderr
    return folder / 'model' / 'm.pth'


def read_bytes(path):
    with open(path, 'rb') as f:
        return f.read()


def example_folder(checkpoint):
    """A fresh folder holding what an example's run may read: the checkpoint (its path, or its
    bytes), the shipped params file, a regular file, a folder and a FIFO."""
    folder = tempfile.mkdtemp(prefix='bad-input-')
    os.makedirs(os.path.join(folder, 'model'))
    with open(os.path.join(folder, 'model', 'm.pth'), 'wb') as f:
        f.write(checkpoint if isinstance(checkpoint, bytes) else read_bytes(checkpoint))
    shutil.copy(os.path.join(ROOT, 'params.pkl'), os.path.join(folder, 'params.pkl'))
    os.makedirs(os.path.join(folder, 'a_folder'))
    with open(os.path.join(folder, 'a_file'), 'w') as f:
        f.write('a file of its own')
    os.mkfifo(os.path.join(folder, 'a_fifo'))
    return folder


def run_and_check(args, folder):
    """Runs main.py with args in folder: refused in one line with exit 2 and every file as it
    was, or run (exit 0, or 3 where it diverged, in one line) with no temporary file left and a
    checkpoint, if any, that loads. Any traceback fails the test. Returns what it printed."""
    before = snapshot(folder)
    ran = main_in_process(args, folder)
    lines = ran.stderr.strip().splitlines()
    # whatever the outcome, what is not a file stays what it is (nothing renamed over a FIFO)
    assert stat.S_ISFIFO(os.lstat(os.path.join(folder, 'a_fifo')).st_mode), args
    assert os.path.isdir(os.path.join(folder, 'a_folder')), args
    if ran.returncode == 2:
        assert len(lines) == 1 and lines[0].startswith('main.py: error: ') and '=' in lines[0], ran
        assert 'Training on' not in ran.stdout, ran.stdout
        assert snapshot(folder) == before, (args, ran.stderr)
    else:
        assert ran.returncode in (0, 3), ran
        assert ran.returncode == 0 or (len(lines) == 1 and 'training diverged' in lines[0]), ran
        assert not [name for name in snapshot(folder) if '.tmp' in name]
        model = os.path.join(folder, 'model', 'm.pth')
        if ran.returncode == 0 and os.path.isfile(model):
            checkpoints.read(model)
    return ran


@pytest.mark.parametrize('name', main.FLAGS)
@settings(max_examples=4)
@given(data=st.data())
def test_every_flag_with_any_value_is_refused_in_one_line_or_runs(base_checkpoint, name, data):
    text = data.draw(value_texts(name), label=name)
    folder = example_folder(base_checkpoint)
    try:
        run_and_check([*BASE, *WHEN_DRAWN.get(name, []), f'{name}={text}'], folder)
    finally:
        shutil.rmtree(folder)


# Every kind of path there is, for every path flag (drawn at random, 4 examples of a flag might
# miss one): missing, empty, a folder, a FIFO (as /dev/null is not a file), under a file, in a
# folder still to be made, and what its suffix makes it (.log: a journal; .webm: no video here)
KINDS_OF_PATH = ['', 'a_folder', 'a_folder/', 'a_fifo', 'a_file/x', 'new_folder/x.mp4', 'x.log', 'x.webm']


@pytest.mark.parametrize('path', KINDS_OF_PATH)
@pytest.mark.parametrize('name', PATH_FLAGS)
def test_every_path_flag_with_every_kind_of_path_is_refused_in_one_line_or_runs(base_checkpoint, name, path):
    folder = example_folder(base_checkpoint)
    try:
        run_and_check([*BASE, *WHEN_DRAWN.get(name, []), f'{name}={path}'], folder)
    finally:
        shutil.rmtree(folder)


@pytest.mark.parametrize('name', [n for n in main.FLAGS if n != 'RESUME'])
@settings(max_examples=3)
@given(data=st.data())
def test_resume_with_any_flag_changed_is_refused_or_goes_on_and_says_what_changed(base_checkpoint, name, data):
    """A flag that built the networks or the saved state (SAVED_STATE_FLAGS) changed is refused;
    any other is accepted, and the line that says the run resumes names it."""
    args = [*BASE, 'RESUME=True', *WHEN_DRAWN.get(name, []), f'{name}={data.draw(value_texts(name))}']
    folder = example_folder(base_checkpoint)
    try:
        ran = run_and_check(args, folder)
    finally:
        shutil.rmtree(folder)
    if ran.returncode == 2:
        return
    config, trained = main.parse_flags(args), main.parse_flags(BASE)   # BASE trained the checkpoint
    changed = config[name] != trained[name]
    assert not (changed and name in SAVED_STATE_FLAGS), ran.stdout
    if config['TRAIN']:            # TRAIN=False evaluates the checkpoint: nothing resumes
        [resumed] = [line for line in ran.stdout.splitlines() if line.startswith('Resuming from ')]
        assert (f' {name}=' in resumed) == changed, resumed


# What a params file may hold: dicts of flag names (the study's, any other, none) and values of
# any type; or anything else a pickle holds; or bytes that are no pickle at all
PARAM_VALUES = st.none() | st.booleans() | INTS | FLOATS | st.text(max_size=6) | st.lists(INTS, max_size=2)
PARAMS = (st.dictionaries(st.sampled_from(main.FLAGS) | st.text(max_size=8), PARAM_VALUES, max_size=4)
          | st.dictionaries(st.sampled_from(list(main.Optimizer.SEARCH_SPACE)), INTS | FLOATS | st.none(),
                            min_size=1, max_size=5)
          | st.lists(PARAM_VALUES, max_size=3) | st.tuples(INTS, FLOATS) | INTS | st.text() | st.none())
PARAMS_FILES = PARAMS.map(pickle.dumps) | st.binary(max_size=64)


@settings(max_examples=60)
@given(contents=PARAMS_FILES)
def test_any_params_file_is_refused_in_one_line_or_trains_with_its_flags(base_checkpoint, contents):
    folder = example_folder(base_checkpoint)
    try:
        with open(os.path.join(folder, 'params.pkl'), 'wb') as f:
            f.write(contents)
        ran = run_and_check([*BASE, 'LOAD_PARAMS=True'], folder)
    finally:
        shutil.rmtree(folder)
    if ran.returncode == 0:
        assert 'Training with the tuned flags from params.pkl: ' in ran.stdout, ran.stdout


def entries(value, path=()):
    """Every entry of a checkpoint's nested dicts and lists, as the path of keys to it."""
    found = [path] if path else []
    items = value.items() if isinstance(value, dict) else enumerate(value) \
        if isinstance(value, (list, tuple)) else []
    for key, inner in items:
        found += entries(inner, (*path, key))
    return found


def replaced(value, path, new):
    """A copy of the nested value with the entry at path replaced by new (None: removed)."""
    if not path:
        return new
    key, rest = path[0], path[1:]
    if isinstance(value, dict):
        copy = dict(value)
        if new is None and not rest:
            del copy[key]
        else:
            copy[key] = replaced(value[key], rest, new)
        return copy
    copy = list(value)
    if new is None and not rest:
        del copy[key]
    else:
        copy[key] = replaced(value[key], rest, new)
    return type(value)(copy)


DTYPES = [torch.float32, torch.float64, torch.float16, torch.int64, torch.int32, torch.uint8, torch.bool]
TENSORS = st.builds(lambda shape, dtype: torch.zeros(shape, dtype=dtype),
                    st.lists(st.integers(0, 5), max_size=3), st.sampled_from(DTYPES))
ENTRY_VALUES = TENSORS | st.none() | PARAM_VALUES | st.dictionaries(st.text(max_size=4), INTS, max_size=2)


@st.composite
def broken_checkpoints(draw, checkpoint_bytes):
    """The BASE checkpoint's bytes cut short or with bytes flipped, or its contents with one entry
    removed or replaced by another value (a tensor of another shape or type, a number, text)."""
    how = draw(st.sampled_from(['cut', 'flip', 'entry']))
    if how == 'cut':
        return checkpoint_bytes[:draw(st.integers(0, len(checkpoint_bytes) - 1))]
    if how == 'flip':
        flipped = bytearray(checkpoint_bytes)
        for i in draw(st.lists(st.integers(0, len(flipped) - 1), min_size=1, max_size=8)):
            flipped[i] ^= draw(st.integers(1, 255))
        return bytes(flipped)
    saved = torch.load(io.BytesIO(checkpoint_bytes), weights_only=True)
    top = draw(st.sampled_from(sorted(saved)))      # each part of the checkpoint as likely
    path = draw(st.sampled_from([p for p in entries(saved) if p[0] == top]))
    new = draw(ENTRY_VALUES)          # None: the entry removed
    out = io.BytesIO()
    torch.save(replaced(saved, path, new), out)
    return out.getvalue()


# RESUME trains 1,500 env steps past the checkpoint: an update, whose Adam step reads the moments
@pytest.mark.parametrize('use', [['TRAIN=False'], ['RESUME=True', 'MAX_ENV_STEPS=3000']],
                         ids=['evaluate', 'resume'])
@settings(max_examples=60)
@given(data=st.data())
def test_any_broken_checkpoint_is_refused_in_one_line_or_used(base_checkpoint, use, data):
    folder = example_folder(data.draw(broken_checkpoints(read_bytes(base_checkpoint))))
    try:
        run_and_check([*BASE, *use], folder)
    finally:
        shutil.rmtree(folder)
