"""The policy networks behind one interface: softmax (4.2), Gaussian (3.1.2), LSTM and CNN (3.1.1)."""
import math

import numpy as np
import pytest
import torch

import main
from plumbing.errors import UsageError
from plumbing.envs import FRAME_STACK
from conftest import main_in_process

CONTINUOUS = ['ENV_ID=MountainCarContinuous-v0', 'TRAIN_TIME_LIMIT=300', 'NUM_ENVS=4',
              'EPISODES_PER_UPDATE=4', 'TRAINING_EPISODES=8', 'EVAL_EPISODES=3',
              'CONFIRM_EPISODES=5', 'EVAL_INTERVAL=1000', 'STOP_RETURN=None']


def gaussian(std=0.7):
    torch.manual_seed(0)
    return main.ContinuousPolicyNetwork(2, 1, 16, np.array([-1.2, -0.07]), np.array([0.6, 0.07]),
                                        init_std=std)


def test_gaussian_log_prob_and_entropy_match_the_normal_formulas():
    policy = gaussian(std=0.7)
    states = torch.tensor([[-0.5, 0.0], [0.3, 0.05]])
    actions = torch.tensor([[0.2], [-1.5]])
    pi = policy.distribution(states)
    mu, sigma = policy.mean(states).squeeze(1), 0.7
    expected = -0.5 * ((actions.squeeze(1) - mu) / sigma) ** 2 - math.log(sigma) - 0.5 * math.log(2 * math.pi)
    assert torch.allclose(pi.log_prob(actions), expected, atol=1e-5)
    assert torch.allclose(pi.entropy(), torch.full((2,), 0.5 * math.log(2 * math.pi * math.e * sigma ** 2)))
    assert torch.equal(pi.mode, policy.mean(states))       # the greedy action is the mean


def test_gaussian_samples_follow_the_distribution():
    policy = gaussian(std=0.5)
    states = torch.zeros(20_000, 2)
    with torch.no_grad():
        actions = policy.sample(states, np.random.default_rng(0))
        mu = policy.mean(states[:1]).item()
    assert actions.shape == (20_000, 1) and actions.dtype == np.float32
    assert abs(actions.mean() - mu) < 0.02 and abs(actions.std() - 0.5) < 0.02


FRAMES = (FRAME_STACK, 50, 75)


def cnn():
    torch.manual_seed(0)
    return main.CNNPolicyNetwork(FRAMES, 3, 16)


def random_frames(n, seed=0):
    return torch.as_tensor(np.random.default_rng(seed).integers(0, 256, (n, *FRAMES)), dtype=torch.uint8)


@pytest.mark.parametrize('make, states', [
    (lambda: main.PolicyNetwork(2, 3, 16), lambda: torch.randn(64, 2) * 0.5),
    (gaussian, lambda: torch.randn(64, 2) * 0.5),
    (cnn, lambda: random_frames(64))], ids=['softmax', 'gaussian', 'cnn'])
def test_the_loss_reaches_every_parameter(make, states):
    policy = make()
    states = states()
    with torch.no_grad():
        actions = torch.as_tensor(policy.sample(states, np.random.default_rng(1)))
    loss, _ = main.reinforce_loss(policy, states, actions, torch.randn(64), 0.01)
    loss.backward()
    for name, p in policy.named_parameters():
        assert p.grad is not None and p.grad.abs().sum() > 0, name


def test_continuous_actions_are_recorded_as_sampled_and_clipped_for_the_env():
    config = main.parse_flags([*CONTINUOUS, 'INIT_STD=5'])
    trainer = main.build_trainer(config, torch.device('cpu'))
    episodes = trainer.collect_episodes(4)
    actions = np.concatenate([e.actions for e in episodes])
    rewards = np.concatenate([e.rewards for e in episodes])
    assert actions.ndim == 2 and actions.shape[1] == 1
    assert np.abs(actions).max() > 1.5           # sigma 5: most samples fall outside [-1, 1]
    # charged on the clip: at most 0.1 an env step, for each of the env steps an action is held
    cost = 0.1 * config['ACTION_REPEAT']
    assert rewards[~np.isclose(rewards, 100, atol=1)].min() >= -cost - 1e-6
    trainer.envs.close()


