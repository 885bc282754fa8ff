"""The checkpoint at MODEL_PATH: what it holds, writing it whole, and loading it, either to act
(load_policy) or to go on training exactly where the run stopped (RESUME=True).

torch.load(path, weights_only=True) reads it: a dict of tensors and plain Python values,
'model' (the averaged policy that evaluations score), 'training_model', 'value_model',
'optimizer', 'value_optimizer', 'episode', 'env_steps', 'updates', 'policy_class', 'network'
(the policy's constructor arguments), 'config' (every flag), 'validation_episodes',
'history' (every evaluation) and 'resume_state' (see resume_state).
"""
import os
import random

import numpy as np
import torch

from plumbing.command_line import ENV_IDS, LONGEST_HOLD, format_value, plain_config
from plumbing.errors import UsageError, check_finite
from plumbing.files import atomic_write


def contents(trainer, network_args):
    return {
        'model': trainer.average_policy.state_dict(),
        'training_model': trainer.policy_network.state_dict(),
        'value_model': trainer.value_network.state_dict(),
        'optimizer': trainer.optimizer.state_dict(),
        'value_optimizer': trainer.value_optimizer.state_dict(),
        'episode': trainer.episode,
        'env_steps': trainer.env_steps,
        'updates': trainer.updates,
        'policy_class': type(trainer.policy_network).__name__,
        'network': network_args,
        'config': plain_config(trainer.config),
        # what a resumed run needs to go on exactly as this one would have
        'validation_episodes': trainer.validation_episodes,
        'history': trainer.history,
        'resume_state': resume_state(trainer),
    }


def save(trainer, path, network_args):
    """The trainer's whole state, written atomically. network_args: what builds the policy
    network again (main.policy_args)."""
    # A finite loss can still give an inf gradient: the weights are checked here, before
    # they could replace the last good checkpoint (a NaN loss stops the next update).
    check_finite('policy weights', trainer.policy_network, trainer.env_steps)
    check_finite('value weights', trainer.value_network, trainer.env_steps)
    atomic_write(path, lambda f: torch.save(contents(trainer, network_args), f))


def read(path):
    """The checkpoint at path, its structure checked; refuses a missing or foreign file."""
    if not os.path.isfile(path):
        raise UsageError(f"MODEL_PATH={path}: no such file; train one first (TRAIN=True)")
    try:
        saved = torch.load(path, map_location='cpu', weights_only=True)
        problem = malformed(saved)
    except Exception as e:  # any unreadable or foreign file is the user's input, not our bug
        problem = type(e).__name__
    if problem:
        raise UsageError(f"MODEL_PATH={path}: not a checkpoint written by main.py ({problem})")
    return saved


def malformed(saved):
    """What is missing or of the wrong kind in a loaded checkpoint, or None."""
    if not isinstance(saved, dict):
        return 'not a dict'
    network, config = saved.get('network'), saved.get('config')
    if not (isinstance(saved.get('model'), dict) and all(torch.is_tensor(v) for v in saved['model'].values())):
        return "no 'model' weights"
    if not (isinstance(network, dict) and isinstance(network.get('hidden_dim'), int)):
        return "no 'network' entry"
    if not isinstance(config, dict):
        return "no 'config' entry"
    if not isinstance(saved.get('policy_class', ''), str):
        return "no 'policy_class' name"
    return None


def policy_from(saved, path, policy_classes):
    """The saved policy network (the averaged one), in eval mode, with the ACTION_REPEAT and the
    ENV_ID it was trained with as attributes; policy_classes: name -> class."""
    name = saved.get('policy_class', 'PolicyNetwork')
    if name not in policy_classes:
        raise UsageError(f"MODEL_PATH={path}: an unknown policy network {name!r}")
    cls = policy_classes[name]
    # it acts as it was trained to (a checkpoint from before ACTION_REPEAT acted every step), on
    # the env it was trained on
    repeat = saved['config'].get('ACTION_REPEAT', 1)
    env_id = saved['config'].get('ENV_ID', 'MountainCar-v0')
    if env_id not in ENV_IDS or not (isinstance(repeat, int) and 1 <= repeat <= LONGEST_HOLD):
        raise UsageError(f"MODEL_PATH={path}: its ENV_ID={env_id!r} or ACTION_REPEAT={repeat!r} "
                         "is not one main.py trains with")
    try:
        policy = cls(**saved['network'])
        policy.load_state_dict(saved['model'])
    except (TypeError, ValueError, RuntimeError, KeyError):
        raise UsageError(f"MODEL_PATH={path}: its weights do not fit a {cls.__name__}") from None
    policy.action_repeat, policy.env_id = repeat, env_id
    return policy.eval()


