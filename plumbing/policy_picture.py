"""PICTURE_PATH: what the car learned, over MountainCar's state space: the policy's greedy action
on a grid of position x velocity, the baseline's V(s) beside it, and one greedy episode's path
drawn on both.

A feed-forward policy's action is a function of (position, velocity), so the grid is the whole
policy. An LSTM's is not (it acts on what it has seen), nor a CNN's (it sees frames): for them the
picture shows V(s) and the episode's path, each step coloured by the action the policy took.
"""
import numpy as np
import torch

from plumbing.files import atomic_write
from plumbing.progress import play_greedy

# Cells of the grid along each axis
GRID = 81
ACTION_NAMES = ('push left', 'no push', 'push right')


def state_grid(observation_space, n=GRID):
    """The positions and velocities of an n x n grid over the observation space, and its states
    as an (n * n, 2) float32 array, row by row (a row: one velocity, every position)."""
    positions = np.linspace(observation_space.low[0], observation_space.high[0], n)
    velocities = np.linspace(observation_space.low[1], observation_space.high[1], n)
    p, v = np.meshgrid(positions, velocities)
    return positions, velocities, np.stack([p.ravel(), v.ravel()], axis=1).astype(np.float32)


@torch.inference_mode()
def greedy_grid(policy, observation_space, n=GRID):
    """The policy's greedy action (the Gaussian's mean) in every state of the grid: (n, n)."""
    _, _, states = state_grid(observation_space, n)
    device = next(policy.parameters()).device
    return policy.greedy(torch.from_numpy(states).to(device)).cpu().numpy().reshape(n, n)


@torch.inference_mode()
def value_grid(value_network, observation_space, return_scale, n=GRID):
    """V(s) * RETURN_SCALE, the baseline's expected return, in every state of the grid: (n, n)."""
    _, _, states = state_grid(observation_space, n)
    device = next(value_network.parameters()).device
    return (value_network(torch.from_numpy(states).to(device)) * return_scale).cpu().numpy().reshape(n, n)


def draw(path, policy, value_network, observation_space, episode, config):
    """The picture at path. episode: one greedy episode's {'observations': [s_0, ..., s_T],
    'actions': [a_0, ..., a_{T-1}]} (progress.play_greedy's). Returns what it drew, in words."""
    import matplotlib                 # imported here: only a run that draws needs it
    matplotlib.use('Agg')
    import matplotlib.pyplot as plt
    from matplotlib.colors import ListedColormap
    positions, velocities, _ = state_grid(observation_space)
    extent = (positions[0], positions[-1], velocities[0], velocities[-1])
    observations, actions = np.asarray(episode['observations']), np.asarray(episode['actions'])
    grid = not policy.frames and not hasattr(policy, 'memory')      # a function of the state
    continuous = actions.ndim > 1
    figure, (left, right) = plt.subplots(1, 2, figsize=(11, 4.2), sharey=True)
    if grid:
        actions_there = greedy_grid(policy, observation_space)
        image = left.imshow(actions_there, origin='lower', extent=extent, aspect='auto',
                            cmap='coolwarm' if continuous else ListedColormap(['C0', '0.85', 'C3']),
                            **({} if continuous else {'vmin': -0.5, 'vmax': 2.5}))
        bar = figure.colorbar(image, ax=left)
        if continuous:
            bar.set_label('mean action (force)')
        else:
            bar.set_ticks([0, 1, 2], labels=ACTION_NAMES)
        left.set_title('the greedy action in every state')
    else:
        colours = actions[:, 0] if continuous else np.array(['C0', '0.6', 'C3'])[actions]
        left.scatter(observations[:-1, 0], observations[:-1, 1], c=colours, s=12)
        left.set_title('its actions on the episode (it acts on what it saw before)')
        left.set_xlim(extent[:2])
        left.set_ylim(extent[2:])
    values = value_grid(value_network, observation_space, config['RETURN_SCALE'])
    image = right.imshow(values, origin='lower', extent=extent, aspect='auto', cmap='viridis')
    figure.colorbar(image, ax=right).set_label('expected discounted return')
    right.set_title('the baseline V(s)' + ('' if config['BASELINE'] else ' (untrained: BASELINE=False)'))
    for axes in (left, right):
        axes.plot(observations[:, 0], observations[:, 1], 'k-', linewidth=1.2,
                  label=f"a greedy episode ({len(actions)} actions)")
        axes.plot(*observations[0], 'ko', markersize=5)
        axes.axvline(0.5, color='k', linestyle=':', linewidth=0.8)       # the flag
        axes.set_xlabel('position (the flag at 0.5)')
    left.set_ylabel('velocity')
    right.legend(loc='lower right', fontsize=8)
    figure.suptitle(f"What the {type(policy).__name__} learned on {config['ENV_ID']}", y=1.02)
    atomic_write(path, lambda f: figure.savefig(f, format='png', dpi=80, bbox_inches='tight'))
    plt.close(figure)
    return ('the greedy action and V(s) over the states, and a greedy episode' if grid else
            "V(s) over the states, and a greedy episode's actions")


def draw_after_training(trainer, config, make_env, device):
    """The picture of the trained run's averaged policy, with one greedy episode from TEST_SEED's
    start on make_env's env (main.py's); returns the line that says what was drawn where."""
    path = config['PICTURE_PATH']
    if trainer.policy_network.frames:
        return (f"No picture at PICTURE_PATH={path}: a CNN's action and V(s) are functions of "
                "frames, not of (position, velocity)")
    env, episode = make_env(config['ENV_ID'], action_repeat=config['ACTION_REPEAT']), {}
    play_greedy(trainer.average_policy, env, config['TEST_SEED'], device, episode=episode)
    env.close()
    drawn = draw(path, trainer.average_policy, trainer.value_network, env.observation_space,
                 episode, config)
    return f"Saved a picture of {drawn} to {path}"
