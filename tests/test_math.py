"""The math: returns against the formula, and the loss's gradient against an exact policy gradient."""
import copy
import itertools

import numpy as np
import pytest
import torch

import main
from plumbing import episodes as episodes_module
from plumbing import training_log


@pytest.mark.parametrize('gamma', [0.0, 0.5, 0.99, 1.0])
def test_discounted_rewards_match_the_formula(gamma):
    rewards = np.random.default_rng(0).normal(size=50).tolist()
    got = main.compute_discounted_rewards(rewards, gamma)
    # G_t = sum_{k >= 0} gamma^k r_{t+k}, summed directly
    want = [sum(gamma ** k * rewards[t + k] for k in range(len(rewards) - t)) for t in range(len(rewards))]
    np.testing.assert_allclose(got, want, rtol=1e-5, atol=1e-5)


def test_discounted_rewards_of_mountaincar_steps():
    # constant -1 rewards: G_t = -(1 - gamma^(T - t)) / (1 - gamma)
    T, gamma = 300, 0.999
    got = main.compute_discounted_rewards([-1.0] * T, gamma)
    want = [-(1 - gamma ** (T - t)) / (1 - gamma) for t in range(T)]
    np.testing.assert_allclose(got, want, rtol=1e-5)
    assert main.compute_discounted_rewards([], gamma).shape == (0,)


@pytest.mark.parametrize('repeat', [1, 4])
def test_an_action_held_for_k_steps_is_discounted_by_gamma_to_the_k(tiny, monkeypatch, repeat):
    # an action that holds for k env steps moves the next one k steps on: G_t = r_t + gamma^k G_{t+1}
    seen, compute = [], main.compute_discounted_rewards

    def spy(rewards, gamma, final_value=0.0):
        seen.append(gamma)
        return compute(rewards, gamma, final_value)
    config = main.parse_flags([*tiny, 'GAMMA=0.99', f'ACTION_REPEAT={repeat}'])
    trainer = main.build_trainer(config, torch.device('cpu'))
    monkeypatch.setattr(main, 'compute_discounted_rewards', spy)
    trainer.update_policy(trainer.collect_episodes(4))
    assert seen and all(gamma == pytest.approx(0.99 ** repeat, rel=1e-12) for gamma in seen)


def test_a_cut_episode_returns_end_with_the_final_value():
    # G_t = sum_{k < T - t} gamma^k r_{t+k} + gamma^(T - t) * G_T, with G_T = V(s_T) at a cut
    rewards, gamma, final_value = [-1.0, -1.0, 2.0, -1.0], 0.9, -7.5
    got = main.compute_discounted_rewards(rewards, gamma, final_value)
    T = len(rewards)
    want = [sum(gamma ** k * rewards[t + k] for k in range(T - t)) + gamma ** (T - t) * final_value
            for t in range(T)]
    np.testing.assert_allclose(got, want, rtol=1e-6)


def episode(T, terminated, rng):
    return main.Episode(rng.normal(size=(T, 2)).astype(np.float32), rng.integers(0, 3, T),
                        -np.ones(T, dtype=np.float32), terminated,
                        final_observation=rng.normal(size=2).astype(np.float32),
                        sampled_by=np.zeros(T, np.int32), env_steps=T)


@pytest.mark.parametrize('bootstrap', [True, False])
def test_only_cut_episodes_bootstrap_from_the_value_of_their_last_state(tiny, bootstrap):
    trainer = main.build_trainer(main.parse_flags([*tiny, f'BOOTSTRAP_CUT={bootstrap}']),
                                 torch.device('cpu'))
    rng = np.random.default_rng(0)
    cut, reached = episode(5, False, rng), episode(3, True, rng)
    got = main.final_values([cut, reached, cut], trainer.value_network, trainer.config, trainer.device)
    with torch.no_grad():
        v = trainer.value_network(torch.from_numpy(cut.final_observation[None]))[0].item()
    want = v * trainer.config['RETURN_SCALE'] if bootstrap else 0.0
    assert got[1] == 0.0                       # the goal: nothing more to earn
    assert got[0] == pytest.approx(want) and got[2] == pytest.approx(want)