# The flags that build the networks, what they see, or the state of the envs and episodes that a
# checkpoint holds: a resumed run goes on with the checkpoint's values, or not at all.
SAVED_STATE_FLAGS = ('ENV_ID', 'POLICY', 'HIDDEN_DIM', 'HIDE_VELOCITY', 'SCALE_OBS', 'NUM_ENVS',
                     'ACTION_REPEAT', 'TRAIN_TIME_LIMIT')


def resume_changes(config, saved, path):
    """The flags of config that differ from those the checkpoint at path was trained with, as
    'NAME=value (the checkpoint's: value)': a resumed run goes on with them (a learning rate, a
    budget). Refuses, in one line, a change of one of SAVED_STATE_FLAGS."""
    trained = saved['config']
    for name in SAVED_STATE_FLAGS:
        if name in trained and trained[name] != config[name]:
            raise UsageError(f"RESUME: {path} was trained with {name}={trained[name]!r}, which "
                             f"built its networks or the state it saved; give {name}={trained[name]!r}, "
                             f"or start afresh with RESUME=False")
    return [f"{name}={format_value(config[name])} (the checkpoint's: {format_value(trained[name])})"
            for name in config if name in trained and name != 'RESUME' and trained[name] != config[name]]


def load(trainer, path, episode_class):
    """Puts the run saved at path back into trainer (RESUME=True) and returns the flags that
    differ from the checkpoint's (resume_changes); refuses, in one line, a checkpoint that cannot
    go on under these flags, or whose contents do not fit the run's networks, envs and episodes.
    Adam's moments go on; its learning rates and beta_1 are the flags'. episode_class: what the
    batch being collected is made of (main.Episode)."""
    saved = read(path)
    trained = saved.get('policy_class', 'PolicyNetwork')
    if trained != type(trainer.policy_network).__name__:
        raise UsageError(f"RESUME: {path} holds a {trained}, the flags make a "
                         f"{type(trainer.policy_network).__name__}; give the POLICY and ENV_ID it "
                         f"was trained with, or start afresh with RESUME=False")
    changes = resume_changes(trainer.config, saved, path)
    try:
        restore(trainer, saved, episode_class)
        problem = unfit(trainer)
    except Exception as e:  # a checkpoint's contents are the user's input, as in read()
        problem = f"{type(e).__name__}: {str(e).splitlines()[0] if str(e) else ''}"[:200]
    if problem:
        raise UsageError(f"MODEL_PATH={path}: cannot resume from it ({problem}); "
                         "start afresh with RESUME=False")
    return changes


def restore(trainer, saved, episode_class):
    trainer.policy_network.load_state_dict(saved['training_model'])
    trainer.average_policy.load_state_dict(saved['model'])
    trainer.value_network.load_state_dict(saved['value_model'])
    # Adam's moments go on; its settings (learning rate, betas, ...) stay the flags', as the
    # trainer built them: load_state_dict would put the checkpoint's in their place, and a changed
    # LEARNING_RATE or ADAM_BETA1 would be silently ignored.
    for optimizer, name in ((trainer.optimizer, 'optimizer'), (trainer.value_optimizer, 'value_optimizer')):
        settings = [dict(group) for group in optimizer.param_groups]
        optimizer.load_state_dict(saved[name])
        for group, own in zip(optimizer.param_groups, settings):
            group.clear()
            group.update(own)
    trainer.episode = saved['episode']
    trainer.env_steps = saved['env_steps']
    trainer.updates = saved['updates']
    # later evaluations draw validation seeds after those already used
    trainer.validation_episodes = saved.get('validation_episodes', 0)
    trainer.history = saved.get('history', [])
    restore_resume_state(trainer, saved.get('resume_state'), episode_class)


def unfit(trainer):
    """What of a restored run would fail later, mid-training, or None: Adam's moments of another
    shape than the weights, counters that are not counts, a history without means, envs' states,
    episodes or a memory of another shape than the run's envs."""
    for optimizer in (trainer.optimizer, trainer.value_optimizer):
        for group in optimizer.param_groups:
            for p in group['params']:
                state = optimizer.state.get(p)
                if state is not None and not adam_state_fits(state, p):
                    return "Adam's moments do not fit the weights"
    counts = (trainer.episode, trainer.env_steps, trainer.updates, trainer.validation_episodes)
    if not all(isinstance(n, int) and n >= 0 for n in counts):
        return 'its counters are not counts'
    if not (isinstance(trainer.history, list) and all(
            isinstance(r, dict) and isinstance(r.get('mean'), float) for r in trainer.history)):
        return 'its history of evaluations is not one'
    if trainer.observations is None:
        return None
    space = trainer.envs.observation_space
    observations = trainer.observations
    if observations.shape != (len(trainer.envs), *space.shape) or observations.dtype != space.dtype:
        return "its envs' observations do not fit the envs"
    action_size = int(np.prod(trainer.envs.action_space.shape or (1,)))
    if not (all(recorder_fits(r, space, action_size) for r in trainer.recorders)
            and all(episode_fits(vars(e), space) for e in trainer.pending)):
        return 'an episode it holds does not fit the envs'
    memory = getattr(trainer.policy_network, 'memory', None)
    shape = (1, len(trainer.envs), trainer.config['HIDDEN_DIM'])
    if memory is not None and (len(memory) != 2 or any(
            m.shape != shape or m.dtype != torch.float32 for m in memory)):
        return "its LSTM's memory does not fit the envs"
    return None


