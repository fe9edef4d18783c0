"""The paper's experiments: ``safevar reproduce`` (:mod:`.reproduce`; Fig. 1 and the option-critic figures are
shipped sweep files, ``sweeps/*.toml``) and Fig. 3 with its statistics (:mod:`.fig3`)."""
