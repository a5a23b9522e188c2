"""The JSON Schemas shipped for editors: current with the schema tables, and they agree with the checks."""
import copy
import json
import tomllib
from pathlib import Path

import pytest

from ergodic_sddp.io import json_schema

ROOT = Path(__file__).resolve().parent.parent
EXAMPLES = ROOT / "examples"


def test_committed_schemas_are_the_generated_ones(tmp_path):
    assert json_schema.main(["--check"]) == 0, "run: python -m ergodic_sddp.io.json_schema"
    (tmp_path / "docs").mkdir()
    for name, make in json_schema.FILES.items():
        schema = make()
        schema["properties"].pop(next(iter(schema["properties"])))  # a schema one section short is stale
        (tmp_path / name).write_text(json.dumps(schema, indent=2) + "\n")
    assert json_schema.main(["--root", str(tmp_path), "--check"]) == 1
    assert json_schema.main(["--root", str(tmp_path)]) == 0 and json_schema.main(["--root", str(tmp_path), "--check"]) == 0


def test_section_descriptions_are_the_help_text():
    helps = json_schema.section_help()
    schema = json_schema.problem_schema()["properties"]
    assert helps.keys() == schema.keys()  # every section of the help is a section of the schema, and back
    assert "replan_every (control steps)" in schema["receding"]["description"]
    assert "module:function" in schema["agents"]["description"]


def _errors(schema_name, raw):
    jsonschema = pytest.importorskip("jsonschema")
    schema = json.loads((ROOT / "docs" / f"{schema_name}.schema.json").read_text())
    return [e.message for e in jsonschema.Draft7Validator(schema).iter_errors(raw)]


@pytest.mark.parametrize("path", sorted(EXAMPLES.glob("*.toml")) + sorted(EXAMPLES.rglob("sweeps/*.toml")),
                         ids=lambda p: p.name)
def test_every_shipped_example_names_and_satisfies_its_schema(path):
    raw = tomllib.loads(path.read_text())
    kind = "search" if "sensor" in raw else "sweep" if "sweep" in raw else "problem"
    first = path.read_text().splitlines()[0]   # the line Taplo / Even Better TOML read the schema from
    assert first.startswith("#:schema ") and (path.parent / first.split()[1]).resolve() == \
        (ROOT / "docs" / f"{kind}.schema.json").resolve()
    assert _errors(kind, raw) == []


@pytest.mark.parametrize("section, change, word", [
    ("domain", {"k": 3}, "'k' was unexpected"),
    ("domain", {"K": "8"}, "not of type 'integer'"),
    ("dynamics", {"drag": 1.0}, "'drag' was unexpected"),       # a built-in model takes no such key
    ("noise", {"reading": "white"}, "is not one of"),
    ("solver", {"method": "ilqr"}, "is not one of"),
    ("density", {"file": "map.png"}, "False schema does not allow"),  # a Gaussian takes no image file
])
def test_schema_refuses_what_the_problem_file_refuses(section, change, word):
    from ergodic_sddp.io import problem_file
    raw = tomllib.loads((EXAMPLES / "paper_unicycle.toml").read_text())
    raw[section] = {**raw.get(section, {}), **change}
    assert any(word in m for m in _errors("problem", raw))
    with pytest.raises(problem_file.ProblemFileError):
        problem_file.describe(copy.deepcopy(raw))


def test_schema_lets_a_user_model_take_its_own_keys():
    raw = tomllib.loads((EXAMPLES / "paper_unicycle.toml").read_text())
    raw["dynamics"] = {"model": "robots:car", "drag": 0.2, "state_dim": 4, "control_dim": 2, "explored": [0, 1]}
    assert _errors("problem", raw) == []
    raw["density"] = {"type": "mixture"}
    assert any("'weights' is a required property" in m for m in _errors("problem", raw))
