"""The simulated boat as a subprocess for end-to-end tests: see `companiond.sim.process`."""

from companiond.sim.process import SimProcess, sim_process

__all__ = ["SimProcess", "sim_process"]
