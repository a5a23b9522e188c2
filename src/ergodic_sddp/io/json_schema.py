"""JSON Schemas of the problem, sweep and search files, for editors that check TOML as you type.

Generated from the tables the files are checked against (``problem_schema.SCHEMA``, the
choices of ``problem_description``, ``sweep_file``'s keys, ``search_file.SEARCH_SCHEMA``), so
they name the same keys, types, choices and required keys; the section descriptions are the
lines of ``problem_schema.FILE_HELP``. They describe the shape of a file only: ranges, sizes
that depend on the model and a user model's own keys are checked by ``ergodic-sddp`` itself.
Taplo and Even Better TOML pick a schema up from a first line such as
``#:schema ../docs/problem.schema.json``.

    python -m ergodic_sddp.io.json_schema [--root DIR] [--check]

writes ``docs/problem.schema.json``, ``docs/sweep.schema.json`` and ``docs/search.schema.json``
(``--check``: changes nothing, exits 1 when a committed file differs from what the tables give).
"""

from __future__ import annotations

import argparse
import json
import re
import sys
from pathlib import Path

from ..problems.basis import NORMALIZATIONS, WEIGHT_KINDS
from ..problems.models import MODELS
from ..target_search import loop
from ..target_search.eid import KINDS as EID_KINDS
from ..solver.options import EXPANSIONS, HESSIANS, METHODS
from . import search_file, sweep_file
from .problem_description import READINGS
from .problem_schema import AGENT_KEYS, DENSITY_KEYS, FILE_HELP, REQUIRED, SCHEMA, density_keys

DRAFT = "http://json-schema.org/draft-07/schema#"
TYPES = {int: "integer", float: "number", str: "string", bool: "boolean", list: "array"}
USER_MODEL = {"type": "string", "pattern": "^[^:]+:[^:]+$", "description": "your own model: module:function"}
CHOICES = {
    ("domain", "weights"): WEIGHT_KINDS,
    ("domain", "normalization"): NORMALIZATIONS,
    ("density", "type"): tuple(DENSITY_KEYS),
    ("noise", "reading"): READINGS,
    ("solver", "method"): METHODS,
    ("solver", "expansion"): EXPANSIONS,
    ("solver", "hessian"): HESSIANS,
    ("sensor", "type"): tuple(search_file.SENSOR_KEYS),
    ("search", "eid"): EID_KINDS,
}


def section_help(text: str = FILE_HELP) -> dict:
    """``[section]`` -> its lines of the help text, joined into one paragraph."""
    out, current = {}, None
    for line in text.splitlines():
        head = re.match(r"^  \[\[?(\w+)\]\]?\s+(.*)$", line)
        if head:
            current = head.group(1)
            out[current] = head.group(2).strip()
        elif current and line.startswith(" " * 13) and line.strip():
            out[current] += " " + line.strip()
        else:
            current = None
    return out


def _value(section: str, key: str, want) -> dict:
    if (section, key) in CHOICES:
        return {"enum": list(CHOICES[(section, key)])}
    if key == "model":
        return {"anyOf": [{"enum": list(MODELS)}, USER_MODEL]}
    return {"type": TYPES[want]}


def _table(section: str, keys: dict, description: str | None = None, required=(), user_keys: bool = False) -> dict:
    """A TOML table; ``user_keys``: any further key is allowed when its model is ``module:function``."""
    properties = {key: _value(section, key, want) for key, want in keys.items()}
    out = {"type": "object", **({"description": description} if description else {}), "properties": properties}
    if required:
        out["required"] = list(required)
    if user_keys:  # a user model's own keyword arguments: allowed only beside a "module:function" model
        out["if"] = {"properties": {"model": USER_MODEL}, "required": ["model"]}
        out["else"] = {"properties": {key: True for key in keys}, "additionalProperties": False}
    else:
        out["additionalProperties"] = False
    return out


