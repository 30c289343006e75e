"""read_reference with a scratch folder parses the CSV block by block: the same frame as one
polars read of the whole file, in time order, whatever the block size."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import polars as pl
import pytest

from roadtwin.stats import table2
from roadtwin.stats.table2 import read_reference


def whole(path: Path, epoch_ns: int) -> pl.DataFrame:
    return read_reference(path, epoch_ns).collect()  # no scratch: one lazy scan, sorted


@pytest.mark.parametrize("block", [64, 1000, table2.CSV_BLOCK_BYTES])
@pytest.mark.parametrize("shuffled", [False, True])
def test_blocks_give_the_whole_file(
    tmp_path: Path, monkeypatch, block: int, shuffled: bool
) -> None:
    rng = np.random.default_rng(3)
    n = 500
    t = np.arange(n) * 0.1
    if shuffled:
        t = rng.permutation(t)
    df = pl.DataFrame({
        "t": t, "x_m": rng.normal(0, 1, n), "y": rng.normal(0, 1, n),
        "heading_deg": rng.uniform(-180, 180, n),
        "station": [None if i % 7 else f"S{i}" for i in range(n)],
    })  # fmt: skip
    path = tmp_path / "ref.csv"
    df.write_csv(path)
    monkeypatch.setattr(table2, "CSV_BLOCK_BYTES", block)
    spill = tmp_path / "spill"
    spill.mkdir()
    got = read_reference(path, 7, spill_dir=spill).collect()
    want = whole(path, 7)
    assert got.height == n and got.equals(want)
    assert got["t_ns"].is_sorted()
