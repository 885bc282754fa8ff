"""What a study found, read from its storage: its trials by state, its wall time, and the trials
worth naming (the best, the flags as given, the trials queued by hand), each with its score.

    python benchmarks/study_summary.py [STORAGE] [--study reinforce] [--record NAME]

STORAGE is a journal file (default: the shipped model/study.log) or a database URL, as main.py's
STORAGE flag. A trial's score is what Optimizer.objective returned: the mean over its training
seeds of the env steps to a held greedy mean of -110 on the validation starts (model/study-held.log),
or to the first (the shipped model/study.log), or for the greedy-mean objective
(model/study-greedy-mean.log) a greedy mean return.
"""
import argparse
import os
import sys

import optuna

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path[:0] = [HERE, os.path.join(HERE, '..')]
import record  # noqa: E402
from plumbing.command_line import format_flags  # noqa: E402
from plumbing.study import OBJECTIVE, best_trial, counted_trials, make_storage  # noqa: E402


def score(study, trial):
    """The trial's score, said as what it is: a study of the greedy-mean objective maximizes a
    return; this project's minimizes env steps."""
    if study.direction == optuna.study.StudyDirection.MAXIMIZE:
        return 'greedy mean return (the greedy-mean objective)', f"{trial.value:.2f}"
    if study.user_attrs.get('objective') == OBJECTIVE:
        return 'env steps to a held -110, mean over its seeds', f"{trial.value:,.0f}"
    return 'env steps to the first -110, mean over its seeds', f"{trial.value:,.0f}"


def trial_rows(study, label, trial):
    """A named trial's rows: its score, and how many of its seeds stopped (and the last stop)."""
    ends = trial.user_attrs.get('ends', [])
    stopped = [end['env_steps'] for end in ends if end['stopped']]
    what, value = score(study, trial)
    rows = [[f"{label}: trial", str(trial.number)], [f"{label}: {what}", value]]
    if ends:
        rows.append([f"{label}: seeds stopped at a confirmed STOP_RETURN", f"{len(stopped)} of {len(ends)}"])
    if stopped:
        rows.append([f"{label}: the last of those stops, env steps", f"{max(stopped):,}"])
    return rows


def env_steps(trial):
    """The env steps a trial trained for, all its seeds together: where its seeds ended, or for
    a trial stopped sooner (pruned), the last step it reported (its steps count on across seeds)."""
    ends = trial.user_attrs.get('ends')
    if ends:
        return sum(end['env_steps'] for end in ends)
    return max(trial.intermediate_values, default=0)


def summary(study):
    trials = counted_trials(study)
    states = {state: sum(t.state.name == state for t in trials) for state in ('COMPLETE', 'PRUNED', 'FAIL')}
    started = [t.datetime_start for t in trials if t.datetime_start]
    ended = [t.datetime_complete for t in trials if t.datetime_complete]
    rows = [['trials', str(len(trials))],
            ['env steps of training, every trial together (the tuning budget)', f"{sum(map(env_steps, trials)):,}"],
            ['complete / pruned / failed', f"{states['COMPLETE']} / {states['PRUNED']} / {states['FAIL']}"],
            ['minutes from the first start to the last end', f"{(max(ended) - min(started)).total_seconds() / 60:.0f}"]]
    rows += trial_rows(study, 'the best', best_trial(study))     # as the study chose it: constraints kept
    for trial in trials:
        if trial.user_attrs.get('the flags as given') and trial.state.name == 'COMPLETE':
            rows += trial_rows(study, 'the flags as given', trial)
    hand = [t for t in trials if t.user_attrs.get('tried by hand')]
    rows.append(['trials queued by hand', ', '.join(str(t.number) for t in hand) or 'none'])
    given = next((t.params for t in trials if t.user_attrs.get('the flags as given')), {})
    for trial in hand:
        rows += hand_queued_rows(study, trial, given)
    return rows


def hand_queued_rows(study, trial, given):
    """A trial queued by hand: the flags where it differs from the flags as given, and what it
    scored (or where it was pruned)."""
    label = f"trial {trial.number}, queued by hand"
    changed = {name: value for name, value in trial.params.items() if given.get(name) != value}
    rows = [[f"{label}: its flags unlike the flags as given", format_flags(changed) or 'none']]
    if trial.state.name == 'PRUNED':
        return rows + [[f"{label}: pruned at env step", f"{max(trial.intermediate_values, default=0):,}"]]
    return rows + trial_rows(study, label, trial)[1:]


def main_benchmark(argv):
    parser = argparse.ArgumentParser()
    parser.add_argument('storage', nargs='?', default=os.path.join(HERE, '..', 'model', 'study.log'))
    parser.add_argument('--study', default='reinforce', help="the study's name in STORAGE")
    parser.add_argument('--record', metavar='NAME', help='write the table to benchmarks/results/NAME.json')
    args = parser.parse_args(argv)
    optuna.logging.set_verbosity(optuna.logging.WARNING)
    study = optuna.load_study(study_name=args.study, storage=make_storage(args.storage))
    rows = summary(study)
    for what, value in rows:
        print(f"{what}: {value}")
    if args.record:
        record.save(args.record, record.command('study_summary.py', argv), ['what', 'value'], rows)
        print(f"recorded in benchmarks/results/{args.record}.json")


if __name__ == '__main__':
    main_benchmark(sys.argv[1:])
