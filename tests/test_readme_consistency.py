"""Every ``omr`` command, option, config key and file named in README.md exists as written.

Extracted from the README's code (inline spans and fenced blocks) and checked against the CLI's own parser
(tools/cli.py ``_parser``: subcommands and each one's option strings), the config schema (the
``firmware_py.config.Config`` dataclasses: ``section.key`` and ``section.sub.key``) and the repository's files
(``config/*.yaml``, modules and tests named by path). A renamed option or key, or a moved file, fails here with
the README line that names it.
"""

from __future__ import annotations

import argparse
import dataclasses
import re
import shlex
from pathlib import Path

from firmware_py.config import Config
from tools.cli import _parser as build_parser

ROOT = Path(__file__).resolve().parents[1]
README = ROOT / "README.md"


def _code() -> list[tuple[int, str]]:
    """(line number, code) of every inline code span and every line of a fenced block."""
    out: list[tuple[int, str]] = []
    fenced = False
    for n, line in enumerate(README.read_text(encoding="utf-8").splitlines(), 1):
        if line.lstrip().startswith("```"):
            fenced = not fenced
            continue
        if fenced:
            out.append((n, re.split(r"\s#\s", line, maxsplit=1)[0]))  # without the shell comment
        else:
            out += [(n, m) for m in re.findall(r"`([^`]+)`", line)]
    return out


def _subparsers(p: argparse.ArgumentParser) -> dict[str, argparse.ArgumentParser]:
    for act in p._actions:
        if isinstance(act, argparse._SubParsersAction):
            return dict(act.choices)
    return {}


def _options(p: argparse.ArgumentParser) -> set[str]:
    return {s for act in p._actions for s in act.option_strings}


def _commands() -> list[tuple[int, list[str]]]:
    """Each ``omr …`` invocation, split like a shell, cut at the first pipe/redirect/`&&`/comment."""
    found = []
    for n, line in _code():
        for code in re.split(r";|&&|\|\|", line):  # one command at a time
            for m in re.finditer(r"(?:^|[\s/$(])omr ([^`]*)", code):
                text = m.group(1).replace("…", " ")
                try:
                    words = shlex.split(text, comments=True)
                except ValueError:
                    words = text.split()
                cut = []
                for w in words:
                    if w in ("|", ">", ">>", "2>&1", "&") or w.startswith((">", "|")):
                        break
                    cut.append(w)
                if cut:
                    found.append((n, cut))
    return found


def test_every_omr_command_and_option_in_the_readme_exists() -> None:
    parser = build_parser()
    subs = _subparsers(parser)
    top = _options(parser)
    bad = []
    commands = _commands()
    for n, words in commands:
        if words[0].startswith("-"):  # omr --version, omr -v …
            opts, sub = top, None
        elif words[0] in subs:
            sub = subs[words[0]]
            opts = _options(sub) | top
        else:
            bad.append(f"README.md:{n}: `omr {words[0]}` is no subcommand ({', '.join(sorted(subs))})")
            continue
        for w in words[1:] if sub is not None else words:
            w = w.strip("[]()")  # the usage lines' [--option X]
            if w.startswith("--") and len(w) > 2:
                name = w.split("=", 1)[0]
                if name not in opts and not name.startswith("--<"):
                    bad.append(f"README.md:{n}: `omr {words[0]}` has no option {name}")
    # an option quoted alone in the prose (`--no-figures`, `--clock realtime`) is one of some subcommand's
    # (lines about other tools' options — the benchmarks, cantools, python -m can.* — are theirs)
    every = top.union(*(_options(p) for p in subs.values()))
    lines = README.read_text(encoding="utf-8").splitlines()
    for n, code in _code():
        m = re.fullmatch(r"(--[a-z][\w-]*)(?:[ =].*)?", code.strip())
        if re.search(r"tools/bench|cantools|python -m |bench_", lines[n - 1]):
            continue
        if m and m.group(1) not in every:
            bad.append(f"README.md:{n}: no omr subcommand has the option {m.group(1)}")
    assert len(commands) >= 20, commands  # the README shows the commands (a parser change must not hide them)
    assert not bad, "\n".join(bad)


def _schema() -> dict[str, object]:
    """Every dotted key of the config: section.key, section.sub.key (dataclass fields)."""
    keys: dict[str, object] = {}

    def walk(cls: type, prefix: str) -> None:
        for f in dataclasses.fields(cls):
            name = f"{prefix}{f.name}"
            keys[name] = f
            t = f.type if isinstance(f.type, type) else None
            default = f.default_factory() if f.default_factory is not dataclasses.MISSING else f.default
            if dataclasses.is_dataclass(default):
                walk(type(default), name + ".")
            elif t is not None and dataclasses.is_dataclass(t):
                walk(t, name + ".")

    walk(Config, "")
    return keys


SECTIONS = {f.name for f in dataclasses.fields(Config)}


def test_every_config_key_in_the_readme_exists() -> None:
    keys = _schema()
    lines = README.read_text(encoding="utf-8").splitlines()
    bad, seen = [], 0
    for n, code in _code():
        for m in re.finditer(r"(?<![\w./-])([a-z_]+(?:\.[A-Za-z_0-9]+)+)(?=[\s:=,)]|$)", code):
            key = m.group(1)
            if key.split(".")[0] not in SECTIONS or re.search(r"\.(py|yaml|json|csv|blf|asc|log|png|md)$", key):
                continue
            parts = key.split(".")
            if (ROOT / parts[0] / f"{parts[1]}.py").is_file():  # a module's name (hil.buses.HIL_BUSES)
                continue
            if "metrics.json" in lines[n - 1]:  # a key of metrics.json (loop.phase_us), not of the config
                continue
            seen += 1
            if key not in keys:
                bad.append(f"README.md:{n}: config key `{key}` is not in the schema")
    assert seen >= 30  # the README quotes the keys users set
    assert not bad, "\n".join(bad)


def test_every_file_the_readme_names_exists() -> None:
    bad, seen = [], 0
    pattern = r"(?<![\w/.-])((?:config|tools|tests|firmware_py|drivers|hil|docs)/[\w./-]*\w)"
    for n, code in _code():
        for m in re.finditer(pattern, code):
            path = m.group(1)
            if any(c in path for c in "*<>{}") or any(re.fullmatch(r"[A-Z_]+", Path(c).stem) for c in path.split("/")):
                continue  # a pattern or a placeholder (config/faults/NAME.yaml)
            seen += 1
            if not (ROOT / path).exists():
                bad.append(f"README.md:{n}: `{path}` does not exist")
    assert seen >= 15
    assert not bad, "\n".join(bad)
