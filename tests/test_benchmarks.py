"""The benchmarks import main.py's internals, so a change there can break them unseen: the ones
that the README's tables of time, steps and ablations come from run here on a tiny budget."""
import contextlib
import io
import json
import math
import os
import pathlib
import re
import runpy
import sys

import gymnasium as gym
import pytest
import torch

import main
from plumbing import checkpoints
from conftest import ROOT, TINY, Ran, main_in_process

sys.path.insert(0, os.path.join(ROOT, 'benchmarks'))   # the tests below call two benchmarks' functions
import first_threshold  # noqa: E402
import fixed_policies  # noqa: E402
import optimum  # noqa: E402


def run_benchmark(name, args, cwd):
    """`python benchmarks/NAME args...` in this process, in the folder cwd: its exit status and
    what it printed (a benchmark is a script: its own Python start-up buys these tests nothing)."""
    path = os.path.join(ROOT, 'benchmarks', name)
    out, err = io.StringIO(), io.StringIO()
    argv, previous, status = sys.argv, os.getcwd(), 0
    sys.argv = [path, *args]
    os.chdir(cwd)
    try:
        with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
            runpy.run_path(path, run_name='__main__')
    except SystemExit as e:
        status = e.code if isinstance(e.code, int) else 1
    finally:
        sys.argv = argv
        os.chdir(previous)
    return Ran(status, out.getvalue(), err.getvalue())


def test_time_to_solve_runs_and_writes_nothing_where_it_is_run(tmp_path):
    out = run_benchmark('time_to_solve.py', ['SEEDS=0', '--heldout', '50', '--raw-steps', '5000', *TINY,
                                             'TRAINING_EPISODES=100000',
                                             'MAX_ENV_STEPS=4000'], tmp_path)
    assert out.returncode == 0, out.stderr
    # the row of seed 0: never at -110 within 4,000 steps, stopped at the budget
    row = re.search(r'^0 \| never \| - \| ([\d,]+) \| [\d.]+ \| (-[\d.]+) \| ([\d.]+)%$',
                    out.stdout, re.MULTILINE)
    assert row, out.stdout
    assert int(row[1].replace(',', '')) >= 4000
    assert -200 <= float(row[2]) < -110
    assert re.search(r'raw env, random actions: median [\d,]+ steps/s', out.stdout)
    # the run's model, log and curve went to its own temporary folder
    assert list(tmp_path.iterdir()) == []


