"""Deep agents: Safe PPO for continuous control (:mod:`safevar.deep.safe_ppo`) and its shared parts.

Importing this package sets ``MKL_CBWR=AUTO`` (MKL's conditional numerical reproducibility) unless the
environment sets it: without it MKL's matrix products depend on memory alignment, and trial k of a batch would
not give the same numbers as the same trial alone (:mod:`safevar.deep.networks`).
"""

import os

os.environ.setdefault("MKL_CBWR", "AUTO")
