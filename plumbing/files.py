"""Files: writes that never leave half a file, paths checked before any work, a lock that keeps a
second run off a run's files, the params file, and the video file.

A checkpoint's contents are in checkpoints.py; the training log's in training_log.py.
"""
import contextlib
import os
import pickle
import re
import shutil
import signal
import threading

import filelock
import numpy as np

from plumbing.command_line import OPTIONAL_FLAGS
from plumbing.errors import STOP_SIGNALS, UsageError

# The flags that name a file (STORAGE too, where it is a journal file's path).
PATH_FLAGS = ('MODEL_PATH', 'PARAMS_PATH', 'VIDEO_PATH', 'LOG_PATH', 'CURVE_PATH', 'PICTURE_PATH',
              'STORAGE')


# --- writing a file whole, or not at all -----------------------------------------------------

def atomic_write(path, write, by_name=False):
    """Writes path through a temporary file in the same folder, then renames it into place:
    a failed write never leaves a half-written file, nor harms the old one. Ctrl-C waits until
    the file is in place, and so does SIGTERM (torch.save interrupted midway fails with an
    error of its own).
    write(f) gets the open temporary file, or with by_name=True its path."""
    folder = os.path.dirname(os.path.abspath(path))
    os.makedirs(folder, exist_ok=True)
    root, ext = os.path.splitext(os.path.basename(path))
    tmp_path = os.path.join(folder, f".{root}.tmp{os.getpid()}{ext}")
    with stop_signals_held_back():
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


@contextlib.contextmanager
def stop_signals_held_back():
    """Holds a Ctrl-C (SIGINT) or a SIGTERM back until the block is done, then delivers it."""
    if threading.current_thread() is not threading.main_thread():
        yield            # signals reach the main thread only
        return
    received = []
    previous = {signum: signal.signal(signum, lambda signum, frame: received.append(signum))
                for signum in STOP_SIGNALS}
    try:
        yield
    finally:
        for signum, handler in previous.items():
            signal.signal(signum, handler)
        for signum in received:
            signal.raise_signal(signum)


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


# --- paths checked before any work -----------------------------------------------------------

def check_path(flag, path):
    """Refuses a path that names a folder, or anything else that exists and is not a regular file
    (a device such as /dev/null, a FIFO, a socket): a file is wanted there, and a whole-or-nothing
    write would rename its temporary file over whatever is there."""
    if not path or path.endswith(os.sep) or '\0' in path:
        raise UsageError(f"{flag}={path!r}: not the path of a file; give one, e.g. {flag}=model/name")
    if os.path.isdir(path):
        raise UsageError(f"{flag}={path}: is a folder; give the path of a file (in it, or elsewhere)")
    if len(os.fsencode(os.path.basename(path))) + LONGEST_SUFFIX > NAME_MAX:
        raise UsageError(f"{flag}={path}: its file name is too long for the files written beside "
                         f"it; give a name of at most {NAME_MAX - LONGEST_SUFFIX} bytes")
    if os.path.exists(path) and not os.path.isfile(path):
        raise UsageError(f"{flag}={path}: is not a regular file (a device, a FIFO or a socket); "
                         f"give the path of a file")


# The longest name a file system here takes, and what a write adds to the name of the file it
# writes beside it (atomic_write's '.NAME.tmp<pid>', the lock's '.NAME.holder')
NAME_MAX = 255
LONGEST_SUFFIX = len('..tmp4194304') + 1


# What write_video writes: imageio's GIF, or ffmpeg's H.264 in one of these containers.
VIDEO_SUFFIXES = ('.mp4', '.mov', '.mkv', '.avi', '.gif')


def check_video_path(path):
    """Refuses a VIDEO_PATH that write_video cannot encode (ffmpeg's H.264 fits no .webm), before
    a run trains for minutes and then fails at its last step."""
    if not path.lower().endswith(VIDEO_SUFFIXES):
        raise UsageError(f"VIDEO_PATH={path}: a video is written as {', '.join(VIDEO_SUFFIXES)}; "
                         "give a path ending in one of them")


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


# --- one run at a time on a file -------------------------------------------------------------

@contextlib.contextmanager
def held_for_writing(paths):
    """Holds each of paths ({flag: path}) for this process while the block runs: an OS lock
    (filelock's, on every platform) on a file beside it, .NAME.lock, and this process's id in
    .NAME.holder. A second run that would write one of them is refused before it does anything,
    with the holder's process id; reading the files is never blocked. The OS drops a lock when
    its process ends, however it ends, so a killed run leaves at most a lock file that nobody
    holds, which refuses no one."""
    with contextlib.ExitStack() as held:
        for flag, path in paths.items():
            held.enter_context(lock_beside(flag, path))
        yield


