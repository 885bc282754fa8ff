"""End to end: tiny runs through `python main.py`, determinism, save/load/resume, files, video."""
import os
import pickle
import signal

import imageio.v2 as imageio
import numpy as np
import pytest
import torch

import main
from plumbing.errors import TrainingDiverged, UsageError
from plumbing import files
from plumbing.training_log import TrainingLog
from conftest import main_in_process, run_main


def params_of(network):
    return torch.cat([p.detach().flatten() for p in network.parameters()])


def tiny_trainer(tiny, *extra):
    config = main.parse_flags([*tiny, *extra])
    trainer = main.build_trainer(config, torch.device('cpu'))
    trainer.train(config['TRAINING_EPISODES'], config['MAX_ENV_STEPS'], 1e9, save_model=False, quiet=True)
    trainer.envs.close()
    return trainer


def test_same_seed_same_run(tiny):
    a, b = tiny_trainer(tiny, 'SEED=3'), tiny_trainer(tiny, 'SEED=3')
    assert a.env_steps == b.env_steps
    assert torch.equal(params_of(a.policy_network), params_of(b.policy_network))
    assert [r['returns'] for r in a.history] == [r['returns'] for r in b.history]
    c = tiny_trainer(tiny, 'SEED=4')
    assert not torch.equal(params_of(a.policy_network), params_of(c.policy_network))


def test_the_default_run_learns():
    """The default flags, SEED=0: a validation evaluation at the env's threshold (-110) within
    300,000 env steps (here, the first comes at 150,279; SEED=0..4's at 50,127 .. 200,043). A
    change that breaks learning fails here, in seconds."""
    config = main.parse_flags(['MAX_ENV_STEPS=300000', 'SAVE_VIDEO=False'])
    trainer = main.build_trainer(config, torch.device('cpu'))
    trainer.train(config['TRAINING_EPISODES'], config['MAX_ENV_STEPS'], 1e9, save_model=False, quiet=True)
    trainer.envs.close()
    reached = [r['env_steps'] for r in trainer.history if r['complete'] and r['mean'] >= -110]
    assert reached and reached[0] <= 300_000, [(r['env_steps'], r['mean']) for r in trainer.history]


def test_evaluations_do_not_touch_the_learning(tiny):
    # benchmarks/first_threshold.py and every figure measured with another EVAL_INTERVAL rest on this: how often
    # a run evaluates changes what it sees of the policy, not the policy
    often, seldom = tiny_trainer(tiny, 'EVAL_INTERVAL=500'), tiny_trainer(tiny, 'EVAL_INTERVAL=3000')
    assert len(often.history) > len(seldom.history) >= 1
    assert often.env_steps == seldom.env_steps and often.updates == seldom.updates
    for network in ('policy_network', 'average_policy', 'value_network'):
        assert torch.equal(params_of(getattr(often, network)), params_of(getattr(seldom, network)))


def test_threads_apply_to_the_update_only(tiny, monkeypatch):
    seen = []
    update_policy = main.REINFORCE.update_policy

    def spy(self, episodes):
        seen.append(torch.get_num_threads())
        return update_policy(self, episodes)
    monkeypatch.setattr(main.REINFORCE, 'update_policy', spy)
    trainer = tiny_trainer(tiny, 'THREADS=2')
    assert trainer.updates > 0 and set(seen) == {2}
    assert torch.get_num_threads() == 1          # collection and evaluation run on one


