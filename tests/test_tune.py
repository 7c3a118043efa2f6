"""``omr tune`` and ``omr robust`` (issue 7): search space, infeasible trials, SQLite resume, the best.yaml round
trip through ``omr hil``, two workers on one PostgreSQL study, Monte Carlo output.

Every run here is a 1 s scenario (the paper's, ``metrics.transient_s`` = 0.2 s) so that a trial costs ≈ 1 s.
"""

from __future__ import annotations

import glob
import json
import os
import shutil
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import pytest
import yaml

optuna = pytest.importorskip("optuna", reason="omr tune needs the tune extra: pip install '.[tune]'")

from firmware_py.config import load_config  # noqa: E402
from firmware_py.schema import ConfigError  # noqa: E402
from tools.cli import main  # noqa: E402
from tools.tune_space import load_space  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
PAPER = ROOT / "config" / "paper.yaml"

SPACE = """
params:
  dsc.k2:               {low: 0.2, high: 2.0, log: true}
  dsc.half_s_gain:      {low: 0.1, high: 0.8}
  dsc.robust.gamma_rho: {low: 0.0, high: 1.0}
  dsc.adaptation.dead_zone: {choices: [true, false]}
  estimator.accel_psd:  {low: 0.05, high: 3.0, log: true}
constraints:
  saturation_fraction: 1.0
"""


@pytest.fixture()
def short(tmp_path):
    d = yaml.safe_load(PAPER.read_text())
    d["sim"]["horizon"] = 1.0
    d["metrics"] = {"transient_s": 0.2}
    p = tmp_path / "short.yaml"
    p.write_text(yaml.safe_dump(d))
    s = tmp_path / "space.yaml"
    s.write_text(SPACE)
    return p, s


def _study(out: Path, name: str = "omr-tune"):
    return optuna.load_study(study_name=name, storage=f"sqlite:///{out / 'study.db'}")


def test_space_file_mistakes_are_named(tmp_path):
    bad = tmp_path / "bad.yaml"
    bad.write_text("params:\n  dsc.k9: {low: 1, high: 2}\n  dsc.k2: {low: 2, high: 1}\n"
                   "  dsc.eps: {low: 0, high: 1, log: true}\n  reference.kind: {low: 0, high: 1}\n")
    with pytest.raises(ConfigError) as e:
        load_space(bad)
    text = "\n".join(e.value.problems)
    assert "params.dsc.k9: not a configuration key" in text
    assert "params.dsc.k2: low must be < high" in text
    assert "params.dsc.eps: log: true needs low > 0" in text
    assert "params.reference.kind: a" in text and "cannot be searched" in text
    # the shipped space is valid and every key is searchable
    sp = load_space(ROOT / "config" / "tuning.yaml")
    assert {p.key for p in sp.params} >= {"dsc.k2", "dsc.adaptation.n_sigma", "estimator.accel_psd"}
    assert main(["tune", "--config", str(PAPER), "--space", str(bad), "--trials", "1", "--out",
                 str(tmp_path / "o")]) == 2


def test_sqlite_resume_and_best_yaml_round_trip(short, tmp_path, capsys):
    cfg, space = short
    out = tmp_path / "tune"
    args = ["tune", "--config", str(cfg), "--space", str(space), "--out", str(out), "--jobs", "1", "--batch", "3",
            "--no-progress"]
    assert main([*args, "--trials", "3"]) == 0
    st = _study(out)
    first = [(t.number, t.params, t.values) for t in st.trials]
    assert len(first) == 3 and st.trials[0].user_attrs.get("baseline")
    # the baseline is the base config's own values (clipped into the space)
    assert st.trials[0].params["dsc.k2"] == 0.5 and st.trials[0].params["dsc.adaptation.dead_zone"] is False
    # an interrupted run leaves a RUNNING trial of a process that is gone: the next run marks it FAIL and goes on
    dead = subprocess.Popen([sys.executable, "-c", "pass"])
    dead.wait()
    t = st.ask()
    t.set_user_attr("worker", f"{socket.gethostname()}:{dead.pid}")
    assert main([*args, "--trials", "6"]) == 0
    st = _study(out)
    states = [t.state for t in st.trials]
    assert states.count(optuna.trial.TrialState.FAIL) == 1
    assert sum(s == optuna.trial.TrialState.COMPLETE for s in states) == 5  # 3 + 2 more: 6 finished with the FAIL
    assert [(t.number, t.params, t.values) for t in st.trials[:3]] == first  # resumed, not restarted
    for f in ("best.yaml", "report.md", "report.json", "history.png", "pareto.png", "importances.png"):
        assert (out / f).is_file(), f
    report = json.loads((out / "report.json").read_text())
    best = report["best"]
    # best.yaml: complete, accepted by check-config, tagged, and omr hil reproduces the trial's metrics
    text = (out / "best.yaml").read_text()
    assert "# [tuned]" in text and "found by: omr tune" in text
    assert main(["check-config", str(out / "best.yaml")]) == 0
    capsys.readouterr()
    assert main(["hil", "--config", str(out / "best.yaml"), "--out", str(tmp_path / "hil"), "--no-figures"]) == 0
    m = json.loads((tmp_path / "hil" / "blf-dsc" / "metrics.json").read_text())
    for key in ("final_rms_error", "rms_error", "max_abs_torque"):
        assert m[key] == pytest.approx(best["metrics"][key], rel=1e-9, abs=1e-12), key
    assert m["effort"]["tv_rate"] == pytest.approx(best["metrics"]["effort"]["tv_rate"], rel=1e-9)


