"""The flags of a run: `python main.py NAME=value ...` over main.py's own lines and the variants,
typed and checked before any work, and `--help`.

A run's config is main.py's flags as its lines set them, then the values of the variant that
ENV_ID or POLICY selects (main.py's VARIANTS), then NAME=value from the command line. A variant
sets a flag only while the flag's line still holds the value the variant was written against, so
an edit of main.py always wins over a variant; the run prints every flag that is not as main.py's
lines set it, and what set it.
"""
import math
import os
import re
import sys

from plumbing.errors import UsageError

# Flags whose default is None, with the type of the value they take otherwise
OPTIONAL_FLAGS = {'RENDER_MODE': str, 'TRAIN_TIME_LIMIT': int, 'STOP_RETURN': float,
                  'UPDATE_STEPS': int, 'MAX_LAG': int, 'MAX_GRAD_NORM': float,
                  'LR_HALF_LIFE': float, 'LOG_PATH': str, 'CURVE_PATH': str, 'PICTURE_PATH': str}
RENDER_MODES = (None, 'human')
POLICIES = ('mlp', 'lstm', 'cnn')
DEVICES = ('auto', 'cpu', 'cuda', 'mps')
ENV_IDS = ('MountainCar-v0', 'MountainCarContinuous-v0')
# Seeds VALIDATION_SEED, VALIDATION_SEED + 1, ... up to this many: a run's evaluations draw
# fresh ones each time (a 20M-step run uses under 100,000), and no other range may start in it.
VALIDATION_SEEDS = 1_000_000
# The longest hold of an action (ACTION_REPEAT): a whole episode of either env (999 env steps).
LONGEST_HOLD = 1000
# numpy's global generator takes seeds below 2^32 (np.random.seed)
SEED_LIMIT = 2 ** 32
# More PyTorch threads than this in an update of these small networks only wait on each other.
MOST_THREADS = 64
# Fitting steps of the baseline on one batch (VALUE_UPDATES): past this, an update is only slow.
MOST_VALUE_UPDATES = 100


def flag_names(namespace):
    """The flags: the names in capitals that come before FLAGS in main.py's namespace. (A
    notebook that runs the flags' cell again finds later cells' capitals there too, after FLAGS.)"""
    names = []
    for name in namespace:
        if name == 'FLAGS':
            break
        if name.isupper():
            names.append(name)
    return names


class Config(dict):
    """A run's flags, NAME -> value, and where each value that is not main.py's own came from.

    origins: NAME -> 'the command line', 'the POLICY=lstm variant', a params file, ...
    overruled: NAME -> (a variant, the value it would have set), where main.py's line was
    edited and so kept."""

    def __init__(self, values, origins=None, overruled=None):
        super().__init__(values)
        self.origins = dict(origins or {})
        self.overruled = dict(overruled or {})

    def updated(self, values, origin):
        """A copy with values in place of this config's, all of them set by origin."""
        return Config({**self, **values}, {**self.origins, **dict.fromkeys(values, origin)},
                      {k: v for k, v in self.overruled.items() if k not in values})


def parse_flags(argv, file_flags, variants, check_config):
    """The Config of a run: file_flags (NAME -> value, as main.py's lines set them), changed by
    the variant that ENV_ID or POLICY selects, then by the NAME=value arguments in argv; checked
    by check_config(config) before anything else is done."""
    given = {}
    for arg in argv:
        name, sep, text = arg.partition('=')
        if not sep:
            raise UsageError(f"'{arg}': flags are given as NAME=value, e.g. TRAIN=False "
                             "(python main.py --help lists them)")
        if name not in file_flags:
            raise UsageError(f"unknown flag '{name}' (python main.py --help lists the flags)")
        given[name] = parse_value(name, text, file_flags[name])
    config, origins, overruled = dict(file_flags), {}, {}
    for (flag, value), changes in variants.items():
        if given.get(flag, file_flags[flag]) != value:
            continue
        variant = f"the {flag}={value} variant"
        for name, (written_against, changed) in changes.items():
            if file_flags[name] == written_against:
                config[name], origins[name] = changed, variant
            elif name not in given and file_flags[name] != changed:
                overruled[name] = (variant, changed)
    config.update(given)
    origins.update(dict.fromkeys(given, 'the command line'))
    check_config(config)
    return Config(config, origins, overruled)


