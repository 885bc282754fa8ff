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

from plumbing.command_line import plain_config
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
    if not os.path.isfile(path):
        raise UsageError(f"MODEL_PATH={path}: no such file; train one first (TRAIN=True)")
    try:
        saved = torch.load(path, map_location='cpu', weights_only=True)
        if not (isinstance(saved, dict) and 'model' in saved
                and 'hidden_dim' in saved.get('network', {})):
            raise ValueError('missing the model or network entries')
    except Exception as e:  # any unreadable or foreign file is the user's input, not our bug
        raise UsageError(f"MODEL_PATH={path}: not a checkpoint written by main.py "
                         f"({type(e).__name__})") from None
    return saved


def policy_from(saved, path, policy_classes):
    """The saved policy network (the averaged one), in eval mode, with the ACTION_REPEAT and the
    ENV_ID it was trained with as attributes; policy_classes: name -> class."""
    name = saved.get('policy_class', 'PolicyNetwork')
    if name not in policy_classes:
        raise UsageError(f"MODEL_PATH={path}: an unknown policy network {name!r}")
    cls = policy_classes[name]
    policy = cls(**saved['network'])
    # it acts as it was trained to (a checkpoint from before ACTION_REPEAT acted every step), on
    # the env it was trained on
    policy.action_repeat = saved['config'].get('ACTION_REPEAT', 1)
    policy.env_id = saved['config'].get('ENV_ID', 'MountainCar-v0')
    try:
        policy.load_state_dict(saved['model'])
    except RuntimeError:
        raise UsageError(f"MODEL_PATH={path}: its weights do not fit a {cls.__name__}") from None
    return policy.eval()


def load(trainer, path, episode_class):
    """Puts the run saved at path back into trainer (RESUME=True), refusing a checkpoint of
    another policy network or size; the learning rates stay the flags'. episode_class: what the
    batch being collected is made of (main.Episode)."""
    saved = read(path)
    trained = saved.get('policy_class', 'PolicyNetwork')
    if trained != type(trainer.policy_network).__name__:
        raise UsageError(f"RESUME: {path} holds a {trained}, the flags make a "
                         f"{type(trainer.policy_network).__name__}; give the POLICY and ENV_ID it "
                         f"was trained with, or start afresh with RESUME=False")
    if saved['network']['hidden_dim'] != trainer.config['HIDDEN_DIM']:
        raise UsageError(f"RESUME: {path} has HIDDEN_DIM={saved['network']['hidden_dim']}; "
                         f"run with that HIDDEN_DIM or start afresh with RESUME=False")
    trainer.policy_network.load_state_dict(saved['training_model'])
    trainer.average_policy.load_state_dict(saved['model'])
    trainer.value_network.load_state_dict(saved['value_model'])
    trainer.optimizer.load_state_dict(saved['optimizer'])
    trainer.value_optimizer.load_state_dict(saved['value_optimizer'])
    # Adam's moment estimates continue; its learning rates are the flags' (load_state_dict
    # would restore the checkpoint's, and a changed LEARNING_RATE would be silently ignored).
    for optimizer, lr in ((trainer.optimizer, trainer.config['LEARNING_RATE']),
                          (trainer.value_optimizer, trainer.config['VALUE_LEARNING_RATE'])):
        for group in optimizer.param_groups:
            group['lr'] = lr
    trainer.episode = saved['episode']
    trainer.env_steps = saved['env_steps']
    trainer.updates = saved['updates']
    # later evaluations draw validation seeds after those already used
    trainer.validation_episodes = saved.get('validation_episodes', 0)
    trainer.history = saved.get('history', [])
    restore_resume_state(trainer, saved.get('resume_state'), episode_class)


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
