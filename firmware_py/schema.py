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
import re
import types
import typing
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any, TypeVar

#: a 3-vector (per axis or per wheel); YAML gives a list of three numbers or one number for all three.
Vec3 = tuple[float, float, float]


class ConfigError(Exception):
    """Invalid configuration: one line per problem, each naming the key path.

    ``kind`` says what was invalid (``configuration``, ``fault file``…) and ``source`` which file, so that the
    command line heads the problems with the right name.
    """

    def __init__(self, problems: list[str], kind: str = "configuration", source: str | None = None) -> None:
        self.problems = list(problems)
        self.kind = kind
        self.source = source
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


def _check_bounds(path: str, v: float, meta: dict[str, Any], problems: list[str], given: Any = None) -> None:
    """Append a problem per bound ``v`` breaks; ``given`` is the value as written (an integer stays one)."""
    shown = v if given is None else given
    if not math.isfinite(v):
        problems.append(f"{path}: must be a finite number, got {shown!r}")
        return
    for key, ok, word in (
        ("gt", lambda b: v > b, ">"),
        ("ge", lambda b: v >= b, ">="),
        ("lt", lambda b: v < b, "<"),
        ("le", lambda b: v <= b, "<="),
    ):
        b = meta.get(key)
        if b is not None and not ok(b):
            problems.append(f"{path}: must be {word} {b:g}, got {shown!r}")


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
            problems.append(f"{path}: expected a number, got {value!r}{_number_hint(value)}")
            return None
        _check_bounds(path, float(value), meta, problems, value)
        return float(value)
    if tp is int:
        if not isinstance(value, int) or isinstance(value, bool):
            problems.append(f"{path}: expected an integer, got {value!r}{_number_hint(value)}")
            return None
        _check_bounds(path, float(value), meta, problems, value)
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


#: YAML 1.1 (PyYAML) floats need a dot and a signed exponent: ``1e-3`` and ``1.0e3`` are strings there
_EXPONENT_FORM = re.compile(r"([-+]?)(\d*)(?:\.(\d*))?[eE]([-+]?)(\d+)")


def _number_hint(value: Any) -> str:
    """A hint for a string that was meant as a number (YAML 1.1 reads ``1e-3`` as a string)."""
    if not isinstance(value, str):
        return ""
    text = value.strip()
    m = _EXPONENT_FORM.fullmatch(text)
    if m and (m.group(2) or m.group(3)):
        sign, whole, frac, esign, exp = m.groups()
        return (f" (YAML 1.1 reads {text} as a string: write {sign}{whole or '0'}.{frac or '0'}e{esign or '+'}{exp})")
    try:
        float(text)
    except ValueError:
        return ""
    return " (a string, not a number: write the number without quotes)"


def _convert_items(path: str, items: list[Any], elem: Any, meta: dict[str, Any], problems: list[str]) -> Any:
    """Each element of a list as a scalar of type ``elem`` (same checks, indexed key paths)."""
    out = []
    for i, v in enumerate(items):
        c = _convert(f"{path}[{i}]", v, elem, meta, problems)
        if c is None:
            return None
        out.append(c)
    return tuple(out)


#: Limits of the one YAML reader (configs and fault files are a few KiB; config/paper.yaml is 3 KiB): a larger
#: file, deeper nesting or more alias expansion is not a configuration but a mistake or an attack (an alias
#: "billion laughs" bomb expands 9 aliases of 9 into 9⁹ nodes; 10⁵ nested brackets overflow the parser's stack).
MAX_YAML_BYTES = 1 << 20
#: deepest nesting of mappings and sequences (a config is 3 levels deep)
MAX_YAML_DEPTH = 32
#: aliases (``*name``) in one file
MAX_YAML_ALIASES = 256
#: nodes after expanding every alias (a full config has about 300)
MAX_YAML_NODES = 100_000


def yaml_loader() -> type:
    """libyaml's C safe loader where PyYAML was built with it (≈ 10× faster), else the pure-Python one."""
    import yaml

    return getattr(yaml, "CSafeLoader", yaml.SafeLoader)  # type: ignore[no-any-return]