def parse_value(name, text, default):
    """Turns the text of NAME=text into the type of the flag's default."""
    kind = OPTIONAL_FLAGS.get(name, type(default))
    if text == 'None' and (name in OPTIONAL_FLAGS or default is None):
        return None
    try:
        if kind is bool:
            if text.lower() in ('true', '1', 'yes'):
                return True
            if text.lower() in ('false', '0', 'no'):
                return False
            raise ValueError
        if kind is int:
            return int(text.replace('_', ''))
        if kind is float:
            return float(text.replace('_', ''))
        return text.strip("'\"")
    except ValueError:
        example = {bool: 'True or False', int: 'an integer', float: 'a number'}[kind]
        raise UsageError(f"{name}={text}: expected {example}"
                         + (" or None" if name in OPTIONAL_FLAGS else "")) from None


# What TRAIN=False reads of the flags when it evaluates a checkpoint; the others are training's.
EVALUATION_FLAGS = ('TRAIN', 'FINETUNE', 'MODEL_PATH', 'ENV_ID', 'POLICY', 'DEVICE', 'EVAL_EPISODES',
                    'TEST_SEED', 'RENDER_MODE', 'SAVE_VIDEO', 'VIDEO_PATH')


def acts(config, name):
    """Whether flag name does anything in this run (all do, but where a checkpoint is evaluated)."""
    return config['TRAIN'] or config['FINETUNE'] or name in EVALUATION_FLAGS


def changes_by_origin(config, file_flags):
    """{what set them: ['NAME=value', ...]} for each flag that acts in this run and whose value is
    not main.py's line's."""
    by_origin = {}
    for name, value in config.items():
        if name in file_flags and value != file_flags[name] and acts(config, name):
            origin = config.origins.get(name, 'the code that called run()')
            by_origin.setdefault(origin, []).append(f"{name}={format_value(value)}")
    return by_origin


def flag_origin_lines(config, file_flags):
    """What a run prints before it starts: each flag whose value is not the one main.py's line
    gives it, grouped by what set it, and the variant values that an edited line overruled."""
    lines = [f"  {origin}: {', '.join(flags)}"
             for origin, flags in changes_by_origin(config, file_flags).items()]
    idle = [f"{name}={format_value(config[name])}" for name, origin in config.origins.items()
            if origin == 'the command line' and not acts(config, name)]
    if idle:
        lines.append(f"  not read when TRAIN=False evaluates a checkpoint: {', '.join(idle)}")
    for name, (variant, value) in config.overruled.items():
        if not acts(config, name):
            continue
        lines.append(f"  main.py's own line, over {variant}: {name}={format_value(config[name])} "
                     f"(the variant's: {format_value(value)})")
    return ["Flags not as main.py's lines set them:", *lines] if lines else []


def format_value(value):
    return f"{value:.4g}" if isinstance(value, float) else str(value)


def format_flags(flags):
    return ', '.join(f"{name}={value:.3g}" if isinstance(value, float) else f"{name}={value}"
                     for name, value in flags.items())


