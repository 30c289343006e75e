"""`roadtwin stats table2`: hand-computed errors on a small fixture, and the same figures as
`roadtwin evaluate`'s scoring on a pipeline run read back from SQLite, MariaDB and MCAP."""

from __future__ import annotations

import json
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest

from roadtwin.cli import main
from roadtwin.evaluate import SETTLE_S, score_run
from roadtwin.messages import MachinePose
from roadtwin.twin_store.backend import MySQLBackend, SQLiteBackend
from roadtwin.twin_store.spool import Spool
from roadtwin.twin_store.store import TwinStore
from stats_fixture import RUN_EPOCH_NS, PipelineRun, archive_run, build_run, store_run
from twin_store_db import ScratchDb, scratch_database

EPOCH = 1_700_000_000 * 10**9


def _errors(out: Path) -> dict[tuple[str, str], dict[str, float]]:
    doc = json.loads((out / "table2.json").read_text())
    return {(r["group"], r["axis"]): r for r in doc["tables"]["errors"]}


def test_hand_computed_fixture(tmp_path: Path) -> None:
    """Reference at 1 Hz; poses between its samples are compared with the interpolated
    reference, headings across 360/0 the short way round.

    e_x = [0.1, -0.2, 0, 0.3]: max 0.3, mean |e| 0.15, bias 0.05, RMSE sqrt(0.035),
    p95 |e| = 0.2 + 0.85 * 0.1 = 0.285 (linear between order statistics 3 and 4).
    e_heading = [2, -1, 0, 0]: max 2, mean |e| 0.75, bias 0.25, RMSE sqrt(5/4).
    """
    ref = tmp_path / "ref.csv"
    ref.write_text(
        "t,x,y,z,heading_deg,pitch_deg,roll_deg\n"
        "0,0,0,0,350,0,0\n1,1,0,0,0,0,0\n2,2,0,0,10,0,0\n3,3,0,0,20,0,0\n"
    )
    poses = [(0.5, 0.6, 357.0), (1.0, 0.8, 359.0), (2.5, 2.5, 15.0), (3.0, 3.3, 20.0),
             (5.0, 9.0, 0.0)]  # fmt: skip  # the last lies outside the reference: dropped
    db = tmp_path / "s.sqlite3"
    with TwinStore(SQLiteBackend(db), Spool(tmp_path / "spool", fsync=False)) as st:
        for t, x, h in poses:
            st.submit(MachinePose(
                site="lab", machine="RH1", t_ns=EPOCH + int(t * 1e9), x_m=x, y_m=0.0, z_m=0.0,
                heading_deg=h, pitch_deg=0.0, roll_deg=0.0, fit_rms_m=0.01, tags=["E"],
                quality="ok",
            ))  # fmt: skip
    out = tmp_path / "out"
    rc = main(["stats", "table2", "--source", f"sqlite:{db}", "--reference", str(ref),
               "--reference-epoch-ns", str(EPOCH), "--out", str(out)])  # fmt: skip
    assert rc == 0
    e = _errors(out)
    x = e[("all", "x")]
    assert x["n"] == 4
    assert x["max_abs"] == pytest.approx(0.3)
    assert x["mean_abs"] == pytest.approx(0.15)
    assert x["bias"] == pytest.approx(0.05)
    assert x["rmse"] == pytest.approx(np.sqrt(0.035))
    assert x["p95_abs"] == pytest.approx(0.285)
    h = e[("all", "heading")]
    assert (h["max_abs"], h["mean_abs"], h["bias"]) == pytest.approx((2.0, 0.75, 0.25))
    assert h["rmse"] == pytest.approx(np.sqrt(1.25))
    assert e[("all", "y")]["max_abs"] == 0.0
    for f in ("table2.md", "table2_errors.csv", "table2_errors.png", "table2_path.png"):
        assert (out / f).stat().st_size > 0, f
    assert "| all | x | 4 | 0.3 |" in (out / "table2.md").read_text()


def test_reference_outside_the_run_is_a_clear_error(tmp_path: Path, capsys) -> None:  # type: ignore[no-untyped-def]
    ref = tmp_path / "ref.csv"
    ref.write_text("t,x\n0,0\n1,1\n")
    db = tmp_path / "s.sqlite3"
    with TwinStore(SQLiteBackend(db), Spool(tmp_path / "spool", fsync=False)) as st:
        st.submit(MachinePose(
            site="lab", machine="RH1", t_ns=EPOCH, x_m=0.0, y_m=0.0, z_m=0.0, heading_deg=0.0,
            pitch_deg=0.0, roll_deg=0.0, fit_rms_m=0.0, tags=["E"], quality="ok",
        ))  # fmt: skip
    rc = main(["stats", "table2", "--source", str(db), "--reference", str(ref),
               "--out", str(tmp_path / "o")])  # fmt: skip
    assert rc == 2
    assert "--reference-epoch-ns" in capsys.readouterr().err


# -- consistency with roadtwin evaluate on a pipeline run ------------------------------------


