"""The install is what the README says: the wheel carries its configs, the robot path stays lean.

* every package of the tree is listed in pyproject.toml (an unlisted one would be missing from the wheel);
* a non-editable ``pip install`` of the wheel into a fresh venv, then ``omr sim`` with no arguments, works
  (slow: it builds the wheel, which needs setuptools ≥ 77 from PyPI or pip's cache);
* nothing on the robot path (firmware_py/, drivers/) imports matplotlib, and importing drivers changes no
  logger: logging is configured by ``omr``'s main() only.
"""

from __future__ import annotations

import json
import os
import pkgutil
import shutil
import subprocess
import sys
import venv
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]

try:
    import tomllib
except ModuleNotFoundError:  # Python 3.10
    tomllib = None  # type: ignore[assignment]


def _pyproject() -> dict:
    if tomllib is None:
        pytest.skip("tomllib needs Python ≥ 3.11")
    return tomllib.loads((ROOT / "pyproject.toml").read_text())


def test_every_package_of_the_tree_is_listed_in_pyproject() -> None:
    st = _pyproject()["tool"]["setuptools"]
    listed = set(st["packages"])
    mapped = st["package-dir"]
    assert mapped == {"firmware_py.configs": "config"}
    found = set()
    for top in ("drivers", "firmware_py", "hil", "tools"):
        for init in (ROOT / top).rglob("__init__.py"):
            rel = init.parent.relative_to(ROOT)
            if "__pycache__" not in rel.parts:
                found.add(".".join(rel.parts))
    # config/ and its sub-folders ship as firmware_py.configs[.sub] (YAML only, no __init__.py)
    for d in [ROOT / "config", *(p for p in (ROOT / "config").rglob("*") if p.is_dir())]:
        if any(d.glob("*.yaml")):
            found.add(".".join(("firmware_py", "configs", *d.relative_to(ROOT / "config").parts)))
    assert listed == found


def test_version_comes_from_the_distribution() -> None:
    want = _pyproject()["project"]["version"]
    r = subprocess.run([sys.executable, "-m", "firmware_py", "--version"], capture_output=True, text=True,
                       timeout=60)
    assert r.returncode == 0, r.stderr
    assert r.stdout.strip() == f"omr (omni-dsc) {want}"


def _robot_modules() -> list[str]:
    names = []
    for top in ("firmware_py", "drivers"):
        pkg = __import__(top)
        names.append(top)
        names += [m.name for m in pkgutil.walk_packages(pkg.__path__, prefix=f"{top}.")
                  if not m.name.startswith("firmware_py.configs")]
    # `python -m firmware_py` is the omr command line (tools/), not robot code
    return sorted(n for n in names if n != "firmware_py.__main__")


def test_the_robot_path_imports_no_plotting_library() -> None:
    """filterpy declares matplotlib as a requirement but imports it only inside its plotting helpers."""
    mods = _robot_modules()
    assert {"firmware_py.estimator", "firmware_py.loop", "drivers.bus", "drivers.odrive"} <= set(mods)
    code = (
        "import importlib, json, sys\n"
        f"for m in {mods!r}: importlib.import_module(m)\n"
        "print(json.dumps(sorted(k for k in sys.modules if k.split('.')[0] in ('matplotlib', 'pylab'))))\n"
    )
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120, cwd=ROOT)
    assert r.returncode == 0, r.stderr
    assert json.loads(r.stdout) == []


def test_importing_the_drivers_configures_no_logging() -> None:
    code = (
        "import logging, drivers, drivers.bus\n"
        "print(logging.getLogger('can.interfaces.socketcand.socketcand').level, len(logging.getLogger().handlers))\n"
    )
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60, cwd=ROOT)
    assert r.returncode == 0, r.stderr
    assert r.stdout.split() == ["0", "0"]  # NOTSET, no root handler: the library leaves logging alone