def check_config(config, search_space):
    """Refuses values that would fail later, before any work is done. search_space: the study's
    (Optimizer.SEARCH_SPACE), whose largest NUM_ENVS bounds the trials' training seeds."""
    def require(ok, message):
        if not ok:
            raise UsageError(message)
    for name, value in config.items():     # NaN passes no comparison, and inf no budget
        require(not isinstance(value, float) or math.isfinite(value),
                f"{name}={value}: must be a finite number")
    require(config['RENDER_MODE'] in RENDER_MODES,
            f"RENDER_MODE={config['RENDER_MODE']}: use None or 'human'")
    require(config['DEVICE'] in DEVICES, f"DEVICE={config['DEVICE']}: use one of {', '.join(DEVICES)}")
    require(0 < config['GAMMA'] <= 1, f"GAMMA={config['GAMMA']}: must be in (0, 1]")
    require(0 < config['POLICY_AVERAGE'] <= 1,
            f"POLICY_AVERAGE={config['POLICY_AVERAGE']}: must be in (0, 1]")
    for name in ('LEARNING_RATE', 'VALUE_LEARNING_RATE', 'RETURN_SCALE'):
        require(config[name] > 0, f"{name}={config[name]}: must be > 0")
    require(config['VALUE_UPDATES'] <= MOST_VALUE_UPDATES,
            f"VALUE_UPDATES={config['VALUE_UPDATES']}: must be at most {MOST_VALUE_UPDATES}")
    for name in ('THREADS', 'NUM_ENVS', 'EPISODES_PER_UPDATE', 'ACTION_REPEAT', 'EVAL_EPISODES',
                 'VALUE_UPDATES', 'CONFIRM_EPISODES', 'EVAL_INTERVAL', 'HIDDEN_DIM', 'TRAINING_EPISODES',
                 'MAX_ENV_STEPS', 'FINETUNE_TRIALS', 'FINETUNE_STEPS', 'FINETUNE_SEEDS'):
        require(config[name] >= 1, f"{name}={config[name]}: must be at least 1")
    require(config['MAX_GRAD_NORM'] is None or config['MAX_GRAD_NORM'] > 0,
            f"MAX_GRAD_NORM={config['MAX_GRAD_NORM']}: must be > 0, or None (no clipping)")
    require(config['LR_HALF_LIFE'] is None or config['LR_HALF_LIFE'] > 0,
            f"LR_HALF_LIFE={config['LR_HALF_LIFE']}: must be > 0 env steps, or None (a constant rate)")
    require(0 <= config['LR_FLOOR'] <= 1, f"LR_FLOOR={config['LR_FLOOR']}: must be in [0, 1]")
    require(0 <= config['ADAM_BETA1'] < 1, f"ADAM_BETA1={config['ADAM_BETA1']}: must be in [0, 1)")
    require(config['ENTROPY_COEF'] >= 0, f"ENTROPY_COEF={config['ENTROPY_COEF']}: must be >= 0")
    require(config['MAX_TRAIN_SECONDS'] > 0, f"MAX_TRAIN_SECONDS={config['MAX_TRAIN_SECONDS']}: must be > 0")
    require(config['TRAIN_TIME_LIMIT'] is None or config['TRAIN_TIME_LIMIT'] >= 1,
            f"TRAIN_TIME_LIMIT={config['TRAIN_TIME_LIMIT']}: must be at least 1, or None")
    require(config['UPDATE_STEPS'] is None or config['UPDATE_STEPS'] >= 1,
            f"UPDATE_STEPS={config['UPDATE_STEPS']}: must be at least 1, or None")
    require(config['MAX_LAG'] is None or config['MAX_LAG'] >= 0,
            f"MAX_LAG={config['MAX_LAG']}: must be at least 0 (0: this policy's steps only), or None")
    require(config['ACTION_REPEAT'] <= LONGEST_HOLD,
            f"ACTION_REPEAT={config['ACTION_REPEAT']}: must be at most {LONGEST_HOLD:,} (a whole episode)")
    require(config['THREADS'] <= MOST_THREADS, f"THREADS={config['THREADS']}: must be at most {MOST_THREADS}")
    for name in ('SEED', 'FINETUNE_SEED'):
        require(0 <= config[name] < SEED_LIMIT, f"{name}={config[name]}: must be in 0 .. 2^32 - 1")
    for name in ('VALIDATION_SEED', 'TEST_SEED'):
        require(config[name] >= 0, f"{name}={config[name]}: must be >= 0")
    require(config['HEARTBEAT_SECONDS'] > 0,
            f"HEARTBEAT_SECONDS={config['HEARTBEAT_SECONDS']}: must be > 0")
    require(config['STORAGE'].endswith('.log') or '://' in config['STORAGE'],
            f"STORAGE={hide_password(config['STORAGE'])}: use a path ending in .log (a journal file) "
            "or a database URL such as postgresql://user:password@host/db")
    require(config['ENV_ID'] in ENV_IDS, f"ENV_ID={config['ENV_ID']}: use one of {', '.join(ENV_IDS)}")
    require(not config['EVAL_GIVE_UP'] or config['ENV_ID'] == 'MountainCar-v0',
            "EVAL_GIVE_UP=True needs MountainCar-v0, where every reward is -1; use EVAL_GIVE_UP=False")
    require(config['CURVE_PATH'] is None or config['LOG_PATH'] is not None,
            f"CURVE_PATH={config['CURVE_PATH']}: the curve is drawn from the training log; "
            "give a LOG_PATH, or CURVE_PATH=None")
    require(config['INIT_STD'] > 0, f"INIT_STD={config['INIT_STD']}: must be > 0")
    require(not (config['FINETUNE'] and config['TRAIN'] and config['RESUME']),
            "RESUME=True: a study's best flags would go on from a checkpoint trained with others; "
            "study first (FINETUNE=True TRAIN=False), then train with LOAD_PARAMS=True")
    require(config['POLICY'] in POLICIES, f"POLICY={config['POLICY']}: use one of {', '.join(POLICIES)}")
    require(config['POLICY'] != 'cnn' or not config['HIDE_VELOCITY'],
            "HIDE_VELOCITY=True: for a policy that sees states; POLICY=cnn sees frames, use POLICY=lstm")
    require(config['POLICY'] != 'cnn' or config['RENDER_MODE'] is None,
            "RENDER_MODE=human: POLICY=cnn renders its frames off-screen; watch the video at VIDEO_PATH")
    require(config['POLICY'] == 'mlp' or config['ENV_ID'] == 'MountainCar-v0',
            f"POLICY={config['POLICY']}: written for MountainCar-v0's discrete actions; use POLICY=mlp")
    check_seed_ranges(config, max(search_space['NUM_ENVS']))