# A two-step problem small enough to enumerate: start state s0; the first action a0 leads to
# one of three states; the second action ends the episode. Rewards depend on state and action.
S0 = torch.tensor([0.3, -0.2])
NEXT_STATES = torch.tensor([[1.0, 0.5], [-0.7, 0.2], [0.1, -0.9]])
REWARD_0 = torch.tensor([1.0, -0.5, 0.2])                    # r(s0, a0)
REWARD_1 = torch.tensor([[0.0, 2.0, -1.0], [1.5, -2.0, 0.3], [-0.4, 0.8, 1.2]])  # r(s1(a0), a1)


def exact_objective(policy):
    """J(theta) = sum over all 9 trajectories of p(tau) * R(tau), computed exactly."""
    p0 = policy(S0[None])[0]
    p1 = policy(NEXT_STATES)
    J = 0.0
    for a0, a1 in itertools.product(range(3), range(3)):
        J = J + p0[a0] * p1[a0, a1] * (REWARD_0[a0] + REWARD_1[a0, a1])
    return J


def sampled_batch(policy, n, generator):
    """n sampled trajectories as REINFORCE sees them: states, actions, returns G_t (gamma = 1)."""
    with torch.no_grad():
        a0 = torch.multinomial(policy(S0[None]).expand(n, 3), 1, generator=generator).squeeze(1)
        s1 = NEXT_STATES[a0]
        a1 = torch.multinomial(policy(s1), 1, generator=generator).squeeze(1)
    r0, r1 = REWARD_0[a0], REWARD_1[a0, a1]
    states = torch.cat([S0.expand(n, 2), s1])
    actions = torch.cat([a0, a1])
    returns = []
    for rewards in zip(r0.tolist(), r1.tolist()):
        returns.append(main.compute_discounted_rewards(list(rewards), 1.0))
    returns = torch.from_numpy(np.stack(returns))            # (n, 2): G_0, G_1
    return states, actions, torch.cat([returns[:, 0], returns[:, 1]])


def flat_grad(scalar, params):
    return torch.cat([g.flatten() for g in torch.autograd.grad(scalar, params)])


def test_reinforce_loss_gradient_matches_the_exact_policy_gradient():
    torch.manual_seed(0)
    policy = main.PolicyNetwork(2, 3, hidden_dim=16)
    params = list(policy.parameters())
    exact = flat_grad(exact_objective(policy), params)

    n = 200_000
    states, actions, returns = sampled_batch(policy, n, torch.Generator().manual_seed(1))
    loss, _ = main.reinforce_loss(policy, states, actions, returns, entropy_coef=0.0)
    # The loss is a mean over the 2n steps; the policy gradient is a sum over the 2 steps of a
    # trajectory, averaged over trajectories. So grad J ~ -2 * grad loss.
    estimate = -2 * flat_grad(loss, params)

    cosine = torch.nn.functional.cosine_similarity(estimate, exact, dim=0)
    assert cosine > 0.99
    assert torch.linalg.norm(estimate - exact) < 0.05 * torch.linalg.norm(exact)


def article_compute_policy_gradient(policy_network, trajectories, gamma=0.99):
    """Section 3.3.1 of the article, as published but for its discounted rewards (3.2.2, the
    same recurrence as main.compute_discounted_rewards): the sum over every step of
    -log pi(a_t|s_t) * G_t, one step at a time."""
    policy_gradients = []
    for states, actions, rewards in trajectories:
        discounted_rewards = main.compute_discounted_rewards(rewards, gamma)
        for state, action, reward in zip(states, actions, discounted_rewards):
            state_tensor = torch.tensor(state, dtype=torch.float32)
            action_tensor = torch.tensor(action, dtype=torch.int64)
            reward_tensor = torch.tensor(reward, dtype=torch.float32)
            log_prob = torch.log(policy_network(state_tensor)[action_tensor])
            policy_gradients.append(-log_prob * reward_tensor)
    return torch.stack(policy_gradients).sum()


