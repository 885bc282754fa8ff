"""What a person sees: a line per evaluation and, on a terminal, a live bar under the lines;
Ctrl-C and SIGTERM, which stop a run between two updates; and the summary at the end of a run."""
import contextlib
import signal
import sys
import threading

import numpy as np
import torch

from plumbing.command_line import changes_by_origin
from plumbing.errors import STOP_SIGNALS, Interrupted, signal_name


class Progress:
    """What long work shows as it goes. On a terminal: a live tqdm bar (training: env steps
    against the budget, steps/s, the latest evaluation and its success rate; a study: trials,
    the best so far) under the lines it prints. Elsewhere (a log file, CI): the lines only.
    quiet: nothing at all."""

    def __init__(self, total, done, quiet, unit='step'):
        self.quiet, self.done = quiet, done
        self.bar = None
        if not quiet and sys.stdout.isatty():
            from tqdm import tqdm
            self.bar = tqdm(total=total, initial=done, unit=unit, unit_scale=unit == 'step',
                            dynamic_ncols=True, leave=False)

    def update(self, done, **figures):
        """done so far, and figures to show beside the bar (e.g. eval='-104.2')."""
        if self.bar is not None:
            if figures:
                self.bar.set_postfix(figures, refresh=False)
            self.bar.update(done - self.done)
        self.done = done

    def print(self, line):
        if self.quiet:
            return
        if self.bar is not None:
            self.bar.write(line)
        else:
            print(line, flush=True)

    def close(self):
        if self.bar is not None:
            self.bar.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


def episode_means(episodes):
    """The mean return and length (env steps) of finished episodes, and the share that
    reached the goal."""
    if not episodes:
        return float('nan'), float('nan'), float('nan')
    return (float(np.mean([e.rewards.sum() for e in episodes])),
            float(np.mean([e.env_steps for e in episodes])),
            float(np.mean([e.terminated for e in episodes])))


def progress_line(record, episodes, steps_per_second, stats):
    mean_return, length, success = episode_means(episodes)
    return (f"steps {record['env_steps']:>10,} | episodes {record['episode']:>6,} | "
            f"return {mean_return:8.1f} | length {length:7.0f} | "
            f"success {success:4.0%} | entropy {stats['entropy']:4.2f} | lag {stats['lag']:4.1f} | "
            f"{steps_per_second:7,.0f} steps/s | {record['seconds']:6.1f} s | "
            + (f"eval {record['mean']:7.1f} +- {record['std']:5.1f} ({record['success']:4.0%})"
               if record['complete'] else f"eval below {record['mean']:.1f}, given up"))


@contextlib.contextmanager
def stop_signals_deferred(progress):
    """A first Ctrl-C or SIGTERM only records itself, and the training loop reads it between two
    updates (it saves the checkpoint there and stops); a second one stops at once, and
    MODEL_PATH keeps the last checkpoint. Yields the record: a list, empty until a signal."""
    if threading.current_thread() is not threading.main_thread():
        yield []         # signals reach the main thread only
        return
    received = []

    def handler(signum, frame):
        if received:
            raise Interrupted(signum)
        received.append(signum)
        name = signal_name(signum)
        progress.print(f"{name}: stopping after this update ({name} again: at once, without saving)")
    previous = {signum: signal.signal(signum, handler) for signum in STOP_SIGNALS}
    try:
        yield received
    finally:
        for signum, handler in previous.items():
            signal.signal(signum, handler)


