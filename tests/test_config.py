"""Configuration loading and validation: every problem is reported with its key path; the CLI exits 2."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest
import yaml

from firmware_py.config import Config, ConfigError, load_config, parse_config, to_dict
from firmware_py.schema import describe, walk
from tools.cli import main

ROOT = Path(__file__).resolve().parents[1]
PAPER = ROOT / "config" / "paper.yaml"


def paper_dict() -> dict:
    return yaml.safe_load(PAPER.read_text())


def test_paper_config_loads_with_the_spec_values():
    cfg = load_config(PAPER)
    assert cfg.robot.m == 10.0 and cfg.plant.c == 0.01 and cfg.dsc.kb2 == (0.1, 0.1, 0.1)
    assert cfg.constraints.kc2 == (0.3, 0.25, 0.15) and cfg.sim.Ts == 0.001
    assert cfg.dsc.network.n_centres == 10 and cfg.dsc.network.eta == 4.0
    # the defaults of the schema are the paper scenario too
    assert to_dict(parse_config({})) == to_dict(cfg)


def test_controller_section_has_no_friction():
    # the controller's nominal model must not know the friction c (the network learns it)
    assert "c" not in {p.split(".")[-1] for p, _, _ in walk(type(load_config(PAPER).robot))}


def _problems(mutate) -> list[str]:
    d = paper_dict()
    mutate(d)
    with pytest.raises(ConfigError) as e:
        parse_config(d)
    return e.value.problems


@pytest.mark.parametrize(
    ("mutate", "expected"),
    [
        (lambda d: d["robot"].__setitem__("m", "heavy"), "robot.m: expected a number"),
        (lambda d: d["robot"].__setitem__("m", -1.0), "robot.m: must be > 0"),
        (lambda d: d["dsc"].__setitem__("kb1", [0.5, 0.5]), "dsc.kb1: expected a list of 3 numbers"),
        (lambda d: d["dsc"].__setitem__("kb2", [0.1, "x", 0.1]), "dsc.kb2[1]: expected a number"),
        (lambda d: d["dsc"].__setitem__("K_lambda", 0.7), "dsc.K_lambda: 0.7 must be > ½ + k3²"),
        (lambda d: d["dsc"]["differentiator"].__setitem__("lambda1", 1.0), "dsc.differentiator.lambda1"),
        (lambda d: d["dsc"]["differentiator"].__setitem__("lambda2", 0.4), "dsc.differentiator.lambda2"),
        (lambda d: d["constraints"].__setitem__("kc2", [0.1, 0.25, 0.15]), "constraints.kc2[0]"),
        (lambda d: d["constraints"].__setitem__("kc1", [0.9, 2.0, 1.0]), "constraints.kc1[0]"),
        (lambda d: d["dsc"].__setitem__("kb1", [0.6, 0.5, 0.5]), "dsc.kb1[0]: 0.6 must be ≤ kc1 − A0"),
        (lambda d: d["initial"].__setitem__("x1", [0.3, 0.45, -0.6]), "initial.x1[2]: |z1(0)|"),
        (lambda d: d["initial"].__setitem__("x2", [0.15, 0.25, 0.1]), "initial.x2[1]: |z2(0)|"),
        (lambda d: d["dsc"].__setitem__("kb_1", 0.5), "dsc.kb_1: unknown key (did you mean 'kb1'?)"),
        (lambda d: d.__setitem__("controler", {}), "controler: unknown key"),
        (lambda d: d["reference"].__setitem__("kind", "spiral"), "reference.kind: must be one of"),
        (lambda d: d["dsc"]["network"].__setitem__("n_centres", 2.5), "dsc.network.n_centres: expected an integer"),
        (lambda d: d.__setitem__("sim", [1, 2]), "sim: expected a mapping"),
        (lambda d: d["sim"].__setitem__("Ts", float("nan")), "sim.Ts: must be a finite number"),
    ],
)
def test_bad_values_name_the_key(mutate, expected):
    problems = _problems(mutate)
    assert any(expected in p for p in problems), problems


def test_every_problem_is_reported_not_just_the_first():
    def two(d):
        d["robot"]["m"] = "x"
        d["pd"]["Kq"] = 1

    problems = _problems(two)
    assert any(p.startswith("robot.m") for p in problems) and any(p.startswith("pd.Kq") for p in problems)


BROKEN = {
    "wrong-type.yaml": ("robot:\n  m: ten\n", "robot.m"),
    "wrong-shape.yaml": ("constraints:\n  kc2: [0.3, 0.25]\n", "constraints.kc2"),
    "infeasible.yaml": ("dsc:\n  K_lambda: 0.5\n", "dsc.K_lambda"),
    "unknown-key.yaml": ("dsc:\n  gamma: 1.0\n", "dsc.gamma"),
    "malformed.yaml": ("robot:\n  m: [1, 2\n", "malformed YAML at line"),
    "not-a-mapping.yaml": ("- 1\n- 2\n", "the top level must be a mapping"),
}


@pytest.mark.parametrize("fname", sorted(BROKEN))
def test_check_config_exit_2_with_key_in_message(tmp_path, capsys, fname):
    text, key = BROKEN[fname]
    f = tmp_path / fname
    f.write_text(text)
    assert main(["check-config", str(f)]) == 2
    err = capsys.readouterr().err
    assert key in err and "Traceback" not in err


def test_check_config_missing_file_and_ok(tmp_path, capsys):
    assert main(["check-config", str(tmp_path / "nope.yaml")]) == 2
    assert "cannot read the config file" in capsys.readouterr().err
    assert main(["check-config", str(PAPER)]) == 0
    out = capsys.readouterr().out
    assert "ok" in out and "warning: dsc.kb2[0]" in out  # kb2 = 0.1 above the conservative bound: a warning


def test_sim_with_bad_config_exits_2_without_traceback_in_a_real_process(tmp_path):
    f = tmp_path / "bad.yaml"
    f.write_text("dsc:\n  kb1: [0.5, 0.5]\n")
    p = subprocess.run([sys.executable, "-m", "firmware_py", "sim", "--config", str(f), "--no-figures",
                        "--out", str(tmp_path)], capture_output=True, text=True, cwd=ROOT, timeout=120)
    assert p.returncode == 2
    assert "dsc.kb1" in p.stderr and "Traceback" not in p.stderr


def test_describe_lists_every_parameter_once():
    text = describe(Config)
    keys = [p for p, _, _ in walk(Config)]
    assert len(keys) == len(set(keys)) and len(keys) > 50
    for k in keys:
        assert f"`{k}`" in text


def test_internal_fields_are_not_yaml_keys():
    problems = _problems(lambda d: d.__setitem__("source", "x"))
    assert any(p.startswith("source: unknown key") for p in problems)
    assert "`source`" not in describe(Config)
