"""What a real run needs besides the article's algorithm, one module per concern.

main.py holds the article: its flags, networks, returns, REINFORCE with its loop, schedule
and stop rule, evaluation, the Optuna `Optimizer` and the run. This package holds the rest; a
reader of main.py crosses into it only where main.py says what is done there (the vector env's
step and the action hold: gymnasium's equations, named in main.py's 4.5):

  command_line    the flags from the command line, the variants, their checks, --help
  preflight       the checks before any work that need the disk, the screen or a checkpoint
  memory          what the flags that size tensors and envs would need, against what is free
  envs            the environments behind one interface: gymnasium's, with frames; the action
                  hold (ActionRepeat); the vector env
  episodes        an episode in progress, recorded as packed arrays; a batch in chunks
  files           atomic writes, path checks, locks, the params file, the video file
  checkpoints     the checkpoint: what it holds, saving, loading, resuming exactly
  training_run    REINFORCE.train's loop besides the algorithm: lines, log, checkpoints, Ctrl-C
  training_log    the training log (a CSV row per update) and the learning curve
  progress        what a person sees: progress lines and bar, Ctrl-C and SIGTERM, the summary
  study           the Optuna study's storage, its measure of a trial's seed, budget, pruner,
                  heartbeat and plots
  cpu             PyTorch's devices: DEVICE's choice; the CPU's threads and oneDNN
  errors          the errors main() turns into exit statuses, the NaN check, the end of the process

Nothing here imports main: what a function needs of main.py (the config, a trainer, the
policy classes) it takes as an argument.
"""
