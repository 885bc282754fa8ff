"""The README's figures that appear in more than one place are the same figure: the headline, the
printout of the pictured run, the Results table, and the learning curve's ceiling."""
import os
import re

from conftest import ROOT
from plumbing.training_log import BEST_GREEDY_RETURN

with open(os.path.join(ROOT, 'README.md'), encoding='utf-8') as f:
    README = f.read()


def one(pattern, text=README):
    """The one match of pattern's group in text (a figure quoted in one place)."""
    found = re.findall(pattern, text, flags=re.S)
    assert len(found) == 1, (pattern, found)
    return found[0]


def results_row(title):
    [row] = [line for line in README.splitlines() if line.startswith(f"| {title} |")]
    return row


def number(text):
    return float(text.replace(',', ''))


def test_the_headline_agrees_with_the_results_table():
    headline = README.split('## Contents')[0]
    five_seeds = results_row('**the default run, SEED=0..4**')
    median = number(one(r"held out (-[\d.]+) \(", five_seeds))
    assert one(r"median\s+of (-[\d.]+) on 1,000 starts", headline) == f"{median:.1f}"
    pictured = one(r"the car pictured below, SEED=0: (-[\d.]+)\)", headline)
    assert pictured == one(r"\| (-[\d.]+) \|$", results_row('its policy, held out'))
    best = one(r"can do there is (-[\d.]+)\.", headline)
    optimum = number(one(r"\| (-[\d.]+) held out;", results_row(
        'the best there is, holding each action for 8 env steps')))
    assert best == f"{optimum:.1f}"
    # the learning curve's ceiling is the same best
    assert BEST_GREEDY_RETURN[('MountainCar-v0', 8)] == round(optimum, 1)


def test_the_printout_agrees_with_the_results_table():
    printout = README.split('## What you will see')[1].split('```')[1]
    row = results_row('one default run, SEED=0: the printout and pictures above')
    first = re.search(r"first evaluation at or above the env's threshold \(-110\) after ([\d,]+) "
                      r"steps, ([\d.]+) s", printout)
    assert f"after {first[1]} env steps ({first[2]} s)" in row
    trained = re.search(r"  ([\d,]+) env steps in (\d+) s of training", printout)
    assert f"stopped at {trained[1]} env steps (the printout's {trained[2]} s of training)" in row
    stop = re.search(r"Stopping: evaluation [-\d.]+ reached STOP_RETURN \(-100\); on 1000 fresh "
                     r"seeds (-[\d.]+)", printout)
    assert f"confirmed {stop[1]} on 1,000 episodes" in row
    test = re.search(r"Evaluation: greedy mean return (-[\d.]+) ", printout)
    assert f"test {test[1]} on 100 episodes" in row