def test_the_loss_is_the_articles_compute_policy_gradient_batched():
    torch.manual_seed(0)
    policy = main.PolicyNetwork(2, 3, hidden_dim=16)
    rng = np.random.default_rng(0)
    trajectories = [(rng.uniform(-1, 0.5, (t, 2)).astype(np.float32), rng.integers(0, 3, t),
                     -np.ones(t, dtype=np.float32)) for t in (5, 9, 3)]
    article = article_compute_policy_gradient(policy, trajectories)
    states = torch.from_numpy(np.concatenate([s for s, _, _ in trajectories]))
    actions = torch.from_numpy(np.concatenate([a for _, a, _ in trajectories]))
    returns = torch.from_numpy(np.concatenate([main.compute_discounted_rewards(r, 0.99)
                                               for _, _, r in trajectories]))
    loss, _ = main.reinforce_loss(policy, states, actions, returns, entropy_coef=0.0)
    # the article sums over the steps, main.py averages over them
    torch.testing.assert_close(loss * len(returns), article)
    params = list(policy.parameters())
    torch.testing.assert_close(flat_grad(loss * len(returns), params), flat_grad(article, params))


def test_entropy_term_is_the_mean_entropy():
    torch.manual_seed(0)
    policy = main.PolicyNetwork(2, 3, hidden_dim=8)
    states = torch.randn(5, 2)
    probs = policy(states)
    want = -(probs * probs.log()).sum(dim=1).mean()
    loss, entropy = main.reinforce_loss(policy, states, torch.zeros(5, dtype=torch.long),
                                        torch.zeros(5), entropy_coef=0.5)
    assert torch.isclose(entropy, want)
    assert torch.isclose(loss, -0.5 * want)


def test_advantages_subtract_the_baseline_and_normalize(tiny):
    config = main.parse_flags([*tiny, 'VALUE_UPDATES=1'])    # the gradient left is the first step's
    trainer = main.build_trainer(config, torch.device('cpu'))
    observations = torch.randn(64, 2) * torch.tensor([0.5, 0.03]) + torch.tensor([-0.5, 0.0])
    returns = -torch.arange(64, dtype=torch.float32)
    before = copy.deepcopy(trainer.value_network)
    with torch.no_grad():
        values = trainer.value_network(observations)
    baseline, value_loss = trainer.fit_baseline(observations, returns, [64])
    torch.testing.assert_close(baseline, values * config['RETURN_SCALE'])    # V before the fit
    assert value_loss == pytest.approx(((values - returns / config['RETURN_SCALE']) ** 2).mean().item())
    # the value gradient it stepped on is that of mean (V - G / scale)^2
    want = torch.autograd.grad(((before(observations) - returns / config['RETURN_SCALE']) ** 2).mean(),
                               before.fc3.bias)[0]
    torch.testing.assert_close(trainer.value_network.fc3.bias.grad, want)
    raw = returns - baseline
    got = main.compute_advantages(returns, baseline, normalize=config['NORMALIZE_ADVANTAGES'])
    np.testing.assert_allclose(got, (raw - raw.mean()) / (raw.std() + 1e-8), rtol=1e-4, atol=1e-5)
    trainer.config = {**config, 'BASELINE': False, 'NORMALIZE_ADVANTAGES': False}
    no_baseline, _ = trainer.fit_baseline(observations, returns, [64])
    assert torch.equal(no_baseline, torch.zeros(64))
    assert torch.equal(main.compute_advantages(returns, no_baseline, normalize=False), returns)


