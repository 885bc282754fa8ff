"""The Optuna study's plumbing: its storage (a journal file, or PostgreSQL), the measure of a
trial's seed (HeldCrossing: env steps to a -110 that holds on fixed validation starts, and how
the run ended), its budget of trials shared by every worker, the heartbeat that reruns a killed worker's
trial, and its plots.

Optimizer (main.py, the article's 4.4) holds the search space and the objective; this module
keeps the study going around them.
"""
import contextlib
import json
import os
import re
import time
import warnings

import gymnasium as gym
import optuna
import optuna.storages.journal
from optuna.trial import TrialState

from plumbing.command_line import VALIDATION_SEEDS, format_flags, hide_password
from plumbing.envs import reward_threshold
from plumbing.errors import TrainingDiverged, UsageError
from plumbing.files import atomic_write
from plumbing.progress import Progress


class StudyFull(Exception):
    """Raised by a trial that started after the study already held FINETUNE_TRIALS trials."""
    reason = 'started past the budget of trials'


def make_pruner():
    """The pruner stops a trial whose points still to go to the threshold (HeldCrossing) are
    more than the median of the completed trials' at the same step. Median rather than
    successive halving: every trial reports at the same steps, which is what the median rule
    compares, and it needs no resource schedule. No pruning before 5 trials have completed (a
    median of fewer is noise), nor in the first quarter of each seed's run (see
    report_evaluation)."""
    return optuna.pruners.MedianPruner(n_startup_trials=5)


def open_study(config, pruner, search_space):
    """The study STUDY_NAME in STORAGE, created if new with the flags as given as its first
    trial (so the study measures the defaults beside what it finds)."""
    storage = config['STORAGE']
    for attempt in range(3):
        try:
            backend = make_storage(storage)
            # reads it whole: a garbage file fails here, untouched
            names = [s.study_name for s in backend.get_all_studies()]
            if config['STUDY_NAME'] in names:     # loaded, not created again: create_study would
                study = optuna.load_study(study_name=config['STUDY_NAME'], storage=backend,
                                          pruner=pruner)    # append an entry to the journal
            else:        # fewest env steps to a held threshold (Optimizer.objective)
                study = optuna.create_study(study_name=config['STUDY_NAME'], storage=backend,
                                            direction='minimize', load_if_exists=True, pruner=pruner)
            trials = study.trials
            break
        except Exception as e:    # a storage that is not one is the user's input, not our bug
            error = f"{type(e).__name__}: {str(e).splitlines()[0] if str(e) else ''}"
            # Workers started together on a new database race to create its tables: the
            # loser's error goes away when it tries again. A journal file fails the same twice.
            if storage.endswith('.log') or attempt == 2:
                raise UsageError(f"STORAGE={hide_password(storage)}: cannot open the study "
                                 f"({error})") from None
            time.sleep(1)
    if study.direction != optuna.study.StudyDirection.MINIMIZE:
        raise UsageError(f"STUDY_NAME={config['STUDY_NAME']}: the study of that name in STORAGE="
                         f"{hide_password(storage)} maximizes a score (the greedy mean return of an "
                         "older objective); choose another STUDY_NAME or STORAGE")
    if study.user_attrs.get('objective') != OBJECTIVE:
        if trials:
            raise UsageError(f"STUDY_NAME={config['STUDY_NAME']}: the study of that name in STORAGE="
                             f"{hide_password(storage)} scores another measure (the first crossing of an "
                             "older objective); choose another STUDY_NAME or STORAGE")
        study.set_user_attr('objective', OBJECTIVE)
    if not trials and in_search_space(config, search_space):
        study.enqueue_trial({name: config[name] for name in search_space},
                            user_attrs={'the flags as given': True}, skip_if_exists=True)
    return study


def make_storage(storage):
    if storage.endswith('.log'):
        check_journal_file(storage)
        os.makedirs(os.path.dirname(os.path.abspath(storage)), exist_ok=True)
        return optuna.storages.JournalStorage(optuna.storages.journal.JournalFileBackend(storage))
    # SQLAlchemy reads postgresql:// as psycopg 3; the driver we install is psycopg2
    return optuna.storages.RDBStorage(re.sub(r'^postgresql://', 'postgresql+psycopg2://', storage))


def check_journal_file(path):
    """Optuna skips a journal's unreadable last line (a write cut short by a kill), so a file of
    one line of anything would pass for an empty journal, and the study would write into it."""
    if not os.path.isfile(path) or os.path.getsize(path) == 0:
        return
    with open(path, 'rb') as f:
        first_line = f.readline()
    try:
        is_journal = 'op_code' in json.loads(first_line)
    except (ValueError, TypeError):
        is_journal = False
    if not is_journal:
        raise ValueError("not an Optuna journal file (its first line is not a journal entry)")


