"""What each addition to the article's algorithm does: the default run with one change undone.

    python benchmarks/ablations.py [SEEDS=0] [ROWS=0,1,...] [--heldout 1000] [--raw-steps 200000]
                                   [--medians] [--record NAME] [NAME=value ...]

Every row is main.py's default configuration with the flags shown, on the same budget
(MAX_ENV_STEPS=6M, MAX_TRAIN_SECONDS=300, unless overridden). NAME=value arguments apply to
every row, except where the row sets that flag itself. It reports the env steps until
a periodic evaluation first met -110, where the run stopped, and the greedy mean return of
the final model over 1,000 held-out starts (see time_to_solve.py), and the raw env's step rate
measured before each row and after the last.

--medians (with SEEDS=0,1,2,3,4, say) measures what a change does over seeds, not to one run:
for each row and seed, the first held-out -110 (first_threshold.py's run of the same flags) and
the run to its stop (time_to_solve.py's), and a row per change of the medians and ranges over
the seeds of the first held-out -110, the stop and the held-out mean. No seconds: its figures
are env steps and returns, which the machine's load does not change.
"""
import math
import os
import statistics
import sys

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import first_threshold  # noqa: E402
import record  # noqa: E402
from time_to_solve import int_list_arg, main, measure_options, raw_steps_per_second, solve_one  # noqa: E402

BUDGET = ['MAX_ENV_STEPS=6000000', 'MAX_TRAIN_SECONDS=300']
# The flags of main.FOUR_ENVS_HOLDING_4 (the Gaussian's variant builds on them), each action held 4 steps
VARIANTS_SHARED = [f'{name}={value}' for name, (_, value) in main.FOUR_ENVS_HOLDING_4.items()]
# The best trial of the study whose score was the greedy mean after 2 x 500,000 env steps: 8 envs,
# the levers off (main.EIGHT_ENVS), and its learning rates
GREEDY_MEAN_BEST = [*(f'{name}={value}' for name, (_, value) in main.EIGHT_ENVS.items()),
                    'LEARNING_RATE=1.06e-3', 'VALUE_LEARNING_RATE=9.82e-4']
# The same acting at every step, with a stop at -105 confirmed on 500 episodes
VARIANTS_SHARED_EVERY_STEP = [*VARIANTS_SHARED, 'ACTION_REPEAT=1', 'STOP_RETURN=-105',
                              'CONFIRM_EPISODES=500']
# Flags set by hand, with no Optuna study, acting at every step
HAND_SET = ['ACTION_REPEAT=1', 'STOP_RETURN=-105', 'CONFIRM_EPISODES=500', 'NUM_ENVS=32',
            'EPISODES_PER_UPDATE=16', 'UPDATE_STEPS=8192', 'GAMMA=0.995', 'LEARNING_RATE=1e-3',
            'VALUE_LEARNING_RATE=3e-3', 'ENTROPY_COEF=0.01', 'POLICY_AVERAGE=0.05',
            'TRAIN_TIME_LIMIT=5000']
# The first flags that learned: bigger batches, gamma 0.999, and no bootstrap at a cut, no
# success guard, no averaged policy, a confirmation on 100 episodes
HAND_SET_BARE = ['ACTION_REPEAT=1', 'STOP_RETURN=-105', 'NUM_ENVS=32', 'EPISODES_PER_UPDATE=32',
                 'UPDATE_STEPS=None', 'GAMMA=0.999', 'LEARNING_RATE=1e-3',
                 'VALUE_LEARNING_RATE=3e-3', 'ENTROPY_COEF=0.01', 'TRAIN_TIME_LIMIT=5000',
                 'BOOTSTRAP_CUT=False', 'SUCCESS_GUARD=False', 'POLICY_AVERAGE=1',
                 'CONFIRM_EPISODES=100', 'EVAL_GIVE_UP=False']
