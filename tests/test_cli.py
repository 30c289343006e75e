"""The offline CLI: contracts of DESIGN.md, bad input is one line and exit 2, the chain works."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from helpers import LAB_4_JSON
from netutil import until_matched, wait_until
from roadtwin.cli import main
from roadtwin.formats import read_fixes_csv, read_pose_csv

GOOD_ROW = "0.0,E,A,B,0.5\n0.0,E,A,C,0.4\n0.0,E,A,D,0.1\n"


def _write(tmp: Path, name: str, text: str) -> Path:
    p = tmp / name
    p.write_text(text)
    return p


@pytest.fixture
def anchors_json(tmp_path: Path) -> Path:
    return _write(tmp_path, "anchors.json", json.dumps(LAB_4_JSON))


def _locate(capsys, anchors: Path, tdoa: Path, out: Path) -> tuple[int, str]:
    code = main(["locate", "--anchors", str(anchors), "--input", str(tdoa), "--output", str(out)])
    return code, capsys.readouterr().err


@pytest.mark.parametrize(
    ("csv_text", "expected"),
    [
        ("t,tag,anchor_a,tdoa_m\n0,E,A,0.5\n", "missing column(s) anchor_b"),
        ("t,tag,anchor_a,anchor_b,tdoa_m\n0,E,A,Z,0.5\n", "unknown anchor id 'Z'"),
        ("t,tag,anchor_a,anchor_b,tdoa_m\n0,E,A,B,nan\n", "non-finite value"),
        ("t,tag,anchor_a,anchor_b,tdoa_m\n0,E,A,B,inf\n", "non-finite value"),
        ("t,tag,anchor_a,anchor_b,tdoa_m\n0,E,A,B,abc\n", "is not a number"),
        ("", "file is empty"),
        ("t,tag,anchor_a,anchor_b,tdoa_m\n", "no data rows"),
        ("t,tag,anchor_a,anchor_b,tdoa_m\n0,E,A,A,0.1\n", "same anchor"),
    ],
)
def test_locate_bad_csv_is_one_line_and_exit_2(
    capsys, tmp_path: Path, anchors_json: Path, csv_text: str, expected: str
) -> None:
    tdoa = _write(tmp_path, "tdoa.csv", csv_text)
    code, err = _locate(capsys, anchors_json, tdoa, tmp_path / "fixes.csv")
    assert code == 2
    assert expected in err
    assert len(err.strip().splitlines()) == 1
    assert "Traceback" not in err
    assert not (tmp_path / "fixes.csv").exists()


@pytest.mark.parametrize(
    ("json_text", "expected"),
    [
        ("{not json", "not valid JSON"),
        ('{"anchors": [{"id": "A"}]}', 'expected {"id"'),
        ('{"anchors": [{"id": "A", "position": [0, 0]}]}', "expected [x, y, z]"),
        ('{"frame": "roadway"}', 'an "anchors" list'),
        ("", "file is empty"),
    ],
)
def test_locate_bad_anchors_json(capsys, tmp_path: Path, json_text: str, expected: str) -> None:
    anchors = _write(tmp_path, "anchors.json", json_text)
    tdoa = _write(tmp_path, "tdoa.csv", "t,tag,anchor_a,anchor_b,tdoa_m\n" + GOOD_ROW)
    code, err = _locate(capsys, anchors, tdoa, tmp_path / "fixes.csv")
    assert code == 2
    assert expected in err
    assert len(err.strip().splitlines()) == 1


def test_missing_file_and_bad_body(capsys, tmp_path: Path, anchors_json: Path) -> None:
    code, err = _locate(capsys, anchors_json, tmp_path / "nope.csv", tmp_path / "f.csv")
    assert code == 2 and "cannot read" in err
    body = _write(tmp_path, "body.json", '{"tags": {"E": [0, 0, 0], "F": [1, 0, 0]}}')
    fixes = _write(tmp_path, "fixes.csv", "t,tag,x,y,z\n0,E,0,0,0\n0,F,1,0,0\n")
    code = main(["pose", "--body", str(body), "--input", str(fixes), "--output", "p.csv"])
    err = capsys.readouterr().err
    assert code == 2 and "need at least 3 tags" in err


def test_console_script_prints_no_traceback(tmp_path: Path, anchors_json: Path) -> None:
    tdoa = _write(tmp_path, "tdoa.csv", "t,tag,anchor_a,anchor_b,tdoa_m\n0,E,A,Q,0.5\n")
    proc = subprocess.run(
        [sys.executable, "-m", "roadtwin.cli", "locate", "--anchors", str(anchors_json),
         "--input", str(tdoa), "--output", str(tmp_path / "f.csv")],
        capture_output=True, text=True, timeout=60,
    )  # fmt: skip
    assert proc.returncode == 2
    assert proc.stderr.count("\n") == 1 and "unknown anchor id 'Q'" in proc.stderr
    assert proc.stdout == ""  # piped: no progress drawn


def test_help_lists_contract_options() -> None:
    proc = subprocess.run(
        [sys.executable, "-m", "roadtwin.cli", "locate", "--help"],
        capture_output=True, text=True, timeout=60,
    )  # fmt: skip
    assert proc.returncode == 0
    for opt in ("--anchors", "--input", "--output", "--solver", "--filter"):
        assert opt in proc.stdout


def test_simulate_locate_pose_chain_los(capsys, tmp_path: Path) -> None:
    """simulate -> locate -> pose on the paper lab in LOS: filtered fixes beat the snapshots."""
    out = tmp_path / "sim"
    assert main(["simulate", "--out", str(out), "--los", "--seed", "5", "--duration", "30"]) == 0
    truth = read_fixes_csv(out / "truth_fixes.csv")
    rmse = {}
    for filt in ("none", "kf", "mckf"):
        fixes_path = tmp_path / f"fixes_{filt}.csv"
        code = main(["locate", "--anchors", str(out / "anchors.json"), "--input",
                     str(out / "tdoa.csv"), "--output", str(fixes_path), "--filter", filt])  # fmt: skip
        assert code == 0
        header = fixes_path.read_text().splitlines()[0]
        assert header.startswith("t,tag,x,y,z")
        fixes = read_fixes_csv(fixes_path)
        key = {(g, t): p for g, t, p in zip(truth.tag, truth.t_s, truth.pos_m, strict=True)}
        late = fixes.t_s >= 2.0
        err = np.array([p - key[(g, t)] for g, t, p in
                        zip(fixes.tag[late], fixes.t_s[late], fixes.pos_m[late], strict=True)])  # fmt: skip
        rmse[filt] = float(np.sqrt(np.mean(np.sum(err**2, axis=1))))
    # 5 cm TOA noise, 4 anchors: the snapshot CRLB here is ~10 cm (see `roadtwin evaluate`)
    assert 0.05 < rmse["none"] < 0.14
    assert rmse["kf"] < 0.7 * rmse["none"]
    assert rmse["mckf"] < 0.7 * rmse["none"]

    pose_path = tmp_path / "pose.csv"
    code = main(["pose", "--body", str(out / "body.json"), "--input",
                 str(tmp_path / "fixes_mckf.csv"), "--output", str(pose_path)])  # fmt: skip
    assert code == 0
    assert pose_path.read_text().splitlines()[0] == "t,x,y,z,heading_deg,pitch_deg,roll_deg"
    pose = read_pose_csv(pose_path)
    true_pose = read_pose_csv(out / "truth_pose.csv")
    idx = np.searchsorted(true_pose["t"], pose["t"])
    assert np.allclose(true_pose["t"][idx], pose["t"])
    late = pose["t"] >= 2.0
    dx = pose["x"][late] - true_pose["x"][idx][late]
    assert np.sqrt(np.mean(dx**2)) < 0.08


def test_pose_of_true_fixes_is_exact(capsys, tmp_path: Path) -> None:
    out = tmp_path / "sim"
    assert main(["simulate", "--out", str(out), "--los", "--duration", "5"]) == 0
    pose_path = tmp_path / "pose.csv"
    code = main(["pose", "--body", str(out / "body.json"), "--input",
                 str(out / "truth_fixes.csv"), "--output", str(pose_path)])  # fmt: skip
    assert code == 0
    pose = read_pose_csv(pose_path)
    true_pose = read_pose_csv(out / "truth_pose.csv")
    assert pose["t"].size == true_pose["t"].size
    for c in ("x", "y", "z", "heading_deg", "pitch_deg", "roll_deg"):
        assert np.max(np.abs(pose[c] - true_pose[c])) < 1e-5, c  # CSV keeps 6 decimals


def test_replay_command_publishes_an_archive(tmp_path: Path) -> None:
    """`roadtwin replay` re-publishes an archive on a real router; a subscriber receives it."""

    import roadtwin.config as roadtwin_config
    from roadtwin.archive.writer import ArchiveWriter
    from roadtwin.bus import Bus, BusConfig
    from roadtwin.messages import TagFix, examples
    from roadtwin.up import free_port

    port = free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    fix = examples()[TagFix]
    with ArchiveWriter(tmp_path / "arch", foxglove_channels=False) as w:
        for k in range(5):
            w.write(fix.key(), fix, fix.t_ns + k)
    site = tmp_path / "site.toml"
    base = Path(roadtwin_config.__file__).parent
    text = (base / "data" / "site_default.toml").read_text()
    text = text.replace("tcp/127.0.0.1:7447", endpoint)
    site.write_text(text.replace('name = "paper-lab"', f'name = "{fix.site}"', 1))
    got: list[object] = []
    router = BusConfig(mode="router", listen=(endpoint,))
    client = BusConfig(mode="client", connect=(endpoint,))
    with Bus(router), Bus(client) as sub, Bus(client) as probe:
        sub.subscribe(f"roadtwin/{fix.site}/**", lambda key, msg: got.append(msg))
        # the subscription has reached the router: another client's publisher is told of it
        until_matched([probe.publisher(fix.key(), TagFix)])
        proc = subprocess.run(
            [sys.executable, "-m", "roadtwin.cli", "replay", str(tmp_path / "arch"),
             "--config", str(site), "--speed", "max"],
            capture_output=True, text=True, timeout=60,
        )  # fmt: skip
        wait_until(lambda: len(got) >= 5, 5.0)
    assert proc.returncode == 0, proc.stderr
    assert len(got) == 5 and all(m == fix for m in got)


@pytest.mark.parametrize("command", [["certs", "user"], ["dashboard", "user"]])
def test_user_commands_add_a_login_the_service_accepts(
    command: list[str], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """`roadtwin certs user` (OPC UA) and `roadtwin dashboard user` (the twin view) write one
    scrypt line to a 0600 users file; the password is read from a file, never printed."""
    import os
    import stat

    from roadtwin.dashboard.auth import check_password

    users, pw = tmp_path / "users", tmp_path / "pw"
    pw.write_text("s3cret-Passw0rd\n")
    assert main([*command, "--users", str(users), "--name", "bob", "--role", "reader",
                 "--password-file", str(pw)]) == 0  # fmt: skip
    out = capsys.readouterr().out
    assert "bob (reader)" in out and "s3cret" not in out and "s3cret" not in users.read_text()
    assert stat.S_IMODE(os.stat(users).st_mode) == 0o600
    assert check_password(str(users), "bob", "s3cret-Passw0rd") == "reader"
    assert check_password(str(users), "bob", "wrong") is None
