"""`roadtwin stats shift` and `stats health` on a pipeline run (tests/stats_fixture.py),
against figures computed by hand from the run."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from roadtwin.cli import main
from roadtwin.twin_store.backend import SQLiteBackend
from stats_fixture import (
    CUT_A,
    ESTOP_S,
    PLC_PERIOD_S,
    POSE_GAP_S,
    RUN_S,
    PipelineRun,
    archive_run,
    build_run,
    store_run,
)


@pytest.fixture(scope="module")
def run(tmp_path_factory: pytest.TempPathFactory) -> PipelineRun:
    return build_run(tmp_path_factory.mktemp("shift"))


@pytest.fixture(scope="module")
def sqlite(run: PipelineRun, tmp_path_factory: pytest.TempPathFactory) -> str:
    path = tmp_path_factory.mktemp("db") / "s.sqlite3"
    store_run(run, SQLiteBackend(path))
    return f"sqlite:{path}"


@pytest.mark.parametrize("kind", ["sqlite", "mcap"])
def test_latest_shift_report(kind: str, run: PipelineRun, sqlite: str, tmp_path: Path) -> None:
    """The run's last 20 s fall in the local "day" shift of 2025-12-14 (00:00 UTC on)."""
    source = sqlite if kind == "sqlite" else str(archive_run(run, tmp_path / "a"))
    out = tmp_path / "out"
    assert main(["stats", "shift", "--source", source, "--config", str(run.site_path),
                 "--machine", "RH1", "--out", str(out)]) == 0  # fmt: skip
    doc = json.loads((out / "shift.json").read_text())
    f = doc["figures"]
    assert f["shift"] == "2025-12-14 day"
    t = run.poses.t_s
    in_shift = (t >= 20.0) & ~((t >= POSE_GAP_S[0]) & (t < POSE_GAP_S[1]))
    assert f["poses"] == int(in_shift.sum())
    assert f["gaps"] == 1
    assert f["longest_gap_s"] == pytest.approx(POSE_GAP_S[1] - POSE_GAP_S[0] + 0.1, abs=1e-6)
    # good time: every 0.1 s interval from a pose of quality ok, except the gap (and the last
    # pose, whose interval runs to the shift end: longer than pose_gap_s).
    rms = run.poses.fit.rms_m[in_shift]
    assert f["pose_availability"] * f["shift_s"] == pytest.approx(
        0.1 * (np.count_nonzero(rms[:-1] < 0.05) - 1), abs=1e-6
    )
    # cutting: PLC samples at 2 Hz in [20, 40) s with the cutter at CUT_A hold 0.5 s each
    # (the last until the shift end, capped at 5 s); the outage sample (no values) holds none.
    tp = np.arange(0.0, RUN_S, PLC_PERIOD_S)
    cut = [m.values["cutter_current_a"] == CUT_A for m in run.messages
           if type(m).__name__ == "PlcSample" and m.t_ns >= run.t_ns(20.0)  # type: ignore[attr-defined]
           and m.values]  # type: ignore[attr-defined]  # fmt: skip
    assert len(cut) == np.count_nonzero(tp >= 20.0)
    assert f["time_cutting_s"] == pytest.approx(0.5 * sum(cut[:-1]) + 5.0 * cut[-1])
    assert f["alarm_events"] == 1
    # issue 22: the fixture's PLC outage (one bad sample, the next good one 0.25 s later)
    assert f["plc_outages"] == 1 and f["plc_outage_s"] == pytest.approx(0.25)
    (alarm,) = [r for r in doc["tables"]["alarms"] if r["name"] == "estop"]
    assert alarm["rising_edges"] == 1 and alarm["active_s"] == pytest.approx(
        ESTOP_S[1] - ESTOP_S[0]
    )
    assert (f["commands"], f["commands_failed"], f["commands_pending"]) == (2, 1, 1)
    assert f["time_moving_s"] + f["time_stopped_s"] + f["time_unknown_s"] == pytest.approx(
        f["shift_s"]
    )
    assert (out / "shift_path.png").stat().st_size > 0


def test_named_shift_and_unknown_shift(run: PipelineRun, sqlite: str, tmp_path: Path) -> None:
    out = tmp_path / "o"
    assert main(["stats", "shift", "--source", sqlite, "--config", str(run.site_path),
                 "--machine", "RH1", "--shift", "2025-12-14:night", "--out", str(out)]) == 0  # fmt: skip
    f = json.loads((out / "shift.json").read_text())["figures"]
    assert f["poses"] == int(np.count_nonzero(run.poses.t_s < 20.0))
    assert (f["commands"], f["commands_executed"], f["commands_rejected"]) == (2, 1, 1)
    assert main(["stats", "shift", "--source", sqlite, "--config", str(run.site_path),
                 "--machine", "RH1", "--shift", "2025-12-14:lunch", "--out", str(out)]) == 2  # fmt: skip


def test_positioning_health(run: PipelineRun, sqlite: str, tmp_path: Path) -> None:
    out = tmp_path / "h"
    assert main(["stats", "health", "--source", sqlite, "--out", str(out)]) == 0
    rows = {r["tag"]: r for r in json.loads((out / "health.json").read_text())["tables"]["tags"]}
    assert set(rows) == {"E", "F", "G"}
    for tag, r in rows.items():
        k = run.fixes.tag == tag
        assert r["fixes"] == int(k.sum())
        span = run.fixes.t_s[k].max() - run.fixes.t_s[k].min()
        assert r["fixes_per_s"] == pytest.approx(k.sum() / span)
        assert r["anchors_mean"] == pytest.approx(run.fixes.n_anchors[k].mean())
        idx = np.flatnonzero(k)
        assert r["nlos_share"] == pytest.approx(np.mean(idx % 50 == 0))
        x = run.fixes.pos_m[k][np.argsort(run.fixes.t_s[k])]
        d2 = x[2:] - 2 * x[1:-1] + x[:-2]
        assert r["noise_x_m"] == pytest.approx(np.sqrt(np.mean(d2[:, 0] ** 2) / 6))
        assert 0 < r["noise_robust_z_m"] < 0.2