def test_main_configures_logging() -> None:
    import logging

    from tools.cli import setup_logging

    try:
        setup_logging(0)
        assert logging.getLogger().level == logging.WARNING
        assert logging.getLogger("can.interfaces.socketcand.socketcand").level == logging.ERROR
        setup_logging(2)
        assert logging.getLogger().level == logging.DEBUG
    finally:
        logging.getLogger("can.interfaces.socketcand.socketcand").setLevel(logging.NOTSET)
        logging.basicConfig(force=True, level=logging.WARNING)


@pytest.mark.slow
@pytest.mark.skipif(os.environ.get("OMNI_DSC_SKIP_INSTALL_TEST") == "1", reason="OMNI_DSC_SKIP_INSTALL_TEST=1")
def test_non_editable_install_runs_omr_sim_without_arguments(tmp_path: Path) -> None:
    """Build the wheel, install it (not editable) into a fresh venv, run ``omr sim`` from an empty folder.

    The venv gets the dependencies (numpy, python-can, …) from this interpreter's site-packages through a .pth
    line placed after its own site-packages, so nothing is downloaded but the build backend; this checkout is
    not on its path (the editable install's finder is only activated by a .pth in a site dir, not here).
    """
    # build from a copy of the tracked sources: setuptools builds in the source folder and reuses a stale
    # build/lib, which could ship modules that no longer exist (or hide missing ones)
    tracked = subprocess.run(["git", "ls-files", "-z"], capture_output=True, cwd=ROOT)
    if tracked.returncode != 0:
        pytest.skip("not a git checkout: cannot tell the tracked sources")
    src = tmp_path / "src"
    for rel in filter(None, tracked.stdout.decode().split("\0")):
        if (ROOT / rel).is_file():
            (src / rel).parent.mkdir(parents=True, exist_ok=True)
            shutil.copy2(ROOT / rel, src / rel)
    wheels = tmp_path / "wheels"
    r = subprocess.run([sys.executable, "-m", "pip", "wheel", "--no-deps", "-q", "-w", str(wheels), str(src)],
                       capture_output=True, text=True, timeout=300, cwd=tmp_path)
    assert r.returncode == 0, r.stdout + r.stderr
    (wheel,) = wheels.glob("omni_dsc-*.whl")
    env_dir = tmp_path / "venv"
    venv.create(env_dir, with_pip=True)
    py = env_dir / "bin" / "python"
    r = subprocess.run([str(py), "-m", "pip", "install", "--no-deps", "--no-index", "-q", str(wheel)],
                       capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stdout + r.stderr
    site = subprocess.run([str(py), "-c", "import sysconfig; print(sysconfig.get_path('purelib'))"],
                          capture_output=True, text=True, check=True).stdout.strip()
    import sysconfig

    (Path(site) / "zz_omni_dsc_test_deps.pth").write_text(sysconfig.get_path("purelib") + "\n")
    run_dir = tmp_path / "elsewhere"
    run_dir.mkdir()
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "VIRTUAL_ENV")}
    where = subprocess.run([str(py), "-c", "import firmware_py.config as c; print(c.__file__); "
                            "print(c.default_config_path())"], capture_output=True, text=True, cwd=run_dir, env=env)
    assert where.returncode == 0, where.stderr
    mod_file, cfg_file = where.stdout.split()
    assert Path(mod_file).is_relative_to(env_dir) and Path(cfg_file).is_relative_to(env_dir), where.stdout
    r = subprocess.run([str(env_dir / "bin" / "omr"), "sim"], capture_output=True, text=True, cwd=run_dir, env=env,
                       timeout=600)
    assert r.returncode == 0, r.stdout + r.stderr
    for name in ("blf-dsc", "quadratic-dsc", "pd"):
        m = json.loads((run_dir / "out" / "sim" / name / "metrics.json").read_text())
        assert m["controller"] == name and m["duration_s"] == pytest.approx(50.0, abs=0.01)
    assert (run_dir / "out" / "sim" / "compare_xy.png").is_file()
    v = subprocess.run([str(env_dir / "bin" / "omr"), "--version"], capture_output=True, text=True, env=env)
    assert v.stdout.strip() == f"omr (omni-dsc) {_pyproject()['project']['version']}"
