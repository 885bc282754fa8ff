"""The errors that main() turns into an exit status and a one-line message (exit_status), the NaN
check, and the end of the process (exit_process)."""
import gc
import signal
import sys

import numpy as np
import torch


class UsageError(Exception):
    """Bad input from the user: main() prints it on one line and exits with status 2."""


class TrainingDiverged(Exception):
    """A loss or a weight became NaN or inf: main() prints it on one line and exits with status 3;
    an Optuna trial that raises it is marked FAIL and the study goes on."""


# The signals that stop a run as Ctrl-C does: Ctrl-C itself, and SIGTERM (docker stop, systemd,
# a batch scheduler, `timeout`).
STOP_SIGNALS = (signal.SIGINT, signal.SIGTERM)


class Interrupted(KeyboardInterrupt):
    """Ctrl-C (SIGINT) or SIGTERM (what `docker stop`, systemd, a batch scheduler and `timeout`
    send) stopped the run, after it saved what it had: main() exits with 128 + the signal's
    number, 130 for Ctrl-C and 143 for SIGTERM, as a shell reports a process the signal ended.
    A KeyboardInterrupt, so that whatever Ctrl-C stops (an Optuna trial) stops the same way."""

    def __init__(self, signum):
        super().__init__(signal_name(signum))
        self.signum = signum

    @property
    def exit_status(self):
        return 128 + self.signum


def exit_status(work):
    """Runs work() and returns the process's exit status: 0 done; 2 refused input (UsageError) and
    3 a diverged run (TrainingDiverged), each said in one line on stderr; 128 + the signal after
    Ctrl-C (130) or SIGTERM (143), once the run saved what it had."""
    try:
        work()
    except (UsageError, TrainingDiverged) as e:
        print(f"main.py: error: {one_line(str(e))}", file=sys.stderr)
        return 2 if isinstance(e, UsageError) else 3
    except KeyboardInterrupt as e:
        return e.exit_status if isinstance(e, Interrupted) else 130
    return 0


def exit_process(status):
    """Ends `python main.py` with status. Python's last garbage collection walks every object that
    torch and its compiler made, about a second (benchmarks: whole_run); frozen first, they are left
    to the OS, which frees the process's memory at once. Every file is written and closed by now."""
    gc.freeze()
    sys.exit(status)


def one_line(message):
    """message with every character that would break its line or not show (a value given as
    NAME=text may hold any) written as its escape, e.g. \\x85."""
    return ''.join(c if c.isprintable() else repr(c)[1:-1] for c in message)


def signal_name(signum):
    return 'Ctrl-C' if signum == signal.SIGINT else signal.Signals(signum).name


def check_finite(what, value, env_steps):
    """Stops the run before NaN or inf losses or weights can reach the checkpoint. value: a
    number, or a network whose weights are checked."""
    if isinstance(value, torch.nn.Module):
        finite = all(torch.isfinite(p).all() for p in value.parameters())
    else:
        finite = np.isfinite(value)
    if not finite:
        raise TrainingDiverged(
            f"training diverged at env step {env_steps:,}: "
            f"the {what} became NaN or inf; a lower LEARNING_RATE or VALUE_LEARNING_RATE "
            f"usually cures it (MODEL_PATH keeps the last good checkpoint)")