def in_search_space(config, search_space):
    def inside(name, space):
        value = config[name]
        return value in space if isinstance(space, list) else space[0] <= value <= space[1]
    return all(inside(name, space) for name, space in search_space.items())


def run_until_full(study, objective, n_trials, config):
    """Runs trials of objective, one at a time, until the study holds n_trials (this worker's and
    every other's: Optuna's own n_trials counts one worker's), with a line for each trial and,
    on a terminal, a bar of the study's trials."""
    started, finished_at_start = time.time(), len(finished_trials(study))
    print(f"Optimizing hyperparameters: study '{config['STUDY_NAME']}' in {config['STORAGE']}, "
          f"{n_trials} trials of {config['FINETUNE_SEEDS']} x {config['FINETUNE_STEPS']:,} "
          f"steps; {len(counted_trials(study))} there already", flush=True)

    def after_trial(study, trial):
        lines = trial_lines(study, trial, n_trials, started, finished_at_start)
        if lines is not None:
            progress.print(lines)
            best = best_trial(study)
            progress.update(len(finished_trials(study)), **({'best': f"{best.value:,.0f}"} if best else {}))
    with Progress(n_trials, finished_at_start, quiet=False, unit='trial') as progress:
        while True:
            rerun_lost_trials(study, config['HEARTBEAT_SECONDS'])
            # A queued trial (a lost one queued again) counts toward the budget, so the study is
            # full only once no trial is left waiting to run.
            waiting = study.get_trials(deepcopy=False, states=(TrialState.WAITING,))
            if len(counted_trials(study)) >= n_trials and not waiting:
                break
            study.optimize(objective, n_trials=1, catch=(TrainingDiverged, StudyFull),
                           callbacks=[after_trial])
    running = [t.number for t in study.get_trials(states=(TrialState.RUNNING,))]
    print(f"The study holds its {n_trials} trials"
          + (f"; trials {running} are still running in other workers" if running else ""))


PRUNE_FROM = 1 / 4   # the share of each seed's FINETUNE_STEPS before its checks go to the pruner
HELD_CHECKS = 5     # the checks after a crossing that must score the threshold too (50,000 env steps)
OBJECTIVE = 'the first held crossing'    # the study's user attribute: a study of another is refused


class HeldCrossing:
    """The study's measure of one training seed of a trial: the env steps at the first check from
    which the averaged policy's greedy mean on the study's fixed validation starts (fixed_starts)
    scores the env's threshold (-110) at it and at the next HELD_CHECKS checks, or at it and every
    check until the run stopped at a confirmed STOP_RETURN: a crossing that holds, where the first
    crossing would reward a policy that swings about -110. score(): that greedy mean, in full (how
    far a policy still is counts too). At each check it hands the pruner the points still to go
    (the least so far of the worst shortfall over the last HELD_CHECKS + 1 checks, a check not yet
    made counted as a policy that never reaches the goal; 0 once held) and beats the trial's
    heartbeat (see rerun_lost_trials)."""

    def __init__(self, trial, seed_index, config, score):
        self.trial, self.seed_index, self.config, self.score = trial, seed_index, config, score
        self.threshold = reward_threshold(config['ENV_ID'])
        # the points from a policy that never reaches the goal (-200 on MountainCar-v0) to the threshold
        self.span = self.threshold + gym.spec(config['ENV_ID']).max_episode_steps
        self.checks = []        # (env steps, score) of every check until the crossing held
        self.held, self.to_go = None, float('inf')

    def on_evaluation(self, record):
        if self.held is None:
            self.checks.append((record['env_steps'], self.score()))
            window = self.checks[-(HELD_CHECKS + 1):]
            unmade = HELD_CHECKS + 1 - len(window)
            worst = max([self.span] * unmade + [self.threshold - score for _, score in window])
            self.to_go = min(self.to_go, max(0.0, worst))
            if self.to_go == 0:
                self.held = window[0][0]
        report_evaluation(self.trial, self.seed_index, self.to_go, record['env_steps'], self.config)

    def held_to_the_stop(self):
        """The first check of the run of checks at the threshold that ends with the last, where
        the run stopped at a confirmed STOP_RETURN before HELD_CHECKS more checks were made."""
        streak = None
        for env_steps, score in self.checks:
            streak = (streak or env_steps) if score >= self.threshold else None
        return streak

    def steps(self):
        """The env steps to the held crossing; where none held in FINETUNE_STEPS, censored:
        FINETUNE_STEPS * (1 + to_go / span), so that nearer is better, never better than a hold."""
        if self.held is not None:
            return self.held
        return self.config['FINETUNE_STEPS'] * (1 + min(self.to_go / self.span, 1.0))

    def result(self, trainer):
        """The seed's env steps to the held crossing (steps()), and how its run ended: its env
        steps, whether it stopped at a confirmed STOP_RETURN, and where it did not, its last
        policy's score on the fixed starts (as many episodes as a confirmation: as good a verdict)."""
        stopped = trainer.history[-1]['solved']
        if stopped and self.held is None:
            self.held = self.held_to_the_stop()
        return {'steps': self.steps(), 'env_steps': trainer.env_steps, 'stopped': stopped,
                'score': None if stopped else self.score()}