VARIANTS = [
    ('defaults', []),
    ('no baseline (so no bootstrap at a cut either)', ['BASELINE=False']),
    ('baseline on unscaled returns', ['RETURN_SCALE=1']),
    ('no advantage normalisation', ['NORMALIZE_ADVANTAGES=False']),
    ('no entropy bonus', ['ENTROPY_COEF=0']),
    ('no observation scaling', ['SCALE_OBS=False']),
    ("the article's gamma", ['GAMMA=0.99']),
    ('gamma 0.999', ['GAMMA=0.999']),
    ("a cut episode's return ends with 0, not V(s_T)", ['BOOTSTRAP_CUT=False']),
    ('8 episodes per update, however many steps', ['UPDATE_STEPS=None']),
    ('batches without a success update pi too', ['SUCCESS_GUARD=False']),
    ('the trained weights evaluated and saved, not their average', ['POLICY_AVERAGE=1']),
    ('confirmation on 100 episodes, not 1,000', ['CONFIRM_EPISODES=100']),
    ('a stop at -104', ['STOP_RETURN=-104']),
    ('evaluations never given up (same learning, more time)', ['EVAL_GIVE_UP=False']),
    ('training time limit 200 (the standard env)', ['TRAIN_TIME_LIMIT=200']),
    ('no training time limit (the article)', ['TRAIN_TIME_LIMIT=None']),
    ('one episode per update, one env (the article)', ['EPISODES_PER_UPDATE=1', 'NUM_ENVS=1']),
    ('32 envs, 32 episodes or 16,384 steps per update',
     ['NUM_ENVS=32', 'EPISODES_PER_UPDATE=32', 'UPDATE_STEPS=16384']),
    ('a new action at every step (the article)', ['ACTION_REPEAT=1']),
    ('each action held for 2 steps', ['ACTION_REPEAT=2']),
    ('each action held for 4 steps', ['ACTION_REPEAT=4']),
    ('one fitting step of the baseline a batch', ['VALUE_UPDATES=1']),
    ('a constant learning rate', ['LR_HALF_LIFE=None']),
    ('no clipping of the gradient', ['MAX_GRAD_NORM=None']),
    ("Adam's default beta_1", ['ADAM_BETA1=0.9']),
    ('8 envs, an update per 4 episodes or 512 steps',
     ['NUM_ENVS=8', 'EPISODES_PER_UPDATE=4', 'UPDATE_STEPS=512']),
    ("2 envs (the study's best trial)", ['NUM_ENVS=2']),
    ("the greedy-mean study's best (model/study-greedy-mean.log)", GREEDY_MEAN_BEST),
    ("the variants' shared flags, each action held for 4 steps", VARIANTS_SHARED),
    ("the variants' shared flags, acting at every step", VARIANTS_SHARED_EVERY_STEP),
    ('flags set by hand, acting at every step', HAND_SET),
    ('the first flags that learned (no bootstrap, guard or averaging)', HAND_SET_BARE),
    ("gymnasium's envs stepped one by one, not the vector env", ['VECTOR_ENV=False']),
    ("the published agents' conditions: an action every env step, 200-step training episodes",
     ['ACTION_REPEAT=1', 'TRAIN_TIME_LIMIT=200']),
]


COLUMNS = ['change', 'flags', 'seed', 'steps to first eval >= -110', 'steps at stop', 'seconds',
           'held-out mean (1000 starts)', 'success']


def row_cells(name, flags, r):
    first = f"{r['first_steps'] / 1e6:.2f}M" if r['first_steps'] else 'never'
    return [name, ' '.join(flags) or '-', str(r['seed']), first, f"{r['steps'] / 1e6:.2f}M",
            f"{r['seconds']:.0f}", f"{r['heldout_mean']:.1f}", f"{r['heldout_success']:.0%}"]


def row_line(name, flags, r):
    return '| ' + ' | '.join(row_cells(name, flags, r)) + ' |'


MEDIAN_COLUMNS = ['change', 'flags', 'seeds', 'first held-out -110: median', 'range',
                  'the stop: median', 'range', 'held out: median', 'range']


def median_range(values, fmt):
    """['median', 'lowest .. highest'] of the values, a None (never) counted as later than any."""
    numbers = sorted(math.inf if v is None else v for v in values)

    def shown(v):
        return 'never' if v == math.inf else fmt(v)
    return [shown(statistics.median(numbers)), f"{shown(numbers[0])} .. {shown(numbers[-1])}"]


def median_cells(name, flags, runs):
    """The row of a change over its seeds' runs (each a dict: first, steps, stopped, heldout_mean)."""
    def millions(v):
        return f"{v / 1e6:.2f}M"
    return [name, ' '.join(flags) or '-', str(len(runs)),
            *median_range([r['first'] for r in runs], millions),
            *median_range([r['steps'] if r['stopped'] else None for r in runs], millions),
            *median_range([r['heldout_mean'] for r in runs], lambda v: f"{v:.1f}")]


