"""The article's REINFORCE loop (section 4.3), ported to Gymnasium 1.x with the fewest changes.

This is the labelled baseline of benchmarks/throughput.py, not part of the project: it keeps
the article's per-step forward pass, the autograd graph of every step held until the episode
ends, the O(T^2) return sum and the `done`-only loop (truncated is ignored, so episodes run
until the car reaches the flag). The only changes, each marked CHANGED:
  - `gym` is `gymnasium`, and the VideoRecorder import is gone (Gymnasium 1.x removed it);
  - the device falls back to the CPU (the article's line crashes without CUDA or MPS);
  - train() takes max_steps and stops there, updating on the unfinished episode, so a benchmark
    can run it on a fixed number of steps; it prints nothing per episode.
"""
import gc

import gymnasium as gym  # CHANGED: was `import gym`
import torch
import torch.nn as nn

device = torch.device('cuda' if torch.cuda.is_available() else 'cpu')  # CHANGED: was ... else 'mps'


class PolicyNetwork(nn.Module):
    def __init__(self, state_dim, action_dim, device=torch.device('cpu')):
        super(PolicyNetwork, self).__init__()
        self.fc1 = nn.Linear(state_dim, 128)
        self.fc2 = nn.Linear(128, 128)
        self.fc3 = nn.Linear(128, action_dim)
        self.device = device
        self.to(device)

    def forward(self, x):
        x = torch.relu(self.fc1(x))
        x = torch.relu(self.fc2(x))
        return torch.softmax(self.fc3(x), dim=-1)


class REINFORCE:
    def __init__(self, env, policy_network, optimizer, gamma=0.99):
        self.env = env
        self.policy_network = policy_network
        self.optimizer = optimizer
        self.gamma = gamma

    def train(self, num_episodes, max_steps):  # CHANGED: max_steps
        total_rewards = []
        steps = 0
        for episode in range(num_episodes):
            state, _ = self.env.reset()
            done = False
            total_reward = 0
            log_probs = []
            rewards = []

            while not done and steps < max_steps:  # CHANGED: `and steps < max_steps`
                state = torch.FloatTensor(state).unsqueeze(0).to(device)
                action_probs = self.policy_network(state)
                action = torch.multinomial(action_probs, 1).item()
                log_prob = torch.log(action_probs.squeeze(0)[action])
                log_probs.append(log_prob)

                next_state, reward, done, _, _ = self.env.step(action)
                rewards.append(reward)
                state = next_state
                total_reward += reward
                steps += 1

            total_rewards.append(total_reward)
            self.update_policy(log_probs, rewards)

            del log_probs, rewards, state, action_probs, action
            gc.collect()
            if steps >= max_steps:  # CHANGED
                break
        return steps, total_rewards

    def update_policy(self, log_probs, rewards):
        discounted_rewards = []
        for t in range(len(rewards)):
            Gt = sum(self.gamma ** i * rewards[t + i] for i in range(len(rewards) - t))
            discounted_rewards.append(Gt)

        discounted_rewards = torch.FloatTensor(discounted_rewards).to(device)
        discounted_rewards = (discounted_rewards - discounted_rewards.mean()) / (discounted_rewards.std() + 1e-9)

        policy_loss = []
        for log_prob, Gt in zip(log_probs, discounted_rewards):
            policy_loss.append(-log_prob * Gt)

        self.optimizer.zero_grad()
        policy_loss = torch.stack(policy_loss).sum()
        policy_loss.backward()
        self.optimizer.step()