def test_a_continuous_run_end_to_end_and_its_checkpoint_evaluated_as_trained(tmp_path):
    model = tmp_path / 'model.pth'
    result = main_in_process([*CONTINUOUS, f'MODEL_PATH={model}', 'SAVE_VIDEO=False'], tmp_path)
    assert result.returncode == 0, result.stderr
    assert 'MountainCarContinuous-v0 threshold of 90' in result.stdout
    assert isinstance(main.load_policy(str(model)), main.ContinuousPolicyNetwork)
    # the flags now say MountainCar-v0; the checkpoint says what it was trained on
    result = main_in_process(['TRAIN=False', f'MODEL_PATH={model}', f'VIDEO_PATH={tmp_path}/v.mp4',
                              'EVAL_EPISODES=3'], tmp_path)
    assert result.returncode == 0, result.stderr
    assert 'ContinuousPolicyNetwork on MountainCarContinuous-v0' in result.stdout
    assert 'MountainCarContinuous-v0 threshold of 90' in result.stdout
    assert (tmp_path / 'v.mp4').stat().st_size > 0


def test_a_variants_values_apply_unless_the_flag_is_given():
    for (flag, value), changes in main.VARIANTS.items():
        for name, (written_against, changed) in changes.items():
            if (flag, name) == ('ENV_ID', 'EVAL_GIVE_UP'):
                continue                 # refused for the Gaussian, below
            config = main.parse_flags([f'{flag}={value}', f'{name}={written_against}'])
            assert config[name] == written_against and config.origins[name] == 'the command line'
    assert main.parse_flags([])['STOP_RETURN'] == main.STOP_RETURN
    with pytest.raises(UsageError, match='EVAL_GIVE_UP=True needs MountainCar-v0'):
        main.parse_flags(['ENV_ID=MountainCarContinuous-v0', 'EVAL_GIVE_UP=True'])


def lstm(hide_velocity=False):
    torch.manual_seed(0)
    return main.RNNPolicyNetwork(2, 3, 16, np.array([-1.2, -0.07]), np.array([0.6, 0.07]),
                                 hide_velocity=hide_velocity)


def test_the_lstm_memory_carries_across_steps_and_is_forgotten_between_episodes():
    policy = lstm()
    x = torch.tensor([[-0.5, 0.01], [0.2, -0.02]])
    with torch.no_grad():
        policy.start(2)
        first = policy.step(x).probs
        second = policy.step(x).probs            # the same states, a different past
        assert not torch.allclose(first, second)
        policy.forget(0)                         # env 0 starts a new episode, env 1 goes on
        third = policy.step(x).probs
        torch.testing.assert_close(third[0], first[0])
        assert not torch.allclose(third[1], second[1])


def test_the_lstm_steps_without_onednn_and_leaves_the_setting_as_it_was(monkeypatch):
    policy = lstm()
    seen = []
    logits = main.RNNPolicyNetwork.logits
    monkeypatch.setattr(main.RNNPolicyNetwork, 'logits', lambda self, *a: (
        seen.append(torch.backends.mkldnn.enabled), logits(self, *a))[1])
    before = torch.backends.mkldnn.enabled
    with torch.no_grad():
        policy.start(2)
        policy.step(torch.zeros(2, 2))
        policy.distribution(torch.zeros(5, 2), [2, 3])    # the update: oneDNN as it was
    assert seen == [False, before, before] and torch.backends.mkldnn.enabled == before


def test_the_update_sees_each_episode_as_the_collection_did():
    policy = lstm()
    rng = np.random.default_rng(0)
    episodes = [torch.tensor(rng.uniform(-1, 0.5, (n, 2)), dtype=torch.float32) for n in (3, 5)]
    with torch.no_grad():
        stepped = []
        for e in episodes:                      # one env, stepped as collect_episodes does
            policy.start(1)
            stepped += [policy.step(s.unsqueeze(0)).probs[0] for s in e]
        laid_end_to_end = policy.distribution(torch.cat(episodes), [3, 5]).probs
    torch.testing.assert_close(laid_end_to_end, torch.stack(stepped))


@pytest.mark.parametrize('make', [lambda: main.PolicyNetwork(2, 3, 16, hide_velocity=True),
                                  lambda: lstm(hide_velocity=True)], ids=['mlp', 'lstm'])
def test_a_hidden_velocity_changes_nothing_the_network_computes(make):
    policy = make()
    x = torch.tensor([[-0.5, 0.05], [0.2, -0.05]])
    y = x.clone()
    y[:, 1] = -y[:, 1]
    with torch.no_grad():
        torch.testing.assert_close(policy.distribution(x, [2]).probs, policy.distribution(y, [2]).probs)


def test_the_lstm_loss_reaches_every_parameter():
    policy = lstm()
    states = torch.randn(12, 2) * 0.5
    loss, _ = main.reinforce_loss(policy, states, torch.randint(0, 3, (12,)), torch.randn(12),
                                  0.01, [5, 7])
    loss.backward()
    for name, p in policy.named_parameters():
        assert p.grad is not None and p.grad.abs().sum() > 0, name