def test_infeasible_configs_and_runs_are_reported_as_such(short, tmp_path):
    cfg, _ = short
    space = tmp_path / "space2.yaml"
    # λ1 below the gain condition (λ1 ≥ 2 for λ2 = 1.5, C = 0.5) → infeasible config, pruned, never run;
    # safety.x2_margin = 0.4: |x2(0)| = 0.15 m/s ≥ 0.4 · kc2 = 0.12 → a safety stop at once, infeasible by its
    # constraint
    space.write_text("params:\n  dsc.differentiator.lambda1: {low: 1.0, high: 3.0}\n"
                     "  safety.x2_margin: {choices: [0.4, 0.98]}\n")
    out = tmp_path / "tune"
    assert main(["tune", "--config", str(cfg), "--space", str(space), "--out", str(out), "--jobs", "1",
                 "--trials", "12", "--batch", "12", "--sampler", "random", "--no-progress"]) in (0, 1)
    st = _study(out)
    pruned = [t for t in st.trials if t.state == optuna.trial.TrialState.PRUNED]
    assert pruned and all("lambda1" in t.user_attrs["infeasible"] for t in pruned)
    assert all(t.params["dsc.differentiator.lambda1"] < 2.0 for t in pruned)
    done = [t for t in st.trials if t.state == optuna.trial.TrialState.COMPLETE]
    stopped = [t for t in done if t.params["safety.x2_margin"] == 0.4]
    assert stopped, "the random sampler drew no x2_margin = 0.4 trial"
    for t in stopped:
        assert t.system_attrs["constraints:stop"] > 0 and t.user_attrs["figures"][0]["stop_reason"] == "state_limit"
    assert all(t.system_attrs["constraints:stop"] == 0 for t in done if t not in stopped)
    front = {t["trial"] for t in json.loads((out / "report.json").read_text())["pareto_front"]}
    assert not front & {t.number for t in stopped}  # no infeasible trial on the reported front


def test_robust_tuning_optimises_a_quantile_over_sampled_plants(short, tmp_path):
    """--robust 3: every trial runs the same 3 sampled plants; its objectives are their 0.9-quantile."""
    cfg, space = short
    out = tmp_path / "tune"
    assert main(["tune", "--config", str(cfg), "--space", str(space), "--out", str(out), "--jobs", "1", "--trials",
                 "2", "--robust", "3", "--batch", "2", "--no-progress"]) == 0
    st = _study(out)
    assert st.user_attrs["problem"]["robust"] == 3 and st.user_attrs["problem"]["quantile"] == 0.9
    frictions = []
    for t in st.trials:
        figs = t.user_attrs["figures"]
        assert len(figs) == 3
        errs = sorted(f["tracking_error"] for f in figs)
        # linear interpolation at 0.9 between the 2nd and 3rd of three sorted values: e1 + 0.8 (e2 − e1)
        assert t.values[0] == pytest.approx(errs[1] + 0.8 * (errs[2] - errs[1]), rel=1e-12)
        frictions.append(tuple(round(f["tracking_error"], 12) for f in figs))
    assert len(set(frictions[0])) == 3  # three different plants


def _pg_bin() -> Path | None:
    found = sorted(glob.glob("/usr/lib/postgresql/*/bin/initdb"))
    if found:
        return Path(found[-1]).parent
    w = shutil.which("initdb")
    return Path(w).resolve().parent if w and Path(w).resolve().is_file() else None


