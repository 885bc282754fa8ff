"""The Optuna study (4.4): a real tiny study, workers sharing it, a killed worker, a diverging
trial, bad storages, and (when a server is given) two workers on PostgreSQL."""
import os
import signal
import subprocess
import sys
import time
import uuid

import imageio.v2 as imageio
import optuna
import pytest
import torch

import main
from plumbing import study as studies
from plumbing.study import counted_trials, in_search_space, make_storage
from plumbing.study import open_study as open_study_in
from conftest import ROOT, main_in_process

# A trial here trains 1 seed for 3,000 steps: seconds, not minutes.
STUDY = ['FINETUNE=True', 'TRAIN=False', 'FINETUNE_SEEDS=1', 'FINETUNE_STEPS=3000']


def study_args(tiny, tmp_path, *extra):
    return [*tiny, *STUDY, f'STORAGE={tmp_path}/study.log', f'PARAMS_PATH={tmp_path}/params.pkl',
            f'MODEL_PATH={tmp_path}/model/model.pth', *extra]


def load_study(storage, name='reinforce'):
    return optuna.load_study(study_name=name, storage=make_storage(str(storage)))


def open_study(config):
    return open_study_in(config, optuna.pruners.NopPruner(), main.Optimizer.SEARCH_SPACE)


def states(study):
    return sorted(t.state.name for t in counted_trials(study))


def test_the_search_space_holds_the_defaults_and_a_new_study_starts_with_them(tmp_path):
    config = main.parse_flags([f'STORAGE={tmp_path}/study.log'])
    assert in_search_space(config, main.Optimizer.SEARCH_SPACE)
    study = open_study(config)
    [first] = study.trials
    assert first.state == optuna.trial.TrialState.WAITING
    assert first.system_attrs['fixed_params'] == {n: config[n] for n in main.Optimizer.SEARCH_SPACE}
    open_study(config)           # opened again: continued, not queued twice
    assert len(load_study(tmp_path / 'study.log').trials) == 1


def test_a_tiny_study_end_to_end_then_continued_then_loaded(tiny, tmp_path):
    result = main_in_process(study_args(tiny, tmp_path, 'FINETUNE_TRIALS=3'), tmp_path)
    assert result.returncode == 0, result.stderr
    assert result.stdout.count('trials done') == 3
    assert len(counted_trials(load_study(tmp_path / 'study.log'))) == 3
    params = main.load_params(str(tmp_path / 'params.pkl'), main.parse_flags([]))
    assert set(params) == set(main.Optimizer.SEARCH_SPACE)
    assert isinstance(params['NUM_ENVS'], int) and isinstance(params['LEARNING_RATE'], float)
    best = studies.best_trial(load_study(tmp_path / 'study.log'))
    assert params == best.params
    for kind in ('history', 'importances'):
        image = imageio.imread(tmp_path / f'study-{kind}.png')      # named after the journal
        assert image.ndim == 3 and image.shape[0] > 200 and image.shape[1] > 300

    # A rerun continues the study: with the same budget nothing is left to do, with a larger
    # one it runs only the missing trials.
    journal = (tmp_path / 'study.log').read_bytes()
    result = main_in_process(study_args(tiny, tmp_path, 'FINETUNE_TRIALS=3'), tmp_path)
    assert result.returncode == 0 and '3 there already' in result.stdout
    assert 'trials done' not in result.stdout
    assert (tmp_path / 'study.log').read_bytes() == journal     # a full study is only read
    result = main_in_process(study_args(tiny, tmp_path, 'FINETUNE_TRIALS=4'), tmp_path)
    assert result.returncode == 0 and result.stdout.count('trials done') == 1
    assert len(counted_trials(load_study(tmp_path / 'study.log'))) == 4

    # LOAD_PARAMS=True trains with every tuned flag, and says which
    params = main.load_params(str(tmp_path / 'params.pkl'), main.parse_flags([]))
    result = main_in_process([*tiny, 'LOAD_PARAMS=True', f'PARAMS_PATH={tmp_path}/params.pkl',
                       'MAX_ENV_STEPS=2000', f'MODEL_PATH={tmp_path}/model.pth', 'SAVE_VIDEO=False'],
                      tmp_path)
    assert result.returncode == 0, result.stderr
    assert f"Training with the tuned flags from {tmp_path}/params.pkl" in result.stdout
    saved = torch.load(tmp_path / 'model.pth', weights_only=True)['config']
    assert all(saved[name] == value for name, value in params.items())


