"""PyTorch's devices: the one a run uses (DEVICE), and the CPU settings that a run changes for a
block of code and puts back after it."""
import contextlib

import torch

from plumbing.errors import UsageError


def choose_device(name, policy='mlp'):
    """The device, and why it was chosen. (The article's `'cuda' if available else 'mps'`
    crashed on a machine with neither.)"""
    if name == 'auto' and policy == 'cnn':
        if torch.cuda.is_available():
            return torch.device('cuda'), "auto: the CNN's convolutions over frames run faster on a GPU"
        return torch.device('cpu'), "auto: no CUDA device here for the CNN"
    if name == 'auto':
        # 128-unit MLPs (or an LSTM) fed a few states a step: on a GPU, a copy and a kernel launch
        # per layer cost more than the arithmetic (Stable-Baselines3 warns of the same).
        return torch.device('cpu'), "auto: small MLPs run fastest on the CPU; DEVICE=cuda or mps to override"
    if name == 'cuda' and not torch.cuda.is_available():
        raise UsageError("DEVICE=cuda: no CUDA device here; use DEVICE=auto or DEVICE=cpu")
    if name == 'mps' and not torch.backends.mps.is_available():
        raise UsageError("DEVICE=mps: no Apple MPS device here; use DEVICE=auto or DEVICE=cpu")
    return torch.device(name), "DEVICE=" + name


@contextlib.contextmanager
def torch_threads(n):
    """Lets PyTorch use n CPU threads inside the block, and one after it.

    A run sets fixed thread counts, not the machine's: the count changes how float sums are
    split, and so the whole run. Only the update is big enough to gain from more threads; the
    per-step forward passes run on one, or a second thread would spin between them."""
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