def check_seed_ranges(config, most_study_envs):
    """Training, validation and test episodes must never share a seed: an evaluation on a seed
    that training used is not held out. Training env i of seed s starts from s * 1000 + i."""
    last_study_seed = config['FINETUNE_SEED'] + config['FINETUNE_SEEDS'] - 1
    ranges = {'SEED': (config['SEED'] * 1000, config['SEED'] * 1000 + config['NUM_ENVS']),
              'FINETUNE_SEED': (config['FINETUNE_SEED'] * 1000,
                                last_study_seed * 1000 + most_study_envs),
              'VALIDATION_SEED': (config['VALIDATION_SEED'],
                                  config['VALIDATION_SEED'] + VALIDATION_SEEDS),
              'TEST_SEED': (config['TEST_SEED'], config['TEST_SEED'] + config['EVAL_EPISODES'])}
    names = list(ranges)
    for i, a in enumerate(names):
        for b in names[i + 1:]:
            if (a, b) == ('SEED', 'FINETUNE_SEED'):
                continue        # two training ranges may share seeds: nothing is evaluated on them
            (a_low, a_high), (b_low, b_high) = ranges[a], ranges[b]
            if a_low < b_high and b_low < a_high:
                raise UsageError(f"{a}={config[a]} and {b}={config[b]}: their episodes' seeds "
                                 f"overlap ({a_low:,}..{a_high - 1:,} and {b_low:,}..{b_high - 1:,}); "
                                 f"choose values whose ranges are apart")


def hide_password(url):
    return re.sub(r'(://[^:/@]*:)[^@]*@', r'\1***@', url)


def plain_config(config):
    """The config as a dict of plain Python types, as torch.load(weights_only=True) reads them."""
    return {k: v for k, v in config.items() if v is None or isinstance(v, (bool, int, float, str))}


def flag_comments(source_path, names):
    """NAME -> the comment on the flag's line in main.py, for every flag."""
    with open(source_path, encoding='utf-8') as f:
        source = f.read()
    return {name: re.search(rf"^{name} = .*?# (.*)$", source, flags=re.M)[1] for name in names}


def help_text(source_path, file_flags, variants):
    comments = flag_comments(source_path, file_flags)
    lines = ["usage: python main.py [NAME=value ...]", "",
             "Trains REINFORCE on MountainCar-v0 (see README.md). Flags, with their values:"]
    for name, value in file_flags.items():
        lines.append(f"  {name + '=' + repr(value):<34} {comments[name]}")
    lines.append("What a variant changes, unless you changed the flag (main.py: VARIANTS):")
    for (flag, value), changes in variants.items():
        lines.append(f"  {flag}={value}: " + ", ".join(f"{name}={changed!r}" for name, (_, changed)
                                                       in changes.items()))
    return "\n".join(lines)


def ran_as_script(script_path):
    """Whether script_path is the script Python was started with (`python main.py ...`), rather
    than a file whose cells a notebook's kernel runs (its argv is the kernel's, not flags)."""
    return bool(script_path and sys.argv and sys.argv[0]
                and os.path.realpath(sys.argv[0]) == os.path.realpath(script_path))


def script_arguments(script_path):
    """The NAME=value arguments of `python main.py ...`; none in a notebook."""
    return sys.argv[1:] if ran_as_script(script_path) else []
