"""Griffe extension for the API pages: Sphinx roles in the docstrings become Markdown code.

The docstrings cross-reference in reST, ``:func:`safevar.exact.evaluate``` or ``:class:`~.normalise.RunningMeanStd```,
which Markdown would print as it stands. Each role becomes a code span of its target (the last part only when the
target starts with ``~``, as Sphinx shows it); the docstrings themselves are not changed.
"""

from __future__ import annotations

import re
from typing import Any

import griffe

ROLE = re.compile(r":(?:py:)?(?:func|class|meth|mod|attr|data|obj|exc|const):`(~?)([^`]+)`")


def _code(match: re.Match[str]) -> str:
    short, target = match.group(1), match.group(2)
    return f"`{target.rsplit('.', 1)[-1] if short else target}`"


class SphinxRoles(griffe.Extension):
    def on_object(self, *, obj: griffe.Object, **kwargs: Any) -> None:
        if obj.docstring is not None:
            obj.docstring.value = ROLE.sub(_code, obj.docstring.value)