def start_worker(args, cwd):
    env = {**os.environ, 'SDL_VIDEODRIVER': 'dummy', 'PYTHONUNBUFFERED': '1'}
    return subprocess.Popen([sys.executable, os.path.join(ROOT, 'main.py'), *args], cwd=cwd,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env)


def running_trials(storage, seconds=120):
    """The trials of the study in storage that a worker is running, once there are any (its
    flags drawn), waiting at most seconds for them; [] if none came."""
    deadline, running = time.time() + seconds, []
    while not running and time.time() < deadline:
        time.sleep(0.2)
        if storage.exists():
            running = [t for t in load_study(storage).trials if t.state.name == 'RUNNING'
                       and len(t.params) == len(main.Optimizer.SEARCH_SPACE)]
    return running


def run_two_workers(args, cwd):
    workers = [start_worker(args, cwd) for _ in range(2)]
    outputs = [w.communicate(timeout=600) for w in workers]
    for w, (out, err) in zip(workers, outputs):
        assert w.returncode == 0, err
    return [out for out, _ in outputs]


def test_two_workers_on_one_journal_file_run_exactly_the_budget(tiny, tmp_path):
    outputs = run_two_workers(study_args(tiny, tmp_path, 'FINETUNE_TRIALS=6'), tmp_path)
    assert all('trials done' in out for out in outputs)       # both did some of the work
    assert sum(out.count('trials done') for out in outputs) == 6
    study = load_study(tmp_path / 'study.log')
    assert len(counted_trials(study)) == 6
    assert all(t.state.is_finished() for t in study.trials)


def test_a_worker_killed_mid_trial_loses_nothing_and_its_trial_runs_again(tiny, tmp_path):
    # Longer trials (40,000 steps) so that the kill lands inside one
    args = study_args(tiny, tmp_path, 'FINETUNE_TRIALS=2', 'FINETUNE_STEPS=40000')
    worker = start_worker(args, tmp_path)
    running = running_trials(tmp_path / 'study.log')
    worker.send_signal(signal.SIGKILL)
    worker.wait()
    assert running, "no trial was running"
    lost = running[0]
    time.sleep(1.5)                               # silent for longer than HEARTBEAT_SECONDS
    result = main_in_process([*args, 'HEARTBEAT_SECONDS=1'], tmp_path)
    assert result.returncode == 0, result.stderr
    assert f"Trial {lost.number} was lost" in result.stdout
    study = load_study(tmp_path / 'study.log')
    lost = study.trials[lost.number]
    assert lost.state.name == 'FAIL'
    [rerun] = [t for t in study.trials if t.user_attrs.get('rerun_of') == lost.number]
    assert rerun.params == lost.params and rerun.state.is_finished()
    assert len(counted_trials(study)) == 2
    assert all(t.state.is_finished() for t in counted_trials(study))
    assert not [f for f in os.listdir(tmp_path) if '.tmp' in f]


def test_a_worker_given_sigterm_leaves_its_trial_as_ctrl_c_does(tiny, tmp_path):
    args = study_args(tiny, tmp_path, 'FINETUNE_TRIALS=2', 'FINETUNE_STEPS=40000')
    worker = start_worker(args, tmp_path)
    running = running_trials(tmp_path / 'study.log')
    worker.send_signal(signal.SIGTERM)
    assert worker.wait(timeout=120) == 143
    assert running, "no trial was running"
    # marked failed at once (not left RUNNING for a heartbeat to find), and not counted
    study = load_study(tmp_path / 'study.log')
    assert study.trials[running[0].number].state.name == 'FAIL'
    assert len(counted_trials(study)) == 0
    result = main_in_process(args, tmp_path)          # the next worker runs the study to its budget
    assert result.returncode == 0, result.stderr
    assert states(load_study(tmp_path / 'study.log')) == ['COMPLETE', 'COMPLETE']


