"""The agents as the commands see them: the registry every command reads (:mod:`.algorithms`), the two runner
families that hold what the agents' train commands, jobs and run directories share (:mod:`.tabular_family`,
:mod:`.deep_family`), one small runner module per agent that says what differs (``safe_ac_run``, ``safe_oc_run``,
``safe_ppo_run``, ``deep_safe_oc_run``), the run directories' folders and records (:mod:`.psi_runs`,
:mod:`.rundir`), the bridges to particular environments (``deep_oc_four_rooms``, ``point_mass_visits``,
``frontier_report``), and the ``evaluate`` and ``env`` commands."""
