"""What REINFORCE.train's loop does besides collecting, updating, evaluating, its schedule and
its stop rule: the history of evaluations, a checkpoint at every evaluation, the training log's
rows, the progress lines and bar, and Ctrl-C or SIGTERM.
"""
import contextlib
import time

from plumbing.envs import reward_threshold
from plumbing.errors import Interrupted, signal_name
from plumbing.progress import Progress, progress_line, stop_signals_deferred


class TrainingRun:
    """One call of REINFORCE.train, around its loop:

        with TrainingRun(trainer, ...) as run:
            while True:
                run.stop_if_interrupted()
                ... collect, update; seconds = run.seconds(); a budget spent? ...
                ... an evaluation due: result = trainer.validate(pass_mark=run.pass_mark), ...
                run.after_update(episodes, stats, result, confirmation, solved, spent)

    pass_mark: where an evaluation may give up (EVAL_GIVE_UP), the lower of STOP_RETURN and the
    env's threshold, so that the log still shows when the threshold was first reached.
    max_env_steps: the bar's end; save_model: checkpoint to MODEL_PATH at every evaluation; log:
    a TrainingLog, or None; on_evaluation(record): called after each evaluation (an Optuna trial
    reports to its pruner there)."""

    def __init__(self, trainer, max_env_steps, save_model, quiet, log, on_evaluation):
        config = trainer.config
        self.trainer, self.save_model, self.log, self.on_evaluation = trainer, save_model, log, on_evaluation
        self.threshold = reward_threshold(config['ENV_ID'])
        stop = config['STOP_RETURN']
        self.pass_mark = self.threshold if stop is None else min(self.threshold, stop)
        self.bar = Progress(min(max_env_steps, config['MAX_ENV_STEPS']), trainer.env_steps, quiet)
        self.started = time.perf_counter()
        self.elapsed = 0.0            # seconds of training, as of the last update
        self.recent = []              # episodes finished since the last printed line
        self.stats = {'entropy': float('nan'), 'lag': float('nan')}   # of the last update
        self.last_line = (self.started, trainer.env_steps)
        self.signals = []             # a Ctrl-C or SIGTERM, once there has been one
        self.exits = contextlib.ExitStack()

    def __enter__(self):
        self.exits.enter_context(self.bar)
        self.signals = self.exits.enter_context(stop_signals_deferred(self.bar))
        return self

    def __exit__(self, *exc):
        self.exits.close()

    def print(self, line):
        self.bar.print(line)

    def stop_if_interrupted(self):
        """After a first Ctrl-C or SIGTERM: saves the checkpoint and raises Interrupted. Between
        two updates, the checkpoint is the whole state of the run, and RESUME=True goes on as if
        nothing had happened."""
        if not self.signals:
            return
        signum = self.signals[0]
        if self.save_model:
            path = self.trainer.config['MODEL_PATH']
            self.trainer.save_checkpoint(path)
            self.print(f"Interrupted by {signal_name(signum)} at {self.trainer.env_steps:,} env "
                       f"steps. Saved model to {path} (RESUME=True goes on from there)")
        raise Interrupted(signum)

    def seconds(self):
        """Seconds of training so far (the clock read once an update; the log's rows keep it)."""
        self.elapsed = time.perf_counter() - self.started
        return self.elapsed

    def after_update(self, episodes, stats, result, confirmation, solved, spent):
        """The update's row in the log and the bar; after an evaluation (result), its record, its
        line and the confirmation's, and the checkpoint. stats: update_policy's, None where no
        update; confirmation: the stop rule's evaluation on fresh seeds, if there was one; spent:
        whether a budget is (TRAINING_EPISODES, MAX_ENV_STEPS or MAX_TRAIN_SECONDS)."""
        self.recent += episodes
        if stats is not None:
            self.stats = stats
        if self.log is not None and episodes:
            self.log.add_update(self.trainer, episodes, self.stats, self.elapsed, result)
        self.bar.update(self.trainer.env_steps, **({} if result is None else {
            'eval': f"{result['mean']:.1f}", 'success': f"{result['success']:.0%}"}))
        if result is not None:
            self.after_evaluation(result, confirmation, solved, spent)

    def after_evaluation(self, result, confirmation, solved, spent):
        trainer = self.trainer
        record = {'episode': trainer.episode, 'env_steps': trainer.env_steps,
                  'seconds': self.elapsed, 'updates': trainer.updates, **result, 'solved': solved}
        trainer.history.append(record)
        if self.on_evaluation is not None:
            self.on_evaluation(record)
        self.print_evaluation(record)
        if confirmation is not None:
            self.print_confirmation(result, confirmation, solved)
        if self.save_model:   # after the confirmation, so that it knows the seeds that one used
            trainer.save_checkpoint(trainer.config['MODEL_PATH'])
        if self.log is not None:
            self.log.save()
        if not solved and spent:
            self.print("Stopping: the training budget is spent "
                       "(TRAINING_EPISODES, MAX_ENV_STEPS or MAX_TRAIN_SECONDS)")

    def print_evaluation(self, record):
        """The line of an evaluation, and a note the first time it reaches the env's threshold."""
        now, history = time.perf_counter(), self.trainer.history
        rate = (self.trainer.env_steps - self.last_line[1]) / (now - self.last_line[0])
        self.print(progress_line(record, self.recent, rate, self.stats))
        self.recent, self.last_line = [], (now, self.trainer.env_steps)
        if self.threshold is not None and record['mean'] >= self.threshold and \
                all(r['mean'] < self.threshold for r in history[:-1]):
            self.print(f"  first evaluation at or above the env's threshold ({self.threshold:g}) "
                       f"after {record['env_steps']:,} steps, {record['seconds']:.1f} s")

    def print_confirmation(self, result, confirmation, solved):
        """The line of the stop rule: an evaluation at STOP_RETURN, and its confirmation."""
        config = self.trainer.config
        found = (f"{confirmation['mean']:.1f}" if confirmation['complete']
                 else f"below {confirmation['mean']:.1f}, given up")
        self.print(f"{'Stopping' if solved else 'Not confirmed, going on'}: evaluation "
                   f"{result['mean']:.1f} reached STOP_RETURN ({config['STOP_RETURN']:g}); on "
                   f"{config['CONFIRM_EPISODES']} fresh seeds {found}")
