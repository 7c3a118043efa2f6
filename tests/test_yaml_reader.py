"""The one YAML reader of configs and fault files against hostile input (issue 10, "YAML abuse").

Before: an alias bomb took 58 s and 5.5 GB, 10⁵ nested brackets raised RecursionError (a traceback), a 50 MB file
took 157 s, a duplicated key was silently the last one, ``Ts: 1e-3`` was reported as a string without a hint,
an empty file silently meant every default. Each limit is a constant of firmware_py.schema; every case below
must end in a ConfigError naming the file (exit 2 at the command line), quickly.
"""

from __future__ import annotations

import itertools
import time
from pathlib import Path

import pytest
import yaml

from firmware_py import schema
from firmware_py.config import load_config
from firmware_py.schema import ConfigError, read_yaml_mapping
from hil.faults import load_faults

#: every hostile file must be refused within this [s] (loose: a loaded 2-core VM; each takes < 0.1 s here)
FAST_S = 5.0


def _refused(path: Path, match: str) -> ConfigError:
    t0 = time.monotonic()
    with pytest.raises(ConfigError) as e:
        read_yaml_mapping(path)
    assert time.monotonic() - t0 < FAST_S
    text = "\n".join(e.value.problems)
    assert str(path) in text and match in text, text
    return e.value


def test_the_c_loader_is_used_where_libyaml_is_present() -> None:
    assert schema.yaml_loader() is getattr(yaml, "CSafeLoader", yaml.SafeLoader)
    if yaml.__with_libyaml__:
        assert schema.yaml_loader() is yaml.CSafeLoader


