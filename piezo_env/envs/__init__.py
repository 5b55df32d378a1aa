"""Gymnasium environments of the piezo stage (``docs/ENV.md``).

Importing ``piezo_env`` registers the ids below (via :func:`register_envs`, which imports only
``gymnasium``'s registry, not the env classes):

.. list-table::
   :header-rows: 1

   * - id
     - decision period
     - episode
     - `max_episode_steps`
     - reference
   * - `piezo_env/PiezoStage-v0`
     - 100 ticks (20 ms)
     - 0.5 s
     - 25
     - f log-uniform 10-200 Hz, A 0.6-1.8 µm, stair p = 0.1
   * - `piezo_env/PiezoStageBandit-v0`
     - the whole reference
     - 0.5 s (first 0.1 s unscored)
     - none: terminates after its one step
     - same distribution
   * - `piezo_env/PiezoStageFixedFreq-v0`
     - 100 ticks
     - 0.5 s
     - 25
     - 60 Hz sine, A 1.2 µm (override `reference_dist`)
   * - `piezo_env/PiezoStageScheduling-v0`
     - 1 tick (5 kHz), ``period_info=False``
     - 0.1 s
     - 500
     - as v0

All have the native vector env ``PiezoStageVectorEnv`` (``gymnasium.make_vec``).
"""

from __future__ import annotations

ENTRY = "piezo_env.envs.piezo_stage:PiezoStageEnv"
VECTOR_ENTRY = "piezo_env.envs.piezo_stage:PiezoStageVectorEnv"

#: id -> (kwargs, max_episode_steps)
VARIANTS = {
    "piezo_env/PiezoStage-v0": ({}, 25),
    "piezo_env/PiezoStageBandit-v0": ({"decision_period": "episode",
                                        "reference_dist": {"duration_s": 0.5, "warmup_s": 0.1}}, None),
    "piezo_env/PiezoStageFixedFreq-v0": ({"reference_dist": {"freq_hz": (60.0, 60.0), "amplitude_um": (1.2, 1.2),
                                                             "stair_prob": 0.0}}, 25),
    # one tick per step: the period's metrics and gains dicts of info (one sample each) are left out
    "piezo_env/PiezoStageScheduling-v0": ({"decision_period": 1, "reference_dist": {"duration_s": 0.1},
                                           "period_info": False}, 500),
}


def register_envs() -> None:
    """Register every id of :data:`VARIANTS` with gymnasium (idempotent)."""
    from gymnasium.envs.registration import register, registry

    for env_id, (kwargs, steps) in VARIANTS.items():
        if env_id in registry:
            continue
        register(id=env_id, entry_point=ENTRY, vector_entry_point=VECTOR_ENTRY, max_episode_steps=steps,
                 kwargs=kwargs)


def __getattr__(name):  # lazy: the env classes import gymnasium.spaces etc.
    if name in ("PiezoStageEnv", "PiezoStageVectorEnv"):
        from . import piezo_stage

        return getattr(piezo_stage, name)
    raise AttributeError(name)
