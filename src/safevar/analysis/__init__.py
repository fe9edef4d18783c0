"""Analysis: pure metrics over (trials, ...) arrays, and plots of the form f(data, ax=None) -> ax."""
