"""Does a change to the updates, made once the policy first meets the threshold, bring a stricter
stop sooner? After its first evaluation at -110, a default run spends several times as long again
waiting for a confirmed -100.

    python benchmarks/late_phase.py VARIANT [SEEDS=0,1,2,3,4] [--record NAME] [NAME=value ...]

VARIANT is one of VARIANTS below. Each run is main.py's, as in time_to_solve.py (whose table
this prints, and with --record NAME writes), until its first periodic evaluation at or above the env's threshold; from there
on the variant's change applies. None of them is a flag of main.py (benchmarks/README.md,
late_phase).
"""
import os
import sys

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), '..'))
import main  # noqa: E402
from time_to_solve import main_benchmark  # noqa: E402

VARIANTS = {
    'none': {},                                    # the run as it is: the table's baseline
    'lr0.3': {'lr_factor': 0.3},                   # both learning rates x 0.3
    'lr2': {'lr_factor': 2.0},                     # both learning rates x 2
    'lr4': {'lr_factor': 4.0},
    'average0.1': {'POLICY_AVERAGE': 0.1},         # a slower average of the weights
    'average0.03': {'POLICY_AVERAGE': 0.03},
    'batch16': {'EPISODES_PER_UPDATE': 16, 'UPDATE_STEPS': 2048},   # updates on twice the steps
    'entropy0': {'ENTROPY_COEF': 0.0},             # no entropy bonus: a policy free to settle
    'entropy0.01': {'ENTROPY_COEF': 0.01},
    'entropy0-lr2': {'ENTROPY_COEF': 0.0, 'lr_factor': 2.0},
}


def late_phase_trainer(change):
    class LatePhase(main.REINFORCE):
        switched = False

        def train(self, *args, **kwargs):
            return super().train(*args, on_evaluation=self.switch_at_the_threshold, **kwargs)

        def switch_at_the_threshold(self, record):
            threshold = main.reward_threshold(self.config['ENV_ID'])
            if self.switched or record['mean'] < threshold:
                return
            self.switched = True
            for optimizer in (self.optimizer, self.value_optimizer):
                for group in optimizer.param_groups:
                    group['lr'] *= change.get('lr_factor', 1.0)
            # in place: train() reads the flags from this same dict
            self.config.update({k: v for k, v in change.items() if k != 'lr_factor'})
            print(f"late phase from {self.env_steps:,} env steps: {change}", flush=True)
    return LatePhase


if __name__ == '__main__':
    usage = (f"usage: python benchmarks/late_phase.py VARIANT [SEEDS=...] [NAME=value ...]; "
             f"VARIANT is one of {', '.join(VARIANTS)}")
    if sys.argv[1:2] in (['-h'], ['--help']):
        print(usage)
        sys.exit(0)
    if len(sys.argv) < 2 or sys.argv[1] not in VARIANTS:
        sys.exit(usage)
    trainer, main.REINFORCE = main.REINFORCE, late_phase_trainer(VARIANTS[sys.argv[1]])   # build_trainer makes it
    try:
        main_benchmark(sys.argv[2:], script=f'late_phase.py {sys.argv[1]}')
    finally:
        main.REINFORCE = trainer         # run in a process that goes on (the tests), the trainer as it was
