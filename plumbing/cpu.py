"""PyTorch's CPU settings that a run changes for a block of code and puts back after it."""
import contextlib

import torch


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
