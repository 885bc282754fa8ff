"""The checks a run makes before any work that need more than the flags: the screen, the files
it will read, and the files it will write. check_config (command_line.py) has seen the flags."""
import os
import sys

from plumbing import checkpoints
from plumbing.errors import UsageError
from plumbing.files import (PATH_FLAGS, check_path, check_video_path, check_writable,
                            remove_stale_temporaries)
from plumbing.memory import check_memory


def check_before_any_work(config, load_params, build_networks, make_env, build_trainer):
    """Refuses, before any work, what check_config cannot see: a missing display, a path flag
    that names a folder or a device, files this run will read that are not what they should be (a
    checkpoint to evaluate on another env than its own, or to resume under flags it cannot go
    on with), flags that need more memory than is free, and files it will write that cannot be.
    Removes the temporary files of killed writes. main.py's load_params(path, config),
    build_networks(config, env, device), make_env(env_id, ...) and build_trainer(config, device)
    make the checks: they build what the run would build."""
    if config['RENDER_MODE'] == 'human' and not has_display():
        raise UsageError("RENDER_MODE=human: no display here (no DISPLAY or WAYLAND_DISPLAY, or "
                         "SDL_VIDEODRIVER=dummy); use RENDER_MODE=None and watch the video at VIDEO_PATH")
    for flag in PATH_FLAGS:
        if config[flag] is not None and (flag != 'STORAGE' or config[flag].endswith('.log')):
            check_path(flag, config[flag])
    if config['SAVE_VIDEO']:
        check_video_path(config['VIDEO_PATH'])
    if config['LOAD_PARAMS'] and not config['FINETUNE']:      # the flags the run will train with
        config = config.updated(load_params(config['PARAMS_PATH'], config), config['PARAMS_PATH'])
    evaluated_class = None        # the policy class of the checkpoint that TRAIN=False evaluates
    if (not config['TRAIN'] and not config['FINETUNE']) or config['RESUME']:
        saved = checkpoints.read(config['MODEL_PATH'])
        if config['RENDER_MODE'] == 'human' and saved.get('policy_class') == 'CNNPolicyNetwork':
            raise UsageError("RENDER_MODE=human: a CNNPolicyNetwork renders its frames off-screen; "
                             "watch the video at VIDEO_PATH")
        if not config['TRAIN']:
            check_trained_as_told(config, saved)
            evaluated_class = saved.get('policy_class', 'PolicyNetwork')
    check_memory(config, build_networks, make_env, evaluated_class)   # a study's trials train too
    if config['TRAIN'] and config['RESUME']:     # the checkpoint put back into a trainer, and away
        trainer = build_trainer(config, 'cpu')
        try:
            trainer.load_checkpoint(config['MODEL_PATH'])
        finally:
            trainer.envs.close()
    for flag in written_flags(config):
        check_writable(flag, config[flag])
        remove_stale_temporaries(config[flag])


def check_trained_as_told(config, saved):
    """A checkpoint is evaluated on the env it was trained on, with its own network: an ENV_ID or
    POLICY on the command line that says otherwise is refused (main.py's own lines are not
    asked: run() says which env it evaluates on)."""
    trained = {'ENV_ID': saved['config'].get('ENV_ID', 'MountainCar-v0'),
               'POLICY': saved['config'].get('POLICY', 'mlp')}
    for flag, value in trained.items():
        if config.origins.get(flag) == 'the command line' and config[flag] != value:
            raise UsageError(f"{flag}={config[flag]}: MODEL_PATH={config['MODEL_PATH']} was trained "
                             f"with {flag}={value}, and is evaluated on what it was trained on; "
                             f"leave {flag} out, or train a policy with {flag}={config[flag]}")


def written_flags(config):
    """The flags naming the files this run writes (the study's plots aside)."""
    writes = {'MODEL_PATH': config['TRAIN'] and config['SAVE_MODEL'],
              'LOG_PATH': config['TRAIN'] and config['LOG_PATH'] is not None,
              'CURVE_PATH': config['TRAIN'] and config['CURVE_PATH'] is not None,
              'PICTURE_PATH': config['TRAIN'] and config['PICTURE_PATH'] is not None
              and config['POLICY'] != 'cnn',
              'VIDEO_PATH': config['SAVE_VIDEO'], 'PARAMS_PATH': config['FINETUNE'],
              'STORAGE': config['FINETUNE'] and config['STORAGE'].endswith('.log')}
    return [flag for flag, on in writes.items() if on]


def training_files(config):
    """{flag: path} of the files a training run writes, which no second run may write at the
    same time: the checkpoint, the log, the curve and the picture."""
    return {flag: config[flag] for flag in written_flags(config)
            if flag in ('MODEL_PATH', 'LOG_PATH', 'CURVE_PATH', 'PICTURE_PATH')}


def has_display():
    """Whether a window can open: pygame on Linux needs an X or Wayland display."""
    if os.environ.get('SDL_VIDEODRIVER') in ('dummy', 'offscreen'):
        return False
    if sys.platform.startswith('linux'):
        return bool(os.environ.get('DISPLAY') or os.environ.get('WAYLAND_DISPLAY'))
    return True
