"""safevar: safe policy learning with constrained return variance."""

from safevar.envs import register_envs

__version__ = "0.1.0"

register_envs()

__all__ = ["__version__", "register_envs"]