def test_first_threshold_scores_the_policy_the_run_saves_on_the_held_out_starts(tmp_path, monkeypatch):
    scored, evaluate = [], main.evaluate_policy

    def evaluate_and_keep(policy, env_id, n_episodes, first_seed, *args, **kwargs):
        result = evaluate(policy, env_id, n_episodes, first_seed, *args, **kwargs)
        if first_seed == first_threshold.HELDOUT_SEED:
            scored.append(({k: v.clone() for k, v in policy.state_dict().items()}, n_episodes, result))
        return result

    monkeypatch.setattr(main, 'evaluate_policy', evaluate_and_keep)
    model, trainer = tmp_path / 'm.pth', main.REINFORCE
    flags = [*TINY, 'TRAINING_EPISODES=100000', 'MAX_ENV_STEPS=6000', f'MODEL_PATH={model}']
    scores = first_threshold.first_crossing(0, 2000, 20, flags)
    assert main.REINFORCE is trainer                                     # put back as it was
    assert [s['env_steps'] // 2000 for s in scores] == [1, 2, 3]         # every 2,000 env steps
    assert [s['heldout'] for s in scores] == [r['mean'] for _, _, r in scored]
    # the last score is of the checkpoint saved there, on 20 held-out starts
    weights, n_episodes, _ = scored[-1]
    saved = checkpoints.read(str(model))['model']
    assert n_episodes == 20 and all(torch.equal(saved[k], weights[k]) for k in saved)
    assert scores[-1]['heldout'] < -110
    # a run ends at its first held-out score at the threshold
    monkeypatch.setattr(main, 'reward_threshold', lambda env_id: -200.0)
    assert len(first_threshold.first_crossing(0, 2000, 20, flags)) == 1


def test_first_threshold_prints_a_row_per_seed_and_writes_nothing_where_it_is_run(tmp_path):
    out = run_benchmark('first_threshold.py', ['SEEDS=0,1', '--every', '2000', '--episodes', '20', *TINY,
                                               'TRAINING_EPISODES=100000', 'MAX_ENV_STEPS=4000'], tmp_path)
    assert out.returncode == 0, out.stderr
    assert re.findall(r'^(\d) \| never \| - \| - \| -$', out.stdout, re.MULTILINE) == ['0', '1'], out.stdout
    assert 'env steps to the first held-out -110: n/a; reached on 0 of 2 seeds' in out.stdout
    assert list(tmp_path.iterdir()) == []


def test_where_time_goes_runs(tmp_path):
    out = run_benchmark('where_time_goes.py', ['--rounds', '1', '--steps', '800', '--batch', '1',
                                               '--late-repeats', '5'], tmp_path)
    assert out.returncode == 0, out.stderr
    parts = dict(re.findall(r'^  (full|no forward pass|no forward, no record) +([\d.]+)$',
                            out.stdout, re.MULTILINE))
    assert len(parts) == 3 and all(float(v) > 0 for v in parts.values()), out.stdout
    assert len(re.findall(r'^update, us per batch step, THREADS=\d: +[\d.]+$', out.stdout,
                          re.MULTILINE)) == 2
    assert len(re.findall(r"^update of a late batch \(\d+ episodes of 14 rows\), ms, THREADS=\d: +[\d.]+$",
                          out.stdout, re.MULTILINE)) == 2
    assert list(tmp_path.iterdir()) == []


def test_few_cars_times_both_ways_of_stepping_the_cars(tmp_path):
    out = run_benchmark('few_cars.py', ['--calls', '50', '--cars', '1,20'], tmp_path)
    assert out.returncode == 0, out.stderr
    rows = re.findall(r'^(\d+) \| ([\d.]+) \| [\d,]+ \| ([\d.]+) \| [\d,]+ \| [\d.]+x$', out.stdout, re.MULTILINE)
    assert [n for n, _, _ in rows] == ['1', '20'] and all(float(a) > 0 and float(f) > 0 for _, a, f in rows)
    assert list(tmp_path.iterdir()) == []


@pytest.mark.parametrize('kind', ['raw', 'vector', 'ours'])
def test_throughput_workers_count_their_steps(tmp_path, kind):
    out = run_benchmark('throughput.py', ['--worker', kind, '--steps', '3000', '--', *TINY], tmp_path)
    assert out.returncode == 0, out.stderr
    result = json.loads(out.stdout.strip().splitlines()[-1])
    assert 3000 <= result['steps'] < 3000 + 8 * 8 * 8 and result['seconds'] > 0


def test_ablations_runs_a_row_and_measures_the_raw_env(tmp_path):
    out = run_benchmark('ablations.py', ['ROWS=4', '--heldout', '50', '--raw-steps', '5000', *TINY,
                                         'TRAINING_EPISODES=100000',
                                         'MAX_ENV_STEPS=4000'], tmp_path)
    assert out.returncode == 0, out.stderr
    assert re.search(r'^\| no entropy bonus \| ENTROPY_COEF=0 \| 0 \| never \| 0\.00M \| \d+ \| '
                     r'-[\d.]+ \| \d+% \|$', out.stdout, re.MULTILINE), out.stdout
    assert re.search(r'raw env, random actions: median [\d,]+ steps/s', out.stdout)
    assert list(tmp_path.iterdir()) == []


def test_lstm_onednn_runs(tmp_path):
    out = run_benchmark('lstm_onednn.py', ['--rounds', '1', '--steps', '400', '--length', '300'], tmp_path)
    assert out.returncode == 0, out.stderr
    collection = re.search(r'collection, 4 envs .*: oneDNN off \(main.py\) +([\d.]+), on +([\d.]+): '
                           r'x[\d.]+$', out.stdout, re.MULTILINE)
    update = re.search(r'update, 4 episodes of 300 steps: oneDNN on \(main.py\) +([\d.]+), '
                       r'off +([\d.]+): x[\d.]+$', out.stdout, re.MULTILINE)
    assert collection and update, out.stdout
    assert all(float(x) > 0 for x in (*collection.groups(), *update.groups()))
    assert list(tmp_path.iterdir()) == []


def tiny_checkpoint(tmp_path, action_repeat):
    """The path of a model trained by a tiny run of main.py."""
    model = tmp_path / 'm.pth'
    trained = main_in_process([*TINY, f'ACTION_REPEAT={action_repeat}', f'MODEL_PATH={model}',
                               'SAVE_VIDEO=False'], tmp_path)
    assert trained.returncode == 0, trained.stderr
    return model


def test_heldout_scores_a_checkpoint_as_it_was_trained(tmp_path):
    model = tiny_checkpoint(tmp_path, action_repeat=3)
    out = run_benchmark('heldout.py', [str(model), '--episodes', '150'], tmp_path)
    assert out.returncode == 0, out.stderr
    score = re.search(r'\(PolicyNetwork on MountainCar-v0\): greedy mean return (-[\d.]+) \+- [\d.]+ '
                      r'over 150 held-out starts, success ([\d.]+)%', out.stdout)
    assert score, out.stdout
    policy = main.load_policy(str(model))      # holds each action for 3 steps, as trained
    want = main.evaluate_policy(policy, 'MountainCar-v0', 150, 3_000_000)
    assert float(score[1]) == round(want['mean'], 2)


def test_collapsed_reads_a_checkpoint_as_resume_would_and_leaves_it_as_it_was(tiny_model, tmp_path):
    model = tiny_model               # TINY holds each action for 8 env steps, as the defaults do
    before, files = model.read_bytes(), sorted(tmp_path.rglob('*'))
    out = run_benchmark('collapsed.py', [str(model), '--updates', '10'], tmp_path)
    assert out.returncode == 0, out.stderr
    steps = re.search(r': ([\d,]+) env steps, (\d+) updates$', out.stdout, re.MULTILINE)
    checkpoint = checkpoints.read(str(model))
    assert steps and int(steps[1].replace(',', '')) == checkpoint['env_steps'], out.stdout
    assert int(steps[2]) == checkpoint['updates']
    episode = re.search(r'^one training episode: ([\d,]+) env steps, cut by the time limit; entropy '
                        r'([\d.e+-]+); .* median of ([\d.]+) \(least ([\d.]+)\); the most likely '
                        r'action on its states: 0: ([\d,]+), 1: ([\d,]+), 2: ([\d,]+)$', out.stdout, re.MULTILINE)
    assert episode, out.stdout
    assert int(episode[1].replace(',', '')) == 300                     # TINY's training time limit
    assert 0 < float(episode[2]) <= round(math.log(3), 2)
    assert float(episode[3]) >= float(episode[4]) >= 0
    assert sum(int(n.replace(',', '')) for n in episode.groups()[4:]) == math.ceil(300 / 8)   # an action per 8 steps
    after = ', '.join(rf'{n}: [\d.e+-]+' for n in (1, 2, 5, 10))     # the updates' marks
    assert re.search(rf"^entropy after the guard's updates on that episode: {after}$", out.stdout,
                     re.MULTILINE), out.stdout
    assert model.read_bytes() == before                                 # the checkpoint untouched
    assert sorted(tmp_path.rglob('*')) == files                        # and nothing written


def test_optimum_finds_sequences_that_reach_the_flag_and_beat_pushing_with_the_velocity():
    push = fixed_policies.PushWithVelocity(continuous=False)
    push.action_repeat = 8
    pushed = main.evaluate_policy(push, 'MountainCar-v0', 6, 3_000_000)['returns']
    best = optimum.best_returns(6, repeat=8)
    finer = optimum.best_returns(6, repeat=8, cell=(3e-4, 3e-5))
    assert all(-200 < b for b in best)                  # every replay reached the flag
    assert all(b >= p for b, p in zip(best, pushed))    # a policy is one of the sequences searched
    assert sum(best) > sum(pushed)
    assert list(best) == list(finer)


def test_optimum_finds_nothing_shorter_than_what_it_found():
    env = gym.make('MountainCar-v0')
    env.reset(seed=3_000_000)
    car = env.unwrapped
    actions = optimum.shortest_actions(car, car.state, repeat=8)
    best = optimum.replay(main.ActionRepeat(gym.make('MountainCar-v0'), 8), 3_000_000, actions)
    steps = int(-best)
    assert 80 < steps < 200
    assert optimum.shortest_actions(car, car.state, repeat=8, limit=steps) is not None
    assert optimum.shortest_actions(car, car.state, repeat=8, limit=steps - 1) is None


def test_optimum_compares_a_checkpoint_start_by_start_and_records_it(tiny_model, tmp_path, monkeypatch):
    import record
    monkeypatch.setattr(record, 'RESULTS', str(tmp_path / 'results'))
    out = run_benchmark('optimum.py', [str(tiny_model), '--episodes', '4', '--record', 'x'], tmp_path)
    assert out.returncode == 0, out.stderr
    assert out.stdout.startswith('MountainCar-v0, ACTION_REPEAT=8, cells of 0.001 x 0.0001, 4 held-out starts:')
    figures = dict(record.load('x')['rows'])
    best, played = float(figures['the best return, mean over the starts']), float(figures['the policy: greedy mean return'])
    behind = float(figures['the policy: steps a start behind the best, mean'])
    assert abs(best - played - behind) < 0.011                   # printed to 0.01
    assert figures['the policy: starts better than the best found (a search that lost its best)'] == '0'
    assert f"  the policy: steps behind, at most: {figures['the policy: steps behind, at most']}" in out.stdout


def test_a_benchmark_records_its_table_and_report_renders_it(tmp_path, monkeypatch):
    import record
    import report
    monkeypatch.setattr(record, 'RESULTS', str(tmp_path / 'results'))
    args = ['SEEDS=0', '--heldout', '20', '--raw-steps', '2000', *TINY, 'TRAINING_EPISODES=100000',
            'MAX_ENV_STEPS=3000']
    (tmp_path / 'run').mkdir()
    out = run_benchmark('time_to_solve.py', [*args, '--record', 'tiny'], tmp_path / 'run')
    assert out.returncode == 0, out.stderr
    saved = record.load('tiny')
    assert saved['command'] == 'python benchmarks/time_to_solve.py ' + ' '.join(args)
    assert saved['commit'] and saved['date'] and saved['raw_env_steps_per_second'] > 0
    [seed, median] = saved['rows']
    assert seed[0] == '0' and median[0] == 'median' and len(seed) == len(saved['columns']) == 7
    assert f"{seed[0]} | {seed[1]} | {seed[2]} | {seed[3]} | " in out.stdout     # what it printed
    # report.py renders it between its markers, and quotes its cells
    text = '<!-- record tiny -->\nold\n<!-- /record -->\n<!-- cell tiny median 4 -->?<!-- /cell -->'
    rendered = report.rendered(text)
    assert f"| {' | '.join(seed)} |" in rendered and f"-->{median[3]}<!-- /cell -->" in rendered


@pytest.mark.parametrize('name, args, records', [
    ('few_cars.py', ['--calls', '20', '--cars', '1,20'], {'x': 2}),
    ('where_time_goes.py', ['--rounds', '1', '--steps', '400', '--batch', '1', '--late-repeats', '2'],
     {'x-collection': 4, 'x-update': 2}),
    ('lstm_onednn.py', ['--rounds', '1', '--steps', '200', '--length', '100'], {'x': 2}),
    ('frame_cost.py', ['--steps', '200', '--repeats', '1', '--frame-steps', '100', '--runs', '1'], {'x': 4}),
    ('throughput.py', ['--steps', '2000', '--common-steps', '300', '--long-steps', '2000', '--repeats', '1',
                       '--raw-steps', '2000'], {'x': 8}),
])
def test_each_benchmark_records_the_table_of_its_section(tmp_path, monkeypatch, name, args, records):
    import record
    monkeypatch.setattr(record, 'RESULTS', str(tmp_path / 'results'))
    (tmp_path / 'run').mkdir()
    out = run_benchmark(name, [*args, '--record', 'x'], tmp_path / 'run')
    assert out.returncode == 0, out.stderr
    for written, n_rows in records.items():
        new = record.load(written)
        assert new['command'] == f"python benchmarks/{name} {' '.join(args)}" and len(new['rows']) == n_rows
        # the same table as the shipped record of the benchmark's section, row by row
        section = {'few_cars.py': 'few_cars', 'lstm_onednn.py': 'lstm_onednn', 'throughput.py': 'throughput',
                   'frame_cost.py': 'frame_cost',
                   'where_time_goes.py': written.replace('x', 'where_time_goes')}[name]
        monkeypatch.setattr(record, 'RESULTS', os.path.join(ROOT, 'benchmarks', 'results'))
        shipped = record.load(section)
        monkeypatch.setattr(record, 'RESULTS', str(tmp_path / 'results'))
        def shape(texts):        # the labels, their counts (rounds, steps, episodes) aside
            return [re.sub(r'\d[\d,]*', 'N', text) for text in texts]
        assert shape(new['columns']) == shape(shipped['columns'])
        assert all(len(row) == len(new['columns']) for row in new['rows'])
        # few_cars: a row per car count asked for; throughput: its shipped rows were named by hand
        if name not in ('few_cars.py', 'throughput.py'):
            assert shape(row[0] for row in new['rows']) == shape(row[0] for row in shipped['rows'])


SCRIPTS = sorted(path.name for path in pathlib.Path(ROOT, 'benchmarks').glob('*.py')
                 if "__name__ == '__main__'" in path.read_text())


@pytest.mark.parametrize('name', SCRIPTS)
def test_every_benchmark_answers_help_with_its_usage_and_runs_nothing(name, tmp_path):
    out = run_benchmark(name, ['--help'], tmp_path)
    assert out.returncode == 0 and 'Traceback' not in out.stderr, out.stderr
    assert 'usage' in out.stdout.lower() or 'python benchmarks/' in out.stdout
    assert list(tmp_path.iterdir()) == []          # nothing was measured, nothing written


def test_whole_run_times_main_py_as_a_user_starts_it_and_reads_it_in_raw_env_steps(tmp_path, monkeypatch):
    import record
    monkeypatch.setattr(record, 'RESULTS', str(tmp_path / 'results'))
    (tmp_path / 'run').mkdir()
    out = run_benchmark('whole_run.py', ['SEEDS=0,1', '--raw-steps', '2000', '--record', 'x', *TINY,
                                         'MAX_ENV_STEPS=2000'], tmp_path / 'run')
    assert out.returncode == 0, out.stderr
    saved = record.load('x')
    assert [row[0] for row in saved['rows']] == ['0', '1', 'median']
    for seed, steps, seconds, before, training, after, raw, whole in saved['rows'][:2]:
        assert int(steps.replace(',', '')) >= 2000 and float(seconds) > 0
        # the three parts of the process add up to it (each rounded to tenths)
        assert float(before) + float(training) + float(after) == pytest.approx(float(seconds), abs=0.16)
        assert float(before) > 0 and float(after) > 0 and float(training) >= 0    # 2,000 steps: ~0.0 s
        # the whole process in raw env steps: its seconds x the raw env's rate before it
        assert float(whole[:-1]) == pytest.approx(float(seconds) * float(raw.replace(',', '')) / 1e6, abs=0.01)
    assert list((tmp_path / 'run').iterdir()) == []       # every file of a run in its own folder


def test_busy_machine_times_a_run_alone_and_beside_a_busy_process(tmp_path, monkeypatch):
    import record
    monkeypatch.setattr(record, 'RESULTS', str(tmp_path / 'results'))
    (tmp_path / 'run').mkdir()
    out = run_benchmark('busy_machine.py', ['--networks', 'mlp', '--raw-steps', '2000', '--record', 'x', *TINY,
                                            'MAX_ENV_STEPS=2000', 'EVAL_EPISODES=3'], tmp_path / 'run')
    assert out.returncode == 0, out.stderr
    [row] = record.load('x')['rows']
    network, wait, alone, busy, ratio, steps, raw = row
    assert record.load('x')['raw_env_steps_per_second'] == pytest.approx(float(raw.replace(',', '')), abs=0.5)
    assert (network, wait) == ('mlp', 'PASSIVE') and float(alone) > 0 and float(busy) > 0
    # the ratio is of the unrounded seconds: it lies between the ratios the rounding allows
    low, high = (float(busy) - 0.05) / (float(alone) + 0.05), (float(busy) + 0.05) / (float(alone) - 0.05)
    assert ratio.endswith('x') and low - 0.005 <= float(ratio[:-1]) <= high + 0.005
    assert int(steps.replace(',', '')) >= 2000                  # the same run both times (checked there)
    assert list((tmp_path / 'run').iterdir()) == []


def test_heldout_records_what_it_printed(tiny_model, tmp_path, monkeypatch):
    import record
    monkeypatch.setattr(record, 'RESULTS', str(tmp_path / 'results'))
    out = run_benchmark('heldout.py', [str(tiny_model), '--episodes', '20', '--record', 'x'], tmp_path)
    assert out.returncode == 0, out.stderr
    [[path, policy, env_id, starts, mean, std, success]] = record.load('x')['rows']
    assert (path, policy, env_id, starts) == (str(tiny_model), 'PolicyNetwork', 'MountainCar-v0', '20')
    assert f"greedy mean return {mean} +- {std} over 20 held-out starts, success {success}" in out.stdout


def test_study_summary_reads_the_shipped_study_as_optuna_does(tmp_path, monkeypatch):
    import optuna
    import record
    from plumbing.study import counted_trials, make_storage
    monkeypatch.setattr(record, 'RESULTS', str(tmp_path / 'results'))
    out = run_benchmark('study_summary.py', ['--record', 'x'], tmp_path)
    assert out.returncode == 0, out.stderr
    figures = dict(record.load('x')['rows'])
    study = optuna.load_study(study_name='reinforce', storage=make_storage(os.path.join(ROOT, 'model', 'study.log')))
    trials = counted_trials(study)
    assert figures['trials'] == str(len(trials))
    assert figures['the best: trial'] == str(study.best_trial.number)
    assert figures['the best: env steps to the first -110, mean over its seeds'] == f"{study.best_value:,.0f}"
    complete, pruned, failed = (int(n) for n in figures['complete / pruned / failed'].split(' / '))
    assert complete + pruned + failed == len(trials) and complete == sum(t.state.name == 'COMPLETE' for t in trials)


def test_sigkill_records_its_counts(tmp_path, monkeypatch):
    import record
    monkeypatch.setattr(record, 'RESULTS', str(tmp_path / 'results'))
    out = run_benchmark('sigkill.py', ['2', '--record', 'x'], tmp_path)
    assert out.returncode == 0, out.stdout + out.stderr
    [[kills, loaded, mid_write, removed, failed]] = record.load('x')['rows']
    assert (kills, loaded, failed) == ('2', '2', '0') and int(removed) == int(mid_write) <= 2


def test_first_threshold_until_checks_past_the_crossing_and_measures_the_held_one(tmp_path, monkeypatch):
    import record
    monkeypatch.setattr(record, 'RESULTS', str(tmp_path / 'results'))
    args = ['SEEDS=0', '--until', '6000', '--every', '1000', '--episodes', '20', *TINY, 'TRAINING_EPISODES=100000']
    marks, evaluate = [], main.evaluate_policy
    def evaluate_policy(policy, env_id, n_episodes, *args, **kwargs):
        if n_episodes == 20:                       # a held-out check, not the run's own evaluation
            marks.append(kwargs.get('pass_mark'))
        return evaluate(policy, env_id, n_episodes, *args, **kwargs)
    monkeypatch.setattr(main, 'evaluate_policy', evaluate_policy)
    out = run_benchmark('first_threshold.py', [*args, '--record', 'x'], tmp_path)
    assert out.returncode == 0, out.stderr
    assert marks and set(marks) == {None}     # every check a whole mean: none given up at a bound
    saved = record.load('x')
    checks = saved['data']['checks']['REINFORCE']['0']
    assert checks[-1][0] >= 6000 and all(b[0] > a[0] for a, b in zip(checks, checks[1:]))
    seed, median = saved['rows']
    assert seed[0] == '0' and median[0] == 'median' and seed[-1] == median[-1]   # one seed: its own median
    import crossings
    assert seed[2] == crossings.steps_text(crossings.first_held([tuple(c) for c in checks], -110), 6000)


def test_first_threshold_pads_a_stopped_run_with_its_last_policy():
    assert first_threshold.checks_to([{'env_steps': 10_004, 'heldout': -105.0}], 10_000, 40_000) == [
        (10_004, -105.0), (20_004, -105.0), (30_004, -105.0), (40_004, -105.0)]


def test_peers_merges_its_agents_into_a_record_of_the_same_conditions(tmp_path, monkeypatch):
    import argparse
    import record
    import peers       # its agents' packages are imported only to train: this needs none of them
    monkeypatch.setattr(record, 'RESULTS', str(tmp_path))
    options = dict(seeds='0', action_repeat=8, train_time_limit=2000, every=10_000, min_steps=300_000,
                   budget_scale=1.0, threads=1)
    def rows(agent, first):
        return [[agent, '0', first, '-', '-', '-', '-', '-'], [agent, 'median', first, '-', '-', '-', '-', '-']]
    peers.save_merged('p', argparse.Namespace(algos='ppo', record='p', **options), rows('PPO', '1'), {'PPO': {}})
    peers.save_merged('p', argparse.Namespace(algos='dqn', record='p', **options), rows('DQN', '2'), {'DQN': {}})
    peers.save_merged('p', argparse.Namespace(algos='ppo', record='p', **options), rows('PPO', '3'), {'PPO': {}})
    saved = record.load('p')
    assert [row[:3] for row in saved['rows']] == [['DQN', '0', '2'], ['DQN', 'median', '2'],
                                                  ['PPO', '0', '3'], ['PPO', 'median', '3']]
    assert '--algos dqn,ppo ' in saved['command'] and '--action-repeat 8 --train-time-limit 2000' in saved['command']
    # other conditions: a new table, not a mix
    other = argparse.Namespace(algos='a2c', record='p', **{**options, 'action_repeat': 1})
    peers.save_merged('p', other, rows('A2C', '4'), {'A2C': {}})
    assert [row[0] for row in record.load('p')['rows']] == ['A2C', 'A2C']


def test_late_phase_records_its_table_under_its_own_command(tmp_path, monkeypatch):
    import record
    monkeypatch.setattr(record, 'RESULTS', str(tmp_path / 'results'))
    args = ['SEEDS=0', '--heldout', '20', '--raw-steps', '2000', *TINY, 'TRAINING_EPISODES=100000',
            'MAX_ENV_STEPS=4000']
    out = run_benchmark('late_phase.py', ['lr2', *args, '--record', 'x'], tmp_path)
    assert out.returncode == 0, out.stderr
    saved = record.load('x')
    assert saved['command'].startswith('python benchmarks/late_phase.py lr2 SEEDS=0 ')
    assert [row[0] for row in saved['rows']] == ['0', 'median']


def test_ablations_medians_are_over_the_seeds_with_never_later_than_any(tmp_path, monkeypatch):
    import ablations
    import record
    assert ablations.median_range([3e5, None, 1e5], lambda v: f"{v:,.0f}") == ['300,000', '100,000 .. never']
    assert ablations.median_range([None, None, 1e5], lambda v: f"{v:,.0f}") == ['never', '100,000 .. never']
    assert ablations.median_range([-99.0, -101.0], lambda v: f"{v:.1f}") == ['-100.0', '-101.0 .. -99.0']
    monkeypatch.setattr(record, 'RESULTS', str(tmp_path / 'results'))
    args = ['ROWS=4', 'SEEDS=0,1', '--medians', '--heldout', '20', *TINY, 'TRAINING_EPISODES=100000',
            'MAX_ENV_STEPS=3000', '--record', 'x']
    out = run_benchmark('ablations.py', args, tmp_path)
    assert out.returncode == 0, out.stderr
    [row] = record.load('x')['rows']
    assert row[:3] == ['no entropy bonus', 'ENTROPY_COEF=0', '2'] and row[5:7] == ['never', 'never .. never']
    assert len(re.findall(r'^no entropy bonus, SEED=\d: ', out.stdout, re.MULTILINE)) == 2
    # run again, it goes on from the record: every run it holds is not run again
    import first_threshold
    monkeypatch.setattr(first_threshold, 'first_crossing', lambda *a: pytest.fail('a recorded run ran again'))
    again = run_benchmark('ablations.py', args, tmp_path)
    assert again.returncode == 0, again.stderr
    measured = ('no entropy bonus, SEED=', '| no entropy bonus |', 'recorded in')
    assert record.load('x')['rows'] == [row]
    assert again.stdout.splitlines() == [line for line in out.stdout.splitlines() if line.startswith(measured)]


def test_peers_help_names_both_conditions_and_every_agent(tmp_path):
    out = run_benchmark('peers.py', ['--help'], tmp_path)     # argparse: no agent package needed
    assert out.returncode == 0
    for word in ('--action-repeat', '--train-time-limit', 'dqn', 'qrdqn', 'trpo', 'ppo', 'a2c'):
        assert word in out.stdout


def test_the_peer_study_measures_as_reinforces_study_does_from_the_zoos_flags():
    import peer_study
    import peers
    from plumbing import study as studies
    import crossings
    config = main.parse_flags([])
    assert crossings.HELD_CHECKS == studies.HELD_CHECKS       # the benchmarks' held crossing is the study's
    # the same fixed validation starts and training seeds as REINFORCE's study
    assert (peer_study.FIRST_START, peer_study.STARTS) == studies.fixed_starts(config)
    assert list(peer_study.TRAINING_SEEDS) == [config['FINETUNE_SEED'] + k for k in range(config['FINETUNE_SEEDS'])]
    # its first trial is the zoo's flags, each inside the space the study searches
    for algo, space in peer_study.SEARCH_SPACES.items():
        zoo = peer_study.ZOO_VALUES[algo]
        assert set(zoo) == set(space)
        given = peers.ZOO[algo]['kwargs']          # the zoo's own, where it sets them
        assert all(zoo[k] == v for k, v in given.items() if k in zoo)
        arch = given.get('policy_kwargs', {}).get('net_arch', [64, 64])    # sb3's MlpPolicy default
        assert peers.agent_flags(peers.ZOO[algo], {'net_arch': zoo['net_arch']})['policy_kwargs']['net_arch'] == arch
        for name, values in space.items():
            assert zoo[name] in values if isinstance(values, list) else values[0] <= zoo[name] <= values[1]


def test_the_holding_study_tunes_its_four_flags_and_keeps_the_rest_as_given(tmp_path):
    import optuna
    import holding_study
    storage, params = tmp_path / 'study.log', tmp_path / 'params.pkl'
    argv = [*TINY, 'FINETUNE_TRIALS=2', 'FINETUNE_STEPS=2000', 'FINETUNE_SEEDS=1', 'THREADS=1',
            f'STORAGE={storage}', f'PARAMS_PATH={params}']
    with contextlib.redirect_stdout(io.StringIO()):
        best = holding_study.run(argv)
    study = optuna.load_study(study_name='reinforce', storage=optuna.storages.JournalStorage(
        optuna.storages.journal.JournalFileBackend(str(storage))))
    config = main.parse_flags(argv)
    first, second = study.trials
    assert first.params == {name: config[name] for name in holding_study.SEARCH_SPACE}   # the flags as given
    assert set(second.params) == {'LEARNING_RATE', 'POLICY_AVERAGE', 'LR_HALF_LIFE', 'LR_FLOOR'}
    assert second.params['LR_FLOOR'] in holding_study.SEARCH_SPACE['LR_FLOOR']
    assert set(best) == set(holding_study.SEARCH_SPACE) and os.path.isfile(params)


def test_the_conditions_study_keeps_the_flags_given_out_of_its_search(tmp_path):
    import optuna
    import conditions_study
    storage, params = tmp_path / 'study.log', tmp_path / 'params.pkl'
    argv = [*TINY, 'ACTION_REPEAT=2', 'TRAIN_TIME_LIMIT=300', 'FINETUNE_TRIALS=2', 'FINETUNE_STEPS=2000',
            'FINETUNE_SEEDS=1', 'THREADS=1', f'STORAGE={storage}', f'PARAMS_PATH={params}']
    assert conditions_study.fixed_flags(argv) == {'ACTION_REPEAT', 'TRAIN_TIME_LIMIT', 'NUM_ENVS', 'EPISODES_PER_UPDATE'}
    with contextlib.redirect_stdout(io.StringIO()):
        best = conditions_study.run(argv)
    study = optuna.load_study(study_name='reinforce', storage=optuna.storages.JournalStorage(
        optuna.storages.journal.JournalFileBackend(str(storage))))
    assert len(study.trials) == 2
    fixed = conditions_study.fixed_flags(argv)
    for trial in study.trials:     # every trial ran under the conditions given, none tuned them
        assert set(trial.params) == set(main.Optimizer.SEARCH_SPACE) - fixed
    config = main.parse_flags(argv)
    assert set(main.load_params(str(params), config)) == set(best) == set(study.trials[0].params)