def test_explained_variance():
    returns = torch.tensor([-10.0, -20.0, -30.0, -40.0])
    assert training_log.explained_variance(returns, returns) == 1.0          # b = G explains everything
    assert training_log.explained_variance(returns, torch.full((4,), -25.0)) == pytest.approx(0.0)
    assert training_log.explained_variance(returns, -returns) < 0            # worse than the mean
    assert np.isnan(training_log.explained_variance(returns, returns, has_baseline=False))


def test_policy_takes_raw_observations_and_returns_probabilities():
    low, high = np.array([-1.2, -0.07]), np.array([0.6, 0.07])
    policy = main.PolicyNetwork(2, 3, 128, low, high)
    probs = policy(torch.tensor([[-0.5, 0.0], [0.5, 0.07], [-1.2, -0.07]]))
    assert probs.shape == (3, 3)
    torch.testing.assert_close(probs.sum(dim=1), torch.ones(3))
    # the scaler maps the bounds of the observation space to -1 and 1
    torch.testing.assert_close(policy.scale(torch.tensor(np.stack([low, high]), dtype=torch.float32)),
                               torch.tensor([[-1.0, -1.0], [1.0, 1.0]]))


def test_update_is_the_same_in_chunks(tiny, monkeypatch):
    """Splitting a long batch into chunks leaves the update as it is (gradient accumulation)."""
    def one_update(chunk):
        monkeypatch.setattr(episodes_module, 'UPDATE_CHUNK', chunk)
        trainer = main.build_trainer(main.parse_flags(tiny), torch.device('cpu'))
        rng = np.random.default_rng(0)
        episodes = [episode(T, terminated, rng) for T, terminated in ((700, True), (300, False), (1000, True))]
        trainer.update_policy(episodes)
        return torch.cat([p.detach().flatten() for p in trainer.policy_network.parameters()])
    torch.testing.assert_close(one_update(256), one_update(1 << 20), rtol=1e-5, atol=1e-6)


class FixedPolicy(torch.nn.Module):
    """pi(a|s) = probs[s_0], whatever the rest of the observation: a known distribution."""

    def __init__(self, probs):
        super().__init__()
        self.probs = torch.tensor(probs, dtype=torch.float32)

    def forward(self, x):
        return self.probs[x[:, 0].long()]

    sample = main.PolicyNetwork.sample     # the sampler under test, on these probabilities


@pytest.mark.parametrize('probs', [[[0.2, 0.5, 0.3]], [[0.0, 0.0, 1.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]]])
def test_sampled_actions_follow_the_policy(probs):
    n = 60_000
    trainer = main.build_trainer(main.parse_flags(['NUM_ENVS=1']), torch.device('cpu'))
    trainer.policy_network = FixedPolicy(probs)
    states = np.zeros((n, 2), dtype=np.float32)
    states[:, 0] = np.arange(n) % len(probs)
    actions = trainer.sample_actions(states)
    assert set(np.unique(actions)) <= {0, 1, 2}
    for s, p in enumerate(probs):
        counts = np.bincount(actions[states[:, 0] == s], minlength=3)
        freq, p = counts / counts.sum(), np.array(p)
        # within 5 standard errors of each probability, and exactly 0 or 1 where p is
        assert np.all(np.abs(freq - p) <= 5 * np.sqrt(p * (1 - p) / counts.sum())), (freq, p)


def test_sampled_actions_stay_in_range_when_probabilities_sum_short_of_one():
    # softmax in float32 can sum to 0.99999994; a draw u above the sum must still give an action
    trainer = main.build_trainer(main.parse_flags(['NUM_ENVS=1']), torch.device('cpu'))
    trainer.policy_network = FixedPolicy([[0.0, 0.0, 0.99]])
    actions = trainer.sample_actions(np.zeros((10_000, 2), dtype=np.float32))
    assert set(actions.tolist()) == {2}


