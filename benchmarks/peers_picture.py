"""benchmarks/peers.png: every agent's held-out mean against env steps, REINFORCE among them,
under each condition, drawn from the record (no run here).

    python benchmarks/peers_picture.py [--out benchmarks/peers.png]

One panel a condition: the zoo's (an action every env step, 200-step training episodes) and
REINFORCE's (each action held for 8 env steps, training episodes cut at 2,000). For each agent,
the median over its seeds of the held-out mean at each check (the k-th check of every seed
together: each comes at the first step past k x 10,000 env steps), and the range of the seeds
shaded. The records: peers.py's (`peers-zoo`, `peers-reinforce-conditions`, and the tuned DQN's
`peers-tuned-reinforce-conditions`) and first_threshold.py --until's
(`first_threshold-held-peers-conditions`, `first_threshold-held`).
"""
import argparse
import os
import sys

import numpy as np

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, HERE)
import record  # noqa: E402

THRESHOLD = -110.0
PANELS = [("the zoo's conditions: an action every env step, 200-step training episodes",
           ['peers-zoo', 'first_threshold-held-peers-conditions']),
          ("REINFORCE's conditions: each action held 8 env steps, training episodes cut at 2,000",
           ['peers-reinforce-conditions', 'first_threshold-held', 'peers-tuned-reinforce-conditions'])]
TUNED = 'tuned'     # a record whose name says so holds agents with a study's flags: labelled apart


def band(runs):
    """From each seed's checks [(env steps, score), ...]: the k-th checks' env steps (their median),
    and the median, lowest and highest score over the seeds that have a k-th check."""
    longest = max(len(checks) for checks in runs)
    steps, median, low, high = [], [], [], []
    for k in range(longest):
        kth = [checks[k] for checks in runs if len(checks) > k]
        scores = [score for _, score in kth]
        steps.append(float(np.median([s for s, _ in kth])))
        median.append(float(np.median(scores)))
        low.append(min(scores))
        high.append(max(scores))
    return np.array(steps), np.array(median), np.array(low), np.array(high)


def agents(names):
    """{agent: [checks of each seed]} from the records named (those missing are left out)."""
    found = {}
    for name in names:
        try:
            checks = record.load(name)['data']['checks']
        except FileNotFoundError:
            continue
        for agent, by_seed in checks.items():
            found[f"{agent} {TUNED}" if TUNED in name else agent] = list(by_seed.values())
    return found


COLORS = {'REINFORCE': 'tab:green', 'DQN': 'tab:blue', 'QRDQN': 'tab:cyan', 'TRPO': 'tab:orange',
          'PPO': 'tab:purple', 'A2C': 'tab:brown'}


def draw(path, panels=PANELS):
    import matplotlib
    matplotlib.use('Agg')
    import matplotlib.pyplot as plt
    figure, axes = plt.subplots(1, len(panels), figsize=(13, 4.8), sharey=True)
    for ax, (title, names) in zip(np.atleast_1d(axes), panels):
        for agent, runs in agents(names).items():
            steps, median, low, high = band(runs)
            color = COLORS.get(agent.split()[0], 'grey')       # one colour an agent, in both panels
            ax.plot(steps, median, color=color, lw=2.4 if agent == 'REINFORCE' else 1.4,
                    ls=':' if agent.endswith(TUNED) else '-',
                    label=f"{agent} ({len(runs)} seeds)")
            ax.fill_between(steps, low, high, color=color, alpha=0.12)
        ax.axhline(THRESHOLD, color='k', ls='--', lw=0.8)
        ax.set_xscale('log')
        ax.set_ylim(-200, -95)
        ax.set_title(title, fontsize=9)
        ax.set_xlabel('env steps of training')
        ax.legend(fontsize=8, loc='lower right')
    np.atleast_1d(axes)[0].set_ylabel('held-out greedy mean return (1,000 starts)')
    figure.suptitle('The held-out mean at each check: the median over the seeds, their range shaded; -110 dashed')
    figure.tight_layout()
    figure.savefig(path, dpi=100)
    plt.close(figure)


if __name__ == '__main__':
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument('--out', default=os.path.join(HERE, 'peers.png'))
    draw(parser.parse_args().out)
