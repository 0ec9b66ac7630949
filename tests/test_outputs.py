"""No surprise on disk: default output names that never collide, a warning before a large log, its size at the end.

In-process (Typer's CliRunner, the working directory moved to a temporary folder): nothing here needs a process.
"""

from __future__ import annotations

import os
from pathlib import Path

import pytest
from typer.testing import CliRunner

from robustrack.cli.app import app
from robustrack.config.scenario import Scenario, load_scenario
from robustrack.io import outnames
from robustrack.sim import runner
from robustrack.studies import reproduce

pytestmark = pytest.mark.component

ROOT = Path(__file__).resolve().parents[1]
cli = CliRunner()


# --- default names ------------------------------------------------------------------------------------------------


def test_default_names_follow_the_stated_rule() -> None:
    assert outnames.log_path(None) == Path("results/paper.h5")
    assert outnames.log_path(Path("configs/three_link.yaml")) == Path("results/three_link.h5")
    assert outnames.log_path(ROOT / "configs" / "robustness" / "both_sensors.yaml") == Path(
        "results/robustness/both_sensors.h5"
    )
    # A replayed study logs beside its worst.yaml, not to results/worst.h5.
    worst = Path("results/both_sensors_worst_case/worst.yaml")
    assert outnames.log_path(worst) == Path("results/both_sensors_worst_case/worst.h5")
    assert outnames.log_path(Path("/tmp/p7.yaml")) == Path("/tmp/p7.h5")
    # The paper's gain keeps its names (README, reproduce); a scenario's gain is named after it.
    assert outnames.gain_path(None) == Path("results/gain.yaml")
    assert outnames.gain_path(None, "paper") == Path("results/paper_gain.yaml")
    assert outnames.gain_path(None, "other/K.yaml") == Path("results/K_check.yaml")
    assert outnames.gain_path(Path("configs/three_link.yaml")) == Path("results/three_link_gain.yaml")
    assert outnames.gain_path(Path("configs/three_link.yaml"), "paper") == Path("results/three_link_paper_gain.yaml")
    assert outnames.gain_path(Path("mine/s.yaml"), "K.yaml") == Path("mine/s_K_check.yaml")


def test_no_two_shipped_scenarios_share_a_default_output() -> None:
    """Every file under configs/ against every other and against the paper's defaults: all names distinct."""
    files = sorted((ROOT / "configs").rglob("*.yaml"))
    assert len(files) >= 10
    logs = [outnames.log_path(f) for f in files] + [outnames.log_path(None)]
    gains = [outnames.gain_path(f, c) for f in files for c in (None, "paper", "K.yaml")]
    gains += [outnames.gain_path(None, c) for c in (None, "paper", "K.yaml")]
    assert len(set(logs)) == len(logs)
    assert len(set(gains)) == len(gains)
    assert not set(logs) & set(gains)


