"""The one-command reproduction writes a report whose claims table matches its runs."""

from __future__ import annotations

from pathlib import Path

import pytest
from typer.testing import CliRunner

from robustrack.cli.app import app

pytestmark = pytest.mark.component

ROOT = Path(__file__).resolve().parents[1]
runner = CliRunner()


@pytest.mark.e2e  # the whole reproduction: gains, four cases, every figure, the report
def test_reproduce_end_to_end_short(tmp_path: Path) -> None:
    res = runner.invoke(
        app,
        [
            *("reproduce", "--out", str(tmp_path), "--trials", "2", "--duration", "2", "--samples", "2000"),
            *("--configs", str(ROOT / "configs")),
        ],
    )
    assert res.exit_code == 0, res.output
    report = (tmp_path / "report.md").read_text()
    assert "over 2000 Monte Carlo samples of the uncertain input matrix (seed 0)" in report
    assert "| claim | paper | measured | verdict (criterion) |" in report
    for claim in ("Fig. 2: slowest uncertain pole", "Fig. 3: torques below 0.3 N m", "joint only: L1, L2 stay"):
        assert claim in report
    # The report stands alone: it cites the repository's equations, never a file outside it.
    assert "docs/equations.md" in report and "NOTES" not in report and "../" not in report
    line = next(x for x in report.splitlines() if x.startswith("| Fig. 2: nominal poles"))
    assert "| as the printed K implies: -2.958, -0.436, -0.322 within 1e-3" in line, line
    assert "docs/equations.md#departures-from-the-printed-paper, D23" in line, line
    # The paper's K: slowest pole -0.29 reproduces whatever the run length.
    line = next(x for x in report.splitlines() if x.startswith("| Fig. 2: slowest"))
    assert line.endswith("| reproduced (within 0.02 of -0.29) |")
    # 2 s cannot show the converged state, the elbow's range or a full turn: no verdict, and no 0 as a number.
    for claim in (
        "both sensors: final position error",
        "Fig. 3: elbow between",
        "Fig. 3: first link turns",
        "position only: position error after",
        "joint only: a, b, d converge",
    ):
        line = next(x for x in report.splitlines() if x.startswith(f"| {claim}"))
        assert "| run too short (" in line, line
    images = [x for x in report.splitlines() if x.startswith("![")]
    assert len(images) >= 15
    for img in images:
        assert (tmp_path / img.split("(")[1].rstrip(")")).is_file()
    assert (tmp_path / "gain.yaml").is_file() and (tmp_path / "both_sensors.h5").is_file()


def test_reproduce_needs_the_case_files(tmp_path: Path) -> None:
    res = runner.invoke(app, ["reproduce", "--configs", str(tmp_path), "--out", str(tmp_path / "o")])
    assert res.exit_code == 2 and "missing case file" in res.output


@pytest.mark.parametrize("samples", ["9", "1000001"])
def test_reproduce_refuses_a_sample_count_outside_its_range(tmp_path: Path, samples: str) -> None:
    res = runner.invoke(app, ["reproduce", "--samples", samples, "--out", str(tmp_path / "o")])
    assert res.exit_code == 2 and f"--samples: {samples} is outside 10 .. 1000000" in res.output
    assert not (tmp_path / "o").exists()


def test_reproduce_refuses_an_arm_case_before_any_work(tmp_path: Path) -> None:
    """A case file with an arm section fails at once with one error line (it ran the gain and every case, then
    raised KeyError 'a' in the claims)."""
    import shutil

    cfg = tmp_path / "cfg"
    cfg.mkdir()
    for case in ("perfect", "joint_only", "position_only"):
        shutil.copy(ROOT / "configs" / f"{case}.yaml", cfg)
    shutil.copy(ROOT / "configs" / "three_link.yaml", cfg / "both_sensors.yaml")
    res = runner.invoke(app, ["reproduce", "--configs", str(cfg), "--out", str(tmp_path / "o"), "--trials", "1"])
    assert res.exit_code == 2, res.output
    assert "reproduce runs the paper's 2-link cases" in res.output
    assert not (tmp_path / "o" / "gain.yaml").exists()
