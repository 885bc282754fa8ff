"""A published agent's flags tuned by the kind of study REINFORCE's flags come from: the same
measure (plumbing/study.py's HeldCrossing: the env steps until the greedy mean on the study's
1,000 fixed validation starts reaches -110 and holds it for five more checks, censored by the
points still to go), on the same training seeds (100 to 104), with the same median pruner.

    python3 -m venv .venv-peers && .venv-peers/bin/pip install -r benchmarks/requirements-peers.txt
    .venv-peers/bin/python benchmarks/peer_study.py [--algo trpo] [--trials 20] [--action-repeat 8]
        [--train-time-limit 2000] [--steps 300000] [--storage PATH] [--record NAME]

Each trial trains the agent (peers.py's: the zoo's vector of envs and normalization, under the
conditions given) on each training seed for at most --steps env steps, a check every 10,000, and
stops a seed once its crossing held. The first trial is the zoo's flags. Unlike REINFORCE's study
there is no stop rule to confirm (the agents have none), so no constraint: the trial's value alone
decides. The study lives in --storage (a journal file: a rerun continues it, and runs again a trial
its stopped worker left unfinished); --record NAME writes its summary (trials, what the pruner
stopped, the env steps of training of every trial measured together: the tuning budget) and the
best flags, which `peers.py --tuned NAME` measures on SEED=0..4 and
the held-out starts, where nobody tuned.
"""
import argparse
import os
import sys

import optuna
from optuna.trial import TrialState

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path[:0] = [HERE, os.path.join(HERE, '..')]
import main  # noqa: E402
import peers  # noqa: E402
import record  # noqa: E402
from plumbing import study as studies  # noqa: E402

# REINFORCE's study's training seeds and fixed validation starts, as main.py's flags set them
CONFIG = main.parse_flags([])
TRAINING_SEEDS = range(CONFIG['FINETUNE_SEED'], CONFIG['FINETUNE_SEED'] + CONFIG['FINETUNE_SEEDS'])
FIRST_START, STARTS = studies.fixed_starts(CONFIG)
EVERY = 10_000
HEARTBEAT_SECONDS = 600     # a trial silent this long was lost with its worker (checks come every few seconds)

# (low, high): drawn on a log scale; a list: the values to try. The zoo's flags lie inside.
SEARCH_SPACES = {
    'trpo': {'learning_rate': (1e-4, 3e-2), 'n_steps': [128, 256, 512, 1024, 2048],
             'batch_size': [32, 64, 128, 256], 'gamma': [0.95, 0.98, 0.99, 0.995, 0.999],
             'gae_lambda': [0.8, 0.9, 0.95, 0.98, 1.0], 'target_kl': [0.001, 0.005, 0.01, 0.03, 0.1],
             'n_critic_updates': [5, 10, 20, 30], 'cg_max_steps': [5, 10, 15, 25],
             'net_arch': ['64,64', '256,256']},
    'dqn': {'learning_rate': (1e-4, 1e-2), 'batch_size': [32, 64, 128, 256],
            'buffer_size': [10_000, 50_000, 100_000], 'learning_starts': [0, 1000, 10_000],
            'gamma': [0.95, 0.98, 0.99, 0.995, 0.999], 'target_update_interval': [1, 600, 1000, 5000],
            # at most one gradient step an action (the zoo's: one per two): with eight an action
            # (train_freq 1) one trial of this study took hours on 2 cores
            'train_freq': [8, 16, 32], 'gradient_steps': [1, 2, 4, 8],
            'exploration_fraction': (0.05, 0.5), 'exploration_final_eps': (0.01, 0.2),
            'net_arch': ['64,64', '256,256']},
}
ZOO_VALUES = {'trpo': {'learning_rate': 1e-3, 'n_steps': 1024, 'batch_size': 128, 'gamma': 0.99,
                       'gae_lambda': 0.95, 'target_kl': 0.01, 'n_critic_updates': 20,
                       'cg_max_steps': 15, 'net_arch': '64,64'},       # sb3-contrib's defaults but two
              'dqn': {**{k: peers.DQN_FLAGS[k] for k in SEARCH_SPACES['dqn'] if k != 'net_arch'},
                      'net_arch': '256,256'}}


def suggest(trial, space):
    return {name: trial.suggest_categorical(name, values) if isinstance(values, list)
            else trial.suggest_float(name, *values, log=True) for name, values in space.items()}


