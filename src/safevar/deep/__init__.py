"""Deep agents: Safe PPO (:mod:`safevar.deep.safe_ppo`) and the deep Safe Option-Critic (:mod:`safevar.deep.safe_oc`),
and the parts they share: the PPO core (:mod:`.ppo`: config fields, the update), the batch driver (:mod:`.batch`),
batched networks and Adam, torsos, normalisers, environments, checkpoints and evaluation.

Importing this package sets ``MKL_CBWR=AUTO`` (MKL's conditional numerical reproducibility) unless the
environment sets it: without it MKL's matrix products depend on memory alignment, and trial k of a batch would
not give the same numbers as the same trial alone (:mod:`safevar.deep.networks`).
"""

import os

os.environ.setdefault("MKL_CBWR", "AUTO")
