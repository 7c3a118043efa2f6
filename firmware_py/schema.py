"""Declare-once configuration schema machinery (after ros2_controllers' parameter YAML).

Each configuration section is a frozen dataclass whose fields are declared with :func:`param`:
type, unit, bounds and a one-line description, all in one place. From that one declaration come

* parsing and validation of a YAML mapping (:func:`parse_section`): unknown keys, wrong types, wrong shapes
  and out-of-range values are reported with their key path (``dsc.kb1[2]: must be > 0, got -0.1``);
* the defaults;
* the configuration reference in the README (:func:`describe`).

Cross-field conditions (feasibility of CONTROL.md §3) live with the root config, not here.
"""

from __future__ import annotations

import dataclasses
import difflib
import math
import types
import typing
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any, TypeVar

#: a 3-vector (per axis or per wheel); YAML gives a list of three numbers or one number for all three.
Vec3 = tuple[float, float, float]


class ConfigError(Exception):
    """Invalid configuration: one line per problem, each naming the key path."""

    def __init__(self, problems: list[str]) -> None:
        self.problems = list(problems)
        super().__init__("\n".join(self.problems))


def param(
    default: Any = dataclasses.MISSING,
    doc: str = "",
    unit: str = "",
    *,
    gt: float | None = None,
    ge: float | None = None,
    lt: float | None = None,
    le: float | None = None,
    choices: tuple[str, ...] | None = None,
    default_factory: Callable[[], Any] | None = None,
) -> Any:
    """Declare one configuration field: default, description, unit and bounds."""
    meta = {"doc": doc, "unit": unit, "gt": gt, "ge": ge, "lt": lt, "le": le, "choices": choices}
    if default_factory is not None:
        return dataclasses.field(default_factory=default_factory, metadata=meta)
    return dataclasses.field(default=default, metadata=meta)


def section(cls: type, doc: str = "") -> Any:
    """Declare a nested section field whose default is the section's own defaults."""
    return dataclasses.field(default_factory=cls, metadata={"doc": doc or (cls.__doc__ or "").strip()})


def _is_vec3(tp: Any) -> bool:
    return tp == Vec3


def _type_name(tp: Any) -> str:
    if _is_vec3(tp):
        return "list of 3 numbers"
    if tp is float:
        return "number"
    if tp is int:
        return "integer"
    if tp is bool:
        return "true/false"
    if tp is str:
        return "string"
    origin = typing.get_origin(tp)
    if origin is tuple:
        return "list of integers" if typing.get_args(tp)[0] is int else "list of numbers"
    if isinstance(tp, types.UnionType) or origin is typing.Union:
        inner = [a for a in typing.get_args(tp) if a is not type(None)]
        return " or ".join(_type_name(a) for a in inner) + " or null"
    return getattr(tp, "__name__", str(tp))


def _is_number(v: Any) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool)


def _check_bounds(path: str, v: float, meta: dict[str, Any], problems: list[str]) -> None:
    if not math.isfinite(v):
        problems.append(f"{path}: must be a finite number, got {v!r}")
        return
    for key, ok, word in (
        ("gt", lambda b: v > b, ">"),
        ("ge", lambda b: v >= b, ">="),
        ("lt", lambda b: v < b, "<"),
        ("le", lambda b: v <= b, "<="),
    ):
        b = meta.get(key)
        if b is not None and not ok(b):
            problems.append(f"{path}: must be {word} {b:g}, got {v!r}")


def _convert(path: str, value: Any, tp: Any, meta: dict[str, Any], problems: list[str]) -> Any:
    """Convert one YAML value to the declared type, appending problems; returns None on failure."""
    if isinstance(value, int) and not isinstance(value, bool) and abs(value) > 2**53:
        problems.append(f"{path}: {str(value)[:20]}… is out of range")
        return None
    if dataclasses.is_dataclass(tp):
        return parse_section(tp, value, path, problems)
    if _is_vec3(tp):
        if _is_number(value):
            value = [value] * 3
        if not isinstance(value, list) or len(value) != 3:
            shape = f"a list of {len(value)}" if isinstance(value, list) else type(value).__name__
            problems.append(f"{path}: expected a list of 3 numbers (or one number for all three), got {shape}")
            return None
        return _convert_items(path, value, float, meta, problems)
    origin = typing.get_origin(tp)
    if origin is tuple:  # variable-length tuple[int, ...] / tuple[float, ...]
        if not isinstance(value, list):
            problems.append(f"{path}: expected a list, got {type(value).__name__}")
            return None
        return _convert_items(path, value, typing.get_args(tp)[0], meta, problems)
    if tp is float:
        if not _is_number(value):
            problems.append(f"{path}: expected a number, got {value!r}")
            return None
        _check_bounds(path, float(value), meta, problems)
        return float(value)
    if tp is int:
        if not isinstance(value, int) or isinstance(value, bool):
            problems.append(f"{path}: expected an integer, got {value!r}")
            return None
        _check_bounds(path, float(value), meta, problems)
        return value
    if tp is bool:
        if not isinstance(value, bool):
            problems.append(f"{path}: expected true or false, got {value!r}")
            return None
        return value
    if tp is str:
        if not isinstance(value, str):
            problems.append(f"{path}: expected a string, got {value!r}")
            return None
        choices = meta.get("choices")
        if choices and value not in choices:
            problems.append(f"{path}: must be one of {', '.join(choices)}; got {value!r}")
            return None
        return value
    if isinstance(tp, types.UnionType) or typing.get_origin(tp) is typing.Union:  # X | None
        if value is None:
            return None
        inner = next(a for a in typing.get_args(tp) if a is not type(None))
        return _convert(path, value, inner, meta, problems)
    raise AssertionError(f"schema type not supported: {tp!r} at {path}")