def test_a_lost_last_trial_queued_again_runs_before_the_study_ends(tiny, tmp_path):
    # Trial 0 finished, trial 1 lost (RUNNING, its worker gone) in a study of 2: the rerun that
    # is queued for it counts toward the budget, which must not end the study before it runs.
    args = study_args(tiny, tmp_path, 'FINETUNE_TRIALS=1')
    assert main_in_process(args, tmp_path).returncode == 0
    study = load_study(tmp_path / 'study.log')
    lost = study.ask()
    main.Optimizer(main.parse_flags([]), 'cpu').suggest_flags(lost)
    time.sleep(1.5)                               # silent for longer than HEARTBEAT_SECONDS
    result = main_in_process([*args, 'FINETUNE_TRIALS=2', 'HEARTBEAT_SECONDS=1'], tmp_path)
    assert result.returncode == 0, result.stderr
    assert f"Trial {lost.number} was lost" in result.stdout
    study = load_study(tmp_path / 'study.log')
    [rerun] = [t for t in study.trials if t.user_attrs.get('rerun_of') == lost.number]
    assert rerun.state.name == 'COMPLETE' and rerun.params == study.trials[lost.number].params
    assert states(study) == ['COMPLETE', 'COMPLETE']


def test_a_diverging_trial_fails_and_the_study_goes_on(tiny, tmp_path, monkeypatch, capsys):
    config = main.parse_flags(study_args(tiny, tmp_path, 'FINETUNE_TRIALS=3'))
    poisoned = {'trial': None}
    original_loss, original_suggest = main.reinforce_loss, main.Optimizer.suggest_flags

    def reinforce_loss(*args):
        loss, entropy = original_loss(*args)
        return (loss * float('nan') if poisoned['trial'] == 1 else loss), entropy

    def suggest_flags(self, trial):
        poisoned['trial'] = trial.number
        # short episodes, so that the trial updates within its 3,000 steps
        return {**original_suggest(self, trial), 'NUM_ENVS': 4, 'TRAIN_TIME_LIMIT': 300}
    monkeypatch.setattr(main, 'reinforce_loss', reinforce_loss)
    monkeypatch.setattr(main.Optimizer, 'suggest_flags', suggest_flags)
    main.Optimizer(config, torch.device('cpu')).optimize(config['FINETUNE_TRIALS'])
    study = load_study(tmp_path / 'study.log')
    assert [t.state.name for t in study.trials] == ['COMPLETE', 'FAIL', 'COMPLETE']
    assert 'training diverged at env step' in study.trials[1].user_attrs['failure']
    assert len(counted_trials(study)) == 3       # a diverged trial uses up the budget
    assert 'Trial 1: FAILED (training diverged at env step' in capsys.readouterr().out


@pytest.mark.parametrize('storage, words', [
    ('study.db', 'use a path ending in .log'),
    ('garbage.log', 'cannot open the study (ValueError: not an Optuna journal file'),
    ('postgresql://user:secret@127.0.0.1:1/nothing', 'cannot open the study (OperationalError'),
])
def test_a_storage_that_is_not_one_is_refused(tmp_path, storage, words):
    (tmp_path / 'garbage.log').write_text('not a journal\n')
    result = main_in_process(['FINETUNE=True', f'STORAGE={storage}'], tmp_path)
    assert result.returncode == 2 and words in result.stderr
    assert len(result.stderr.strip().splitlines()) == 1 and 'secret' not in result.stderr
    assert (tmp_path / 'garbage.log').read_text() == 'not a journal\n'
    assert sorted(os.listdir(tmp_path)) == ['garbage.log']


@pytest.mark.skipif(not os.environ.get('TEST_POSTGRES_URL'),
                    reason='no PostgreSQL server: set TEST_POSTGRES_URL=postgresql://... '
                           '(.ci/run starts one)')
