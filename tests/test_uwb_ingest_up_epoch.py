"""`roadtwin up`'s simulated anchors get an explicit, stated time base; a set one is kept."""

from __future__ import annotations

from pathlib import Path

import pytest

from roadtwin.up import resolve_site, write_local_site


def test_up_sets_and_states_the_simulated_anchors_epoch(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    site = write_local_site(tmp_path / "site.toml", tmp_path / "var")
    cfg, _ = resolve_site(site, epoch_unix_ns=1_750_000_000_123_456_789)
    assert cfg.ingest.clock_epoch_unix_ns == 1_750_000_000_123_456_789
    err = capsys.readouterr().err
    assert "clock_epoch_unix_ns = 1750000000123456789 (2025-06-15T15:06:40Z, UTC)" in err


def test_up_keeps_an_epoch_the_site_sets(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    site = write_local_site(
        tmp_path / "site.toml",
        tmp_path / "var",
        overrides={"ingest": {"clock_epoch_unix_ns": 1_700_000_000 * 10**9}},
    )
    cfg, _ = resolve_site(site, epoch_unix_ns=1_750_000_000 * 10**9)
    assert cfg.ingest.clock_epoch_unix_ns == 1_700_000_000 * 10**9
    assert "clock_epoch_unix_ns" not in capsys.readouterr().err