@pytest.mark.parametrize('repeat', [1, 3, 4])
def test_collector_counts_steps_and_respects_the_time_limit(tiny, repeat):
    trainer = main.build_trainer(main.parse_flags([*tiny, f'ACTION_REPEAT={repeat}']),
                                 torch.device('cpu'))
    episodes = trainer.collect_episodes(6)
    assert len(episodes) >= 6
    for e in episodes:
        assert 1 <= e.env_steps <= 300
        assert len(e.rewards) == -(-e.env_steps // repeat)       # an action per `repeat` steps
        assert e.rewards.sum() == -e.env_steps                   # r = -1 for every env step
        assert e.observations.shape == (len(e.rewards), 2) and e.actions.shape == (len(e.rewards),)
        assert e.terminated or e.env_steps == 300   # truncated only at the training limit
        assert set(np.unique(e.actions)) <= {0, 1, 2}
    # every env step counted once: those of the finished episodes and of those still running
    running = sum(len(r.rewards) * repeat for r in trainer.recorders)
    assert trainer.env_steps == sum(e.env_steps for e in episodes) + running


def test_an_update_waits_for_its_episodes_or_for_update_steps(tiny):
    trainer = tiny_trainer(tiny)
    trainer.policy_network = PushWithVelocity()   # episodes of different lengths, all < 300
    trainer.observations = None
    assert len(trainer.collect_episodes(4)) >= 4
    # the first episode to finish holds > 1 step: the batch is full with it (and any that
    # finished on the same step)
    batch = trainer.collect_episodes(4, max_steps=1)
    assert 1 <= len(batch) < 4
    # max_steps counts env steps (ACTION_REPEAT of them an action)
    lengths = [e.env_steps for e in trainer.collect_episodes(100, max_steps=500)]
    assert sum(lengths) >= 500 and sum(lengths[:-len(trainer.envs)]) < 500 and len(lengths) < 100


def test_each_step_records_the_policy_that_chose_it(tiny):
    trainer = main.build_trainer(main.parse_flags(tiny), torch.device('cpu'))
    n_envs = len(trainer.envs)
    assert trainer.collect_episodes(100, max_env_steps=96 * n_envs) == []   # 96 steps of each env,
    actions = 96 // trainer.config['ACTION_REPEAT']                         # 12 actions of 8 steps
    trainer.updates = 1                                             # as if pi had been updated
    begun_before = [e for e in trainer.collect_episodes(4) if e.sampled_by[0] == 0]
    assert len(begun_before) == 4
    for e in begun_before:
        assert e.sampled_by.tolist() == [0] * actions + [1] * (len(e.rewards) - actions)


def test_collector_keeps_the_state_after_the_last_step(tiny):
    trainer = tiny_trainer(tiny)
    episodes = trainer.collect_episodes(3)
    assert len(episodes) >= 3
    env = main.gym.make('MountainCar-v0').unwrapped
    env.reset(seed=0)
    for e in episodes:
        assert e.sampled_by[0] <= trainer.updates
        # s_T is what the env gives for the last action, held, from the last recorded state
        env.state = e.observations[-1].astype(np.float64)
        for _ in range(e.env_steps - (len(e.rewards) - 1) * trainer.config['ACTION_REPEAT']):
            final_observation, _, terminated, _, _ = env.step(int(e.actions[-1]))
        np.testing.assert_allclose(e.final_observation, final_observation, rtol=1e-6)
        assert terminated == e.terminated


def test_train_save_load_and_resume(tiny, tmp_path):
    model = tmp_path / 'model' / 'model.pth'
    result = main_in_process([*tiny, f'MODEL_PATH={model}', 'SAVE_VIDEO=False'], tmp_path)
    assert result.returncode == 0, result.stderr
    assert 'Evaluation: greedy mean return' in result.stdout
    assert 'steps/s' in result.stdout and 'success' in result.stdout
    checkpoint = torch.load(model, weights_only=True)
    for key in ('model', 'optimizer', 'episode', 'env_steps', 'config'):
        assert key in checkpoint
    assert checkpoint['episode'] >= 16 and checkpoint['env_steps'] > 0
    assert checkpoint['config']['TRAIN_TIME_LIMIT'] == 300
    assert [f for f in os.listdir(model.parent) if f.startswith('.')] == []   # no temp file left

    policy = main.load_policy(str(model))
    assert not policy.training
    assert next(policy.parameters()).device.type == 'cpu'
    saved = main.PolicyNetwork(**checkpoint['network'])
    saved.load_state_dict(checkpoint['model'])
    x = torch.tensor([[-0.5, 0.0], [0.3, 0.05]])
    torch.testing.assert_close(policy(x), saved(x))

    # TRAIN=False evaluates the saved model and leaves it untouched
    before = model.read_bytes()
    result = main_in_process([f'MODEL_PATH={model}', 'TRAIN=False', 'EVAL_EPISODES=3', 'SAVE_VIDEO=False'], tmp_path)
    assert result.returncode == 0, result.stderr
    assert 'Loaded model' in result.stdout and model.read_bytes() == before

    # RESUME=True continues from the counters and weights of the checkpoint
    result = main_in_process([*tiny, f'MODEL_PATH={model}', 'RESUME=True', 'TRAINING_EPISODES=32',
                       'SAVE_VIDEO=False'], tmp_path)
    assert result.returncode == 0, result.stderr
    resumed = torch.load(model, weights_only=True)
    assert f"Resuming from {model}: {checkpoint['episode']:,} episodes" in result.stdout
    assert resumed['episode'] >= 32 and resumed['env_steps'] > checkpoint['env_steps']
    this_run = resumed['env_steps'] - checkpoint['env_steps']
    assert f"  {this_run:,} env steps in " in result.stdout
    assert f"{resumed['env_steps']:,} with the run it resumed" in result.stdout


def test_resume_loads_weights_and_optimizer(tiny, tmp_path):
    trainer = tiny_trainer(tiny)
    path = str(tmp_path / 'm.pth')
    trainer.save_checkpoint(path)
    fresh = main.build_trainer(main.parse_flags([*tiny, 'SEED=9']), torch.device('cpu'))
    fresh.load_checkpoint(path)
    assert torch.equal(params_of(fresh.policy_network), params_of(trainer.policy_network))
    assert torch.equal(params_of(fresh.average_policy), params_of(trainer.average_policy))
    assert not torch.equal(params_of(trainer.average_policy), params_of(trainer.policy_network))
    assert torch.equal(params_of(fresh.value_network), params_of(trainer.value_network))
    assert fresh.optimizer.state_dict()['state'][0]['step'] == trainer.optimizer.state_dict()['state'][0]['step']
    assert (fresh.episode, fresh.env_steps, fresh.updates) == (trainer.episode, trainer.env_steps, trainer.updates)


def test_resume_trains_with_the_learning_rates_of_the_flags(tiny, tmp_path):
    # constant rates: with LR_HALF_LIFE, each update halves the flag's rate by the env steps so far
    # (test_the_policy_learning_rate_halves_every_lr_half_life_env_steps)
    tiny = [*tiny, 'LR_HALF_LIFE=None']
    trainer = tiny_trainer(tiny)
    path = str(tmp_path / 'm.pth')
    trainer.save_checkpoint(path)
    resumed = main.build_trainer(main.parse_flags([*tiny, 'LEARNING_RATE=5e-4',
                                                   'VALUE_LEARNING_RATE=2e-3']), torch.device('cpu'))
    resumed.load_checkpoint(path)
    assert [g['lr'] for g in resumed.optimizer.param_groups] == [5e-4]
    assert [g['lr'] for g in resumed.value_optimizer.param_groups] == [2e-3]
    assert trainer.optimizer.param_groups[0]['lr'] == main.parse_flags(tiny)['LEARNING_RATE']


def test_missing_or_foreign_model_is_refused(tmp_path):
    result = main_in_process(['TRAIN=False', f'MODEL_PATH={tmp_path}/none.pth'], tmp_path)
    assert result.returncode == 2 and 'MODEL_PATH' in result.stderr and 'no such file' in result.stderr
    junk = tmp_path / 'junk.pth'
    junk.write_bytes(b'not a model')
    result = main_in_process(['TRAIN=False', f'MODEL_PATH={junk}'], tmp_path)
    assert result.returncode == 2 and 'not a checkpoint' in result.stderr
    assert junk.read_bytes() == b'not a model'
    result = main_in_process(['RESUME=True', f'MODEL_PATH={junk}'], tmp_path)
    assert result.returncode == 2 and junk.read_bytes() == b'not a model'


class Boom:
    def __reduce__(self):
        return (os.system, ('echo pwned > pwned.txt',))


def test_params_file_round_trip_and_refusals(tmp_path):
    defaults = main.parse_flags([])
    path = tmp_path / 'params.pkl'
    tuned = {'LEARNING_RATE': 0.002, 'GAMMA': 0.995, 'NUM_ENVS': 8, 'MAX_GRAD_NORM': None}
    files.save_params_file(str(path), tuned)
    params = main.load_params(str(path), defaults)
    assert params == tuned                  # None: an optional flag off, as the study chose
    assert isinstance(params['NUM_ENVS'], int)

    evil = tmp_path / 'evil.pkl'
    evil.write_bytes(pickle.dumps({'LEARNING_RATE': Boom(), 'GAMMA': 0.99}))
    with pytest.raises(UsageError, match='PARAMS_PATH'):
        main.load_params(str(evil), defaults)
    assert not (tmp_path / 'pwned.txt').exists() and not os.path.exists('pwned.txt')

    for bad, words in [({'MAX_ENV_STEPS': 10 ** 12}, "'MAX_ENV_STEPS' is not one of the study's flags"),
                       ({'lr': 0.001, 'gamma': 0.99}, "'lr' is not one of the study's flags"),
                       ({'MODEL_PATH': 'x.pth'}, "'MODEL_PATH' is not one of the study's flags"),
                       ({'NUM_ENVS': 8.5}, "NUM_ENVS=8.5: must be an integer"),
                       ({'NUM_ENVS': None}, "NUM_ENVS=None: must be an integer"),
                       ({'BASELINE': 1}, "'BASELINE' is not one of the study's flags"),
                       ({'LEARNING_RATE': -1.0}, "LEARNING_RATE=-1.0: must be > 0"),
                       ([0.001, 0.99], "expected a dict")]:
        wrong = tmp_path / 'wrong.pkl'
        wrong.write_bytes(pickle.dumps(bad))
        with pytest.raises(UsageError, match=f"PARAMS_PATH=.*{words}"):
            main.load_params(str(wrong), defaults)
    result = main_in_process(['LOAD_PARAMS=True', f'PARAMS_PATH={wrong}'], tmp_path)
    assert result.returncode == 2 and 'PARAMS_PATH' in result.stderr
    assert not (tmp_path / 'model').exists()


@pytest.mark.parametrize('repeat', [1, 4])
def test_video_has_one_frame_per_step_plus_the_first(tmp_path, repeat):
    torch.manual_seed(0)
    policy = main.PolicyNetwork(2, 3, 16)
    policy.action_repeat = repeat
    path = tmp_path / 'video.mp4'
    frames = main.record_video(policy, 'MountainCar-v0', str(path), seed=5)
    # an untrained policy does not reach the goal: 200 env steps (50 actions of 4), so 201 frames
    assert frames == 201
    reader = imageio.get_reader(str(path))
    read = [frame for frame in reader]
    assert len(read) == frames
    assert read[0].shape == (400, 600, 3)   # not resized


def test_stop_return_is_confirmed_on_fresh_seeds(tiny):
    # any evaluation reaches -1000: the run stops at the first one, after a confirmation
    trainer = tiny_trainer(tiny, 'STOP_RETURN=-1000', 'TRAINING_EPISODES=1000')
    assert len(trainer.history) == 1 and trainer.episode < 1000
    assert trainer.validation_episodes == 3 + 5      # EVAL_EPISODES, then CONFIRM_EPISODES
    # nothing reaches 0: the run goes on to its budget, each evaluation on fresh seeds
    trainer = tiny_trainer(tiny, 'STOP_RETURN=0', 'TRAINING_EPISODES=12', 'EVAL_INTERVAL=300')
    seeds = [r['first_seed'] for r in trainer.history]
    assert len(seeds) > 1 and len(set(seeds)) == len(seeds)


@pytest.mark.parametrize('signum, status', [(signal.SIGINT, 130), (signal.SIGTERM, 143)],
                         ids=['ctrl-c', 'sigterm'])
def test_ctrl_c_or_sigterm_saves_the_steps_trained_until_then(tiny, tmp_path, signum, status):
    import csv
    import subprocess
    import sys
    import time
    from conftest import ROOT
    model = tmp_path / 'model.pth'
    # no evaluation, so no checkpoint, before the signal: the only one is what the signal saved
    args = [*tiny, 'TRAINING_EPISODES=1000000', 'EVAL_INTERVAL=1000000', f'MODEL_PATH={model}',
            'SAVE_VIDEO=False']
    process = subprocess.Popen([sys.executable, os.path.join(ROOT, 'main.py'), *args], cwd=tmp_path,
                               stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                               env={**os.environ, 'PYTHONUNBUFFERED': '1'},
                               # a shell that starts the tests in the background ignores SIGINT
                               preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
    for line in process.stdout:      # wait until training is under way
        if line.startswith('Training on'):
            break
    time.sleep(1.5)
    process.send_signal(signum)
    out, _ = process.communicate(timeout=120)
    assert process.returncode == status
    name = 'Ctrl-C' if signum == signal.SIGINT else 'SIGTERM'
    assert f'Interrupted by {name} at ' in out and f'Saved model to {model}' in out
    checkpoint = torch.load(model, weights_only=True)
    assert checkpoint['history'] == [] and checkpoint['updates'] > 0
    with open(tmp_path / 'model' / 'training_log.csv') as f:     # a row for every update
        rows = list(csv.DictReader(f))
    assert [int(r['updates']) for r in rows] == list(range(1, checkpoint['updates'] + 1))
    assert int(rows[-1]['env_steps']) == checkpoint['env_steps']


def test_sigterm_in_the_final_evaluation_exits_143(tiny_model, tmp_path):
    import subprocess
    import sys
    from conftest import ROOT
    model = tiny_model
    # 20,000 greedy episodes of a barely trained car: seconds of evaluation
    process = subprocess.Popen([sys.executable, os.path.join(ROOT, 'main.py'), 'TRAIN=False',
                                f'MODEL_PATH={model}', 'EVAL_EPISODES=20000', 'SAVE_VIDEO=False'],
                               cwd=tmp_path, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                               text=True, env={**os.environ, 'PYTHONUNBUFFERED': '1'})
    for line in process.stdout:
        if line.startswith('Loaded model'):
            break
    process.send_signal(signal.SIGTERM)
    out, err = process.communicate(timeout=120)
    assert process.returncode == 143, err
    assert 'Evaluation:' not in out and torch.load(model, weights_only=True)['episode'] > 0


def test_ctrl_c_during_a_write_waits_until_the_file_is_whole(tmp_path):
    # Ctrl-C raises KeyboardInterrupt (a shell that starts the tests in the background makes
    # them ignore SIGINT instead)
    path = tmp_path / 'model.pth'
    path.write_bytes(b'old')

    def write(f):
        f.write(b'new, ')
        signal.raise_signal(signal.SIGINT)      # Ctrl-C halfway through the write
        f.write(b'whole')
    previous = signal.signal(signal.SIGINT, signal.default_int_handler)
    try:
        with pytest.raises(KeyboardInterrupt):
            files.atomic_write(str(path), write)
    finally:
        signal.signal(signal.SIGINT, previous)
    assert path.read_bytes() == b'new, whole'
    assert os.listdir(tmp_path) == ['model.pth']   # no temporary file left behind


def test_a_failed_write_keeps_the_old_file(tmp_path):
    path = tmp_path / 'model.pth'
    path.write_bytes(b'old')

    def write(f):
        f.write(b'half')
        raise OSError('disk full')
    with pytest.raises(OSError):
        files.atomic_write(str(path), write)
    assert path.read_bytes() == b'old'
    assert os.listdir(tmp_path) == ['model.pth']


class PushWithVelocity(main.Policy):
    """A fixed policy that scores about -120: push in the direction the car is moving."""

    def forward(self, x):
        push_right = (x[:, 1] >= 0).long()
        return torch.nn.functional.one_hot(push_right * 2, 3).float()

    def distribution(self, x):
        return torch.distributions.Categorical(probs=self(x))

    sample = main.PolicyNetwork.sample     # samples from forward's probabilities


@pytest.mark.parametrize('seed', [0, 5])     # episodes of 123 and 124 steps: 30 actions and 3
def test_an_action_repeat_is_the_same_action_stepped_again(seed):   # steps, or 31 actions
    """One step of ActionRepeat(env, 4): four steps of the env with that action, their rewards
    summed, fewer where the episode ends, and every frame filmed when asked."""
    held = main.make_env('MountainCar-v0', action_repeat=4, render_mode='rgb_array')
    plain = main.make_env('MountainCar-v0')
    held.reset(seed=seed)
    observation, _ = plain.reset(seed=seed)
    frames = main.wrapper(held, main.ActionRepeat).film = []
    done, env_steps, rewards = False, 0, 0.0
    while not done:
        action = 2 if observation[1] >= 0 else 0     # push with the velocity: ends in ~120 steps
        got, reward, terminated, truncated, info = held.step(action)
        total = 0.0
        for steps in range(1, 5):
            observation, r, plain_terminated, plain_truncated, _ = plain.step(action)
            total += r
            if plain_terminated or plain_truncated:
                break
        assert info['env_steps'] == steps and reward == total == -steps
        np.testing.assert_array_equal(got, observation)
        assert (terminated, truncated) == (plain_terminated, plain_truncated)
        done, env_steps, rewards = terminated or truncated, env_steps + steps, rewards + reward
    assert terminated and env_steps == {0: 123, 5: 124}[seed]
    assert len(frames) == env_steps == -rewards     # a frame for every env step, not every action
    assert all(frame.shape == (400, 600, 3) for frame in frames)


def test_a_checkpoint_acts_with_the_action_repeat_it_was_trained_with(tiny, tmp_path):
    model = tmp_path / 'm.pth'
    result = main_in_process([*tiny, 'ACTION_REPEAT=3', f'MODEL_PATH={model}', 'SAVE_VIDEO=False'], tmp_path)
    assert result.returncode == 0, result.stderr
    policy = main.load_policy(str(model))
    assert policy.action_repeat == 3
    # TRAIN=False, whatever ACTION_REPEAT says now, evaluates it as it was trained
    shown = main_in_process(['TRAIN=False', f'MODEL_PATH={model}', 'SAVE_VIDEO=False', 'EVAL_EPISODES=3',
                      'ACTION_REPEAT=1'], tmp_path)
    assert shown.returncode == 0, shown.stderr
    want = main.evaluate_policy(policy, 'MountainCar-v0', 3, main.TEST_SEED)
    assert f"greedy mean return {want['mean']:.2f}" in shown.stdout
    # a checkpoint of a main.py from before the flag acted at every step
    checkpoint = torch.load(model, weights_only=True)
    del checkpoint['config']['ACTION_REPEAT']
    torch.save(checkpoint, tmp_path / 'old.pth')
    assert main.load_policy(str(tmp_path / 'old.pth')).action_repeat == 1


def test_an_evaluation_holds_each_action_for_the_policys_action_repeat():
    policy = PushWithVelocity()
    policy.action_repeat = 4
    got = main.evaluate_policy(policy, 'MountainCar-v0', 10, 7)['returns']
    want = []
    for seed in range(7, 17):
        env = main.gym.make('MountainCar-v0')
        observation, _ = env.reset(seed=seed)
        total, done, t = 0.0, False, 0
        while not done:
            if t % 4 == 0:
                action = 2 if observation[1] >= 0 else 0
            observation, reward, terminated, truncated, _ = env.step(action)
            total, done, t = total + reward, terminated or truncated, t + 1
        want.append(total)
    assert got == want
    policy.action_repeat = 1
    assert main.evaluate_policy(policy, 'MountainCar-v0', 10, 7)['returns'] != want


@pytest.mark.parametrize('pass_mark', [-110.0, -119.0, -150.0])
def test_an_evaluation_gives_up_only_when_it_cannot_pass(pass_mark):
    policy = PushWithVelocity()
    full = main.evaluate_policy(policy, 'MountainCar-v0', 40, 7)
    early = main.evaluate_policy(policy, 'MountainCar-v0', 40, 7, pass_mark=pass_mark)
    assert full['complete'] and (early['mean'] >= pass_mark) == (full['mean'] >= pass_mark)
    if early['complete']:
        assert early == full
    else:   # the returns so far bound the final ones from above
        assert early['mean'] < pass_mark and early['mean'] >= full['mean']
        assert all(a >= b for a, b in zip(early['returns'], full['returns']))


def test_a_run_ends_with_a_summary(tiny, tmp_path):
    result = main_in_process([*tiny, f'MODEL_PATH={tmp_path}/m.pth', 'SAVE_VIDEO=False'], tmp_path)
    assert result.returncode == 0, result.stderr
    summary = result.stdout.split('Summary:\n')[1].splitlines()
    assert summary[0].startswith('  trained PolicyNetwork on MountainCar-v0; flags changed: ')
    assert 'TRAIN_TIME_LIMIT=300' in summary[0] and 'SAVE_VIDEO=False' in summary[0]
    assert summary[1].endswith('s of training') and 'env steps in' in summary[1]
    # the verdict is the test episodes' mean against the threshold
    mean = float(summary[2].split('greedy mean return ')[1].split()[0])
    verdict = 'meets' if mean >= -110 else 'does NOT meet'
    assert summary[2] == f"  greedy mean return {mean:.2f} over 3 test episodes: {verdict} the threshold of -110"
    evaluation = [line for line in result.stdout.splitlines() if line.startswith('Evaluation: ')]
    assert evaluation[0].startswith(f"Evaluation: greedy mean return {mean:.2f} ")
    assert summary[3] == (f'  files written: {tmp_path}/m.pth, model/training_log.csv, '
                          'model/learning_curve.png, model/policy.png')


@pytest.mark.parametrize('flag, value', [('ENV_ID', 'MountainCarContinuous-v0'), ('POLICY', 'lstm')])
def test_a_checkpoint_is_not_evaluated_as_what_it_is_not(tiny_model, tmp_path, flag, value):
    model = tiny_model
    result = main_in_process(['TRAIN=False', f'MODEL_PATH={model}', f'{flag}={value}'], tmp_path)
    assert result.returncode == 2 and len(result.stderr.splitlines()) == 1
    default = {'ENV_ID': 'MountainCar-v0', 'POLICY': 'mlp'}[flag]
    assert result.stderr.startswith(f"main.py: error: {flag}={value}: MODEL_PATH={model} was "
                                    f"trained with {flag}={default}")
    assert 'Loaded model' not in result.stdout


def test_evaluating_a_checkpoint_lists_only_the_flags_that_act(tiny_model, tmp_path):
    model = tiny_model
    result = main_in_process(['TRAIN=False', f'MODEL_PATH={model}', 'EVAL_EPISODES=5', 'SAVE_VIDEO=False',
                       'LEARNING_RATE=0.5', 'NUM_ENVS=2'], tmp_path)
    assert result.returncode == 0, result.stderr
    assert 'not read when TRAIN=False evaluates a checkpoint: LEARNING_RATE=0.5, NUM_ENVS=2' in result.stdout
    changed = result.stdout.split('Summary:\n')[1].splitlines()[0]
    assert changed == (f"  evaluated PolicyNetwork on MountainCar-v0; flags changed: TRAIN=False, "
                       f"SAVE_VIDEO=False, EVAL_EPISODES=5, MODEL_PATH={model} (the command line)")


def test_a_diverging_run_stops_with_one_line_and_keeps_a_finite_checkpoint(tiny, tiny_model, tmp_path):
    model = tiny_model
    result = main_in_process([*tiny, 'RESUME=True', 'TRAINING_EPISODES=60', 'LEARNING_RATE=1e30',
                       f'MODEL_PATH={model}', 'SAVE_VIDEO=False'], tmp_path)
    assert result.returncode == 3
    assert result.stderr.startswith('main.py: error: training diverged at env step ')
    assert 'LEARNING_RATE' in result.stderr and len(result.stderr.strip().splitlines()) == 1
    checkpoint = torch.load(model, weights_only=True)
    assert all(torch.isfinite(w).all() for w in checkpoint['model'].values())
    assert all(torch.isfinite(w).all() for w in checkpoint['training_model'].values())


@pytest.mark.parametrize('network', ['policy_network', 'value_network'])
def test_weights_that_became_inf_never_replace_the_last_checkpoint(tiny, tmp_path, network):
    trainer = tiny_trainer(tiny)
    path = tmp_path / 'm.pth'
    trainer.save_checkpoint(path)
    saved = path.read_bytes()
    with torch.no_grad():
        next(getattr(trainer, network).parameters())[0] = float('inf')   # a finite loss, an inf step
    with pytest.raises(TrainingDiverged, match='weights became NaN or inf'):
        trainer.save_checkpoint(path)
    assert path.read_bytes() == saved


@pytest.mark.parametrize('flag', ['MODEL_PATH', 'VIDEO_PATH'])
def test_an_unwritable_output_folder_is_refused_before_any_work(tiny, tmp_path, flag):
    (tmp_path / 'a_file').write_text('not a folder')
    result = main_in_process([*tiny, f'{flag}={tmp_path}/a_file/out.mp4'], tmp_path)
    assert result.returncode == 2 and result.stderr.startswith(f'main.py: error: {flag}=')
    assert 'cannot write in' in result.stderr and 'Training on' not in result.stdout
    assert sorted(os.listdir(tmp_path)) == ['a_file']


def interrupted_and_resumed(config, path, at_evaluation, resume_flags=None):
    """Trains until the at_evaluation-th evaluation, then Ctrl-C; resumes from the checkpoint
    that the Ctrl-C saved in a new trainer (with resume_flags changed, if given), and trains it
    to the end."""
    first = main.build_trainer(config, torch.device('cpu'))

    def press_ctrl_c(record):
        if len(first.history) == at_evaluation:
            signal.raise_signal(signal.SIGINT)
    with pytest.raises(KeyboardInterrupt):
        first.train(config['TRAINING_EPISODES'], config['MAX_ENV_STEPS'], 1e9, save_model=True,
                    quiet=True, on_evaluation=press_ctrl_c)
    first.envs.close()
    resumed = main.build_trainer({**config, **(resume_flags or {}), 'RESUME': True}, torch.device('cpu'))
    resumed.load_checkpoint(path)
    assert resumed.env_steps == first.env_steps and 0 < resumed.env_steps
    resumed.train(config['TRAINING_EPISODES'], config['MAX_ENV_STEPS'], 1e9, save_model=False, quiet=True)
    resumed.envs.close()
    return resumed


@pytest.mark.parametrize('variant', [[], ['MAX_LAG=1'], ['POLICY=lstm', 'HIDE_VELOCITY=True'],
                                     ['ENV_ID=MountainCarContinuous-v0', 'EVAL_GIVE_UP=False']],
                         ids=['mlp', 'mlp-max-lag', 'lstm', 'gaussian'])
def test_a_resumed_run_ends_where_the_uninterrupted_run_ends(tiny, tmp_path, variant):
    path = str(tmp_path / 'm.pth')
    args = [*tiny, *variant, 'TRAINING_EPISODES=40', 'TRAIN_TIME_LIMIT=500', f'MODEL_PATH={path}']
    whole = tiny_trainer(args)
    resumed = interrupted_and_resumed(main.parse_flags(args), path, at_evaluation=2)
    assert (resumed.env_steps, resumed.episode, resumed.updates) == \
        (whole.env_steps, whole.episode, whole.updates)
    assert torch.equal(params_of(resumed.policy_network), params_of(whole.policy_network))
    assert torch.equal(params_of(resumed.average_policy), params_of(whole.average_policy))
    # the same evaluations, on the same fresh validation seeds
    assert [(r['first_seed'], r['returns']) for r in resumed.history] == \
        [(r['first_seed'], r['returns']) for r in whole.history]


@pytest.mark.parametrize('variant', [[], ['POLICY=lstm', 'HIDE_VELOCITY=True']], ids=['mlp', 'lstm'])
def test_legs_that_end_mid_batch_train_the_policy_of_one_run(tiny, tmp_path, variant):
    """MAX_ENV_STEPS=1000, then RESUME=True with 2000, 3000, ...: legs end mid-batch (a batch is
    8 episodes of up to 300 steps), keep the batch so far in their checkpoint, and make the
    updates of one run to the end."""
    path = str(tmp_path / 'm.pth')
    batches = [*tiny, *variant, 'TRAINING_EPISODES=1000000', 'EPISODES_PER_UPDATE=8', 'UPDATE_STEPS=None']
    config = main.parse_flags([*batches, f'MODEL_PATH={path}'])
    leg, legs = 1000, 8
    whole = tiny_trainer([*batches, f'MAX_ENV_STEPS={leg * legs}'])
    waiting = []          # the finished episodes each leg's checkpoint keeps for the next
    for k in range(1, legs + 1):
        trainer = main.build_trainer({**config, 'RESUME': k > 1}, torch.device('cpu'))
        if k > 1:
            trainer.load_checkpoint(path)
        trainer.train(config['TRAINING_EPISODES'], leg * k, 1e9, save_model=True, quiet=True)
        trainer.envs.close()
        waiting.append(len(trainer.pending))
    assert sum(n > 0 for n in waiting[:-1]) >= 2, waiting      # most legs did end mid-batch
    assert (trainer.env_steps, trainer.episode, trainer.updates) == \
        (whole.env_steps, whole.episode, whole.updates)
    assert torch.equal(params_of(trainer.policy_network), params_of(whole.policy_network))
    assert torch.equal(params_of(main.load_policy(path)), params_of(whole.average_policy))


def test_stale_temporary_files_of_a_killed_run_are_removed(tiny, tmp_path):
    import subprocess
    import sys
    dead = subprocess.Popen([sys.executable, '-c', 'pass'])
    dead.wait()                                          # a process id that has ended
    stale = tmp_path / f'.m.tmp{dead.pid}.pth'
    live = tmp_path / f'.m.tmp{os.getppid()}.pth'        # a writer still running: left alone
    other = tmp_path / f'.other.tmp{dead.pid}.pth'       # not a temporary of MODEL_PATH
    for f in (stale, live, other):
        f.write_bytes(b'half a checkpoint')
    result = main_in_process([*tiny, f'MODEL_PATH={tmp_path}/m.pth', 'SAVE_VIDEO=False'], tmp_path)
    assert result.returncode == 0, result.stderr
    assert not stale.exists() and live.exists() and other.exists()
    main.load_policy(str(tmp_path / 'm.pth'))


def test_the_training_log_has_a_row_per_update_and_a_resume_appends(tiny, tmp_path):
    import csv
    model, log = tmp_path / 'm.pth', tmp_path / 'model' / 'training_log.csv'
    result = main_in_process([*tiny, f'MODEL_PATH={model}', 'SAVE_VIDEO=False'], tmp_path)
    assert result.returncode == 0, result.stderr
    with open(log) as f:
        rows = list(csv.DictReader(f))
    checkpoint = torch.load(model, weights_only=True)
    assert tuple(rows[0]) == TrainingLog.COLUMNS
    assert len(rows) == checkpoint['updates']                  # one row per update
    assert [int(r['updates']) for r in rows] == list(range(1, len(rows) + 1))
    assert all(-1 <= float(r['return']) / float(r['length']) <= -1 for r in rows)   # r_t = -1
    evaluations = [r for r in rows if r['eval_mean']]
    assert len(evaluations) == len(checkpoint['history'])
    assert [float(r['eval_mean']) for r in evaluations] == \
        pytest.approx([h['mean'] for h in checkpoint['history']], abs=1e-4)
    # a row cut short by a kill is dropped, and a resumed run appends after the checkpoint's rows
    with open(log, 'a') as f:
        f.write('123456789,4,1,0.5,-3')
    result = main_in_process([*tiny, f'MODEL_PATH={model}', 'SAVE_VIDEO=False', 'RESUME=True',
                       'TRAINING_EPISODES=32'], tmp_path)
    assert result.returncode == 0, result.stderr
    with open(log) as f:
        resumed = list(csv.DictReader(f))
    assert resumed[:len(rows)] == rows
    assert len(resumed) == torch.load(model, weights_only=True)['updates']
    steps = [int(r['env_steps']) for r in resumed]
    assert steps == sorted(steps) and '123456789' not in log.read_text()


def test_the_learning_curve_is_a_real_image(tiny, tmp_path):
    result = main_in_process([*tiny, f'MODEL_PATH={tmp_path}/m.pth', 'SAVE_VIDEO=False',
                       f'CURVE_PATH={tmp_path}/curve.png'], tmp_path)
    assert result.returncode == 0, result.stderr
    image = imageio.imread(tmp_path / 'curve.png')
    assert image.shape[0] > 400 and image.shape[1] > 400 and image.std() > 10   # a drawing, not blank


def test_the_curve_is_drawn_once_curve_seconds_have_passed_and_at_the_end(tmp_path, monkeypatch):
    # a drawing costs ~1 s (the first imports matplotlib): a run shorter than CURVE_SECONDS
    # draws once, at the end, not at its first checkpoint as well
    drawn = []
    monkeypatch.setattr('plumbing.training_log.draw_learning_curve', lambda rows, *_: drawn.append(len(rows)))
    log = TrainingLog(str(tmp_path / 'log.csv'), str(tmp_path / 'curve.png'), 'MountainCar-v0')
    log.add({'env_steps': 100, 'seconds': 0.5})
    log.save()                                    # a checkpoint, seconds after the start
    assert drawn == []
    log.drawn_at -= TrainingLog.CURVE_SECONDS     # as if CURVE_SECONDS had passed
    log.add({'env_steps': 200, 'seconds': 31.0})
    log.save()
    assert drawn == [2]
    log.close()                                   # the end of the run
    assert drawn == [2, 2]


def test_the_progress_output_is_plain_lines_when_not_a_terminal(tiny, tmp_path):
    result = main_in_process([*tiny, f'MODEL_PATH={tmp_path}/m.pth', 'SAVE_VIDEO=False'], tmp_path)
    assert result.returncode == 0, result.stderr
    lines = [line for line in result.stdout.splitlines() if line.startswith('steps ')]
    assert lines and '\r' not in result.stdout and '\r' not in result.stderr
    assert all('eval ' in line for line in lines)          # one line per evaluation


def test_a_gif_video(tiny, tmp_path):
    result = main_in_process([*tiny, f'MODEL_PATH={tmp_path}/m.pth', f'VIDEO_PATH={tmp_path}/car.gif'], tmp_path)
    assert result.returncode == 0, result.stderr
    frames = imageio.mimread(tmp_path / 'car.gif')
    assert len(frames) > 50 and frames[0].shape[:2] == (200, 300)


def test_a_nearly_full_disk_is_refused(tmp_path, monkeypatch):
    import collections
    usage = collections.namedtuple('usage', 'total used free')
    monkeypatch.setattr(files.shutil, 'disk_usage', lambda path: usage(10 ** 9, 10 ** 9 - 2 ** 20, 2 ** 20))
    with pytest.raises(UsageError, match=r'MODEL_PATH=.*less than 16 MiB free'):
        files.check_writable('MODEL_PATH', str(tmp_path / 'm.pth'))
    assert os.listdir(tmp_path) == []


def test_resume_with_another_policy_is_refused(tiny, tiny_model, tmp_path):
    model = tiny_model
    before = model.read_bytes()
    result = main_in_process([*tiny, 'POLICY=lstm', 'RESUME=True', f'MODEL_PATH={model}', 'SAVE_VIDEO=False'],
                      tmp_path)
    assert result.returncode == 2 and 'holds a PolicyNetwork' in result.stderr
    assert model.read_bytes() == before


def test_on_a_terminal_a_progress_bar_runs_under_the_lines(tiny, tmp_path):
    import fcntl
    import pty
    import struct
    import subprocess
    import sys
    import termios
    from conftest import ROOT
    leader, follower = pty.openpty()
    fcntl.ioctl(follower, termios.TIOCSWINSZ, struct.pack('HHHH', 40, 120, 0, 0))  # 120 columns
    process = subprocess.Popen([sys.executable, os.path.join(ROOT, 'main.py'), *tiny,
                                f'MODEL_PATH={tmp_path}/m.pth', 'SAVE_VIDEO=False'], cwd=tmp_path,
                               stdout=follower, stderr=follower,
                               env={**os.environ, 'SDL_VIDEODRIVER': 'dummy'})
    os.close(follower)
    output = b''
    while True:
        try:
            chunk = os.read(leader, 4096)
        except OSError:          # the run ended and closed its end
            break
        if not chunk:
            break
        output += chunk
    assert process.wait(timeout=120) == 0
    text = output.decode(errors='replace')
    assert '%|' in text and 'step/s' in text          # tqdm's bar
    assert 'steps ' in text and 'Summary:' in text     # the lines, as without a terminal


@pytest.mark.parametrize('flag, value, saved', [('NUM_ENVS', '8', '4'), ('NUM_ENVS', '2', '4'),
                                                ('HIDE_VELOCITY', 'True', 'False'), ('SCALE_OBS', 'False', 'True'),
                                                ('ACTION_REPEAT', '4', '8'), ('TRAIN_TIME_LIMIT', '500', '300'),
                                                ('HIDDEN_DIM', '64', '128')])
def test_resume_refuses_a_flag_that_built_the_networks_or_the_saved_state(tiny, tiny_model, tmp_path, flag, value, saved):
    before = tiny_model.read_bytes()
    result = main_in_process([*tiny, 'RESUME=True', f'MODEL_PATH={tiny_model}', 'SAVE_VIDEO=False',
                              f'{flag}={value}'], tmp_path)
    assert result.returncode == 2, result.stdout
    assert result.stderr == (f"main.py: error: RESUME: {tiny_model} was trained with {flag}={saved}, "
                             f"which built its networks or the state it saved; give {flag}={saved}, "
                             f"or start afresh with RESUME=False\n")
    assert 'Resuming' not in result.stdout and 'Training on' not in result.stdout
    assert tiny_model.read_bytes() == before and os.listdir(tmp_path) == ['m.pth']


def test_resume_goes_on_with_other_rates_and_says_so(tiny, tiny_model, tmp_path):
    result = main_in_process([*tiny, 'RESUME=True', f'MODEL_PATH={tiny_model}', 'SAVE_VIDEO=False',
                              'LEARNING_RATE=1e-3', 'ADAM_BETA1=0.9', 'TRAINING_EPISODES=20'], tmp_path)
    assert result.returncode == 0, result.stderr
    [resumed] = [line for line in result.stdout.splitlines() if line.startswith('Resuming from')]
    assert "; flags not as it was trained: TRAINING_EPISODES=20 (the checkpoint's: 16), " in resumed
    assert "LEARNING_RATE=0.001 (the checkpoint's: 0.00276)" in resumed
    assert "ADAM_BETA1=0.9 (the checkpoint's: 0.5)" in resumed
    resumed_run = torch.load(tiny_model, weights_only=True)
    assert [g['betas'] for g in resumed_run['optimizer']['param_groups']] == [(0.9, 0.999)]
    assert [g['betas'] for g in resumed_run['value_optimizer']['param_groups']] == [(0.9, 0.999)]


def test_a_run_draws_the_policy_picture_and_its_grid_is_the_policys_greedy_actions(tiny, tmp_path, monkeypatch):
    import matplotlib.axes
    from plumbing import policy_picture
    shown = []
    imshow = matplotlib.axes.Axes.imshow
    monkeypatch.setattr(matplotlib.axes.Axes, 'imshow', lambda self, data, *a, **k: (
        shown.append(np.array(data)), imshow(self, data, *a, **k))[1])
    result = main_in_process([*tiny, f'MODEL_PATH={tmp_path}/m.pth', 'SAVE_VIDEO=False',
                              f'PICTURE_PATH={tmp_path}/policy.png'], tmp_path)
    assert result.returncode == 0, result.stderr
    assert f"Saved a picture of the greedy action and V(s) over the states, and a greedy episode to {tmp_path}/policy.png" in result.stdout
    image = imageio.imread(tmp_path / 'policy.png')
    assert image.shape[0] > 250 and image.shape[1] > 600 and image.std() > 10
    # the left panel is the saved policy's greedy action in every state of the grid, the right
    # one its baseline's V(s) * RETURN_SCALE there
    policy = main.load_policy(str(tmp_path / 'm.pth'))
    space = main.make_env('MountainCar-v0').observation_space
    positions, velocities, states = policy_picture.state_grid(space)
    greedy = main.greedy_actions(policy, states, 'cpu').reshape(len(velocities), len(positions))
    actions, values = shown
    assert np.array_equal(actions, greedy) and set(np.unique(actions)) <= {0, 1, 2}
    assert actions[0, 0] == greedy[0, 0] and states[0].tolist() == [space.low[0], space.low[1]]
    value = main.build_networks(main.parse_flags(tiny), main.make_env('MountainCar-v0'), 'cpu')[1]
    value.load_state_dict(torch.load(tmp_path / 'm.pth', weights_only=True)['value_model'])
    np.testing.assert_allclose(values, value(torch.from_numpy(states)).detach().numpy().reshape(
        values.shape) * 100.0, rtol=1e-5)


def test_the_picture_of_a_recurrent_policy_says_what_it_shows(tiny, tmp_path):
    lstm = main_in_process([*tiny, 'POLICY=lstm', 'HIDE_VELOCITY=True', 'SAVE_VIDEO=False',
                            f'MODEL_PATH={tmp_path}/m.pth', f'PICTURE_PATH={tmp_path}/lstm.png'], tmp_path)
    assert lstm.returncode == 0, lstm.stderr
    assert "V(s) over the states, and a greedy episode's actions" in lstm.stdout
    assert imageio.imread(tmp_path / 'lstm.png').std() > 10