def _density(description: str) -> dict:
    """Each type requires its keys and refuses the other types' (the problem file does the same)."""
    out = _table("density", SCHEMA["density"], description, REQUIRED["density"])
    out["allOf"] = []
    for kind, keys in DENSITY_KEYS.items():
        refused = {key: False for key in SCHEMA["density"] if key not in density_keys(kind)}
        out["allOf"].append(
            {
                "if": {"properties": {"type": {"const": kind}}, "required": ["type"]},
                "then": {"required": list(keys), "properties": refused},
            }
        )
    return out


def problem_schema() -> dict:
    helps = section_help()
    properties = {}
    for section, keys in SCHEMA.items():
        if section == "density":
            properties[section] = _density(helps.get(section))
        else:
            properties[section] = _table(
                section, keys, helps.get(section), REQUIRED.get(section, ()), user_keys=section == "dynamics"
            )
    properties["agents"] = {
        "type": "array",
        "minItems": 1,
        "description": helps.get("agents"),
        "items": _table("agents", AGENT_KEYS, None, ("model", "x0"), user_keys=True),
    }
    return {
        "$schema": DRAFT,
        "title": "ergodic-sddp problem file",
        "type": "object",
        "description": "ergodic-sddp solve FILE; every key is checked (ergodic-sddp solve --help)",
        "properties": properties,
        "additionalProperties": False,
        "required": ["domain", "density", "horizon"],
        "oneOf": [{"required": ["agents"]}, {"required": ["dynamics", "initial"]}],
    }


def search_schema() -> dict:
    out = problem_schema()
    del out["properties"]["density"]
    out["required"] = ["domain", "horizon", *search_file.SEARCH_SECTIONS]
    out["properties"]["domain"]["required"] = ["lengths"]  # a search chooses K from the sensor's range
    out["title"] = "ergodic-sddp search file"
    out["description"] = "ergodic-sddp search FILE: a problem file without [density], with these three sections"
    for section, keys in search_file.SEARCH_SCHEMA.items():
        out["properties"][section] = _table(section, keys, required=("type",) if section == "sensor" else ())
    out["properties"]["search"]["properties"]["methods"] = {"type": "array", "items": {"enum": list(loop.METHODS)}}
    return out


def sweep_schema() -> dict:
    mc = {key: {"type": "integer", "minimum": 0} for key in sweep_file.MONTECARLO_KEYS}
    return {
        "$schema": DRAFT,
        "title": "ergodic-sddp sweep file",
        "type": "object",
        "description": "ergodic-sddp sweep FILE: a base problem file and axes over its keys",
        "properties": {
            "base": {"type": "string", "description": "the problem file, relative to this file"},
            "mode": {"enum": list(sweep_file.MODES)},
            "montecarlo": {"type": "object", "properties": mc, "additionalProperties": False},
            "sweep": {
                "type": "object",
                "description": 'axis "section.key" = [values]',
                "minProperties": 1,
                "additionalProperties": {"anyOf": [{"type": "array", "minItems": 1}, {"type": "object"}]},
            },
        },
        "additionalProperties": False,
        "required": ["base", "sweep"],
    }


FILES = {
    "docs/problem.schema.json": problem_schema,
    "docs/sweep.schema.json": sweep_schema,
    "docs/search.schema.json": search_schema,
}


def text(make) -> str:
    return json.dumps(make(), indent=2) + "\n"


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m ergodic_sddp.io.json_schema", description=__doc__.split("\n\n")[0])
    p.add_argument("--root", type=Path, default=Path(__file__).resolve().parents[3], help="the repository")
    p.add_argument("--check", action="store_true", help="change nothing; exit 1 if a committed schema is stale")
    args = p.parse_args(argv)
    stale = []
    for name, make in FILES.items():
        path = args.root / name
        new = text(make)
        if args.check:
            if not path.is_file() or path.read_text() != new:
                stale.append(name)
        elif not path.is_file() or path.read_text() != new:
            path.write_text(new)
    if stale:
        print(
            f"{', '.join(stale)}: differ from the schema tables (run python -m ergodic_sddp.io.json_schema)",
            file=sys.stderr,
        )
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