@pytest.fixture()
def postgres(tmp_path):
    """A throwaway PostgreSQL cluster on a Unix socket in tmp_path (no TCP), stopped at the end."""
    pytest.importorskip("psycopg2", reason="the PostgreSQL driver (psycopg2, in the tune extra) is not installed")
    bindir = _pg_bin()
    if bindir is None:
        pytest.skip("PostgreSQL is not installed (Debian: apt-get install postgresql; .ci/run installs it)")
    run_as: list[str] = []
    # a short path of its own (a Unix socket path has ≈ 107 bytes; pytest's tmp folders are private to root)
    root = Path(tempfile.mkdtemp(prefix="omr-pg-"))
    os.chmod(root, 0o755)
    if os.geteuid() == 0:  # initdb refuses root: run the cluster as the package's postgres user
        try:
            import pwd

            pw = pwd.getpwnam("postgres")
        except KeyError:
            shutil.rmtree(root)
            pytest.skip("running as root and there is no 'postgres' user to own the cluster")
        shutil.chown(root, pw.pw_uid, pw.pw_gid)
        run_as = ["runuser", "-u", "postgres", "--"]
    data, sock = root / "data", root
    port = 20000 + os.getpid() % 20000
    r = subprocess.run([*run_as, str(bindir / "initdb"), "-D", str(data), "-A", "trust", "-U", "omr"],
                       capture_output=True, text=True)
    if r.returncode != 0:
        shutil.rmtree(root, ignore_errors=True)
        pytest.skip(f"initdb failed: {r.stderr.strip()[-300:]}")
    r = subprocess.run([*run_as, str(bindir / "pg_ctl"), "-D", str(data), "-w", "-t", "60", "-l", str(root / "log"),
                        "-o", f"-c listen_addresses='' -k {sock} -p {port}", "start"], capture_output=True, text=True)
    if r.returncode != 0:
        shutil.rmtree(root, ignore_errors=True)
        pytest.skip(f"pg_ctl start failed: {r.stderr.strip()[-300:]}")
    try:
        subprocess.run([*run_as, str(bindir / "createdb"), "-h", str(sock), "-p", str(port), "-U", "omr", "omr"],
                       check=True, capture_output=True)
        yield f"postgresql+psycopg2://omr@/omr?host={sock}&port={port}"
    finally:
        subprocess.run([*run_as, str(bindir / "pg_ctl"), "-D", str(data), "-m", "fast", "-w", "stop"],
                       capture_output=True)
        shutil.rmtree(root, ignore_errors=True)


def test_two_workers_share_one_postgresql_study(short, tmp_path, postgres):
    cfg, space = short
    cmd = [sys.executable, "-m", "firmware_py", "tune", "--config", str(cfg), "--space", str(space),
           "--storage", postgres, "--study", "shared", "--trials", "8", "--jobs", "1", "--batch", "2",
           "--no-progress"]
    procs = [subprocess.Popen([*cmd, "--out", str(tmp_path / f"w{i}")], stdout=subprocess.PIPE,
                              stderr=subprocess.PIPE, text=True) for i in range(2)]
    outs = [p.communicate(timeout=600) for p in procs]
    for p, (_o, e) in zip(procs, outs):
        assert p.returncode == 0, e[-2000:]
    st = optuna.load_study(study_name="shared", storage=postgres)
    done = [t for t in st.trials if t.state == optuna.trial.TrialState.COMPLETE]
    workers = {t.user_attrs["worker"] for t in st.trials}
    assert len(workers) == 2, workers  # both processes added trials to the one study
    assert 8 <= len(done) <= 8 + 2 * 2  # the study's total (each worker may finish the round it asked for)
    assert sum(bool(t.user_attrs.get("baseline")) for t in st.trials) >= 1


def test_robust_writes_samples_share_and_percentiles(short, tmp_path, capsys):
    cfg, _ = short
    out = tmp_path / "robust"
    assert main(["robust", "--config", str(cfg), "--samples", "6", "--seed", "3", "--jobs", "1", "--out",
                 str(out)]) == 0
    r = json.loads((out / "robust.json").read_text())
    assert r["samples"] == 6 and len(r["per_sample"]) == 6
    assert 0.0 <= r["share_within_constraints"] <= 1.0
    p = r["percentiles"]["tracking_error_mm"]
    assert p["p5"] <= p["p50"] <= p["p95"] <= p["p100"]
    # the draws differ from sample to sample and stay feasible (initial state inside the barriers)
    frictions = {s["draw"]["plant"]["c"] for s in r["per_sample"]}
    assert len(frictions) == 6 and all(0.005 <= c <= 0.02 for c in frictions)
    base = load_config(cfg)
    for s in r["per_sample"]:
        x1 = s["draw"]["initial"]["x1"]
        assert all(abs(a - b) <= 0.05 + 1e-12 for a, b in zip(x1, base.initial.x1))
    assert (out / "robust.png").is_file()
    assert "within all constraints" in capsys.readouterr().out
    time.sleep(0)


def test_storage_retries_the_table_creation_race_of_workers_started_together(monkeypatch):
    """Two workers on an empty PostgreSQL race to CREATE Optuna's tables; the loser's IntegrityError
    ('duplicate key value violates unique constraint "pg_type_typname_nsp_index"', seen in this suite) is
    retried, other errors are reported at once (exit-2 TuneError naming the URL)."""
    from tools import tune

    class IntegrityError(Exception):
        pass

    calls = []

    class FakeStorages:
        @staticmethod
        def RDBStorage(url, engine_kwargs):
            calls.append(url)
            if len(calls) < 3:
                raise IntegrityError('duplicate key value violates unique constraint "pg_type_typname_nsp_index"')
            return "storage"

    class FakeOptuna:
        storages = FakeStorages

    monkeypatch.setattr("time.sleep", lambda s: None)
    assert tune._storage(FakeOptuna, "postgresql://x") == "storage"
    assert len(calls) == 3

    class BadURL:
        class storages:  # noqa: N801
            @staticmethod
            def RDBStorage(url, engine_kwargs):
                raise ValueError("Could not parse SQLAlchemy URL")

    with pytest.raises(tune.TuneError, match="cannot open the study storage: ValueError"):
        tune._storage(BadURL, "nonsense")