def test_a_file_over_the_size_cap_is_refused_without_parsing(tmp_path: Path) -> None:
    p = tmp_path / "big.yaml"
    line = "  - [1.0, 2.0, 3.0, 4.0, 5.0, 6.0, 7.0, 8.0]\n"
    p.write_text("junk:\n" + line * (schema.MAX_YAML_BYTES // len(line) + 1))
    assert p.stat().st_size > schema.MAX_YAML_BYTES
    _refused(p, f"larger than {schema.MAX_YAML_BYTES // 1024} KiB")


def test_a_file_just_under_the_cap_is_read(tmp_path: Path) -> None:
    p = tmp_path / "long.yaml"
    comment = "# " + "x" * 1000 + "\n"
    p.write_text(comment * (schema.MAX_YAML_BYTES // len(comment) - 1) + "sim:\n  horizon: 1.0\n")
    assert read_yaml_mapping(p) == {"sim": {"horizon": 1.0}}


def _bomb(levels: int) -> str:
    # a: 9 leaves; each next level: 9 aliases of the previous one -> 9**(levels + 1) leaves once expanded
    names = [f"l{i}" for i in range(levels + 1)]
    out = [f"{names[0]}: &{names[0]} [x, x, x, x, x, x, x, x, x]"]
    for prev, cur in itertools.pairwise(names):
        out.append(f"{cur}: &{cur} [" + ", ".join([f"*{prev}"] * 9) + "]")
    out.append(f"sim:\n  horizon: *{names[-1]}")
    return "\n".join(out) + "\n"


def test_an_alias_bomb_is_refused_by_its_expanded_size(tmp_path: Path) -> None:
    p = tmp_path / "bomb.yaml"
    p.write_text(_bomb(8))  # 9**9 ≈ 3.9e8 leaves from 72 aliases (under the alias cap: the size is what stops it)
    assert 72 <= schema.MAX_YAML_ALIASES
    _refused(p, f"more than {schema.MAX_YAML_NODES} nodes once aliases are expanded")


def test_too_many_aliases_are_refused(tmp_path: Path) -> None:
    p = tmp_path / "aliases.yaml"
    n = schema.MAX_YAML_ALIASES + 1
    p.write_text("a: &a 1\nb: [" + ", ".join(["*a"] * n) + "]\n")
    _refused(p, f"more than {schema.MAX_YAML_ALIASES} aliases")


def test_a_few_aliases_are_fine(tmp_path: Path) -> None:
    p = tmp_path / "ok.yaml"
    p.write_text("constraints:\n  tau_max: &t [1.0, 1.0, 1.0]\n  tau_min: *t\n")
    assert read_yaml_mapping(p)["constraints"]["tau_min"] == [1.0, 1.0, 1.0]


def test_a_recursive_alias_is_refused(tmp_path: Path) -> None:
    p = tmp_path / "rec.yaml"
    p.write_text("a: &a [1, *a]\n")
    _refused(p, "recursive alias")


@pytest.mark.parametrize("depth", [schema.MAX_YAML_DEPTH + 1, 100_000])
def test_deep_nesting_is_refused_not_a_recursion_error(tmp_path: Path, depth: int) -> None:
    p = tmp_path / "deep.yaml"
    p.write_text("sim: " + "[" * depth + "]" * depth + "\n")
    e = _refused(p, "nesting")
    assert "RecursionError" not in "\n".join(e.problems)


def test_deep_nesting_is_refused_by_the_pure_python_loader_too(tmp_path: Path, monkeypatch) -> None:
    monkeypatch.setattr(schema, "yaml_loader", lambda: yaml.SafeLoader)
    p = tmp_path / "deep.yaml"
    p.write_text("sim: " + "[" * 100_000 + "]" * 100_000 + "\n")
    _refused(p, f"nesting deeper than {schema.MAX_YAML_DEPTH} levels at line 1")


def test_a_duplicated_key_is_an_error_naming_the_key_and_both_lines(tmp_path: Path) -> None:
    p = tmp_path / "dup.yaml"
    p.write_text("sim:\n  Ts: 0.002\n  horizon: 1.0\n  Ts: 0.01\n")
    _refused(p, "sim.Ts: key given twice (line 2 and line 4)")


def test_a_duplicated_section_is_an_error(tmp_path: Path) -> None:
    p = tmp_path / "dup.yaml"
    p.write_text("sim:\n  Ts: 0.002\nloop: {}\nsim:\n  horizon: 2.0\n")
    _refused(p, "sim: key given twice (line 1 and line 4)")


def test_the_same_key_in_two_mappings_is_fine(tmp_path: Path) -> None:
    p = tmp_path / "ok.yaml"
    p.write_text("plant:\n  m: 10.0\nrobot:\n  m: 11.0\n")
    assert read_yaml_mapping(p) == {"plant": {"m": 10.0}, "robot": {"m": 11.0}}


@pytest.mark.parametrize("text", ["", "# only a comment\n", "~\n", "---\n"])
def test_an_empty_file_is_an_error(tmp_path: Path, text: str) -> None:
    # chosen over a warning: an empty --config would run the robot on every default (node ids, limits)
    # without a word; `{}` says "every default" on purpose, and no --config means the embedded default
    p = tmp_path / "empty.yaml"
    p.write_text(text)
    _refused(p, "is empty")


def test_braces_mean_every_default(tmp_path: Path) -> None:
    p = tmp_path / "defaults.yaml"
    p.write_text("{}\n")
    assert read_yaml_mapping(p) == {}
    assert load_config(p).sim.Ts == 0.001  # the schema's default


def test_exponent_without_a_dot_gets_the_yaml_1_1_hint(tmp_path: Path) -> None:
    p = tmp_path / "ts.yaml"
    p.write_text("sim:\n  Ts: 1e-3\n  horizon: 1.0e3\n")
    with pytest.raises(ConfigError) as e:
        load_config(p)
    assert "sim.Ts: expected a number, got '1e-3' (YAML 1.1 reads 1e-3 as a string: write 1.0e-3)" in e.value.problems
    # YAML 1.1 also needs the exponent's sign: 1.0e3 is a string there
    assert any("sim.horizon" in q and "write 1.0e+3" in q for q in e.value.problems), e.value.problems


def test_written_right_the_exponent_is_a_number(tmp_path: Path) -> None:
    p = tmp_path / "ts.yaml"
    p.write_text("sim:\n  Ts: 1.0e-3\n  horizon: 1.0e+1\n")
    cfg = load_config(p)
    assert cfg.sim.Ts == 1e-3 and cfg.sim.horizon == 10.0


def test_integers_are_reported_as_integers(tmp_path: Path) -> None:
    p = tmp_path / "te.yaml"
    p.write_text("sim:\n  trace_every: 0\n")
    with pytest.raises(ConfigError) as e:
        load_config(p)
    assert e.value.problems == ["sim.trace_every: must be >= 1, got 0"]  # not "got 0.0"


@pytest.mark.parametrize(("data", "match"), [
    (b"\xff\xfe\x00sim", "not UTF-8"),
    (b"a: " + b"9" * 5000 + b"\n", "malformed YAML"),  # an int of 5000 digits: Python refuses to convert it
    (b"a: [1, 2\n", "malformed YAML at line"),
    (b"- 1\n- 2\n", "top level must be a mapping"),
    (b"a: !!python/object:os.system x\n", "malformed YAML"),
])
def test_other_bad_files_are_config_errors(tmp_path: Path, data: bytes, match: str) -> None:
    p = tmp_path / "bad.yaml"
    p.write_bytes(data)
    _refused(p, match)


def test_a_folder_or_a_missing_file_is_a_config_error(tmp_path: Path) -> None:
    _refused(tmp_path, "cannot read")
    _refused(tmp_path / "nope.yaml", "cannot read")


def test_fault_files_go_through_the_same_reader_and_say_so(tmp_path: Path) -> None:
    p = tmp_path / "faults.yaml"
    p.write_text("description: a\ndescription: b\n")
    with pytest.raises(ConfigError) as e:
        load_faults(p)
    assert e.value.kind == "fault file" and e.value.source == str(p)
    assert "description: key given twice (line 1 and line 2)" in e.value.problems[0]
    p.write_text(_bomb(8))
    with pytest.raises(ConfigError) as e:
        load_faults(p)
    assert e.value.kind == "fault file" and "nodes once aliases are expanded" in e.value.problems[0]
    p.write_text("loss:\n  rate: 2\n")
    with pytest.raises(ConfigError) as e:
        load_faults(p)
    assert e.value.kind == "fault file" and e.value.source == str(p)


def test_config_errors_say_configuration(tmp_path: Path) -> None:
    p = tmp_path / "c.yaml"
    p.write_text("sim:\n  Ts: -1\n")
    with pytest.raises(ConfigError) as e:
        load_config(p)
    assert e.value.kind == "configuration" and e.value.source == str(p)
