"""When does the policy first reach -110 held out, not by a lucky evaluation?

    python benchmarks/first_threshold.py [SEEDS=0,1,2,3,4] [--every 10000] [--episodes 1000]
                                         [--starts 3000000] [--until ENV_STEPS] [--record NAME]
                                         [NAME=value ...]

time_to_solve.py counts the env steps to the run's first periodic evaluation at -110: 100
episodes, every 50,000 env steps. That figure comes in steps of 50,000, and it is the first of
many noisy scores to pass, so a finer EVAL_INTERVAL brings it sooner on lucky evaluations as
much as on better policies. Here every seed's run is main.py's default run (no learning
changes: evaluations do not touch it), evaluated every `--every` env steps (EVAL_INTERVAL) and,
at each of those evaluations, the averaged policy, the one that the run would save, is also
scored on the same `--episodes` held-out starts (seeds 3,000,000 on, as time_to_solve.py's
held-out figure). The run ends at the first of those scores at -110 or better. The held-out
starts are the same every time, so a crossing depends far less on the luck of the starts than
an evaluation on 100 fresh ones does; the standard error printed beside it says how much is left.

--until ENV_STEPS goes on past the first crossing, checking to ENV_STEPS, and reports the three
measures of crossings.py, as peers.py does for the published agents: the first held-out -110, the
first held -110 (it and the next five checks at -110 or better) and the held-out mean at 50k,
100k and 200k env steps. A run that stops sooner (its confirmed STOP_RETURN) keeps its policy
from then on: its later checks are its last.

--starts moves the starts elsewhere: to validation starts (1,000,000 .. 1,999,999, never the
benchmarks' held-out ones) with training seeds apart from SEED=0..4 (SEEDS=100,101,...), it tries
flags without tuning on what the benchmarks hold out.

The held-out episodes of MountainCar-v0 run on the vector env (VECTOR_ENV; the same numbers as
gymnasium's envs, tests/test_envs.py), which is what makes a thousand episodes at every point
affordable; another ENV_ID (or POLICY=cnn's frames) runs on gymnasium's.
"""
import argparse
import contextlib
import io
import os
import statistics
import sys
import tempfile

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), '..'))
import crossings  # noqa: E402
import main  # noqa: E402
import record  # noqa: E402
from time_to_solve import HELDOUT_SEED, describe, int_list_arg  # noqa: E402


class ReachedThreshold(Exception):
    pass


def held_out_trainer(episodes, scores, first_start, until=None):
    """A REINFORCE that scores its averaged policy on the starts from seed first_start at each
    evaluation (appending to scores) and ends the run at the first score at the env's threshold,
    or with until, at the first evaluation at or past until env steps."""
    class HeldOut(main.REINFORCE):
        def train(self, *args, **kwargs):
            return super().train(*args, on_evaluation=self.score_held_out, **kwargs)

        def score_held_out(self, record):
            threshold = main.reward_threshold(self.config['ENV_ID'])
            # given up below the threshold, as the run's own evaluations are (EVAL_GIVE_UP): the
            # same verdict, sooner; with until, every check is a whole mean (a measure of its own)
            give_up = threshold if self.config['EVAL_GIVE_UP'] and until is None else None
            score = main.evaluate_policy(self.average_policy, self.config['ENV_ID'], episodes,
                                         first_start, self.device, pass_mark=give_up, vector=True)
            scores.append({'env_steps': record['env_steps'], 'validation': record['mean'],
                           'heldout': score['mean'], 'standard_error': score['std'] / episodes ** 0.5})
            checked_to_the_end = until is not None and record['env_steps'] >= until
            if checked_to_the_end or (until is None and score['mean'] >= threshold):
                raise ReachedThreshold
    return HeldOut


def first_crossing(seed, every, episodes, extra, first_start=HELDOUT_SEED, until=None):
    """The held-out scores of one seed's run, up to its first at the threshold (or to until)."""
    folder = tempfile.mkdtemp(prefix=f'first_threshold_{seed}_')
    config = main.parse_flags([f'SEED={seed}', 'SAVE_VIDEO=False', f'MODEL_PATH={folder}/model.pth',
                               'LOG_PATH=None', 'CURVE_PATH=None', 'PICTURE_PATH=None', *extra,
                               f'EVAL_INTERVAL={every}'])
    scores, trainer = [], main.REINFORCE
    main.REINFORCE = held_out_trainer(episodes, scores, first_start, until)   # build_trainer makes this one
    try:
        with contextlib.suppress(ReachedThreshold), contextlib.redirect_stdout(io.StringIO()):
            main.run(config)
    finally:
        main.REINFORCE = trainer
    return scores


