"""Time to solve: the default run for SEED=0..4, and its model on 1,000 held-out starts.

    python benchmarks/time_to_solve.py [SEEDS=0,1,2,3,4] [--heldout 1000] [--starts 3000000]
                                       [--raw-steps 200000] [--record NAME] [NAME=value ...]

For each seed it runs main.py's default configuration (no video; its model, log and curve
under /tmp) and reports the env steps and wall time until a periodic evaluation first met the
env's threshold (-110), the steps and time when the run stopped, and the greedy mean return of
the saved model over 1,000 starts from seeds that neither training nor any evaluation used.
Extra NAME=value arguments are passed to main.py, so the same script measures any variant.
--starts moves those starts (to validation starts, 1,900,000 say, with training seeds
SEEDS=100,...: how a choice is made without looking at what the benchmarks hold out).

Before each seed and after the last, it times the raw env (random actions, no learning), so
every time can be read as a cost in raw env steps (seconds x raw steps/s) and compared across
machines.
"""
import argparse
import os
import statistics
import sys
import tempfile

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), '..'))
import main  # noqa: E402
import record  # noqa: E402
from throughput import worker_raw  # noqa: E402

HELDOUT_SEED = 3_000_000   # neither training (SEED * 1000 + i) nor VALIDATION_SEED / TEST_SEED
HELDOUT_EPISODES = 1000
RAW_STEPS = 200_000        # each timing of the raw env


def solve_one(seed, extra, heldout_episodes=HELDOUT_EPISODES, first_start=HELDOUT_SEED):
    folder = tempfile.mkdtemp(prefix=f'time_to_solve_{seed}_')
    # every file of the run in its own folder: a user's model, log and curve stay as they are
    config = main.parse_flags([f'SEED={seed}', 'SAVE_VIDEO=False', f'MODEL_PATH={folder}/model.pth',
                               f'LOG_PATH={folder}/training_log.csv',
                               f'CURVE_PATH={folder}/learning_curve.png',
                               f'PICTURE_PATH={folder}/policy.png', *extra])
    summary = main.run(config)
    threshold = main.reward_threshold(config['ENV_ID'])
    first = next((r for r in summary['history'] if r['mean'] >= threshold), None)
    policy = main.load_policy(config['MODEL_PATH'])
    heldout = main.evaluate_policy(policy, config['ENV_ID'], heldout_episodes, first_start)
    return {'seed': seed,
            'first_steps': first and first['env_steps'], 'first_seconds': first and first['seconds'],
            'steps': summary['env_steps'], 'seconds': summary['train_seconds'],
            'stopped': bool(summary['history'] and summary['history'][-1]['solved']),   # not a budget
            'heldout_mean': heldout['mean'], 'heldout_success': heldout['success']}


def describe(values, fmt):
    values = [v for v in values if v is not None]
    if not values:
        return 'n/a'
    return f"median {fmt(statistics.median(values))}, range {fmt(min(values))} .. {fmt(max(values))}"


def int_list_arg(argv, name, default):
    """Splits NAME=0,1,... (replacing default; the last one wins) from the other arguments."""
    values, rest = list(default), []
    for arg in argv:
        if arg.startswith(f'{name}='):
            values = [int(v) for v in arg[len(name) + 1:].split(',')]
        else:
            rest.append(arg)
    return values, rest


def measure_options(argv, doc=__doc__):
    """--heldout N (the held-out starts, 1,000), --starts N (the first one's seed, 3,000,000),
    --raw-steps N (each timing of the raw env, 200,000) and --record NAME (write the table to
    benchmarks/results/NAME.json), and the rest of argv; --help prints doc and them."""
    parser = argparse.ArgumentParser(description=doc, formatter_class=argparse.RawDescriptionHelpFormatter,
                                     epilog="NAME=value arguments are main.py's flags (python main.py --help)")
    parser.add_argument('--heldout', type=int, default=HELDOUT_EPISODES, help='held-out starts')
    parser.add_argument('--starts', type=int, default=HELDOUT_SEED, help="the first start's seed")
    parser.add_argument('--raw-steps', type=int, default=RAW_STEPS, help='steps of each timing of the raw env')
    parser.add_argument('--record', metavar='NAME', help='write the table to benchmarks/results/NAME.json')
    return parser.parse_known_args(argv)