def read_yaml_mapping(path: Path, what: str = "config file") -> dict[str, Any]:
    """Read a YAML file whose top level is a mapping; ConfigError (naming the file, line and column) otherwise.

    The one reader of configs and fault files. Beyond YAML syntax it rejects: a file over
    :data:`MAX_YAML_BYTES`, nesting deeper than :data:`MAX_YAML_DEPTH`, more than :data:`MAX_YAML_ALIASES`
    aliases or :data:`MAX_YAML_NODES` nodes once they are expanded, recursive aliases, a key given twice in
    one mapping (PyYAML would keep the last without a word), and an empty file (it would silently mean every
    default; write ``{}`` to mean that).
    """
    import yaml

    path = Path(path)

    kind = "configuration" if what == "config file" else what

    def error(problem: str) -> ConfigError:
        return ConfigError([f"{path}: {problem}"], kind=kind, source=str(path))

    try:
        with path.open("rb") as fh:
            raw = fh.read(MAX_YAML_BYTES + 1)
    except OSError as e:
        raise error(f"cannot read the {what} ({e.strerror or e})") from None
    if len(raw) > MAX_YAML_BYTES:
        raise error(f"the {what} is larger than {MAX_YAML_BYTES // 1024} KiB (firmware_py.schema.MAX_YAML_BYTES); "
                    "is it the right file?")
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError as e:
        raise error(f"cannot read the {what} (not UTF-8 text: {e.reason} at byte {e.start})") from None
    loader_cls = yaml_loader()
    try:
        _scan_events(text, loader_cls)
        loader = loader_cls(text)
        try:
            node = loader.get_single_node()
            if node is not None:
                _check_nodes(node)
                data = loader.construct_document(node)
        finally:
            loader.dispose()
    except _YAMLLimitError as e:
        raise error(str(e)) from None
    except yaml.YAMLError as e:
        mark = getattr(e, "problem_mark", None)
        where = f" at line {mark.line + 1}, column {mark.column + 1}" if mark is not None else ""
        problem = getattr(e, "problem", None) or str(e).splitlines()[0]
        raise error(f"malformed YAML{where}: {problem}") from None
    except (ValueError, OverflowError, RecursionError) as e:  # e.g. an integer of more than 4300 digits
        raise error(f"malformed YAML: {str(e).splitlines()[0] if str(e) else type(e).__name__}") from None
    if node is None or data is None:
        raise error(f"the {what} is empty: it would silently mean every default; write the keys to set, "
                    "or `{}` if every default is meant")
    if not isinstance(data, dict):
        raise error(f"the top level must be a mapping of sections, got {type(data).__name__}")
    return data


class _YAMLLimitError(Exception):
    """A YAML file over one of the reader's limits (the message says which, and where)."""


def _scan_events(text: str, loader_cls: type) -> None:
    """Depth and alias limits from the parser's events, before any node is composed (the composer recurses)."""
    import yaml

    depth = 0
    aliases = 0
    for ev in yaml.parse(text, Loader=loader_cls):
        if isinstance(ev, (yaml.MappingStartEvent, yaml.SequenceStartEvent)):
            depth += 1
            if depth > MAX_YAML_DEPTH:
                line = ev.start_mark.line + 1 if ev.start_mark is not None else "?"
                raise _YAMLLimitError(f"nesting deeper than {MAX_YAML_DEPTH} levels at line {line} "
                                 "(firmware_py.schema.MAX_YAML_DEPTH)")
        elif isinstance(ev, (yaml.MappingEndEvent, yaml.SequenceEndEvent)):
            depth -= 1
        elif isinstance(ev, yaml.AliasEvent):
            aliases += 1
            if aliases > MAX_YAML_ALIASES:
                line = ev.start_mark.line + 1 if ev.start_mark is not None else "?"
                raise _YAMLLimitError(f"more than {MAX_YAML_ALIASES} aliases (line {line}; "
                                 "firmware_py.schema.MAX_YAML_ALIASES)")


def _check_nodes(root: Any) -> None:
    """Expanded node count (aliases counted as often as they are used), recursive aliases, duplicated keys."""
    import yaml

    size: dict[int, int] = {}  # id(node) -> nodes under it, aliases expanded (memoised: a DAG is linear)
    on_path: set[int] = set()

    def visit(node: Any, where: str) -> int:
        key = id(node)
        if key in size:
            return size[key]
        if key in on_path:
            line = node.start_mark.line + 1 if node.start_mark is not None else "?"
            raise _YAMLLimitError(f"{where or 'the top level'}: a recursive alias (an anchor used inside itself, "
                             f"line {line})")
        on_path.add(key)
        n = 1
        if isinstance(node, yaml.MappingNode):
            seen: dict[tuple[str, str], Any] = {}
            for k, v in node.value:
                if isinstance(k, yaml.ScalarNode) and k.tag != "tag:yaml.org,2002:merge":
                    ident = (k.tag, k.value)
                    if ident in seen:
                        first = seen[ident].start_mark
                        raise _YAMLLimitError(
                            f"{_join(where, k.value)}: key given twice (line {first.line + 1} and line "
                            f"{k.start_mark.line + 1}); remove one (YAML would silently keep the last)")
                    seen[ident] = k
                n += visit(k, where) + visit(v, _join(where, str(k.value)) if isinstance(k, yaml.ScalarNode)
                                          else where)
        elif isinstance(node, yaml.SequenceNode):
            for i, v in enumerate(node.value):
                n += visit(v, f"{where}[{i}]")
        if n > MAX_YAML_NODES:
            raise _YAMLLimitError(f"{where or 'the top level'}: more than {MAX_YAML_NODES} nodes once aliases are "
                             "expanded (firmware_py.schema.MAX_YAML_NODES)")
        on_path.discard(key)
        size[key] = n
        return n

    visit(root, "")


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
        msg = str(e)
        problems.append(msg if path and msg.startswith(f"{path}.") else f"{where}: {msg}")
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