def fixed_starts(config):
    """The study's validation starts, the same for every trial and check: the last
    CONFIRM_EPISODES seeds of the validation range (a run's own evaluations draw from its start)."""
    n = config['CONFIRM_EPISODES']
    return config['VALIDATION_SEED'] + VALIDATION_SEEDS - n, n


def record_seeds(trial, seeds, config):
    """Writes on the trial each seed's env steps to the threshold and how its run ended
    (HeldCrossing.result), and returns the mean of the env steps: the trial's value. A seed
    that neither stopped at a confirmed STOP_RETURN nor ends with a policy that scores it is
    unsolved; a trial with one is infeasible, to the sampler (a constraint) and to best_trial:
    it cannot win."""
    trial.set_user_attr('steps', [seed['steps'] for seed in seeds])
    trial.set_user_attr('ends', [{k: seed[k] for k in ('env_steps', 'stopped', 'score')} for seed in seeds])
    stop = config['STOP_RETURN']
    unsolved = 0 if stop is None else sum(not s['stopped'] and s['score'] < stop for s in seeds)
    trial.set_user_attr('unsolved_seeds', unsolved)
    trial.set_constraint('unsolved_seeds', unsolved)
    return float(sum(seed['steps'] for seed in seeds) / len(seeds))


def report_evaluation(trial, seed_index, value, env_steps, config):
    """Hands a trial's value at env_steps of its seed seed_index to the pruner, which stops the
    trial if it is behind, and beats the trial's heartbeat (see rerun_lost_trials). Nothing is
    handed over in a seed's first PRUNE_FROM of FINETUNE_STEPS: the points to go are the worst
    of six checks, which say little before a policy has had the time to hold (a quarter of
    1,000,000 is 250,000 env steps: a run that holds from 100,000 on has shown it by then). Its step is
    the env steps after the trial's earlier seeds' FINETUNE_STEPS, rounded down to EVAL_INTERVAL
    so that trials of all batch sizes compare at one step. A trial's last evaluation can share its
    step with the one before it: Optuna keeps the first value and warns of the second, as it
    should here."""
    trial.set_user_attr('heartbeat', time.time())
    if env_steps < config['FINETUNE_STEPS'] * PRUNE_FROM:
        return
    interval = config['EVAL_INTERVAL']
    step = seed_index * config['FINETUNE_STEPS'] + env_steps // interval * interval
    with warnings.catch_warnings():
        warnings.simplefilter('ignore')
        trial.report(value, step)
    if trial.should_prune():
        raise optuna.TrialPruned(f"pruned at step {step:,}")


def best_completed_trial(study, config):
    """The study's best trial (best_trial), said in a line; refuses a study whose trials all
    failed or were pruned."""
    best = best_trial(study)
    if best is None:
        raise UsageError(f"STORAGE={config['STORAGE']}: no trial of study "
                         f"'{config['STUDY_NAME']}' completed (all pruned or failed)")
    caveat = ('' if best.user_attrs.get('unsolved_seeds', 0) == 0 else
              " (no trial went on to STOP_RETURN on every seed in FINETUNE_STEPS: the best of all)")
    print(f"Best trial {best.number}: {outcome(best)}{caveat}; " + format_flags(best.params))
    return best


@contextlib.contextmanager
def noting_divergence(trial):
    """Writes a TrainingDiverged raised in the block on the trial (its user attribute 'failure',
    which counted_trials reads: a diverged trial uses up the budget), and raises it on."""
    try:
        yield
    except TrainingDiverged as e:
        trial.set_user_attr('failure', str(e))
        raise


def refuse_past_the_budget(trial, n_trials):
    """Two workers that both see n_trials - 1 trials both start one: the later one stops here,
    so that the study ends with exactly n_trials (its FAIL does not count, see counted_trials)."""
    earlier = [t for t in counted_trials(trial.study) if t.number < trial.number]
    if len(earlier) >= n_trials:
        trial.set_user_attr('failure', StudyFull.reason)
        raise StudyFull(StudyFull.reason)


def counted_trials(study):
    """The trials that use up FINETUNE_TRIALS: finished, running or queued, and failed by
    divergence. A trial that failed otherwise (its worker was killed or interrupted) does not
    count, nor one started past the budget."""
    return [t for t in study.trials
            if t.state != TrialState.FAIL or 'diverged' in t.user_attrs.get('failure', '')]


