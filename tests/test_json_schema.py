"""``omr describe-config --json-schema``: a JSON Schema generated from the declarations, for editors.

It must accept every shipped config, reject what ``omr check-config`` rejects key by key (unknown keys, wrong
types, out-of-range values, values outside a choice), and cover exactly the declared parameters.
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest
import yaml

from firmware_py.config import Config, ConfigError, parse_config
from firmware_py.schema import json_schema, walk

jsonschema = pytest.importorskip("jsonschema")

ROOT = Path(__file__).resolve().parents[1]
# config/faults/*.yaml are fault scenarios and config/tuning.yaml is omr tune's search space: other schemas
SHIPPED = sorted(p for p in (ROOT / "config").glob("*.yaml") if p.name != "tuning.yaml")


@pytest.fixture(scope="module")
def validator():
    r = subprocess.run([sys.executable, "-m", "firmware_py", "describe-config", "--json-schema"],
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 0, r.stderr
    schema = json.loads(r.stdout)
    jsonschema.Draft7Validator.check_schema(schema)
    return jsonschema.Draft7Validator(schema)


def _leaves(schema: dict, path: str = "") -> set[str]:
    out = set()
    for k, v in schema["properties"].items():
        p = f"{path}.{k}" if path else k
        out |= _leaves(v, p) if "properties" in v else {p}
    return out


def test_the_schema_covers_exactly_the_declared_parameters() -> None:
    assert _leaves(json_schema(Config)) == {p for p, _, _ in walk(Config)}


def test_a_declaration_carries_type_unit_bounds_default() -> None:
    s = json_schema(Config)["properties"]
    kb1 = s["dsc"]["properties"]["kb1"]
    assert kb1["description"] == "barrier on |z1| (≤ kc1 − A0) [m, m, rad]"
    assert kb1["default"] == [0.5, 0.5, 0.5]
    assert kb1["anyOf"][0] == {"type": "array", "items": {"type": "number", "exclusiveMinimum": 0},
                               "minItems": 3, "maxItems": 3}
    assert s["loop"]["properties"]["priority"] == {"description": "SCHED_FIFO priority", "type": "integer",
                                                   "minimum": 1, "maximum": 99, "default": 50}
    assert s["reference"]["properties"]["kind"]["enum"][:3] == ["sinusoid", "circle", "lemniscate"]
    assert s["dsc"]["additionalProperties"] is False


@pytest.mark.parametrize("path", SHIPPED, ids=lambda p: p.name)
def test_every_shipped_config_validates(validator, path: Path) -> None:
    errors = [f"{list(e.absolute_path)}: {e.message}" for e in validator.iter_errors(yaml.safe_load(path.read_text()))]
    assert errors == []


def test_an_empty_config_and_empty_sections_validate(validator) -> None:
    assert list(validator.iter_errors({})) == []
    assert list(validator.iter_errors({"robot": None, "dsc": {"network": None}})) == []


@pytest.mark.parametrize(("bad", "where"), [
    ({"dsc": {"kb1": [0.5, -0.1, 0.5]}}, ["dsc", "kb1"]),          # below the bound (gt 0)
    ({"dsc": {"kb1": [0.5, 0.5]}}, ["dsc", "kb1"]),                # a vector of 2
    ({"dsc": {"kb3": 1.0}}, ["dsc"]),                              # unknown key
    ({"motors": {"protocol": "canopen"}}, ["motors", "protocol"]), # not a choice
    ({"loop": {"priority": 100}}, ["loop", "priority"]),           # above le 99
    ({"loop": {"sched_fifo": "yes"}}, ["loop", "sched_fifo"]),     # not a boolean
    ({"sim": {"Ts": "1ms"}}, ["sim", "Ts"]),                       # not a number
])
def test_a_bad_config_is_rejected_where_check_config_rejects_it(validator, bad: dict, where: list[str]) -> None:
    errors = list(validator.iter_errors(bad))
    assert errors and all(list(e.absolute_path)[: len(where)] == where for e in errors), [e.message for e in errors]
    with pytest.raises(ConfigError) as e:  # the same mapping fails the real validation, at the same key
        parse_config(bad)
    assert any(line.startswith(".".join(where)) for line in e.value.problems), e.value.problems