@contextlib.contextmanager
def sigterm_interrupts():
    """Outside the training loop, SIGTERM stops the process as Ctrl-C does (left to the OS, it
    ends the process on the spot, without a word): it raises Interrupted, so that what is running
    ends as it ends on Ctrl-C (a write is finished first, an Optuna trial is marked failed)."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return

    def handler(signum, frame):
        raise Interrupted(signum)
    previous = signal.signal(signal.SIGTERM, handler)
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, previous)


def training_line(config):
    """What a training run says before it starts."""
    return (f"Training on {config['NUM_ENVS']} x {config['ENV_ID']} "
            f"(training time limit {config['TRAIN_TIME_LIMIT']} steps, each action held for "
            f"{config['ACTION_REPEAT']} steps), an update per {config['EPISODES_PER_UPDATE']} episodes"
            + (f" or {config['UPDATE_STEPS']:,} steps" if config['UPDATE_STEPS'] else ""))


def loaded_line(config, policy):
    """What TRAIN=False says of the checkpoint it evaluates: its network, and the env it was
    trained on (evaluated on that one, whatever ENV_ID's line says)."""
    return (f"Loaded model from {config['MODEL_PATH']} ({type(policy).__name__} on {policy.env_id}"
            + (f", not ENV_ID's {config['ENV_ID']})" if config['ENV_ID'] != policy.env_id else ")"))


def resuming_line(path, trainer, changed):
    """What a resumed run says before it starts: where it goes on from, and the flags not as the
    checkpoint was trained (checkpoints.resume_changes)."""
    return (f"Resuming from {path}: {trainer.episode:,} episodes, {trainer.env_steps:,} steps"
            + (f"; flags not as it was trained: {', '.join(changed)}" if changed else ""))


def verdict(result, threshold):
    return "meets" if result['mean'] >= threshold else "does NOT meet"


def verdict_line(result, config, threshold):
    """The final evaluation (result, on the test seeds) against the env's threshold."""
    return (f"Evaluation: greedy mean return {result['mean']:.2f} +- {result['std']:.2f} over "
            f"{config['EVAL_EPISODES']} episodes (seeds {config['TEST_SEED']}..."
            f"{config['TEST_SEED'] + config['EVAL_EPISODES'] - 1}), success {result['success']:.0%}: "
            f"{verdict(result, threshold)} the {config['ENV_ID']} threshold of {threshold:g}")


def show_episodes(policy_network, env, n_episodes, first_seed, device='cpu'):
    """RENDER_MODE='human': greedy episodes in a window, on env (made with render_mode='human')."""
    for k in range(n_episodes):
        total = play_greedy(policy_network, env, first_seed + k, device)
        print(f"Shown episode {k}: return {total:.0f}")
    env.close()


@torch.inference_mode()
def play_greedy(policy_network, env, seed, device='cpu', film=None, episode=None):
    """One greedy episode of env from the start of seed; its return. film: a list that gets the
    first frame (what follows, the env's ActionRepeat films); episode: a dict that gets its
    'observations' (s_0 .. s_T) and 'actions'."""
    observation, _ = env.reset(seed=seed)
    policy_network.start(1)
    if film is not None:
        film.append(env.render())
    observations, actions = [observation], []
    done, total = False, 0.0
    while not done:
        state = torch.as_tensor(observation[None], dtype=torch.float32, device=device)
        action = policy_network.greedy(state).cpu().numpy()[0]
        observation, reward, terminated, truncated, _ = env.step(action)
        observations.append(observation)
        actions.append(action)
        total += reward
        done = terminated or truncated
    if episode is not None:
        episode.update(observations=observations, actions=actions)
    return total


def print_summary(config, file_flags, summary, files, policy_name, threshold):
    """The run in a few lines: what was trained, with which flags not as main.py's lines set them
    (and what set them), how long, how well, and the files written."""
    changed = '; '.join(f"{', '.join(flags)} ({origin})"
                        for origin, flags in changes_by_origin(config, file_flags).items())
    result = summary['evaluation']
    print("Summary:")
    print(f"  {'trained' if config['TRAIN'] else 'evaluated'} {policy_name} on {config['ENV_ID']}; "
          f"flags changed: {changed or 'none'}")
    if config['TRAIN']:
        resumed = summary['env_steps'] - summary['env_steps_this_run']
        print(f"  {summary['env_steps_this_run']:,} env steps in {summary['train_seconds']:.0f} s of "
              f"training" + (f", {summary['env_steps']:,} with the run it resumed" if resumed else ""))
    print(f"  greedy mean return {result['mean']:.2f} over {len(result['returns'])} test episodes: "
          f"{verdict(result, threshold)} the threshold of {threshold:g}")
    print(f"  files written: {', '.join(files) or 'none'}")