def test_two_workers_on_postgresql_run_exactly_the_budget(tiny, tmp_path):
    url, name = os.environ['TEST_POSTGRES_URL'], f'test-{uuid.uuid4().hex[:8]}'
    args = [*tiny, *STUDY, f'STORAGE={url}', f'STUDY_NAME={name}', 'FINETUNE_TRIALS=4',
            f'PARAMS_PATH={tmp_path}/params.pkl', f'MODEL_PATH={tmp_path}/model.pth']
    outputs = run_two_workers(args, tmp_path)
    assert sum(out.count('trials done') for out in outputs) == 4
    study = load_study(url, name)
    assert len(counted_trials(study)) == 4
    assert all(t.state.is_finished() for t in study.trials)


def test_finetune_then_train_uses_the_best_flags(tiny, tmp_path):
    args = study_args(tiny, tmp_path, 'FINETUNE_TRIALS=2', 'TRAIN=True', 'MAX_ENV_STEPS=2000',
                      'SAVE_VIDEO=False')
    result = main_in_process(args, tmp_path)
    assert result.returncode == 0, result.stderr
    assert 'Training with the tuned flags from the study just run' in result.stdout
    best = studies.best_trial(load_study(tmp_path / 'study.log')).params
    saved = torch.load(tmp_path / 'model' / 'model.pth', weights_only=True)['config']
    assert all(saved[name] == value for name, value in best.items())


def test_the_measure_is_the_env_steps_to_a_crossing_that_holds_censored_by_the_distance_left(tiny):
    config = main.parse_flags([*tiny, 'FINETUNE_STEPS=100000', 'EVAL_INTERVAL=10000'])
    study = optuna.create_study(direction='minimize')

    class Run:       # what result() reads of a trainer: how its run ended
        def __init__(self, stopped):
            self.history, self.env_steps = [{'solved': stopped}], 0

    def race(scores, stopped=False, seed_index=0):
        trial = study.ask()
        held = studies.HeldCrossing(trial, seed_index, config, iter(scores + [-150.0]).__next__)
        for k, _ in enumerate(scores):
            held.on_evaluation({'env_steps': 10_000 * (k + 1) + 37})
        steps = held.result(Run(stopped))['steps']
        return steps, study._storage.get_trial(trial._trial_id).intermediate_values
    # a swing back below -110 within five checks does not hold: the crossing that holds is later
    steps, reported = race([-200.0, -108.0, -109.0, -120.0, -105.0, -104.0, -110.0, -103.0, -106.0, -101.0])
    assert steps == 50_037
    # points to go: the worst shortfall of the last six checks (unmade ones -200: 90 points short),
    # the least so far, 0 once six in a row scored -110 or better; none go to the pruner in the
    # first quarter of each seed's FINETUNE_STEPS (25,000 here), a later seed's counted on from its start
    assert reported == {30_000: 90.0, 40_000: 90.0, 50_000: 90.0,
                        60_000: 90.0, 70_000: 10.0, 80_000: 10.0, 90_000: 10.0, 100_000: 0.0}
    assert sorted(race([-200.0] * 4, seed_index=2)[1]) == [230_000, 240_000]
    # a run that stopped at a confirmed STOP_RETURN holds from the start of its last streak
    assert race([-200.0, -108.0, -120.0, -105.0, -103.0], stopped=True)[0] == 40_037
    # none held and no stop: the budget and a share of it for the closest six came, 10 of 90 points
    assert race([-200.0, -105.0, -104.0, -103.0, -102.0, -101.0, -120.0, -101.0])[0] == pytest.approx(
        100_000 * (1 + 10 / 90))
    assert race([-200.0] * 4)[0] == 200_000
    assert race([-105.0] * 3)[0] == 200_000       # fewer than six checks and no stop: not held


