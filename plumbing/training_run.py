"""What REINFORCE.train's loop does besides collecting, updating and evaluating: the budgets, the
evaluation schedule, the history of evaluations, the stop rule's confirmation on fresh seeds, a
checkpoint at every evaluation, the training log's rows, the progress lines and bar, and Ctrl-C.
"""
import contextlib
import time

from plumbing.envs import reward_threshold
from plumbing.progress import Progress, ctrl_c_deferred, progress_line


class TrainingRun:
    """One call of REINFORCE.train, around its loop:

        with TrainingRun(trainer, ...) as run:
            while not run.over:
                run.stop_if_interrupted()
                ... collect, update ...
                result = trainer.validate(pass_mark=run.pass_mark) if run.evaluation_due() else None
                run.after_update(episodes, stats, result)

    budgets: (most episodes, most env steps, most seconds); save_model: checkpoint to MODEL_PATH
    at every evaluation; log: a TrainingLog, or None; on_evaluation(record): called after each
    evaluation (an Optuna trial reports to its pruner there)."""

    def __init__(self, trainer, budgets, save_model, quiet, log, on_evaluation):
        config = trainer.config
        self.trainer, self.save_model, self.log, self.on_evaluation = trainer, save_model, log, on_evaluation
        self.max_episodes, self.max_env_steps, self.max_seconds = budgets
        self.threshold = reward_threshold(config['ENV_ID'])
        # An evaluation may give up below the lower of the two marks, so that the log still
        # shows when the env's threshold was first reached.
        stop = config['STOP_RETURN']
        self.pass_mark = self.threshold if stop is None else min(self.threshold, stop)
        self.next_evaluation = self.next_evaluation_step()
        self.bar = Progress(min(self.max_env_steps, config['MAX_ENV_STEPS']), trainer.env_steps, quiet)
        self.started = time.perf_counter()
        self.seconds, self.out_of_budget = 0.0, False   # as of the last update
        self.recent = []              # episodes finished since the last printed line
        self.stats = {'entropy': float('nan'), 'lag': float('nan')}   # of the last update
        self.last_line = (self.started, trainer.env_steps)
        self.pressed = []             # a Ctrl-C, once there has been one
        self.over = False
        self.exits = contextlib.ExitStack()

    def __enter__(self):
        self.exits.enter_context(self.bar)
        self.pressed = self.exits.enter_context(ctrl_c_deferred(self.bar))
        return self

    def __exit__(self, *exc):
        self.exits.close()

    def print(self, line):
        self.bar.print(line)

    def stop_if_interrupted(self):
        """After a first Ctrl-C: saves the checkpoint and raises KeyboardInterrupt. Between two
        updates, the checkpoint is the whole state of the run, and RESUME=True goes on as if
        nothing had happened."""
        if not self.pressed:
            return
        if self.save_model:
            path = self.trainer.config['MODEL_PATH']
            self.trainer.save_checkpoint(path)
            self.print(f"Interrupted: saved the checkpoint to {path}")
        raise KeyboardInterrupt

    def evaluation_due(self):
        """Whether to evaluate after the update just made: at the first update after every
        EVAL_INTERVAL env steps, and once a budget is spent. (Reads the clock, once an update.)"""
        trainer = self.trainer
        self.seconds = time.perf_counter() - self.started
        self.out_of_budget = (trainer.episode >= self.max_episodes or
                              trainer.env_steps >= self.max_env_steps or self.seconds >= self.max_seconds)
        return trainer.env_steps >= self.next_evaluation or self.out_of_budget

    def next_evaluation_step(self):
        """The next multiple of EVAL_INTERVAL: runs with other batch sizes evaluate at the same
        points (the first update after each), which is where an Optuna pruner compares them."""
        interval = self.trainer.config['EVAL_INTERVAL']
        return (self.trainer.env_steps // interval + 1) * interval

    def after_update(self, episodes, stats, result):
        """The update's row in the log and the bar; after an evaluation (result), its record, its
        line, the stop rule, and the checkpoint. stats: update_policy's, None where no update."""
        self.recent += episodes
        if stats is not None:
            self.stats = stats
        if self.log is not None and episodes:
            self.log.add_update(self.trainer, episodes, self.stats, self.seconds, result)
        self.bar.update(self.trainer.env_steps, **({} if result is None else {
            'eval': f"{result['mean']:.1f}", 'success': f"{result['success']:.0%}"}))
        if result is not None:
            self.after_evaluation(result)

    def after_evaluation(self, result):
        trainer = self.trainer
        self.next_evaluation = self.next_evaluation_step()
        record = {'episode': trainer.episode, 'env_steps': trainer.env_steps,
                  'seconds': self.seconds, 'updates': trainer.updates, **result}
        trainer.history.append(record)
        if self.on_evaluation is not None:
            self.on_evaluation(record)
        self.print_evaluation(record)
        stopping = self.confirm_stop_return(result)
        if self.save_model:   # after the confirmation, so that it knows the seeds that one used
            trainer.save_checkpoint(trainer.config['MODEL_PATH'])
        if self.log is not None:
            self.log.save()
        if not stopping and self.out_of_budget:
            self.print("Stopping: the training budget is spent "
                       "(TRAINING_EPISODES, MAX_ENV_STEPS or MAX_TRAIN_SECONDS)")
        self.over = stopping or self.out_of_budget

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

    def confirm_stop_return(self, result):
        """Whether to stop: an evaluation at STOP_RETURN or above, confirmed by CONFIRM_EPISODES
        more on fresh validation seeds (and a line that says which)."""
        config = self.trainer.config
        stop = config['STOP_RETURN']
        if stop is None or result['mean'] < stop:
            return False
        # The best of many noisy evaluations overstates the policy: confirm on fresh seeds, on
        # more of them (100 greedy returns have a standard error of about 1.1; 1,000, about 0.35).
        confirmation = self.trainer.validate(config['CONFIRM_EPISODES'], pass_mark=stop)
        verdict = 'Stopping' if confirmation['mean'] >= stop else 'Not confirmed, going on'
        found = (f"{confirmation['mean']:.1f}" if confirmation['complete']
                 else f"below {confirmation['mean']:.1f}, given up")
        self.print(f"{verdict}: evaluation {result['mean']:.1f} reached STOP_RETURN "
                   f"({stop:g}); on {config['CONFIRM_EPISODES']} fresh seeds {found}")
        return confirmation['mean'] >= stop
