"""The three measures of a run's held-out checks (benchmarks/crossings.py), against their
definitions written out the long way, on generated runs; and the picture drawn from them."""
import os
import statistics
import sys

from hypothesis import given
from hypothesis import strategies as st

from conftest import ROOT

sys.path.insert(0, os.path.join(ROOT, 'benchmarks'))
import crossings  # noqa: E402
import peers_picture  # noqa: E402

THRESHOLD = -110.0
SCORES = st.lists(st.floats(min_value=-200, max_value=-90, allow_nan=False), max_size=40)


def as_checks(scores, every=10_000):
    return [((k + 1) * every + k % 7, score) for k, score in enumerate(scores)]   # a little past each multiple


@given(SCORES)
def test_the_first_crossing_is_the_first_check_at_the_threshold(scores):
    checks = as_checks(scores)
    at = [steps for steps, score in checks if score >= THRESHOLD]
    assert crossings.first_crossing(checks, THRESHOLD) == (at[0] if at else None)


@given(SCORES)
def test_the_first_held_crossing_is_the_first_of_six_checks_in_a_row_at_the_threshold(scores):
    checks = as_checks(scores)
    held = None
    for i in range(len(checks)):
        window = checks[i:i + 6]
        if len(window) == 6 and min(score for _, score in window) >= THRESHOLD:
            held = checks[i][0]
            break
    assert crossings.first_held(checks, THRESHOLD) == held
    if held is not None:            # a held crossing is a crossing, never before the first
        assert held >= crossings.first_crossing(checks, THRESHOLD)


def test_a_crossing_that_falls_back_is_not_held_and_one_that_stays_is():
    swings = as_checks([-120, -109, -108, -111, -105, -104, -103, -102, -101, -100, -100])
    assert crossings.first_crossing(swings, THRESHOLD) == swings[1][0]
    assert crossings.first_held(swings, THRESHOLD) == swings[4][0]   # -105 and the five after it
    assert crossings.first_held(swings[:9], THRESHOLD) is None       # only four checks after -105


@given(SCORES, st.integers(min_value=0, max_value=500_000))
def test_the_mean_at_some_env_steps_is_the_first_check_at_or_past_them(scores, env_steps):
    checks = as_checks(scores)
    past = [score for steps, score in checks if steps >= env_steps]
    assert crossings.mean_at(checks, env_steps) == (past[0] if past else None)


@given(st.lists(SCORES, min_size=1, max_size=6))
def test_the_median_crossing_counts_a_run_that_never_crossed_as_later_than_any(runs):
    runs = [as_checks(scores) for scores in runs]
    row = crossings.median_row(runs, THRESHOLD)
    firsts = [crossings.first_crossing(c, THRESHOLD) for c in runs]
    crossed = sorted(f for f in firsts if f is not None)
    # the median of the crossings padded with nevers at the end, taken by hand
    padded = crossed + [None] * (len(runs) - len(crossed))
    middle = padded[(len(runs) - 1) // 2:len(runs) // 2 + 1]
    expected = 'none' if None in middle else f"{sum(middle) / len(middle):,.0f}"
    if len(crossed) < len(runs):
        expected += f" ({len(crossed)} of {len(runs)})"
    assert row[0] == expected and len(row) == 2 + len(crossings.MEANS_AT)


@given(st.lists(SCORES.filter(bool), min_size=1, max_size=5))
def test_the_pictures_band_is_the_median_and_range_of_each_kth_check(runs):
    runs = [as_checks(scores) for scores in runs]
    steps, median, low, high = peers_picture.band(runs)
    assert len(steps) == max(len(c) for c in runs)
    for k in range(len(steps)):
        kth = [c[k][1] for c in runs if len(c) > k]
        assert median[k] == statistics.median(kth) and low[k] == min(kth) and high[k] == max(kth)


def test_the_picture_is_drawn_from_the_records(tmp_path, monkeypatch):
    import record
    monkeypatch.setattr(record, 'RESULTS', str(tmp_path))
    checks = {'0': as_checks([-150, -120, -105]), '1': as_checks([-160, -111, -108])}
    record.save('a', 'python x', ['agent'], [['DQN']], data={'checks': {'DQN': checks}})
    record.save('b', 'python y', ['seed'], [['0']], data={'checks': {'REINFORCE': checks}})
    record.save('a-tuned', 'python z', ['agent'], [['DQN']], data={'checks': {'DQN': checks}})
    assert set(peers_picture.agents(['a', 'b', 'missing'])) == {'DQN', 'REINFORCE'}
    assert set(peers_picture.agents(['a', 'a-tuned'])) == {'DQN', 'DQN tuned'}    # both kept, apart
    peers_picture.draw(str(tmp_path / 'peers.png'), [('one', ['a', 'a-tuned']), ('two', ['b'])])
    assert (tmp_path / 'peers.png').read_bytes()[:8] == b'\x89PNG\r\n\x1a\n'
