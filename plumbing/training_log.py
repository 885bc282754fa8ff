"""LOG_PATH, a CSV row per update, and CURVE_PATH, the learning curve drawn from those rows."""
import contextlib
import csv
import io
import os
import time

import gymnasium as gym
import numpy as np

from plumbing.files import atomic_write
from plumbing.progress import episode_means

# The best mean return there is on MountainCar-v0's 1,000 held-out starts for a policy that holds
# each action for 8 env steps, the default ACTION_REPEAT (benchmarks/optimum.py searches it out;
# main.py does not): a curve's ceiling, which an evaluation of 100 starts can pass when its starts
# are easy ones. Keyed by (ENV_ID, ACTION_REPEAT); no line where it was not measured.
BEST_GREEDY_RETURN = {('MountainCar-v0', 8): -98.6}


def explained_variance(returns, baseline, has_baseline=True):
    """1 - Var(G - b) / Var(G): the share of the returns' variance that the baseline explains
    (1: all of it, 0: no better than their mean, below 0: worse), the log's explained_variance."""
    if not has_baseline or len(returns) < 2 or returns.var() == 0:
        return float('nan')
    return float(1 - (returns - baseline).var() / returns.var())


def open_training_log(config, resume_at_step=None):
    """The TrainingLog at LOG_PATH (continued where the checkpoint stopped, given the env step
    it stopped at), or none (LOG_PATH=None)."""
    if config['LOG_PATH'] is None:
        return contextlib.nullcontext(None)
    return TrainingLog(config['LOG_PATH'], config['CURVE_PATH'], config['ENV_ID'],
                       config['ACTION_REPEAT'], resume_at_step)


class TrainingLog:
    """LOG_PATH (model/training_log.csv): a row per update, and CURVE_PATH, the learning curve
    drawn from the rows at the first checkpoint CURVE_SECONDS after the last drawing (or the
    start), and at the end: a run shorter than that draws it once. A resumed run keeps the rows
    up to its checkpoint and appends to them."""
    COLUMNS = ('env_steps', 'episodes', 'updates', 'seconds', 'return', 'length', 'success',
               'entropy', 'value_loss', 'explained_variance', 'lag',
               'eval_mean', 'eval_std', 'eval_success', 'eval_complete')
    CURVE_SECONDS = 30.0      # a drawing takes ~0.4 s (the first ~1.3 s): at most one every 30 s

    def __init__(self, path, curve_path, env_id, action_repeat=1, resume_at_step=None):
        self.path, self.curve_path, self.env_id = path, curve_path, env_id
        self.action_repeat = action_repeat
        self.rows = read_training_log(path, resume_at_step) if resume_at_step is not None else []
        self.seconds_before = self.rows[-1]['seconds'] if self.rows else 0.0
        atomic_write(path, lambda f: f.write(csv_text(self.COLUMNS, self.rows).encode()))
        self.file = open(path, 'a', newline='', encoding='utf-8')
        self.writer = csv.DictWriter(self.file, self.COLUMNS)
        self.drawn_at = time.perf_counter()   # not at the first checkpoint: 1.3 s of a short run

    def add_update(self, trainer, episodes, stats, seconds, result):
        """The row of the update the trainer has just made on episodes (result: the evaluation
        that followed it, or None)."""
        mean_return, length, success = episode_means(episodes)
        row = {'env_steps': trainer.env_steps, 'episodes': trainer.episode, 'updates': trainer.updates,
               'seconds': round(seconds, 3), 'return': mean_return, 'length': length,
               'success': success,
               **{k: stats[k] for k in ('entropy', 'value_loss', 'explained_variance', 'lag')}}
        if result is not None:
            row.update(eval_mean=result['mean'], eval_std=result['std'],
                       eval_success=result['success'], eval_complete=result['complete'])
        self.add(row)

    def add(self, row):
        row = {**{c: '' for c in self.COLUMNS}, **row, 'seconds': self.seconds_before + row['seconds']}
        self.writer.writerow(csv_fields(row))
        self.rows.append(row)

    def save(self, force=False):
        self.file.flush()
        if self.curve_path and (force or time.perf_counter() - self.drawn_at >= self.CURVE_SECONDS):
            draw_learning_curve(self.rows, self.curve_path, self.env_id, self.action_repeat)
            self.drawn_at = time.perf_counter()

    def close(self):
        if not self.file.closed:
            self.save(force=True)
            self.file.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


