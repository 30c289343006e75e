"""Writing a stats result: Markdown and CSV for people, JSON for programs, PNG plots.

A result is a title, a dict of scalar figures and a dict of named tables (polars frames).
``write_report`` writes ``<out>/<name>.md``, ``<out>/<name>.json`` and
``<out>/<name>_<table>.csv`` per table; the plots are separate functions.
"""

from __future__ import annotations

import json
import math
from collections.abc import Mapping
from pathlib import Path

import polars as pl


def _fmt(v: object) -> str:
    if isinstance(v, float):
        if math.isnan(v):
            return "n/a"
        return f"{v:.4g}" if abs(v) < 1e4 else f"{v:.0f}"
    return "n/a" if v is None else str(v)


def markdown_table(df: pl.DataFrame) -> str:
    head = "| " + " | ".join(df.columns) + " |"
    sep = "|" + "|".join("---" for _ in df.columns) + "|"
    rows = ["| " + " | ".join(_fmt(v) for v in r) + " |" for r in df.iter_rows()]
    return "\n".join([head, sep, *rows])


def _json_value(v: object) -> object:
    if isinstance(v, float) and not math.isfinite(v):
        return None
    return v


def write_report(
    out_dir: str | Path, name: str, title: str, figures: Mapping[str, object],
    tables: Mapping[str, pl.DataFrame], notes: str = "",
) -> dict[str, Path]:  # fmt: skip
    """Write the Markdown, JSON and CSV files of a result; returns them by kind."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    written: dict[str, Path] = {}
    md = [f"# {title}", ""]
    if notes:
        md += [notes, ""]
    if figures:
        md += ["| figure | value |", "|---|---|"]
        md += [f"| {k} | {_fmt(v)} |" for k, v in figures.items()]
        md.append("")
    for tname, df in tables.items():
        md += [f"## {tname}", "", markdown_table(df), ""]
        path = out / f"{name}_{tname}.csv"
        df.write_csv(path)
        written[f"csv:{tname}"] = path
    (out / f"{name}.md").write_text("\n".join(md), "utf-8")
    written["md"] = out / f"{name}.md"
    doc = {
        "title": title,
        "figures": {k: _json_value(v) for k, v in figures.items()},
        "tables": {
            t: [{k: _json_value(v) for k, v in r.items()} for r in df.iter_rows(named=True)]
            for t, df in tables.items()
        },
    }
    (out / f"{name}.json").write_text(json.dumps(doc, indent=1), "utf-8")
    written["json"] = out / f"{name}.json"
    return written


def plot_errors(aligned: pl.DataFrame, path: str | Path, title: str = "") -> Path:
    """The paper's Fig. 10: error per sample, position axes (cm) and angles (deg)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (ax1, ax2) = plt.subplots(2, 1, figsize=(9, 6), sharex=True)
    n = range(aligned.height)
    for a in ("x", "y", "z"):
        if f"e_{a}" in aligned.columns:
            ax1.plot(n, aligned[f"e_{a}"].to_numpy() * 100, lw=0.8, label=a)
    ax1.set_ylabel("position error (cm)")
    ax1.legend(loc="upper right")
    ax1.grid(alpha=0.3)
    for a in ("heading", "pitch", "roll"):
        if f"e_{a}" in aligned.columns:
            ax2.plot(n, aligned[f"e_{a}"].to_numpy(), lw=0.8, label=a)
    ax2.set_ylabel("angle error (deg)")
    ax2.set_xlabel("sample")
    ax2.legend(loc="upper right")
    ax2.grid(alpha=0.3)
    if title:
        fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return Path(path)


def plot_path(
    pose: pl.DataFrame, path: str | Path, ref: pl.DataFrame | None = None,
    axis: tuple[float, float, float, float] | None = None, title: str = "",
) -> Path:  # fmt: skip
    """Plan view (x against y) of the machine's path, the reference and the planned axis
    ``(x0, y0, ux, uy)``."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(8, 5))
    ax.plot(pose["x_m"].to_numpy(), pose["y_m"].to_numpy(), lw=0.8, label="pose")
    if ref is not None and "r_x" in ref.columns:
        ax.plot(ref["r_x"].to_numpy(), ref["r_y"].to_numpy(), "--", lw=0.8, label="reference")
    if axis is not None and pose.height:
        x0, y0, ux, uy = axis
        s = ((pose["x_m"] - x0) * ux + (pose["y_m"] - y0) * uy).to_numpy()
        lo, hi = float(s.min()) - 1, float(s.max()) + 1
        ax.plot([x0 + lo * ux, x0 + hi * ux], [y0 + lo * uy, y0 + hi * uy], ":", c="k",
                label="planned axis")  # fmt: skip
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.set_aspect("equal", adjustable="datalim")
    ax.grid(alpha=0.3)
    ax.legend()
    if title:
        ax.set_title(title)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return Path(path)
