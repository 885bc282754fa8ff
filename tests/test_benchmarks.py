"""The benchmarks import main.py's internals, so a change there can break them unseen: the ones
that the README's tables of time, steps and ablations come from run here on a tiny budget."""
import re

from conftest import TINY, run_main


def run_benchmark(name, args, cwd):
    return run_main(args, cwd, script=f'benchmarks/{name}')


def test_time_to_solve_runs_and_writes_nothing_where_it_is_run(tmp_path):
    out = run_benchmark('time_to_solve.py', ['SEEDS=0', *TINY, 'TRAINING_EPISODES=100000',
                                             'MAX_ENV_STEPS=4000'], tmp_path)
    assert out.returncode == 0, out.stderr
    # the row of seed 0: never at -110 within 4,000 steps, stopped at the budget
    row = re.search(r'^0 \| never \| - \| ([\d,]+) \| [\d.]+ \| (-[\d.]+) \| ([\d.]+)%$',
                    out.stdout, re.MULTILINE)
    assert row, out.stdout
    assert int(row[1].replace(',', '')) >= 4000
    assert -200 <= float(row[2]) < -110
    assert re.search(r'raw env, random actions: median [\d,]+ steps/s', out.stdout)
    # the run's model, log and curve went to its own temporary folder
    assert list(tmp_path.iterdir()) == []


def test_where_time_goes_runs(tmp_path):
    out = run_benchmark('where_time_goes.py', ['--rounds', '1', '--steps', '800'], tmp_path)
    assert out.returncode == 0, out.stderr
    parts = dict(re.findall(r'^  (full|no forward pass|no forward, no record) +([\d.]+)$',
                            out.stdout, re.MULTILINE))
    assert len(parts) == 3 and all(float(v) > 0 for v in parts.values()), out.stdout
    assert len(re.findall(r'^update, us per batch step, THREADS=\d: +[\d.]+$', out.stdout,
                          re.MULTILINE)) == 2
    assert len(re.findall(r'^update of a late batch \(4 episodes of 14 rows\), ms, THREADS=\d: +[\d.]+$',
                          out.stdout, re.MULTILINE)) == 2
    assert list(tmp_path.iterdir()) == []


def test_ablations_runs_a_row_and_measures_the_raw_env(tmp_path):
    out = run_benchmark('ablations.py', ['ROWS=4', *TINY, 'TRAINING_EPISODES=100000',
                                         'MAX_ENV_STEPS=4000'], tmp_path)
    assert out.returncode == 0, out.stderr
    assert re.search(r'^\| no entropy bonus \| ENTROPY_COEF=0 \| 0 \| never \| 0\.00M \| \d+ \| '
                     r'-[\d.]+ \| \d+% \|$', out.stdout, re.MULTILINE), out.stdout
    assert re.search(r'raw env, random actions: median [\d,]+ steps/s', out.stdout)
    assert list(tmp_path.iterdir()) == []


def test_lstm_onednn_runs(tmp_path):
    out = run_benchmark('lstm_onednn.py', ['--rounds', '1', '--steps', '400'], tmp_path)
    assert out.returncode == 0, out.stderr
    collection = re.search(r'collection, 4 envs .*: oneDNN off \(main.py\) +([\d.]+), on +([\d.]+): '
                           r'x[\d.]+$', out.stdout, re.MULTILINE)
    update = re.search(r'update, 4 episodes of 5,000 steps: oneDNN on \(main.py\) +([\d.]+), '
                       r'off +([\d.]+): x[\d.]+$', out.stdout, re.MULTILINE)
    assert collection and update, out.stdout
    assert all(float(x) > 0 for x in (*collection.groups(), *update.groups()))
    assert list(tmp_path.iterdir()) == []


def test_heldout_scores_a_checkpoint_as_it_was_trained(tmp_path):
    model = tmp_path / 'm.pth'
    trained = run_main([*TINY, 'ACTION_REPEAT=3', f'MODEL_PATH={model}', 'SAVE_VIDEO=False'], tmp_path)
    assert trained.returncode == 0, trained.stderr
    out = run_benchmark('heldout.py', [str(model), '--episodes', '150'], tmp_path)
    assert out.returncode == 0, out.stderr
    score = re.search(r'\(PolicyNetwork on MountainCar-v0\): greedy mean return (-[\d.]+) \+- [\d.]+ '
                      r'over 150 held-out starts, success ([\d.]+)%', out.stdout)
    assert score, out.stdout
    import main
    policy = main.load_policy(str(model))      # holds each action for 3 steps, as trained
    want = main.evaluate_policy(policy, 'MountainCar-v0', 150, 3_000_000)
    assert float(score[1]) == round(want['mean'], 2)