def _convert_items(path: str, items: list[Any], elem: Any, meta: dict[str, Any], problems: list[str]) -> Any:
    """Each element of a list as a scalar of type ``elem`` (same checks, indexed key paths)."""
    out = []
    for i, v in enumerate(items):
        c = _convert(f"{path}[{i}]", v, elem, meta, problems)
        if c is None:
            return None
        out.append(c)
    return tuple(out)


def read_yaml_mapping(path: Path, what: str = "config file") -> dict[str, Any]:
    """Read a YAML file whose top level is a mapping; ConfigError (naming the file, line and column) otherwise."""
    import yaml

    try:
        text = path.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as e:
        why = getattr(e, "strerror", None) or str(e)
        raise ConfigError([f"{path}: cannot read the {what} ({why})"]) from None
    try:
        data = yaml.safe_load(text)
    except yaml.YAMLError as e:
        mark = getattr(e, "problem_mark", None)
        where = f" at line {mark.line + 1}, column {mark.column + 1}" if mark is not None else ""
        problem = getattr(e, "problem", None) or str(e).splitlines()[0]
        raise ConfigError([f"{path}: malformed YAML{where}: {problem}"]) from None
    if data is None:
        data = {}
    if not isinstance(data, dict):
        raise ConfigError([f"{path}: the top level must be a mapping of sections, got {type(data).__name__}"])
    return data


T = TypeVar("T")


def parse_section(cls: type[T], data: Any, path: str, problems: list[str]) -> T | None:
    """Parse a YAML mapping into the section dataclass ``cls``; problems are appended with key paths."""
    where = path or "the top level"
    if data is None:
        data = {}
    if not isinstance(data, dict):
        problems.append(f"{where}: expected a mapping of keys, got {type(data).__name__}")
        return None
    hints = typing.get_type_hints(cls)
    fields = {f.name: f for f in dataclasses.fields(cls) if not f.metadata.get("internal")}  # type: ignore[arg-type]
    for key in data:
        if key not in fields:
            near = difflib.get_close_matches(str(key), list(fields), n=1)
            hint = f" (did you mean '{near[0]}'?)" if near else f" (allowed: {', '.join(fields)})"
            problems.append(f"{_join(path, str(key))}: unknown key{hint}")
    kwargs: dict[str, Any] = {}
    ok = True
    for name, f in fields.items():
        p = _join(path, name)
        if name in data:
            v = _convert(p, data[name], hints[name], dict(f.metadata), problems)
            if v is None and data[name] is not None:
                ok = False
                continue
            kwargs[name] = v
        elif f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING:
            problems.append(f"{p}: missing required key ({f.metadata.get('doc', '')})")
            ok = False
    if not ok:
        return None
    try:
        return cls(**kwargs)
    except (TypeError, ValueError) as e:  # a section's own __post_init__ check
        problems.append(f"{where}: {e}")
        return None


def _join(path: str, key: str) -> str:
    return f"{path}.{key}" if path else key


def walk(cls: type, path: str = "") -> Iterator[tuple[str, Any, dataclasses.Field[Any]]]:
    """Yield (key path, type, field) for every leaf parameter of a section, depth first."""
    hints = typing.get_type_hints(cls)
    for f in dataclasses.fields(cls):
        if f.metadata.get("internal"):
            continue
        p = _join(path, f.name)
        tp = hints[f.name]
        if dataclasses.is_dataclass(tp):
            yield from walk(tp, p)
        else:
            yield p, tp, f


