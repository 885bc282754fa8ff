"""The two errors that main() turns into an exit status and a one-line message."""
import numpy as np
import torch


class UsageError(Exception):
    """Bad input from the user: main() prints it on one line and exits with status 2."""


class TrainingDiverged(Exception):
    """A loss or a weight became NaN or inf: main() prints it on one line and exits with status 3;
    an Optuna trial that raises it is marked FAIL and the study goes on."""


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