def csv_text(columns, rows):
    out = io.StringIO()
    writer = csv.DictWriter(out, columns, lineterminator='\n')
    writer.writeheader()
    writer.writerows(csv_fields(row) for row in rows)
    return out.getvalue()


def csv_fields(row):
    """A row's numbers as text, with 6 significant digits."""
    return {k: f"{v:.6g}" if isinstance(v, (float, np.floating)) else v for k, v in row.items()}


def read_training_log(path, up_to_step):
    """The rows of a training log up to env step up_to_step (those a checkpoint there has seen),
    as numbers; a row cut short by a kill, or rows past the checkpoint, are left out."""
    if not os.path.isfile(path):
        return []
    with open(path, newline='', encoding='utf-8') as f:
        rows = list(csv.DictReader(f))
    kept = []
    for row in rows:
        if None in row.values() or not row['env_steps'].isdigit() or int(row['env_steps']) > up_to_step:
            break
        kept.append({k: int(v) if k in ('env_steps', 'episodes', 'updates') else
                     (v == 'True' if k == 'eval_complete' and v else float(v) if v else '')
                     for k, v in row.items()})
    return kept


def draw_learning_curve(rows, path, env_id, action_repeat):
    """The greedy evaluations, and the training episodes' return and length, against env steps."""
    import matplotlib                 # imported here: only a run that draws needs it
    matplotlib.use('Agg')             # no display
    import matplotlib.pyplot as plt
    steps = np.array([r['env_steps'] for r in rows])
    evaluated = [r for r in rows if r['eval_mean'] != '']
    figure, (top, middle, bottom) = plt.subplots(3, 1, figsize=(8, 8), sharex=True,
                                                 gridspec_kw={'height_ratios': [2, 1, 1]})
    complete = [r for r in evaluated if r['eval_complete']]
    given_up = [r for r in evaluated if not r['eval_complete']]
    # the mean only: the spread of single returns (the std, in the log) is ~10 on MountainCar,
    # wider than the changes the curve is there to show
    top.plot([r['env_steps'] for r in complete], [r['eval_mean'] for r in complete], 'o-',
             color='C0', markersize=3, label='greedy evaluation (mean return)')
    if given_up:
        top.plot([r['env_steps'] for r in given_up], [r['eval_mean'] for r in given_up], 'v',
                 color='C0', alpha=0.4, markersize=4, label='given up: somewhere below this')
    threshold = gym.spec(env_id).reward_threshold
    if threshold is not None:
        top.axhline(threshold, color='C2', linestyle='--', label=f"the env's threshold ({threshold:g})")
    best = BEST_GREEDY_RETURN.get((env_id, action_repeat))
    if best is not None:
        top.axhline(best, color='C3', linestyle=':',
                    label=f"the best there is, held {action_repeat} steps ({best:g})")
    top.set_ylabel('greedy return')
    top.set_title(f'REINFORCE on {env_id}')
    low, high = top.get_ylim()
    top.set_ylim(low, high + 0.35 * (high - low))      # room above the curve for the legend
    top.legend(loc='upper left', ncol=2, fontsize=8)
    middle.plot(steps, [r['return'] for r in rows], color='C1', linewidth=0.8)
    middle.set_yscale('symlog', linthresh=100)    # early returns are -10,000, late ones -110
    middle.set_ylabel('training return')
    bottom.plot(steps, [r['length'] for r in rows], color='C4', linewidth=0.8)
    bottom.set_yscale('log')
    bottom.set_ylabel('training length')
    bottom.set_xlabel('env steps')
    for axes in (top, middle, bottom):
        axes.grid(alpha=0.3)
    atomic_write(path, lambda f: figure.savefig(f, format='png', dpi=80, bbox_inches='tight'))
    plt.close(figure)
