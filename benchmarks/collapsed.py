"""Why a collapsed policy stays collapsed: what the success guard's updates do to a checkpoint.

    python benchmarks/collapsed.py MODEL_PATH [--updates 1000]

A run can collapse: its policy becomes deterministic (entropy near 0) on a way of driving that
never reaches the flag, every training episode is then cut by the time limit, and the success
guard turns every update into a step on the entropy bonus alone, which should pull the policy
back toward uniform. This loads a checkpoint as RESUME=True would (the training weights and
Adam's state, not the averaged policy), collects one training episode with it, and prints
  - that episode: its length, whether it reached the flag, the policy's entropy on its states
    and how far the chosen action's logit is ahead of the next one;
  - the entropy bonus's gradient on it beside Adam's second-moment estimate sqrt(v), which
    divides it: Adam's step on a weight is about lr * gradient / sqrt(v), and v forgets the
    gradients of before the collapse only over about 1 / (1 - beta2) = 1,000 updates;
  - the entropy after 1, 10, 100, ... of the guard's own updates (REINFORCE.update_policy) on
    that episode, as the run would make them.
"""
import argparse
import os
import statistics
import sys

import torch

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), '..'))
import main  # noqa: E402
from plumbing import checkpoints  # noqa: E402


def trainer_from_checkpoint(path):
    """The trainer of the run that saved path, as RESUME=True rebuilds it."""
    saved = checkpoints.read(path)['config']
    config = {**main.default_config(), **saved, 'MODEL_PATH': path, 'SAVE_MODEL': False}
    trainer = main.build_trainer(config, torch.device('cpu'))
    trainer.load_checkpoint(path)
    return trainer


def policy_on(trainer, episode):
    """Entropy, logit margins (the most likely action's minus the next one's) and how often each
    action is the most likely one, on the episode's states."""
    with torch.no_grad():
        pi = trainer.policy_network.distribution(torch.from_numpy(episode.observations))
        logits = pi.logits     # log pi(a|s): the network's logits less their logsumexp, same margins
        top2 = logits.topk(2, dim=-1).values
        entropy = pi.entropy().mean().item()
    counts = torch.bincount(logits.argmax(dim=-1), minlength=logits.shape[-1])
    return entropy, (top2[:, 0] - top2[:, 1]).tolist(), counts.tolist()


def entropy_gradient_against_adam(trainer, episode):
    """Medians, over the weights whose gradient is not 0, of the gradient of the guard's loss
    (the entropy bonus alone), of Adam's sqrt(v) for them, and of the one over the other (over
    sqrt(v) + eps, as Adam divides)."""
    trainer.optimizer.zero_grad()
    observations = torch.from_numpy(episode.observations)
    actions = torch.from_numpy(episode.actions)
    loss, _ = main.reinforce_loss(trainer.policy_network, observations, actions,
                                  torch.zeros(len(actions)), trainer.config['ENTROPY_COEF'])
    loss.backward()
    gradients, roots = [], []
    for p in trainer.policy_network.parameters():
        v = trainer.optimizer.state[p]['exp_avg_sq']
        moving = p.grad != 0
        gradients += p.grad[moving].abs().tolist()
        roots += v[moving].sqrt().tolist()
    trainer.optimizer.zero_grad()
    eps = trainer.optimizer.param_groups[0]['eps']     # Adam divides by sqrt(v) + eps
    ratios = [g / (r + eps) for g, r in zip(gradients, roots)]
    return (statistics.median(gradients), statistics.median(roots), statistics.median(ratios),
            len(gradients))


def main_benchmark(argv):
    parser = argparse.ArgumentParser()
    parser.add_argument('model_path')
    parser.add_argument('--updates', type=int, default=1000)
    args = parser.parse_args(argv)
    trainer = trainer_from_checkpoint(args.model_path)
    print(f"{args.model_path}: {trainer.env_steps:,} env steps, {trainer.updates:,} updates")
    trainer.start_envs()
    episode = trainer.collect_episodes(1)[0]
    entropy, margins, counts = policy_on(trainer, episode)
    print(f"one training episode: {episode.env_steps:,} env steps, "
          f"{'reached the flag' if episode.terminated else 'cut by the time limit'}; entropy "
          f"{entropy:.2e}; the most likely action's logit ahead of the next by a median of "
          f"{statistics.median(margins):.1f} (least {min(margins):.1f}); the most likely action "
          f"on its states: {', '.join(f'{a}: {n:,}' for a, n in enumerate(counts))}")
    gradient, root, ratio, moving = entropy_gradient_against_adam(trainer, episode)
    print(f"the entropy bonus's gradient on it: median {gradient:.2e} over the {moving:,} weights it "
          f"moves; Adam's sqrt(v) for them: median {root:.2e}; a step of about gradient / sqrt(v) "
          f"x lr, median {ratio:.1e} x lr")
    if episode.terminated:
        print("(the episode reached the flag: the success guard would not act on it)")
        return
    marks = {m * 10 ** k for k in range(7) for m in (1, 2, 5)} | {args.updates}   # 1, 2, 5, 10, ...
    entropies = []
    for update in range(1, args.updates + 1):
        trainer.update_policy([episode])
        if update in marks:
            entropies.append(f"{update:,}: {policy_on(trainer, episode)[0]:.2e}")
    print(f"entropy after the guard's updates on that episode: {', '.join(entropies)}")


if __name__ == '__main__':
    main_benchmark(sys.argv[1:])
