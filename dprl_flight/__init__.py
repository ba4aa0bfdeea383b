"""dprl-flight: vision-based deep RL for UAV navigation with privileged information (DPRL).

Data flows one way: sim (simulator) -> learn (training) -> policy (export, runtime) -> fly (MAVLink bridge)
-> flightlog (MCAP); config, frames and observation are shared by all of them.
"""

__version__ = "0.1.0"

import gymnasium as _gym

if "dprl_flight/Nav-v0" not in _gym.registry:
    _gym.register(id="dprl_flight/Nav-v0", entry_point="dprl_flight.sim.gym_env:NavEnv", max_episode_steps=None)
