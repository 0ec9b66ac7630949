"""worst-case and sensitivity write as they go and resume: interrupted, rerun, the same worst case and store.

The real CLI in a subprocess gets SIGINT once its store shows about half of the study's points done
(polled, no fixed sleep); the rerun of the same command (in this process, as are the uninterrupted study
and the refused one: only the signal needs a process of its own) replays what the store holds and
computes the rest. Its results and store equal those of an uninterrupted study, bit for bit (every variable, every
attribute but the provenance of the run: when and by which command line it was created).
"""

from __future__ import annotations

import json
import signal
import subprocess
import time
from pathlib import Path

import numpy as np
import pytest
import yaml
from conftest import CLI_DEFAULT_SIGINT, cli

pytestmark = pytest.mark.e2e

PCT10 = {n: {"pct": 10} for n in ("a", "b", "d", "L1_m", "L2_m")}
#: Attributes that record the run rather than the study (the sweep's store has them too).
PROVENANCE = {"created_utc", "history", "command"}


def points_done(store: Path) -> int:
    import zarr

    try:
        return int(np.sum(zarr.open_group(str(store), mode="r")["point_status"][:] == 1))
    except Exception:  # not created yet, or being created
        return 0


def interrupt_at(args: list[str], store: Path, at: int) -> tuple[int, str]:
    """Run the CLI with ``args``, SIGINT once ``store`` has ``at`` points done; (points kept, stderr)."""
    proc = subprocess.Popen([*CLI_DEFAULT_SIGINT, *args], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    deadline = time.monotonic() + 300
    while points_done(store) < at:
        assert proc.poll() is None, proc.communicate()
        assert time.monotonic() < deadline, "the study never got that far"
        time.sleep(0.05)
    proc.send_signal(signal.SIGINT)
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == 130, err
    return points_done(store), err


def assert_same_store(a: Path, b: Path) -> None:
    import xarray as xr

    x, y = xr.open_zarr(a).load(), xr.open_zarr(b).load()
    assert set(x.variables) == set(y.variables)
    for name in x.variables:
        assert x[name].dims == y[name].dims, name
        assert x[name].attrs == y[name].attrs, name
        if x[name].dtype.kind == "f":
            np.testing.assert_array_equal(x[name].values, y[name].values, err_msg=name)  # NaN == NaN, exactly
        else:
            assert (x[name].values == y[name].values).all(), name
    ax = {k: v for k, v in x.attrs.items() if k not in PROVENANCE}
    ay = {k: v for k, v in y.attrs.items() if k not in PROVENANCE}
    assert ax == ay


@pytest.fixture
def study(tmp_path: Path) -> Path:
    path = tmp_path / "study.yaml"
    path.write_text(yaml.safe_dump({"uncertainty": {"parameters": PCT10}, "simulation": {"duration_s": 2.0}}))
    return path


def test_worst_case_interrupted_at_half_its_budget_resumes_to_the_same_worst_case_and_store(
    study: Path, tmp_path: Path
) -> None:
    """5 parameters, budget 40: 4 generations of 10 points, then 1 nominal + 32 corners + 40 random points.

    Interrupted after two generations, so that the store already holds a batch that is not the study's first:
    a batch written at its own indices (0 .. 9, not 10 .. 19) is then read back wrong. Interrupted after the
    first generation only (or with a budget of two generations), that bug passes: the rerun rewrites the rows as
    wrongly as the uninterrupted study does."""
    common = ["--metric", "tracking_error_final_m", "--seeds", "2", "--budget", "40", "--no-certificate", "--json"]
    whole = cli("worst-case", str(study), *common, "--out", str(tmp_path / "whole"))
    assert whole.returncode == 0, whole.stderr
    args = ["worst-case", str(study), *common, "--out", str(tmp_path / "part")]
    store = tmp_path / "part" / "worst_case.zarr"
    kept, err = interrupt_at(args, store, 20)  # half the search's 40 points
    assert 20 <= kept < 113, kept
    last = err.strip().splitlines()[-1]
    assert last == (
        f"interrupted: {kept} of 113 points done and kept in {store}; run the same command again to go on from there"
    ), err
    again = cli(*args)
    assert again.returncode == 0, again.stderr
    a, b = json.loads(whole.stdout), json.loads(again.stdout)
    # The rerun simulated only what the interrupted run had not kept: a restart from scratch would simulate 113.
    assert a["search"]["points_simulated"] == 113 and b["search"]["points_simulated"] == 113 - kept, (kept, b)
    assert b["worst"] == a["worst"] and b["history"] == a["history"] and b["search"]["metric"] == a["search"]["metric"]
    assert_same_store(tmp_path / "whole" / "worst_case.zarr", store)
    replay = (tmp_path / "whole" / "worst.yaml").read_text().replace(str(tmp_path / "whole"), str(tmp_path / "part"))
    assert (tmp_path / "part" / "worst.yaml").read_text() == replay  # it names its own path
    # Another budget against this store: refused in one line, the store untouched.
    other = cli(
        "worst-case", str(study), *common[:-4], "--budget", "60", "--no-certificate", "--out", str(tmp_path / "part")
    )
    assert other.returncode == 2 and len(other.stderr.strip().splitlines()) == 1, other.stderr
    assert "holds the results of another study" in other.stderr and "--force" in other.stderr
    assert_same_store(tmp_path / "whole" / "worst_case.zarr", store)


def test_sensitivity_interrupted_resumes_to_the_same_indices_and_store(study: Path, tmp_path: Path) -> None:
    """Sobol n = 16: 112 points x 4 seeds, two tasks of 56 points in this process; SIGINT after the first (the
    signal stops the second task within its next chunk)."""
    common = ["--metric", "tracking_error_final_m", "--n", "16", "--seeds", "4", "--json"]
    whole = cli("sensitivity", str(study), *common, "--out", str(tmp_path / "whole"))
    assert whole.returncode == 0, whole.stderr
    args = ["sensitivity", str(study), *common, "--out", str(tmp_path / "part")]
    store = tmp_path / "part" / "sensitivity.zarr"
    kept, err = interrupt_at(args, store, 56)
    assert 56 <= kept < 112 and "points done and kept in" in err, (kept, err)
    again = cli(*args)
    assert again.returncode == 0, again.stderr
    assert json.loads(again.stdout)["indices"] == json.loads(whole.stdout)["indices"]
    assert json.loads(whole.stdout)["points_simulated"] == 112
    assert json.loads(again.stdout)["points_simulated"] == 112 - kept  # the kept points were read back
    assert_same_store(tmp_path / "whole" / "sensitivity.zarr", store)