def main_benchmark(argv):
    seeds, rest = int_list_arg(argv, 'SEEDS', [0, 1, 2, 3, 4])
    parser = argparse.ArgumentParser()
    parser.add_argument('--every', type=int, default=10_000)
    parser.add_argument('--episodes', type=int, default=1000)
    parser.add_argument('--starts', type=int, default=HELDOUT_SEED, help="the first start's seed")
    parser.add_argument('--until', type=int, help='go on to this many env steps: the three measures')
    parser.add_argument('--record', metavar='NAME', help='write the table to benchmarks/results/NAME.json')
    args, extra = parser.parse_known_args(rest)
    threshold = main.reward_threshold(main.parse_flags(extra)['ENV_ID'])
    # the starts' name in the table: held-out, or where they are (validation starts, say)
    args.where = 'held-out' if args.starts == HELDOUT_SEED else f"from seed {args.starts:,}"
    if args.until:
        return held_benchmark(argv, seeds, args, extra, threshold)
    print(f"seed | env steps to the first {args.where} mean >= {threshold:g} ({args.episodes} starts "
          f"from seed {args.starts:,}, "
          f"checked every {args.every:,}) | held-out mean there +- standard error | "
          f"the run's own evaluation there | the run's first evaluation >= {threshold:g}, if sooner")
    firsts, cells = [], []
    for seed in seeds:
        scores = first_crossing(seed, args.every, args.episodes, extra, args.starts)
        last = scores[-1]
        reached = last['heldout'] >= threshold
        lucky = next(s['env_steps'] for s in scores if s['validation'] >= threshold or s is last)
        lucky = f"{lucky:,}" if lucky < last['env_steps'] else '-'
        firsts.append(last['env_steps'] if reached else None)
        cells.append([str(seed), f"{last['env_steps']:,}", f"{last['heldout']:.2f} +- "
                      f"{last['standard_error']:.2f}", f"{last['validation']:.1f}", lucky]
                     if reached else [str(seed), 'never', '-', '-', lucky])
        print(' | '.join(cells[-1]))
    print(f"env steps to the first {args.where} {threshold:g}: {describe(firsts, lambda v: f'{v:,.0f}')}; "
          f"reached on {sum(f is not None for f in firsts)} of {len(seeds)} seeds")
    if args.record:
        crossed = [f for f in firsts if f is not None]
        cells.append(['median', f"{statistics.median(crossed):,.0f}" if crossed else 'never', '', '', ''])
        columns = ['seed', f'env steps to the first {args.where} mean >= {threshold:g}',
                   f'{args.where} mean there (+- standard error)', "the run's own evaluation there",
                   f"the run's first evaluation >= {threshold:g}, if sooner"]
        record.save(args.record, record.command('first_threshold.py', argv), columns, cells)
        print(f"recorded in benchmarks/results/{args.record}.json")


def checks_to(scores, every, until):
    """(env steps, held-out mean) of each check; a run that stopped before until keeps its last
    policy, so its checks go on with its last score, every `every` env steps, to until."""
    checks = [(s['env_steps'], s['heldout']) for s in scores]
    while checks[-1][0] < until:
        checks.append((checks[-1][0] + every, checks[-1][1]))
    return checks


def held_benchmark(argv, seeds, args, extra, threshold):
    """--until: each seed's run checked to args.until env steps, and the measures of crossings.py."""
    columns = ['seed', f'first {args.where} {threshold:g}', f'first held {threshold:g}', f'{args.where} mean at 50k',
               'at 100k', 'at 200k', f'at {args.until:,}']
    print(' | '.join(columns))
    runs, rows = {}, []
    for seed in seeds:
        runs[seed] = checks_to(first_crossing(seed, args.every, args.episodes, extra, args.starts, args.until),
                               args.every, args.until)
        checks = runs[seed]
        rows.append([str(seed), crossings.steps_text(crossings.first_crossing(checks, threshold), args.until),
                     crossings.steps_text(crossings.first_held(checks, threshold), args.until),
                     *(crossings.score_text(crossings.mean_at(checks, s)) for s in (*crossings.MEANS_AT, args.until))])
        print(' | '.join(rows[-1]), flush=True)
    rows.append(['median', *crossings.median_row(runs.values(), threshold, (*crossings.MEANS_AT, args.until))])
    print(' | '.join(rows[-1]))
    if args.record:
        record.save(args.record, record.command('first_threshold.py', argv), columns, rows,
                    data={'checks': {'REINFORCE': {str(seed): checks for seed, checks in runs.items()}}})
        print(f"recorded in benchmarks/results/{args.record}.json")


if __name__ == '__main__':
    main_benchmark(sys.argv[1:])
