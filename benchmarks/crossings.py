"""The three measures of a run's held-out checks, the same for REINFORCE (first_threshold.py) and
for the published agents (peers.py). A run's checks are (env steps, held-out mean) pairs, one
every 10,000 env steps or so (at the first update after each multiple), in order.

- the first held-out -110 (first_crossing): the first check at the threshold or better;
- the first held -110 (first_held): the first check from which it and the next HELD_CHECKS
  (50,000 env steps) all score the threshold or better: a crossing that holds, not one that
  records a policy swinging about the threshold;
- the held-out mean at 50k, 100k, 200k env steps (mean_at): the first check at or past each.
"""
import math
import statistics

HELD_CHECKS = 5          # as plumbing/study.py's: the study scores the held crossing these measure
MEANS_AT = (50_000, 100_000, 200_000)


def first_crossing(checks, threshold):
    """The env steps of the first check at threshold or better, or None."""
    return next((steps for steps, score in checks if score >= threshold), None)


def first_held(checks, threshold, following=HELD_CHECKS):
    """The env steps of the first check from which it and the `following` checks after it all
    score threshold or better, or None (a crossing too near the last check cannot be called held)."""
    for i in range(len(checks) - following):
        if all(score >= threshold for _, score in checks[i:i + following + 1]):
            return checks[i][0]
    return None


def mean_at(checks, env_steps):
    """The score of the first check at or past env_steps, or None if the run ended before it."""
    return next((score for steps, score in checks if steps >= env_steps), None)


def steps_text(value, budget):
    """A crossing's env steps as a table shows them: 'none in BUDGET' where there is none."""
    return f"{value:,}" if value is not None else f"none in {budget:,}"


def score_text(score):
    """A check's score as a table shows it; '-' where the run ended before it."""
    return '-' if score is None else f"{score:.2f}"


def median_steps(values):
    """The median of crossings' env steps, a None (never crossed) counted as later than any: 'none'
    where the median itself never crossed; 'N of M' said where some seeds never did."""
    numbers = sorted(math.inf if v is None else v for v in values)
    median = statistics.median(numbers)
    crossed = sum(v is not None for v in values)
    shown = 'none' if median == math.inf else f"{median:,.0f}"
    return shown + ('' if crossed == len(values) else f" ({crossed} of {len(values)})")


def median_score(values):
    """The median of the scores there are ('-' where no run reached that check)."""
    present = [v for v in values if v is not None]
    return f"{statistics.median(present):.2f}" if present else '-'


def median_row(runs, threshold, means_at=MEANS_AT):
    """Over the runs (each its list of checks): the medians of the first crossing, of the first
    held crossing and of the mean at each of means_at, as a table shows them."""
    runs = list(runs)
    return [median_steps([first_crossing(c, threshold) for c in runs]),
            median_steps([first_held(c, threshold) for c in runs]),
            *(median_score([mean_at(c, s) for c in runs]) for s in means_at)]