def test_an_lstm_run_with_hidden_velocity_end_to_end(tiny, tmp_path):
    model = tmp_path / 'model.pth'
    result = main_in_process([*tiny, 'POLICY=lstm', 'HIDE_VELOCITY=True', f'MODEL_PATH={model}',
                       'SAVE_VIDEO=False'], tmp_path)
    assert result.returncode == 0, result.stderr
    policy = main.load_policy(str(model))
    assert isinstance(policy, main.RNNPolicyNetwork) and policy.scale.keep.tolist() == [1.0, 0.0]
    result = main_in_process(['TRAIN=False', f'MODEL_PATH={model}', 'SAVE_VIDEO=False',
                       'EVAL_EPISODES=3'], tmp_path)
    assert result.returncode == 0 and 'RNNPolicyNetwork on MountainCar-v0' in result.stdout


def test_the_cnn_gives_probabilities_for_a_batch_of_frames():
    policy = cnn()
    with torch.no_grad():
        probs = policy(random_frames(5))
        actions = policy.sample(random_frames(5), np.random.default_rng(0))
    assert probs.shape == (5, 3) and torch.allclose(probs.sum(dim=1), torch.ones(5))
    assert actions.shape == (5,) and set(actions.tolist()) <= {0, 1, 2}
    value = main.CNNValueNetwork(FRAMES, 16)
    assert value(random_frames(5)).shape == (5,)


def test_the_frames_show_the_car_and_where_it_went():
    env = main.make_env('MountainCar-v0', frames=True)
    frames, _ = env.reset(seed=0)
    assert frames.shape == FRAMES and frames.dtype == np.uint8
    assert (frames[0] == frames[-1]).all()            # at the start: the first frame, repeated
    assert np.median(frames) == 0 and frames.max() > 200   # a dark background, a bright car
    for _ in range(20):
        previous = frames
        frames, *_ = env.step(2)                     # push right: the car moves
    assert (frames[0] == previous[-1]).all()          # the stack shifts by one frame a step
    assert not (frames[-1] == frames[0]).all()
    env.close()


def test_a_cnn_run_end_to_end_and_its_checkpoint_evaluated_as_trained(tiny, tmp_path):
    model = tmp_path / 'model.pth'
    result = main_in_process([*tiny, 'POLICY=cnn', 'TRAIN_TIME_LIMIT=200', 'TRAINING_EPISODES=4',
                       'EVAL_EPISODES=2', 'EVAL_INTERVAL=800', f'MODEL_PATH={model}',
                       'SAVE_VIDEO=False'], tmp_path)
    assert result.returncode == 0, result.stderr
    assert 'Device: cpu (auto: no CUDA device here for the CNN)' in result.stdout
    # no picture of the policy over (position, velocity): it sees frames, and says so
    assert ("No picture at PICTURE_PATH=model/policy.png: a CNN's action and V(s) are functions of "
            "frames") in result.stdout and not (tmp_path / 'model' / 'policy.png').exists()
    assert 'model/policy.png' not in result.stdout.split('files written: ')[1]
    policy = main.load_policy(str(model))
    assert isinstance(policy, main.CNNPolicyNetwork)
    result = main_in_process(['TRAIN=False', f'MODEL_PATH={model}', f'VIDEO_PATH={tmp_path}/v.mp4',
                       'EVAL_EPISODES=2'], tmp_path)
    assert result.returncode == 0, result.stderr
    assert 'CNNPolicyNetwork on MountainCar-v0' in result.stdout and (tmp_path / 'v.mp4').stat().st_size > 0


def test_cnn_defaults_and_refusals():
    # the CNN's budget is in env steps, the same run on any machine; its seconds stay a safety cap
    cnn = main.parse_flags(['POLICY=cnn'])
    assert cnn['MAX_ENV_STEPS'] < main.MAX_ENV_STEPS and cnn['MAX_TRAIN_SECONDS'] == main.MAX_TRAIN_SECONDS
    assert main.parse_flags([])['LEARNING_RATE'] == main.LEARNING_RATE
    with pytest.raises(UsageError, match='HIDE_VELOCITY=True'):
        main.parse_flags(['POLICY=cnn', 'HIDE_VELOCITY=True'])
    with pytest.raises(UsageError, match='RENDER_MODE=human'):
        main.parse_flags(['POLICY=cnn', 'RENDER_MODE=human'])
    # each variant runs with every value it lists, not the MLP's
    for (flag, value), changes in main.VARIANTS.items():
        config = main.parse_flags([f'{flag}={value}'])
        for name, (_, changed) in changes.items():
            assert config[name] == changed != main.default_config()[name], (flag, name)
