"""Tabular agents: every trial of a batch runs in one compiled program over arrays with a leading trials axis."""
