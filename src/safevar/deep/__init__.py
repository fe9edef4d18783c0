"""Deep agents: Safe PPO for continuous control (:mod:`safevar.deep.safe_ppo`)."""