@contextlib.contextmanager
def lock_beside(flag, path):
    folder = os.path.dirname(os.path.abspath(path))
    os.makedirs(folder, exist_ok=True)
    lock_path = os.path.join(folder, f".{os.path.basename(path)}.lock")
    holder_path = os.path.join(folder, f".{os.path.basename(path)}.holder")
    lock = filelock.FileLock(lock_path, timeout=0)
    try:
        lock.acquire()
    except filelock.Timeout:
        raise UsageError(f"{flag}={path}: another run (process {holder_of(holder_path)}) is writing "
                         f"it; wait for it to end, or give this run another {flag}") from None
    try:
        # the id in a file of its own: on Windows, the locked file cannot be read by another process
        with open(holder_path, 'w') as f:
            f.write(str(os.getpid()))
        yield
    finally:
        with contextlib.suppress(OSError):
            os.remove(holder_path)
        # Removed while still held (filelock's acquire sees a removed file and does not take it),
        # so that no other run holds this path meanwhile; on Windows, filelock's release removes it.
        with contextlib.suppress(OSError):
            os.remove(lock_path)
        lock.release()


def holder_of(holder_path):
    """The process id that the run holding a lock wrote beside it ('unknown' if it has not yet)."""
    try:
        with open(holder_path) as f:
            return f.read().strip() or 'unknown'
    except OSError:
        return 'unknown'


# --- the params file -------------------------------------------------------------------------

class RefuseEveryClass(pickle.Unpickler):
    """A params file holds a dict of numbers; a pickle that names any class could run code."""

    def find_class(self, module, name):
        raise pickle.UnpicklingError(f"refused to load {module}.{name}")


def load_params(path, config, check_config, tuned_flags):
    """The tuned flags in a params file, e.g. {'LEARNING_RATE': 0.001, 'NUM_ENVS': 8}, checked
    against config: each must be one of tuned_flags (the study's), of the flag's type, and pass
    check_config."""
    if not os.path.isfile(path):
        raise UsageError(f"PARAMS_PATH={path}: no such file; write one with FINETUNE=True")
    try:
        with open(path, 'rb') as f:
            params = RefuseEveryClass(f).load()
    except Exception as e:
        raise UsageError(f"PARAMS_PATH={path}: not a params file ({type(e).__name__})") from None
    if not isinstance(params, dict):
        raise UsageError(f"PARAMS_PATH={path}: expected a dict of flag names and values")
    for name, value in params.items():
        if name not in tuned_flags:
            raise UsageError(f"PARAMS_PATH={path}: {name!r} is not one of the study's flags (a "
                             "params file maps them to values; write a new one with FINETUNE=True)")
        kind = OPTIONAL_FLAGS.get(name, type(config[name]))
        if value is None and name in OPTIONAL_FLAGS:
            continue        # None: an optional flag off (no clipping, a constant rate)
        if isinstance(value, bool) or not isinstance(value, int if kind is int else (int, float)):
            raise UsageError(f"PARAMS_PATH={path}: {name}={value!r}: must be "
                             + ('an integer' if kind is int else 'a number'))
    try:
        check_config({**config, **params})
    except UsageError as e:
        raise UsageError(f"PARAMS_PATH={path}: {e}") from None
    return params


def save_params_file(path, params):
    """params as a plain dict of flag names and Python ints, floats and None."""
    plain = {name: None if v is None else int(v) if isinstance(v, (int, np.integer)) else float(v)
             for name, v in params.items()}
    atomic_write(path, lambda f: pickle.dump(plain, f))


# --- the video -------------------------------------------------------------------------------

def write_video(path, frames, fps):
    """frames (600x400 RGB arrays) as an mp4 with imageio, or for a path ending in .gif a looping
    GIF of every other frame at half size (the README's car)."""
    import imageio.v2 as imageio  # imported here: only a run that records needs ffmpeg

    def write(tmp_path):
        if path.lower().endswith('.gif'):
            imageio.mimwrite(tmp_path, [f[::2, ::2] for f in frames[::2]], duration=2000 / fps, loop=0)
        else:   # macro_block_size=1 keeps the 600x400 frames as they are (ffmpeg would resize them)
            imageio.mimwrite(tmp_path, frames, fps=fps, macro_block_size=1)
    atomic_write(path, write, by_name=True)
