"""The search space of ``omr tune``: a YAML file of config keys with ranges (``config/tuning.yaml``).

Format::

    params:
      dsc.k1:            {low: 0.05, high: 0.3, log: true}     # a vector key: one value for all three axes
      dsc.k2:            {low: 0.2, high: 5.0, log: true, per_axis: true}   # three values, dsc.k2[0..2]
      dsc.differentiator.substeps: {low: 5, high: 20}           # an integer key: integer values
      dsc.adaptation.dead_zone:    {choices: [true, false]}     # categorical
      dsc.adaptation.rho_max:      {choices: [null, 0.1, 0.3]}
    constraints:                                                # optional: feasibility limits of a trial
      saturation_fraction: 0.01                                 # max over wheels of effort.saturation_fraction

Every key must name a number, integer or true/false of the configuration schema (``omr describe-config``);
``low < high``; ``log`` needs ``low > 0``. A mistake is a :class:`~firmware_py.schema.ConfigError` naming the key
(exit 2). A trial's values are applied to the base config and the result validated like any config file: a trial
whose config fails the feasibility checks (CONTROL.md §3) is an infeasible trial, never evaluated.
"""

from __future__ import annotations

import math
import types
import typing
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from firmware_py.config import Config, parse_config, to_dict
from firmware_py.schema import ConfigError, Vec3, read_yaml_mapping, walk

#: constraint limits a space may set, with their defaults
CONSTRAINT_DEFAULTS = {"saturation_fraction": 0.01}


@dataclass(frozen=True)
class Param:
    """One searched key: ``name`` is the Optuna parameter (``dsc.k2`` or ``dsc.k2[1]``)."""

    name: str
    key: str
    index: int | None  # element of a vector key; None: the scalar, or one value for all three
    kind: str  # "float", "int" or "categorical"
    low: float = 0.0
    high: float = 0.0
    log: bool = False
    choices: tuple[Any, ...] = ()
    vector: bool = False


@dataclass(frozen=True)
class Space:
    params: tuple[Param, ...]
    constraints: dict[str, float]
    source: str

    def suggest(self, trial: Any) -> dict[str, Any]:
        """Ask an Optuna trial for a value of every parameter; returns {param name: value}."""
        out: dict[str, Any] = {}
        for p in self.params:
            if p.kind == "categorical":
                out[p.name] = trial.suggest_categorical(p.name, list(p.choices))
            elif p.kind == "int":
                out[p.name] = trial.suggest_int(p.name, int(p.low), int(p.high), log=p.log)
            else:
                out[p.name] = trial.suggest_float(p.name, p.low, p.high, log=p.log)
        return out

    def values_of(self, cfg: Config) -> dict[str, Any]:
        """The base config's value of every parameter (the baseline trial), clipped into its range."""
        d = to_dict(cfg)
        out: dict[str, Any] = {}
        for p in self.params:
            v = _get(d, p.key)
            if p.vector:
                v = v[p.index] if p.index is not None else v[0]
            if p.kind == "categorical":
                out[p.name] = v if v in p.choices else p.choices[0]
            else:
                v = min(max(v, p.low), p.high)
                out[p.name] = round(v) if p.kind == "int" else float(v)
        return out

    def apply(self, base: Config, values: dict[str, Any]) -> Config:
        """The base config with ``values`` set; ConfigError when the result is not a valid, feasible config."""
        d = to_dict(base)
        for p in self.params:
            v = values[p.name]
            if p.vector:
                cur = list(_get(d, p.key))
                if p.index is None:
                    cur = [v, v, v]
                else:
                    cur[p.index] = v
                v = cur
            _set(d, p.key, v)
        return parse_config(d, source=base.source)


def _get(d: dict[str, Any], key: str) -> Any:
    for k in key.split("."):
        d = d[k]
    return d


def _set(d: dict[str, Any], key: str, v: Any) -> None:
    parts = key.split(".")
    for k in parts[:-1]:
        d = d[k]
    d[parts[-1]] = v


def _schema_keys() -> dict[str, Any]:
    return {path: tp for path, tp, _f in walk(Config)}