@pytest.mark.parametrize('guard', [True, False])
def test_a_batch_without_a_success_trains_only_the_entropy(tiny, monkeypatch, guard):
    seen = []
    loss = main.reinforce_loss

    def spy(policy_network, observations, actions, advantages, entropy_coef, lengths):
        seen.append(advantages.clone())
        return loss(policy_network, observations, actions, advantages, entropy_coef, lengths)
    monkeypatch.setattr(main, 'reinforce_loss', spy)
    trainer = main.build_trainer(main.parse_flags([*tiny, f'SUCCESS_GUARD={guard}']), torch.device('cpu'))
    rng = np.random.default_rng(0)
    trainer.update_policy([episode(50, False, rng), episode(70, False, rng)])
    assert torch.equal(seen[-1], torch.zeros(120)) == guard
    trainer.update_policy([episode(50, False, rng), episode(70, True, rng)])
    assert seen[-1].abs().sum() > 0          # one success: the advantages are used


@pytest.mark.parametrize('max_lag', [None, 2])
def test_steps_older_than_max_lag_add_nothing_to_the_policy_gradient(tiny, max_lag):
    """With MAX_LAG=2 at update 5, the actions chosen by the policies of updates 0 to 2 do not
    change the update (the entropy and the baseline do not depend on them); without, they do."""
    def updated_weights(stale_actions):
        torch.manual_seed(0)
        trainer = main.build_trainer(main.parse_flags([*tiny, f'MAX_LAG={max_lag}']),
                                     torch.device('cpu'))
        trainer.updates = 5
        rng = np.random.default_rng(0)
        episodes = [episode(T, terminated, rng) for T, terminated in ((60, True), (40, False))]
        for e in episodes:
            e.sampled_by = np.repeat(np.arange(6, dtype=np.int32), len(e.rewards) // 6 + 1)[:len(e.rewards)]
            e.actions[e.sampled_by < 3] = stale_actions
        trainer.update_policy(episodes)
        return torch.cat([p.detach().flatten() for p in trainer.policy_network.parameters()])
    same = torch.allclose(updated_weights(0), updated_weights(2), rtol=0, atol=1e-7)
    assert same == (max_lag is not None)


def test_max_lag_keeps_the_steps_of_the_last_policies(tiny):
    trainer = main.build_trainer(main.parse_flags([*tiny, 'MAX_LAG=1']), torch.device('cpu'))
    trainer.updates = 7
    e = episode(5, True, np.random.default_rng(0))
    e.sampled_by = np.array([4, 5, 6, 6, 7], dtype=np.int32)
    assert main.recent_steps([e], trainer.updates, trainer.config['MAX_LAG']).tolist() == [0.0, 0.0, 1.0, 1.0, 1.0]


@pytest.mark.parametrize('w', [0.25, 1.0])
def test_the_evaluated_policy_is_a_running_average_of_the_trained_one(tiny, w):
    trainer = main.build_trainer(main.parse_flags([*tiny, f'POLICY_AVERAGE={w}']), torch.device('cpu'))
    rng = np.random.default_rng(0)

    def flat(net):
        return torch.cat([p.detach().flatten() for p in net.parameters()]).clone()
    assert torch.equal(flat(trainer.average_policy), flat(trainer.policy_network))
    for _ in range(3):
        before = flat(trainer.average_policy)
        trainer.update_policy([episode(40, True, rng), episode(60, False, rng)])
        theta = flat(trainer.policy_network)
        # avg <- avg + w * (theta - avg)
        torch.testing.assert_close(flat(trainer.average_policy), before + w * (theta - before))
    assert not torch.equal(theta, before)


@pytest.mark.parametrize('k', [1, 3])
def test_value_updates_are_that_many_adam_steps_of_the_fit_on_one_batch(tiny, k):
    """VALUE_UPDATES=k: the value network takes k Adam steps on the least-squares loss of the
    batch's returns, the first from the gradient the update computes, the others afresh."""
    flags = [*tiny, f'VALUE_UPDATES={k}', 'BOOTSTRAP_CUT=False']
    trainer = main.build_trainer(main.parse_flags(flags), torch.device('cpu'))
    rng = np.random.default_rng(0)
    episodes = [episode(40, True, rng), episode(60, False, rng)]
    twin = copy.deepcopy(trainer.value_network)
    adam = torch.optim.Adam(twin.parameters(), lr=trainer.config['VALUE_LEARNING_RATE'],
                            betas=(trainer.config['ADAM_BETA1'], 0.999))
    states = torch.from_numpy(np.concatenate([e.observations for e in episodes]))
    returns = torch.from_numpy(np.concatenate([main.compute_discounted_rewards(
        e.rewards.tolist(), trainer.gamma) for e in episodes])) / trainer.config['RETURN_SCALE']
    for _ in range(k):            # (V(s_t) - G_t / RETURN_SCALE)^2, averaged, k times
        adam.zero_grad()
        ((twin(states) - returns) ** 2).mean().backward()
        adam.step()
    trainer.update_policy(episodes)
    for got, want in zip(trainer.value_network.parameters(), twin.parameters()):
        torch.testing.assert_close(got, want, rtol=1e-5, atol=1e-6)


@pytest.mark.parametrize('max_norm', [None, 0.01])
def test_max_grad_norm_caps_the_policy_gradient_that_adam_steps_on(tiny, monkeypatch, max_norm):
    trainer = main.build_trainer(main.parse_flags([*tiny, f'MAX_GRAD_NORM={max_norm}',
                                                   'ADAM_BETA1=0.5']), torch.device('cpu'))
    assert trainer.optimizer.param_groups[0]['betas'] == (0.5, 0.999)
    assert trainer.value_optimizer.param_groups[0]['betas'] == (0.5, 0.999)
    norms, step = [], trainer.optimizer.step

    def spy():
        grads = [p.grad.flatten() for p in trainer.policy_network.parameters()]
        norms.append(torch.cat(grads).norm().item())
        step()
    monkeypatch.setattr(trainer.optimizer, 'step', spy)
    rng = np.random.default_rng(0)
    trainer.update_policy([episode(40, True, rng), episode(60, False, rng)])
    if max_norm is None:
        assert norms[0] > 0.01                  # the unclipped gradient of this batch
    else:
        assert norms[0] == pytest.approx(0.01, rel=1e-4)


def policy_learning_rates(flags, env_steps_at_updates, monkeypatch):
    """The policy's learning rate at each of a trainer's updates, made at the given env steps; and
    the trainer."""
    trainer = main.build_trainer(main.parse_flags(flags), torch.device('cpu'))
    used, step = [], trainer.optimizer.step
    monkeypatch.setattr(trainer.optimizer, 'step',
                        lambda: (used.append(trainer.optimizer.param_groups[0]['lr']), step()))
    rng = np.random.default_rng(0)
    for env_steps in env_steps_at_updates:
        trainer.env_steps = env_steps
        trainer.update_policy([episode(40, True, rng), episode(60, False, rng)])
    return used, trainer


def test_the_policy_learning_rate_halves_every_lr_half_life_env_steps(tiny, monkeypatch):
    flags = [*tiny, 'LR_HALF_LIFE=1000', 'LR_FLOOR=0', 'LEARNING_RATE=0.004', 'VALUE_LEARNING_RATE=0.001']
    used, trainer = policy_learning_rates(flags, (0, 1000, 3000), monkeypatch)
    assert used == pytest.approx([0.004, 0.002, 0.0005])      # LEARNING_RATE * 2^(-steps / 1000)
    assert trainer.value_optimizer.param_groups[0]['lr'] == 0.001   # the baseline's stays


def test_the_halving_stops_at_lr_floor(tiny, monkeypatch):
    flags = [*tiny, 'LR_HALF_LIFE=1000', 'LR_FLOOR=0.25', 'LEARNING_RATE=0.004']
    used, _ = policy_learning_rates(flags, (1000, 2000, 3000, 50_000), monkeypatch)
    assert used == pytest.approx([0.002, 0.001, 0.001, 0.001])   # LEARNING_RATE * max(2^(-k), 1/4)