@pytest.fixture(scope="module")
def run(tmp_path_factory: pytest.TempPathFactory) -> PipelineRun:
    return build_run(tmp_path_factory.mktemp("t2"), pose_gap=False)


@pytest.fixture(scope="module")
def truth_csv(run: PipelineRun, tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The simulator's truth pose at full precision (truth_pose.csv's columns)."""
    tr = run.sim.truth
    t = tr.pose_t_s["RH1"]
    p, a = tr.pose_pos_m["RH1"], tr.pose_angles_deg["RH1"]
    path = tmp_path_factory.mktemp("ref") / "truth_pose.csv"
    rows = ["t,x,y,z,heading_deg,pitch_deg,roll_deg"]
    rows += [",".join(repr(float(v)) for v in (t[i], *p[i], *a[i])) for i in range(t.size)]
    path.write_text("\n".join(rows) + "\n")
    return path


@pytest.fixture(scope="module")
def mysql(run: PipelineRun) -> Iterator[ScratchDb]:
    for d in scratch_database():
        be = MySQLBackend(d.url("roadtwin_store"), admin_url=d.url("roadtwin_migrator"))
        store_run(run, be)
        be.close()
        yield d


def _source(kind: str, run: PipelineRun, tmp: Path, mysql_db: ScratchDb | None) -> str:
    if kind == "sqlite":
        store_run(run, SQLiteBackend(tmp / "s.sqlite3"))
        return f"sqlite:{tmp / 's.sqlite3'}"
    if kind == "mcap":
        return str(archive_run(run, tmp / "archive"))
    assert mysql_db is not None
    return mysql_db.url("roadtwin_reader")


@pytest.mark.integration
@pytest.mark.parametrize("kind", ["sqlite", "mcap", "mysql"])
def test_matches_evaluate_on_a_pipeline_run(
    kind: str, run: PipelineRun, truth_csv: Path, tmp_path: Path, request: pytest.FixtureRequest
) -> None:
    db = request.getfixturevalue("mysql") if kind == "mysql" else None
    score = score_run(run.sim, run.fixes, "chan-taylor", "mckf", "LOS", float("nan"))
    assert run.poses.t_s[0] == 0.0  # --skip counts from the first pose, evaluate from t = 0
    out = tmp_path / "out"
    rc = main(["stats", "table2", "--source", _source(kind, run, tmp_path, db),
               "--reference", str(truth_csv), "--reference-epoch-ns", str(RUN_EPOCH_NS),
               "--skip", str(SETTLE_S), "--group", "station", "--out", str(out)])  # fmt: skip
    assert rc == 0
    e = _errors(out)
    for i, axis in enumerate(("x", "y", "z")):
        assert e[("all", axis)]["max_abs"] == pytest.approx(
            score.machine_max_abs_xyz_m[i], abs=1e-9
        )
        assert e[("stations@end", axis)]["max_abs"] == pytest.approx(
            score.station_max_abs_xyz_m[i], abs=1e-9
        )
    for i, axis in enumerate(("heading", "pitch", "roll")):
        assert e[("all", axis)]["max_abs"] == pytest.approx(score.angle_max_abs_deg[i], abs=1e-9)
        assert e[("all", axis)]["rmse"] == pytest.approx(score.angle_rmse_deg[i], abs=1e-9)
    assert e[("all", "xyz")]["rmse"] == pytest.approx(score.machine_rmse_m, abs=1e-9)
    stations = {g for g, _ in e if g.startswith("S")}
    assert len(stations) >= 2


@pytest.mark.integration
def test_a_frame_of_fewer_columns_from_mcap_is_the_same_values(
    run: PipelineRun, tmp_path: Path
) -> None:
    """table2 decodes only its pose columns from an archive: the values are those of the
    whole frame, and of the same frame read from SQLite; asking for more copies it again."""

    from roadtwin.errors import InputError
    from roadtwin.stats.jobs import TABLE2_POSE_COLUMNS
    from roadtwin.stats.sources import Source

    cols = list(TABLE2_POSE_COLUMNS)
    with Source(_source("mcap", run, tmp_path, None)) as mc, \
            Source(_source("sqlite", run, tmp_path, None)) as sq:  # fmt: skip
        part = mc.scan("pose", cols).collect().sort("t_ns")
        assert part.columns == cols and part.height > 0
        whole = mc.scan("pose").collect().sort("t_ns")  # copied again, every column
        assert whole.columns == list(sq.scan("pose").collect_schema().names())
        assert part.equals(whole.select(cols))
        assert part.equals(sq.scan("pose", cols).collect().sort("t_ns"))
        fix_cols = ["tag", "t_ns", "sigma_m", "flags"]
        fix = mc.scan("fix", fix_cols).collect().sort("tag", "t_ns")
        assert fix.equals(mc.scan("fix").select(fix_cols).collect().sort("tag", "t_ns"))
        assert fix.equals(sq.scan("fix", fix_cols).collect().sort("tag", "t_ns"))
        with pytest.raises(InputError, match="no column"):
            mc.scan("pose", ["x_m", "speed"])