def _base_kind(tp: Any) -> tuple[str | None, bool]:
    """(float|int|bool|None, vector) of a schema type; None for keys that cannot be searched."""
    if tp == Vec3:
        return "float", True
    if tp is float:
        return "float", False
    if tp is int:
        return "int", False
    if tp is bool:
        return "bool", False
    if isinstance(tp, types.UnionType) or typing.get_origin(tp) is typing.Union:
        inner = [a for a in typing.get_args(tp) if a is not type(None)]
        if len(inner) == 1:
            k, vec = _base_kind(inner[0])
            return (k + "?" if k else None), vec
    return None, False


def load_space(path: Path) -> Space:
    """Read and check a search-space YAML file (module doc); ConfigError lists every problem."""
    path = Path(path)
    data = read_yaml_mapping(path, "search-space file")
    problems: list[str] = []
    unknown = set(data) - {"params", "constraints"}
    for k in sorted(unknown):
        problems.append(f"{path}: {k}: unknown section (allowed: params, constraints)")
    raw = data.get("params")
    if not isinstance(raw, dict) or not raw:
        problems.append(f"{path}: params: expected a mapping of config keys to ranges")
        raise ConfigError(problems)
    keys = _schema_keys()
    params: list[Param] = []
    for key, spec in raw.items():
        where = f"{path}: params.{key}"
        if key not in keys:
            problems.append(f"{where}: not a configuration key (see `omr describe-config`)")
            continue
        kind, vector = _base_kind(keys[key])
        if kind is None:
            problems.append(f"{where}: a {keys[key]} key cannot be searched (numbers, integers, true/false only)")
            continue
        if not isinstance(spec, dict):
            problems.append(f"{where}: expected {{low: …, high: …[, log: true]}} or {{choices: [...]}}")
            continue
        extra = set(spec) - {"low", "high", "log", "choices", "per_axis"}
        if extra:
            problems.append(f"{where}: unknown field(s) {', '.join(sorted(map(str, extra)))} "
                            "(allowed: low, high, log, choices, per_axis)")
            continue
        per_axis = spec.get("per_axis", False)
        if per_axis not in (True, False) or (per_axis and not vector):
            problems.append(f"{where}: per_axis: true only for a key of 3 values")
            continue
        idx: list[int | None] = [0, 1, 2] if per_axis else [None]
        if "choices" in spec:
            ch = spec["choices"]
            if not isinstance(ch, list) or not ch or set(spec) - {"choices", "per_axis"}:
                problems.append(f"{where}: choices: expected a non-empty list (and no low/high)")
                continue
            for i in idx:
                params.append(Param(_name(key, i), key, i, "categorical", choices=tuple(ch), vector=vector))
            continue
        if kind.startswith("bool"):
            problems.append(f"{where}: a true/false key takes choices: [true, false]")
            continue
        lo, hi, log = spec.get("low"), spec.get("high"), spec.get("log", False)
        if not all(isinstance(x, (int, float)) and not isinstance(x, bool) and math.isfinite(x) for x in (lo, hi)):
            problems.append(f"{where}: low and high must be finite numbers, got low={lo!r}, high={hi!r}")
            continue
        if not lo < hi:
            problems.append(f"{where}: low must be < high, got low={lo!r}, high={hi!r}")
            continue
        if log not in (True, False) or (log and lo <= 0):
            problems.append(f"{where}: log: true needs low > 0 (got low={lo!r})")
            continue
        is_int = kind.startswith("int")
        if is_int and not (float(lo).is_integer() and float(hi).is_integer()):
            problems.append(f"{where}: an integer key needs integer low and high")
            continue
        for i in idx:
            params.append(Param(_name(key, i), key, i, "int" if is_int else "float", float(lo), float(hi),
                                bool(log), vector=vector))
    cons = dict(CONSTRAINT_DEFAULTS)
    rc = data.get("constraints", {}) or {}
    if not isinstance(rc, dict):
        problems.append(f"{path}: constraints: expected a mapping")
    else:
        for k, v in rc.items():
            if k not in CONSTRAINT_DEFAULTS:
                problems.append(f"{path}: constraints.{k}: unknown (allowed: {', '.join(CONSTRAINT_DEFAULTS)})")
            elif not (isinstance(v, (int, float)) and not isinstance(v, bool) and 0 <= v <= 1):
                problems.append(f"{path}: constraints.{k}: expected a number in [0, 1], got {v!r}")
            else:
                cons[k] = float(v)
    if problems:
        raise ConfigError(problems)
    return Space(tuple(params), cons, str(path))


def _name(key: str, i: int | None) -> str:
    return key if i is None else f"{key}[{i}]"