def finished_trials(study):
    return [t for t in counted_trials(study) if t.state.is_finished()]


def rerun_lost_trials(study, heartbeat_seconds):
    """A worker killed by SIGKILL leaves its trial RUNNING for ever. Each trial records the time
    of its last evaluation (its heartbeat, user attribute 'heartbeat'); one silent for
    heartbeat_seconds is marked FAIL and queued again with its flags, and the next free worker
    runs it. (Optuna's own heartbeat exists for database storages only; this one works the same
    on a journal file and on PostgreSQL.)"""
    for trial in study.get_trials(deepcopy=False, states=(TrialState.RUNNING,)):
        last_heard = trial.user_attrs.get('heartbeat', trial.datetime_start.timestamp())
        if time.time() - last_heard < heartbeat_seconds:
            continue
        try:
            study.tell(trial.number, state=TrialState.FAIL)
        except ValueError:
            continue          # another worker marked it first, and queues it again
        print(f"Trial {trial.number} was lost (no heartbeat for {heartbeat_seconds:g} s): "
              f"queued again with its flags", flush=True)
        study.enqueue_trial(trial.params, user_attrs={'rerun_of': trial.number})


def trial_lines(study, trial, n_trials, started, finished_at_start):
    """Two lines for a finished trial: its flags and outcome; the study's progress and pace since
    this worker started (at time.time() = started, with finished_at_start trials finished).
    None for a trial that started past the budget (it did nothing)."""
    if trial.user_attrs.get('failure') == StudyFull.reason:
        return None
    finished = len(finished_trials(study))
    trials_per_minute = (finished - finished_at_start) / max(time.time() - started, 1) * 60
    best = best_trial(study)
    label = ' (the flags as given)' if trial.user_attrs.get('the flags as given') else ''
    return (f"Trial {trial.number}{label}: {outcome(trial)} | {format_flags(trial.params)}\n"
            f"  {finished} of {n_trials} trials done"
            + (f", best {best.value:,.0f} env steps (trial {best.number})" if best else "")
            + (f", {trials_per_minute:.2f} trials/min, about "
               f"{(n_trials - finished) / trials_per_minute:.0f} min left" if trials_per_minute > 0 else ""))


def outcome(trial):
    """What a finished trial found, in a few words."""
    if trial.state == TrialState.PRUNED:
        return f"pruned at step {max(trial.intermediate_values, default=0):,}"
    if trial.state != TrialState.COMPLETE:
        return f"FAILED ({trial.user_attrs.get('failure', 'an error')})"
    said = [f"stopped at {e['env_steps']:,}" if e['stopped'] else f"{e['score']:.1f} at {e['env_steps']:,}"
            for e in trial.user_attrs.get('ends', [])]
    return (f"{trial.value:,.0f} env steps to a held threshold (mean of "
            f"{', '.join(f'{s:,.0f}' for s in trial.user_attrs.get('steps', []))})"
            + (f"; ends: {', '.join(said)}" if said else ""))


def best_trial(study):
    """The completed trial with the fewest env steps to the threshold among those that went on to
    STOP_RETURN on every seed (record_seeds); where none did, among all completed ones."""
    complete = [t for t in study.trials if t.state == TrialState.COMPLETE]
    solved = [t for t in complete if t.user_attrs.get('unsolved_seeds', 0) == 0]
    return min(solved or complete, key=lambda t: t.value) if complete else None


def save_study_plots(study, config):
    """The optimisation history and the flags' importances, as PNGs next to the study, named
    after its journal file (model/study-held.log: model/study-held-history.png) or, in a
    database, after STUDY_NAME; each path said in a line."""
    import matplotlib               # imported here: only a study needs it
    matplotlib.use('Agg')           # no display
    import matplotlib.pyplot as plt
    from optuna.visualization import matplotlib as plots
    storage = config['STORAGE']
    if storage.endswith('.log'):
        stem = os.path.join(os.path.dirname(storage), os.path.basename(storage)[:-len('.log')])
    else:
        stem = os.path.join(os.path.dirname(config['MODEL_PATH']), config['STUDY_NAME'])
    complete = [t for t in study.trials if t.state == TrialState.COMPLETE]
    for kind, plot in (('history', plots.plot_optimization_history),
                       ('importances', plots.plot_param_importances)):
        if kind == 'importances' and len(complete) < 2:
            continue        # importances need at least two finished trials
        with warnings.catch_warnings():
            warnings.simplefilter('ignore')   # the plots are "experimental"; few trials tie
            figure = plot(study).figure
        path = f"{stem}-{kind}.png"
        figure.set_size_inches(8, 5)
        atomic_write(path, lambda f: figure.savefig(f, format='png', dpi=100, bbox_inches='tight'))
        plt.close(figure)
        print(f"Saved {path}")
