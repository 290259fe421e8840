"""The paper's MetaDrive driving task (Sec. 4.1) and its worker processes.

Importing this package registers ``DreamerSAC/MetaDrive-CC-v0`` with gymnasium; MetaDrive itself
is imported only when an environment is created.
"""

import gymnasium as gym

from dreamer_sac.envs.config import SCENARIO_SETS, EnvConfig, ScenarioSet

ENV_ID = "DreamerSAC/MetaDrive-CC-v0"

if ENV_ID not in gym.registry:
    gym.register(id=ENV_ID, entry_point="dreamer_sac.envs.driving:MetaDriveCCEnv", disable_env_checker=True)


def make_env(config: EnvConfig | None = None, scenarios: "str | ScenarioSet" = "train"):
    """Create the task in this process (at most one per process: MetaDrive's engine rule).
    ``scenarios``: ``train``, ``test``, ``long`` or a :class:`ScenarioSet` (any range of map seeds)."""
    from dreamer_sac.envs.driving import MetaDriveCCEnv

    return MetaDriveCCEnv(config, scenarios=scenarios)


__all__ = ["ENV_ID", "EnvConfig", "SCENARIO_SETS", "ScenarioSet", "make_env"]
