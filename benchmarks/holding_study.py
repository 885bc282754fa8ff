"""REINFORCE's study (main.py's Optimizer, the article's 4.4) of the flags that decide whether a
policy keeps what it learns: the policy's learning rate, how fast it halves and where the halving
stops, and the average of the weights that evaluations score and the checkpoint saves. Every other
flag keeps its value (the defaults, or what the command line sets). For the held crossing
(benchmarks/README.md#peers):

    python benchmarks/holding_study.py FINETUNE_TRIALS=24 FINETUNE_STEPS=1000000 THREADS=1 \\
        STORAGE=model/study-holding.log PARAMS_PATH=model/params-holding.pkl
    python benchmarks/study_summary.py model/study-holding.log --record study-holding

The study is main.py's own: its measure (the held crossing on the validation starts), training
seeds, pruner, constraint (every seed stops at a confirmed STOP_RETURN within FINETUNE_STEPS),
first trial (the flags as given) and storage; a second process with the same command is a second
worker. FINETUNE_STEPS=1000000, main.py's own: a rate that halves early learns the last points
slowly, and a study capped at 600,000 env steps (as the held studies ran) would rule it out
before it could stop. The shipped journal ran with the first-crossing flags as given
(benchmarks/README.md: Holding what it learns has its command). Its params file holds
LR_FLOOR, which main.py's own study does not tune: measure its best with its flags on the command
line (the last line of the study prints them), not with LOAD_PARAMS.
"""
import os
import sys

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, os.path.join(HERE, '..'))
import main  # noqa: E402

# main.py's ranges for three of them; the floor as fractions of LEARNING_RATE (0: none, the defaults)
SEARCH_SPACE = {name: main.Optimizer.SEARCH_SPACE[name]
                for name in ('LEARNING_RATE', 'POLICY_AVERAGE', 'LR_HALF_LIFE')}
SEARCH_SPACE['LR_FLOOR'] = [0.0, 0.125, 0.25, 0.5]


class HoldingOptimizer(main.Optimizer):
    """main.py's Optimizer searching SEARCH_SPACE alone."""
    SEARCH_SPACE = SEARCH_SPACE


def run(argv):
    if '-h' in argv or '--help' in argv:
        print(__doc__.strip() + "\n\nNAME=value arguments are main.py's flags (python main.py --help)")
        return 0
    config = main.parse_flags(argv)
    device, why = main.choose_device(config['DEVICE'], config['POLICY'])
    print(f"Device: {device} ({why}); searched: {', '.join(SEARCH_SPACE)}; every other flag as given")
    return HoldingOptimizer(config, device).optimize(config['FINETUNE_TRIALS'])


if __name__ == '__main__':
    sys.exit(main.errors.exit_status(lambda: run(sys.argv[1:])))