def adam_state_fits(state, weight):
    """Whether Adam's state of one weight is what its step reads: a step count and two moments
    of the weight's shape."""
    moments = [state.get(k) for k in ('exp_avg', 'exp_avg_sq')]
    step = state.get('step')
    return (torch.is_tensor(step) and step.dim() == 0 and step.is_floating_point() and
            all(torch.is_tensor(m) and m.shape == weight.shape and m.dtype == weight.dtype
                for m in moments))


def recorder_fits(recorder, space, action_size):
    """Whether an episode in progress holds as many observations, actions and policies as rewards."""
    steps = len(recorder.rewards)
    return (len(recorder.observations) == steps * int(np.prod(space.shape))
            and len(recorder.actions) == steps * action_size and len(recorder.sampled_by) == steps)


def episode_fits(e, space):
    """Whether a finished episode's arrays are of one length, its observations of the envs' shape,
    and its counts counts."""
    steps, final = len(e['rewards']), e['final_observation']
    return (steps > 0 and e['observations'].shape == (steps, *space.shape)
            and len(e['actions']) == steps and len(e['sampled_by']) == steps
            and isinstance(e['terminated'], bool) and isinstance(e['env_steps'], int)
            and e['env_steps'] > 0 and isinstance(final, np.ndarray) and final.shape == space.shape)


def resume_state(trainer):
    """Everything else that the rest of a run depends on: every random generator, each training
    env where it is, with the episode it is in the middle of (a resumed run finishes those
    episodes, as the uninterrupted run would), and the finished episodes of the batch being
    collected (a run stopped by MAX_ENV_STEPS mid-batch updates on them once resumed). Left out
    for POLICY='cnn': its episodes are frames, hundreds of MB; a resumed CNN run starts its envs
    and its batch afresh."""
    state = {'python': random.getstate(), 'numpy': numpy_global_state(), 'torch': torch.get_rng_state(),
             'actions': trainer.rng.bit_generator.state}
    if trainer.observations is not None and not trainer.policy_network.frames:
        state['envs'] = [trainer.envs.state(i) for i in range(len(trainer.envs))]
        state['episodes'] = [recorder.state() for recorder in trainer.recorders]
        state['observations'] = torch.from_numpy(trainer.observations.copy())
        state['pending'] = [{name: torch.from_numpy(np.array(value)) if isinstance(value, np.ndarray)
                             else value for name, value in vars(episode).items()}
                            for episode in trainer.pending]
        memory = getattr(trainer.policy_network, 'memory', None)      # an LSTM's (h, c)
        state['memory'] = None if memory is None else list(memory)
    return state


def restore_resume_state(trainer, state, episode_class):
    if state is None:
        return         # a checkpoint of an older main.py: the run goes on, not exactly
    random.setstate(state['python'])
    np.random.set_state(state['numpy'])
    torch.set_rng_state(state['torch'])
    trainer.rng.bit_generator.state = state['actions']
    if 'envs' not in state or 'sampled_by' not in state['episodes'][0]:
        return         # no envs saved (POLICY='cnn'), or an older main.py's: they start afresh
    if not len(state['envs']) == len(state['episodes']) == len(trainer.envs):
        raise ValueError("its envs are not the run's envs")
    for i, saved in enumerate(state['envs']):
        trainer.envs.restore(i, saved)
    trainer.recorders = []
    for saved in state['episodes']:
        trainer.recorders.append(trainer.new_recorder())
        trainer.recorders[-1].restore(saved)
    trainer.observations = state['observations'].numpy().copy()
    trainer.pending = [episode_class(**{name: value.numpy() if torch.is_tensor(value) else value
                                        for name, value in saved.items()})
                       for saved in state.get('pending', [])]
    if state['memory'] is not None:
        trainer.policy_network.memory = tuple(m.to(trainer.device) for m in state['memory'])


def numpy_global_state():
    kind, key, pos, has_gauss, gauss = np.random.get_state()
    return (kind, key.tolist(), pos, has_gauss, gauss)
