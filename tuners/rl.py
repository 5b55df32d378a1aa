"""Reinforcement learning of the gains with Stable-Baselines3, exported as a gain table.

:func:`train` trains SAC or PPO on a piezo-stage env over randomised reference frequencies
(default the contextual bandit ``piezo_env/PiezoStageBandit-v0``: one set of gains per
0.5 s sine, f log-uniform in 10-200 Hz) in ``n_envs`` copies (default 8 in the env's native
batched vector env; ``DummyVecEnv``/``SubprocVecEnv`` on request, see docs/ENV.md).
``piezo-lab train`` puts the outer PI (Kp, Ki, β_f) in the action beside the env's five
gains (:func:`default_env_kwargs`). :func:`export_table` runs the deterministic policy at each
breakpoint frequency and records its gains as a :class:`tuners.gaintable.GainTable`;
:func:`evaluate_gains` scores gain sets on the twin with seeded noise, as ``piezo-lab
compare`` does (1 s sines, first 0.1 s unscored). Settings and measured results: docs/RL.md.

Robust stability (``action_map``, ``piezo-lab train --min-margin``): :class:`ActionMap` adds a
penalty to the learner's reward when the robust margin 1/‖T_I‖∞ of the gains (batched,
:class:`piezo_env.stability.FastMargin`) is below the constraint, and can make the action a
residual around the thesis's Table 7-1 schedule (``--prior thesis``); :func:`export_table` checks every row with
the exact ``compute_margins`` and projects rows below the constraint toward the thesis gains.

The policy's weights are exported as a plain ``state_dict`` (``torch.save``). An SB3 model
zip (``model.save``) contains cloudpickle data: load only zips you made yourself.

The code lives in one module per concern, each importing only those below it (none imports this
face); this module hands their public names on, so ``from tuners.rl import X`` is the API:

* :mod:`tuners.rl_envs` — one env (:func:`make_env`), SB3 vector envs (:func:`make_vec_env`,
  :func:`native_vec_env`, :func:`choose_vec`) and the env settings of ``piezo-lab train``
  (:func:`default_env_kwargs`, :data:`OUTER_RANGES`);
* :mod:`tuners.rl_actions` — the action space (:class:`ActionMap`, :func:`action_margins`) and its VecEnv wrapper;
* :mod:`tuners.rl_eval` — :func:`evaluate_gains`, :func:`validation_reward`, :func:`heldout_evaluation`,
  :func:`vec_throughput`;
* :mod:`tuners.rl_policy` — :func:`load_policy`, :func:`model_predictor`, :func:`policy_gains`,
  :func:`save_weights`, :func:`export_table` and its projections (:func:`project_nearest`, :func:`project_to_margin`);
* :mod:`tuners.rl_train` — :func:`train`, :class:`TrainResult`; its SB3 callbacks and checkpoints are
  :mod:`tuners.rl_callbacks` and :mod:`tuners.rl_checkpoint`.

Heavy imports (torch, SB3) happen inside the functions: importing this face loads none of them.
"""

from __future__ import annotations

from .errors import RLError
from .rl_actions import MARGIN_GAINS, PRIORS, RESIDUAL_MAPS, ActionMap, action_margins
from .rl_envs import (DEFAULT_ACTION_GAINS, DEFAULT_ENV, LAB_ENV_IDS, OUTER_RANGES, VEC_MODES, choose_vec,
                      default_env_kwargs, env_config, make_env, make_vec_env, native_vec_env)
from .rl_eval import evaluate_gains, heldout_evaluation, validation_reward, vec_throughput
from .rl_policy import (ALGOS, DEFAULT_BREAKPOINTS, PROJECTIONS, export_table, load_policy, model_predictor,
                        policy_gains, project_nearest, project_to_margin, save_weights)
from .rl_train import DEFAULT_N_ENVS, TrainResult, train

__all__ = [
    # settings
    "DEFAULT_ENV", "LAB_ENV_IDS", "DEFAULT_BREAKPOINTS", "ALGOS", "VEC_MODES", "DEFAULT_N_ENVS",
    "DEFAULT_ACTION_GAINS", "OUTER_RANGES", "default_env_kwargs", "PRIORS", "RESIDUAL_MAPS", "MARGIN_GAINS",
    "PROJECTIONS", "RLError",
    # the action space (tuners.rl_actions)
    "ActionMap", "action_margins",
    # envs (tuners.rl_envs)
    "env_config", "make_env", "native_vec_env", "make_vec_env", "choose_vec",
    # training (tuners.rl_train)
    "TrainResult", "train",
    # policies (tuners.rl_policy)
    "load_policy", "policy_gains", "model_predictor", "project_to_margin", "project_nearest", "export_table",
    "save_weights",
    # evaluation (tuners.rl_eval)
    "evaluate_gains", "validation_reward", "heldout_evaluation", "vec_throughput",
]