def objective(trial, args):
    studies.refuse_past_the_budget(trial, args.trials)
    tuned = suggest(trial, SEARCH_SPACES[args.algo])
    measure = {'ENV_ID': 'MountainCar-v0', 'FINETUNE_STEPS': args.steps, 'EVAL_INTERVAL': EVERY}
    values, trained = [], 0
    try:
        for k, seed in enumerate(TRAINING_SEEDS):
            checks = []         # (env steps, mean on the validation starts) of this seed
            held = studies.HeldCrossing(trial, k, measure, lambda: checks[-1][1])

            def on_check(env_steps, mean):
                checks.append((env_steps, mean))
                held.on_evaluation({'env_steps': env_steps})       # the pruner may stop the trial here
                return held.held is None                           # held: this seed is measured
            try:
                peers.run_one(args.algo, seed, EVERY, args.steps, args.action_repeat, args.train_time_limit,
                              tuned, first_seed=FIRST_START, episodes=STARTS, on_check=on_check)
            finally:
                trained += checks[-1][0] if checks else 0      # it stops at a check or the budget
            values.append(held.steps())
    finally:
        trial.set_user_attr('env_steps', trained)
    trial.set_user_attr('steps', values)
    return sum(values) / len(values)


def summary_rows(study):
    trials = studies.finished_trials(study)
    states = {s: sum(t.state == s for t in trials) for s in TrialState}
    best = study.best_trial
    return [['trials', str(len(trials))],
            ['complete, pruned', f"{states[TrialState.COMPLETE]}, {states[TrialState.PRUNED]}"],
            ['env steps of training, every trial together (the tuning budget)',
             f"{sum(t.user_attrs.get('env_steps', 0) for t in trials):,}"],
            ["the zoo's flags (trial 0): mean env steps to a held -110", f"{trials[0].value:,.0f}"
             if trials[0].value is not None else 'pruned'],
            [f"the best trial ({best.number}): mean env steps to a held -110", f"{best.value:,.0f}"],
            ['its flags', ' '.join(f"{k}={v}" for k, v in best.params.items())]]


def main_study(argv):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument('--algo', default='trpo', choices=sorted(SEARCH_SPACES))
    parser.add_argument('--trials', type=int, default=20, help='trials the study holds when done')
    parser.add_argument('--action-repeat', type=int, default=8)
    parser.add_argument('--train-time-limit', type=int, default=2000)
    parser.add_argument('--steps', type=int, default=300_000, help='most env steps of each training seed')
    parser.add_argument('--storage', help='a journal file (default: benchmarks/results/peer-study-ALGO.log)')
    parser.add_argument('--record', metavar='NAME', help="write the summary and the best flags to benchmarks/results/NAME.json")
    args = parser.parse_args(argv)
    import torch
    torch.set_num_threads(1)
    storage = args.storage or os.path.join(record.RESULTS, f'peer-study-{args.algo}.log')
    study = optuna.create_study(study_name=args.algo, storage=studies.make_storage(storage), direction='minimize',
                                load_if_exists=True, pruner=studies.make_pruner())
    # seeded by the trials the study holds: a second worker, or one going on, draws flags of its own
    study.sampler = optuna.samplers.TPESampler(seed=len(study.trials))
    if not study.trials:
        study.enqueue_trial(ZOO_VALUES[args.algo])
    optuna.logging.set_verbosity(optuna.logging.WARNING)
    # REINFORCE's study loop: every worker's trials count toward --trials, a lost trial runs again
    loop = {'STUDY_NAME': args.algo, 'STORAGE': storage, 'FINETUNE_SEEDS': len(TRAINING_SEEDS),
            'FINETUNE_STEPS': args.steps, 'HEARTBEAT_SECONDS': HEARTBEAT_SECONDS}
    studies.run_until_full(study, lambda trial: objective(trial, args), args.trials, loop)
    rows = summary_rows(study)
    for row in rows:
        print(f"{row[0]}: {row[1]}")
    if args.record:
        command = ('.venv-peers/bin/python benchmarks/peer_study.py ' +
                   ' '.join(a for a in argv if a not in ('--record', args.record)))
        record.save(args.record, command, ['what', 'value'], rows,
                    data={'algo': args.algo, 'best_flags': study.best_trial.params,
                          'conditions': {'action_repeat': args.action_repeat,
                                         'train_time_limit': args.train_time_limit}})
        print(f"recorded in benchmarks/results/{args.record}.json")


if __name__ == '__main__':
    main_study(sys.argv[1:])