def test_synth_gain_of_a_scenario_leaves_the_papers_gain_alone(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.chdir(tmp_path)
    (tmp_path / "configs").mkdir()
    (tmp_path / "configs" / "narrow.yaml").write_text("prior: {L1: {offset_pct: -5, std: 0.02}}\n")
    res = cli.invoke(app, ["synth-gain", "--samples", "500"])
    assert res.exit_code == 0, res.output
    paper = (tmp_path / "results" / "gain.yaml").read_bytes()
    res = cli.invoke(app, ["synth-gain", "configs/narrow.yaml", "--samples", "500"])
    assert res.exit_code == 0, res.output
    assert (tmp_path / "results" / "gain.yaml").read_bytes() == paper
    assert (tmp_path / "results" / "narrow_gain.yaml").is_file()
    assert (tmp_path / "results" / "narrow_gain.poles.h5").is_file()
    assert "gain file results/narrow_gain.yaml" in res.output


def test_run_logs_beside_a_scenario_outside_configs(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """A replay of a study (its worst.yaml) logs into the study's folder; the final line gives the size written."""
    study = tmp_path / "results" / "s_worst_case"
    study.mkdir(parents=True)
    (study / "worst.yaml").write_text("mode: perfect\nsimulation: {duration_s: 0.05}\n")
    monkeypatch.chdir(tmp_path)
    res = cli.invoke(app, ["run", "results/s_worst_case/worst.yaml", "--backend", "numpy"])
    assert res.exit_code == 0, res.output
    log = study / "worst.h5"
    assert log.is_file() and not (tmp_path / "results" / "worst.h5").exists()
    flat = " ".join(res.output.split())  # the console may wrap a long line
    assert flat.endswith(f"log: results/s_worst_case/worst.h5 ({runner.fmt_bytes(log.stat().st_size)})"), res.output


# --- a large log ----------------------------------------------------------------------------------------------------


def test_fmt_bytes() -> None:
    assert runner.fmt_bytes(2.15e9) == "2.1 GB"
    assert runner.fmt_bytes(461e6) == "461 MB"
    assert runner.fmt_bytes(35_400) == "35 kB"
    assert runner.fmt_bytes(12) == "12 B"


def test_large_log_warning_gives_the_size_and_a_stride_that_fits() -> None:
    """The README's 1000 trials x 100 s at stride 1: about 2.3 GB predicted (2.15 GB measured); stride 5 fits."""
    sc = Scenario().with_overrides(simulation={"trials": 1000, "duration_s": 100.0})
    est = runner.log_size_estimate_bytes(sc)
    assert est == 10001 * (1000 * (10 + 2 * 9 + 8) + 6) * 8 + 10001 * 8  # the closed form of the estimate
    text = runner.large_log_warning(sc, Path("results/both_sensors.h5"))
    assert text is not None and text.startswith("warning: the log results/both_sensors.h5 will take about 2.3 GB")
    assert "1000 trials x 10001 records at stride 1" in text
    assert "--log-every 5 makes it about 461 MB" in text and "--no-log" in text and "log_float32" in text
    # Stride 2 would still be over 1 GB: 5 is the smallest of 2, 5, 10, ... under it.
    two = runner.log_size_estimate_bytes(sc.with_overrides(simulation={"log_every": 2})) * runner.TYPICAL_COMPRESSION
    assert two > runner.LARGE_LOG_BYTES
    assert runner.large_log_warning(sc.with_overrides(simulation={"log_every": 5}), Path("x.h5")) is None
    assert runner.large_log_warning(sc, None) is None  # --no-log
    float32 = sc.with_overrides(simulation={"log_float32": True})
    assert "log_float32" not in (runner.large_log_warning(float32, Path("x.h5")) or "log_float32")
    assert runner.large_log_warning(sc, Path("x.h5"), limit=3e9) is None


def test_run_warns_before_simulating_and_not_with_no_log(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(runner, "LARGE_LOG_BYTES", 1e4)
    steps: list[int] = []
    real_run = runner.simulate.run_system

    def spy(*a: object, **k: object) -> object:
        steps.append(len(steps))
        return real_run(*a, **k)

    monkeypatch.setattr(runner.simulate, "run_system", spy)
    out = tmp_path / "big.h5"
    args = ["run", "--duration", "0.2", "--trials", "3", "--backend", "numpy"]
    res = cli.invoke(app, [*args, "--out", str(out)])
    assert res.exit_code == 0, res.output
    lines = res.output.splitlines()
    warn = [i for i, x in enumerate(lines) if x.startswith("warning: the log ")]
    assert len(warn) == 1 and "--log-every 2 makes it about" in lines[warn[0]], res.output
    flat = " ".join(res.output.split())  # the console may wrap a long line
    assert flat.endswith(f"log: {out} ({runner.fmt_bytes(out.stat().st_size)})"), res.output
    assert steps == [0]
    res = cli.invoke(app, [*args, "--no-log"])
    assert res.exit_code == 0 and "warning:" not in res.output


def test_predicted_size_is_within_a_fifth_of_the_written_one(tmp_path: Path) -> None:
    """TYPICAL_COMPRESSION against a real log of each model (the paper's arm and the 3-link arm)."""
    for name in ("both_sensors", "three_link"):  # 20 trials x 10 s: 5.8 and 7.4 MB, so the header does not count
        sc = load_scenario(ROOT / "configs" / f"{name}.yaml").with_overrides(
            simulation={"trials": 20, "duration_s": 10.0}
        )
        out = tmp_path / f"{name}.h5"
        runner.execute(sc, out, backend="numpy", workers=1)
        predicted = runner.log_size_estimate_bytes(sc) * runner.TYPICAL_COMPRESSION
        assert 0.8 < predicted / os.path.getsize(out) < 1.2, (name, predicted, os.path.getsize(out))


# --- reproduce --------------------------------------------------------------------------------------------------


def test_reproduce_refuses_to_replace_an_earlier_reproduction(tmp_path: Path) -> None:
    """One line, exit 2, before any work, and the earlier files untouched; --force lets the check pass."""
    out = tmp_path / "r"
    perfect = str(ROOT / "configs" / "perfect.yaml")
    res = cli.invoke(app, ["run", perfect, "--duration", "0.05", "--out", str(out / "perfect.h5")])
    assert res.exit_code == 0, res.output
    before = (out / "perfect.h5").read_bytes()
    configs = str(ROOT / "configs")
    res = cli.invoke(app, ["reproduce", "--out", str(out), "--trials", "1", "--duration", "0.05", "--configs", configs])
    assert res.exit_code == 2
    assert res.output.strip().splitlines() == [
        f"error: {out}: holds 1 file(s) of an earlier reproduction (perfect.h5); --force replaces them, --out DIR "
        "writes elsewhere"
    ]
    assert (out / "perfect.h5").read_bytes() == before and sorted(p.name for p in out.iterdir()) == ["perfect.h5"]
    scenarios = {
        c: (ROOT / "configs" / f"{c}.yaml", load_scenario(ROOT / "configs" / f"{c}.yaml")) for c in reproduce.CASES
    }
    reproduce._check_outputs(out, scenarios, force=True)  # the same outputs pass with --force


def test_reproduce_writes_into_its_own_folder_by_default() -> None:
    import inspect

    from robustrack.cli.reproduce import reproduce as reproduce_command

    default = inspect.signature(reproduce_command).parameters["out"].default
    assert default == outnames.REPRODUCTION == Path("results/reproduction")
    # No run's default output lands there: every shipped scenario's log and gain are elsewhere.
    for cfg in sorted((ROOT / "configs").rglob("*.yaml")):
        rel = cfg.relative_to(ROOT)
        assert outnames.REPRODUCTION not in outnames.log_path(rel).parents, rel
    res = cli.invoke(app, ["reproduce", "--help"])
    assert res.exit_code == 0 and "results/reproduction" in res.output and "--force" in res.output


def test_sweep_and_study_defaults_follow_the_same_rule() -> None:
    """Two sweep or study files of one name in different folders get different default outputs."""
    assert outnames.study_path(Path("configs/sweeps/noise.yaml"), ".zarr") == Path("results/sweeps/noise.zarr")
    assert outnames.study_path(Path("mine/noise.yaml"), ".zarr") == Path("mine/noise.zarr")
    robust = Path("configs/robustness/both_sensors.yaml")
    assert outnames.study_path(robust, "_worst_case") == Path("results/robustness/both_sensors_worst_case")
    assert outnames.study_path(Path("configs/both_sensors.yaml"), "_worst_case") != outnames.study_path(
        robust, "_worst_case"
    )


def test_a_table_wider_than_the_console_is_printed_whole() -> None:
    """In a pipe Rich's console is 80 wide, and a wider table had its last cells cropped (8.88e-16 -> 8.88e-1)."""
    import io

    from rich.table import Table

    from robustrack.cli import common

    table = Table()
    table.add_column("metric", no_wrap=True)
    table.add_column("value", no_wrap=True, justify="right")
    table.add_row("m" * 80, "8.88e-16")
    buf = io.StringIO()
    console = common.SafeConsole(file=buf, width=80, highlight=False)
    common.show(table, console=console)
    assert "8.88e-16" in buf.getvalue() and "value" in buf.getvalue(), buf.getvalue()
    assert console.width == 80  # the console's own width is left as it was
