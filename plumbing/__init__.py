"""What a real run needs besides the article's algorithm, one module per concern.

main.py holds the article: its flags, networks, returns, REINFORCE, evaluation, the Optuna
`Optimizer` and the run. This package holds the rest, so that a reader of main.py never has to
cross it:

  command_line    the flags from the command line, the variants, their checks, --help
  envs            the environments: the vector env, the ActionRepeat and frame wrappers
  episodes        an episode in progress, recorded as packed arrays
  files           atomic writes, path checks, locks, the params file, the video file
  checkpoints     the checkpoint: what it holds, saving, loading, resuming exactly
  study           the Optuna study's storage, budget of trials, heartbeat and plots
  progress        what a person sees: progress lines and bar, Ctrl-C, the summary
  training_log    the training log (a CSV row per update) and the learning curve
  cpu             PyTorch's CPU settings: threads and oneDNN
  errors          the two errors main() turns into exit statuses

Nothing here imports main: what a function needs of main.py (the config, a trainer, the
policy classes) it takes as an argument.
"""
