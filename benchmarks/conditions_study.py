"""REINFORCE's study (main.py's Optimizer, the article's 4.4) under conditions given on the command
line: a flag the study tunes that the command line sets stays out of its search, at the value
given. Under the published agents' conditions, for the race (benchmarks/README.md#peers):

    python benchmarks/conditions_study.py ACTION_REPEAT=1 TRAIN_TIME_LIMIT=200 STOP_RETURN=None \\
        FINETUNE_TRIALS=20 FINETUNE_STEPS=300000 THREADS=1 \\
        STORAGE=model/study-peers-conditions.log PARAMS_PATH=model/params-peers-conditions.pkl
    python benchmarks/study_summary.py model/study-peers-conditions.log --record study-peers-conditions
    python benchmarks/first_threshold.py --until 300000 ACTION_REPEAT=1 TRAIN_TIME_LIMIT=200 \\
        LOAD_PARAMS=True PARAMS_PATH=model/params-peers-conditions.pkl --record ...

The study is main.py's own: its measure (the held crossing on the validation starts), training
seeds, pruner, first trial (the flags as given) and storage; a second process with the same
command is a second worker. STOP_RETURN=None trains every seed its FINETUNE_STEPS, as the
agents' study (peer_study.py) does, where no stop rule's constraint would rule every trial out.
"""
import os
import sys

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, os.path.join(HERE, '..'))
import main  # noqa: E402


class ConditionsOptimizer(main.Optimizer):
    """main.py's Optimizer with the flags in fixed kept out of its search space."""

    def __init__(self, config, device, fixed):
        super().__init__(config, device)
        self.SEARCH_SPACE = {name: space for name, space in main.Optimizer.SEARCH_SPACE.items()
                             if name not in fixed}


def fixed_flags(argv):
    """The flags of the study's search space that argv (NAME=value ...) sets."""
    return {arg.partition('=')[0] for arg in argv} & set(main.Optimizer.SEARCH_SPACE)


def run(argv):
    if '-h' in argv or '--help' in argv:
        print(__doc__.strip() + "\n\nNAME=value arguments are main.py's flags (python main.py --help)")
        return 0
    config = main.parse_flags(argv)
    fixed = fixed_flags(argv)
    device, why = main.choose_device(config['DEVICE'], config['POLICY'])
    print(f"Device: {device} ({why}); kept out of the search: "
          f"{', '.join(f'{name}={config[name]}' for name in sorted(fixed)) or 'nothing'}")
    return ConditionsOptimizer(config, device, fixed).optimize(config['FINETUNE_TRIALS'])


if __name__ == '__main__':
    sys.exit(main.errors.exit_status(lambda: run(sys.argv[1:])))
