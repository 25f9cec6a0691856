"""Ned2 skills (Grab, Put) as Gymnasium environments, registered on import.

>>> import gymnasium as gym, vias.runtime.tasks
>>> env = gym.make("vias/NedGrab-v0")
"""

import gymnasium as gym

from .ned import OBS_DIM, OBS_LAYOUT, describe_observation  # noqa: F401

ENV_IDS = {"grab": "vias/NedGrab-v0", "put": "vias/NedPut-v0"}

for _task, _id in ENV_IDS.items():
    if _id not in gym.registry:
        gym.register(id=_id, entry_point="vias.runtime.tasks.env:NedSkillEnv", kwargs={"task": _task})
