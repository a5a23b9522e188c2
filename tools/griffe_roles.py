"""``make docs``: the docstrings' reST roles (``:class:`Solution```, ``:func:`~ergodic_sddp.solve```)
as Markdown for the API reference, which mkdocstrings renders as Markdown and would show the roles
as they are written.

A role whose name is one the API page renders (``docs/api.md``'s ``::: ergodic_sddp.NAME`` lines,
named plainly or by a dotted path ending in it) becomes a link to it; any other becomes inline code
(``~`` keeps the last part of a dotted path, as in Sphinx). A Griffe extension, loaded by mkdocs.yml.
"""

from __future__ import annotations

import re
from pathlib import Path
from typing import Any

import griffe

ROLE = re.compile(r":(?:py:)?(?:class|func|meth|data|mod|attr|exc|obj):`(~?)([\w.]+)(\(\))?`")
API_PAGE = Path(__file__).resolve().parents[1] / "docs" / "api.md"


def api_names(page: Path = API_PAGE) -> set[str]:
    """The public names the API page renders (``::: ergodic_sddp.NAME``)."""
    return set(re.findall(r"^::: ergodic_sddp\.(\w+)\s*$", page.read_text(), flags=re.M))


def convert(text: str, linked: set[str]) -> str:
    """``text`` with each reST role as a Markdown link to the API page (names in ``linked``) or code."""

    def one(m: re.Match) -> str:
        short, target, call = m.group(1), m.group(2), m.group(3) or ""
        shown = (target.rsplit(".", 1)[-1] if short else target) + call
        name = target.rsplit(".", 1)[-1]
        plain = target == name or target == f"ergodic_sddp.{name}"
        return f"[`{shown}`][ergodic_sddp.{name}]" if plain and name in linked else f"`{shown}`"

    return ROLE.sub(one, text)


class ReSTRoles(griffe.Extension):
    """Rewrites every docstring's roles as it is loaded (see the module docstring)."""

    def __init__(self) -> None:
        super().__init__()
        self.linked = api_names()

    def on_instance(self, *, obj: griffe.Object, **kwargs: Any) -> None:
        if obj.docstring is not None:
            obj.docstring.value = convert(obj.docstring.value, self.linked)