def describe(cls: type) -> str:
    """The configuration reference as a Markdown table, generated from the declarations."""
    rows = ["| key | type | unit | default | allowed | description |", "|---|---|---|---|---|---|"]
    for p, tp, f in walk(cls):
        m = f.metadata
        if f.default is not dataclasses.MISSING:
            d = f.default
        elif f.default_factory is not dataclasses.MISSING:
            d = f.default_factory()
        else:
            d = "(required)"
        if isinstance(d, tuple):
            d = "[" + ", ".join(f"{x:g}" if isinstance(x, float) else str(x) for x in d) + "]"
        allowed = []
        for key, word in (("gt", ">"), ("ge", "≥"), ("lt", "<"), ("le", "≤")):
            if m.get(key) is not None:
                allowed.append(f"{word} {m[key]:g}")
        if m.get("choices"):
            allowed.append(" \\| ".join(m["choices"]))
        rows.append(
            f"| `{p}` | {_type_name(tp)} | {m.get('unit', '')} | {d} | {', '.join(allowed)} | {m.get('doc', '')} |"
        )
    return "\n".join(rows)


#: JSON Schema dialect of :func:`json_schema` (draft-07: what yaml-language-server and most editors support best)
JSON_SCHEMA_DIALECT = "http://json-schema.org/draft-07/schema#"


def _json_default(v: Any) -> Any:
    return [_json_default(x) for x in v] if isinstance(v, tuple) else v


def _json_bounds(meta: dict[str, Any]) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for key, word in (("gt", "exclusiveMinimum"), ("ge", "minimum"), ("lt", "exclusiveMaximum"), ("le", "maximum")):
        if meta.get(key) is not None:
            out[word] = meta[key]
    return out


def _json_type(tp: Any, meta: dict[str, Any]) -> dict[str, Any]:
    """JSON Schema of one declared leaf type, with the declaration's bounds and choices."""
    if _is_vec3(tp):
        num = {"type": "number", **_json_bounds(meta)}
        return {"anyOf": [{"type": "array", "items": num, "minItems": 3, "maxItems": 3}, num]}
    if tp is float:
        return {"type": "number", **_json_bounds(meta)}
    if tp is int:
        return {"type": "integer", **_json_bounds(meta)}
    if tp is bool:
        return {"type": "boolean"}
    if tp is str:
        return {"type": "string", **({"enum": list(meta["choices"])} if meta.get("choices") else {})}
    origin = typing.get_origin(tp)
    if origin is tuple:
        return {"type": "array", "items": _json_type(typing.get_args(tp)[0], meta)}
    if isinstance(tp, types.UnionType) or origin is typing.Union:
        inner = [a for a in typing.get_args(tp) if a is not type(None)]
        return {"anyOf": [*(_json_type(a, meta) for a in inner), {"type": "null"}]}
    raise AssertionError(f"schema type not supported in JSON Schema: {tp!r}")


def _json_section(cls: type, doc: str) -> dict[str, Any]:
    hints = typing.get_type_hints(cls)
    props: dict[str, Any] = {}
    required = []
    for f in dataclasses.fields(cls):
        m = dict(f.metadata)
        if m.get("internal"):
            continue
        tp = hints[f.name]
        if dataclasses.is_dataclass(tp):
            sub = _json_section(tp, m.get("doc", ""))  # type: ignore[arg-type]
            sub["type"] = ["object", "null"]  # an empty section (``robot:``) is YAML null: its defaults
            props[f.name] = sub
            continue
        desc = m.get("doc", "")
        if m.get("unit"):
            desc = f"{desc} [{m['unit']}]"
        prop = {"description": desc, **_json_type(tp, m)}
        if f.default is not dataclasses.MISSING:
            prop["default"] = _json_default(f.default)
        elif f.default_factory is not dataclasses.MISSING:
            prop["default"] = _json_default(f.default_factory())
        else:
            required.append(f.name)
        props[f.name] = prop
    out: dict[str, Any] = {"type": "object", "description": doc or (cls.__doc__ or "").strip(),
                           "properties": props, "additionalProperties": False}
    if required:
        out["required"] = required
    return out


def json_schema(cls: type, title: str = "") -> dict[str, Any]:
    """A JSON Schema (draft-07) of a config file, generated from the declarations: types, units (in the
    descriptions), bounds, choices (``enum``), defaults; unknown keys are errors (``additionalProperties``).

    Cross-field conditions (feasibility, CONTROL.md §3) and a section's own ``__post_init__`` checks are not
    expressible here: ``omr check-config`` remains the full validation.
    """
    return {"$schema": JSON_SCHEMA_DIALECT, "title": title or cls.__name__, **_json_section(cls, "")}