def medians_benchmark(command, options, chosen, seeds, extra):
    """--medians: each chosen row on every seed; a row of medians per change. With --record, the
    record is written after every run, and a run it already holds (the same seeds and flags) is
    not run again: a measurement stopped part-way goes on where it stopped."""
    done = recorded_runs(options.record, seeds, extra)
    for name, flags in (VARIANTS[i] for i in chosen):
        runs = done.setdefault(name, {})
        for seed in seeds:
            if str(seed) not in runs:
                runs[str(seed)] = medians_run(seed, [*BUDGET, *extra, *flags], options.heldout)
                if options.record:
                    save_medians(options.record, command, seeds, extra, done)
            run = runs[str(seed)]
            print(f"{name}, SEED={seed}: first held-out -110 {run['first']}, stop "
                  f"{run['steps'] if run['stopped'] else 'none'}, held out "
                  f"{run['heldout_mean']:.2f}", flush=True)
        print('| ' + ' | '.join(median_cells(name, flags, list(runs.values()))) + ' |', flush=True)
    if options.record:          # again at the end: the table as this code renders every run held
        save_medians(options.record, command, seeds, extra, done)
        print(f"recorded in benchmarks/results/{options.record}.json")


def medians_run(seed, flags, heldout):
    """One seed of a change (its own flags last: they win): the first held-out -110, and the
    stop and held-out mean of its run to the stop."""
    scores = first_threshold.first_crossing(seed, 10_000, heldout, flags)
    crossed = scores[-1]['heldout'] >= -110
    run = solve_one(seed, flags, heldout)
    return {'first': scores[-1]['env_steps'] if crossed else None, 'steps': run['steps'],
            'stopped': run['stopped'], 'heldout_mean': run['heldout_mean']}


def recorded_runs(name, seeds, extra):
    """{change: {seed: run}} of the record NAME where it was measured on these seeds and flags."""
    old = record.load_measured(name, {'seeds': seeds, 'flags': extra})
    return old['data']['runs'] if old else {}


def save_medians(name, command, seeds, extra, runs):
    """The record of every change measured so far, in VARIANTS' order; its command names them all."""
    measured = [i for i, (change, _) in enumerate(VARIANTS) if change in runs]
    rows = [median_cells(*VARIANTS[i], list(runs[VARIANTS[i][0]].values())) for i in measured]
    command = ' '.join([*(arg for arg in command.split() if not arg.startswith('ROWS=')),
                        'ROWS=' + ','.join(map(str, measured))])
    record.save(name, command, MEDIAN_COLUMNS, rows,
                data={'options': {'seeds': seeds, 'flags': extra}, 'runs': runs})


def main_benchmark(argv):
    command = record.command('ablations.py', argv)
    medians = '--medians' in argv
    argv = [arg for arg in argv if arg != '--medians']
    # ROWS=0,3,...: some of the variants, by their place in VARIANTS
    options, argv = measure_options(argv, __doc__)
    chosen, argv = int_list_arg(argv, 'ROWS', range(len(VARIANTS)))
    seeds, extra = int_list_arg(argv, 'SEEDS', [0])
    if medians:
        return medians_benchmark(command, options, chosen, seeds, extra)
    rows, raw_rates = [], []
    for name, flags in (VARIANTS[i] for i in chosen):
        for seed in seeds:
            raw_rates.append(raw_steps_per_second(options.raw_steps))
            # a row's own flags win over the command line's (e.g. its own STOP_RETURN)
            rows.append((name, flags, solve_one(seed, [*BUDGET, *extra, *flags], options.heldout)))
            print(f"row done (raw env {raw_rates[-1]:,.0f} steps/s before it): "
                  + row_line(*rows[-1]), flush=True)
    raw_rates.append(raw_steps_per_second(options.raw_steps))
    print("\n| change | flags | seed | steps to first eval >= -110 | steps at stop | seconds | held-out mean (1000 starts) | success |")
    print("|---|---|---|---|---|---|---|---|")
    for row in rows:
        print(row_line(*row))
    print(f"raw env, random actions: median {statistics.median(raw_rates):,.0f} steps/s (range "
          f"{min(raw_rates):,.0f} .. {max(raw_rates):,.0f}, one run before each row and one after)")
    if options.record:
        record.save(options.record, command, COLUMNS, [row_cells(*row) for row in rows],
                    raw_rate=statistics.median(raw_rates))
        print(f"recorded in benchmarks/results/{options.record}.json")


if __name__ == '__main__':
    main_benchmark(sys.argv[1:])