def test_the_fixed_starts_are_validation_seeds_no_run_evaluates_or_tests_on(tiny):
    config = main.parse_flags(tiny)
    first, n = studies.fixed_starts(config)
    assert n == config['CONFIRM_EPISODES']
    assert config['VALIDATION_SEED'] + 100_000 <= first       # past a run's own evaluations
    assert first + n <= config['TEST_SEED']                    # before the test seeds
    policy = main.build_networks(config, main.make_env(config['ENV_ID']), 'cpu')[0]
    want = main.evaluate_policy(policy, config['ENV_ID'], n, first, 'cpu')['mean']
    assert main.Optimizer(config, 'cpu').score(policy) == want     # in full, on those starts


def test_a_trial_whose_seeds_did_not_all_stop_cannot_win(tiny, tmp_path):
    config = main.parse_flags([*tiny, 'STOP_RETURN=-100', f'STORAGE={tmp_path}/study.log'])
    study = optuna.create_study(direction='minimize')

    def finished(steps, stops):     # a stop's env steps, or the score of a run that did not stop
        trial = study.ask()
        seeds = [{'steps': n, 'env_steps': stop, 'stopped': True, 'score': None} if stop > 0 else
                 {'steps': n, 'env_steps': 600_000, 'stopped': False, 'score': stop}
                 for n, stop in zip(steps, stops)]
        value = studies.record_seeds(trial, seeds, config)
        assert value == sum(steps) / len(steps)           # the mean over the seeds
        study.tell(trial, value)
        return trial.number
    fast_but_unsolved = finished([50_000, 60_000], [400_000, -100.5])
    solved = finished([90_000, 100_000], [300_000, -99.9])
    assert studies.best_trial(study).number == solved
    # the constraint, for the sampler: feasible where <= 0
    assert study.trials[fast_but_unsolved].system_attrs['constraints:unsolved_seeds'] == 1.0
    assert study.trials[solved].system_attrs['constraints:unsolved_seeds'] == 0.0
    # where no trial is feasible, the best of all, and the line says so
    study = optuna.create_study(direction='minimize')
    fast_but_unsolved, _ = finished([50_000], [-105.0]), finished([90_000], [-101.0])
    assert studies.best_trial(study).number == fast_but_unsolved


def refused_untouched(tmp_path, storage, why):
    """FINETUNE=True on the study in storage: exit 2, one line saying why, the journal as it was."""
    journal = storage.read_bytes()
    result = main_in_process(['FINETUNE=True', 'TRAIN=False', f'STORAGE={storage}'], tmp_path)
    assert result.returncode == 2
    assert result.stderr.strip().splitlines() == [
        f"main.py: error: STUDY_NAME=reinforce: the study of that name in STORAGE={storage} "
        f"{why}; choose another STUDY_NAME or STORAGE"]
    assert storage.read_bytes() == journal


def test_a_study_of_the_older_objective_is_refused_untouched(tmp_path):
    storage = tmp_path / 'study.log'
    optuna.create_study(study_name='reinforce', storage=make_storage(str(storage)), direction='maximize')
    refused_untouched(tmp_path, storage, "maximizes a score (the greedy mean return of an older objective)")


def test_a_study_of_the_first_crossing_is_refused_untouched(tmp_path):
    storage = tmp_path / 'study.log'
    study = optuna.create_study(study_name='reinforce', storage=make_storage(str(storage)), direction='minimize')
    study.add_trial(optuna.trial.create_trial(value=70_000.0))     # its trials scored the first crossing
    refused_untouched(tmp_path, storage, "scores another measure (the first crossing of an older objective)")


def test_the_shipped_params_are_the_best_trial_of_the_shipped_study():
    study = load_study(os.path.join(ROOT, 'model', 'study.log'))
    best = studies.best_trial(study)
    assert best.user_attrs['unsolved_seeds'] == 0          # every seed went on to a confirmed -100
    # FINETUNE_TRIALS=40, and one queued by hand after them: the best's flags as main.py's lines write them
    assert len(counted_trials(study)) == 41 and all(t.state.is_finished() for t in study.trials)
    shipped = main.load_params(os.path.join(ROOT, 'params.pkl'), main.parse_flags([]))
    assert shipped == best.params and set(shipped) == set(main.Optimizer.SEARCH_SPACE)