def table_rows(rows):
    """The table of the record: a row per seed, and their medians."""
    def median(key):
        values = [r[key] for r in rows if r[key] is not None]
        return statistics.median(values) if values else None
    cells = [[str(r['seed']), f"{r['first_steps']:,}" if r['first_steps'] else 'never',
              f"{r['first_seconds']:.1f}" if r['first_seconds'] else '-', f"{r['steps']:,}",
              f"{r['seconds']:.1f}", f"{r['heldout_mean']:.2f}", f"{r['heldout_success']:.1%}"]
             for r in rows]
    first, first_seconds = median('first_steps'), median('first_seconds')
    cells.append(['median', f"{first:,.0f}" if first else 'never', f"{first_seconds:.0f}" if first_seconds else '-',
                  f"{median('steps'):,.0f}", f"{median('seconds'):.0f}", f"{median('heldout_mean'):.2f}", ''])
    return cells


def raw_steps_per_second(steps=RAW_STEPS):
    run = worker_raw(steps)
    return run['steps'] / run['seconds']


def main_benchmark(argv, script='time_to_solve.py'):
    command = record.command(script, argv)
    options, argv = measure_options(argv)
    seeds, extra = int_list_arg(argv, 'SEEDS', [0, 1, 2, 3, 4])
    rows, raw_rates = [], []
    for seed in seeds:
        raw_rates.append(raw_steps_per_second(options.raw_steps))
        rows.append(solve_one(seed, extra, options.heldout, options.starts))
    raw_rates.append(raw_steps_per_second(options.raw_steps))
    raw = statistics.median(raw_rates)
    mark = f"{main.reward_threshold(main.parse_flags(extra)['ENV_ID']):g}"   # -110, or 90 (continuous)
    starts = 'held-out' if options.starts == HELDOUT_SEED else f"from seed {options.starts:,}"
    columns = ['seed', f'env steps to first eval >= {mark}', 'seconds', 'env steps at stop', 'seconds',
               f'{starts} mean', f'{starts} success']
    print(f"\nseed | steps to first eval >= {mark} | seconds | steps at stop | seconds | "
          f"{starts} mean ({options.heldout}) | success")
    cells = table_rows(rows)
    for row in cells[:-1]:
        print(' | '.join(row))
    print(f"steps to first {mark}: {describe([r['first_steps'] for r in rows], lambda v: f'{v / 1e6:.2f}M')}")
    print(f"seconds to first {mark}: {describe([r['first_seconds'] for r in rows], lambda v: f'{v:.0f} s')}")
    print(f"seconds of training: {describe([r['seconds'] for r in rows], lambda v: f'{v:.0f} s')}")
    print(f"{starts} greedy mean return: {describe([r['heldout_mean'] for r in rows], lambda v: f'{v:.2f}')}")
    solved = sum(r['heldout_mean'] >= float(mark) for r in rows)
    print(f"seeds whose {starts} mean >= {mark}: {solved} of {len(rows)}")
    print(f"raw env, random actions: median {raw:,.0f} steps/s "
          f"(range {min(raw_rates):,.0f} .. {max(raw_rates):,.0f}, {len(raw_rates)} runs of "
          f"{options.raw_steps:,} steps)")
    cost = statistics.median(r['seconds'] for r in rows) * raw
    print(f"median seconds of training x raw steps/s = {cost / 1e6:.1f}M raw env steps")
    if options.record:
        record.save(options.record, command, columns, cells, raw_rate=raw)
        print(f"recorded in benchmarks/results/{options.record}.json")


if __name__ == '__main__':
    main_benchmark(sys.argv[1:])
