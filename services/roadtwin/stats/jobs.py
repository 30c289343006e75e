"""The ``roadtwin stats`` commands as functions of plain values (the CLI only parses argv).

- :func:`table2_job`: pose error against a reference (the paper's Table 2 and Fig. 10).
- :func:`shift_job`: shift report of one machine.
- :func:`health_job`: positioning health per tag.
Each writes Markdown, CSV, JSON and PNG files into ``out_dir`` and returns the paths.
"""

from __future__ import annotations

import logging
from pathlib import Path

import polars as pl

from roadtwin.errors import InputError
from roadtwin.stats import report
from roadtwin.stats.shift import (
    CUTTING_ABOVE,
    CUTTING_VAR,
    Axis,
    positioning_health,
    shift_alarms,
    shift_commands,
    shift_plc_summary,
    shift_pose_summary,
)
from roadtwin.stats.sources import Source
from roadtwin.stats.table2 import MAX_REF_GAP_S, read_reference, table2

_log = logging.getLogger(__name__)

#: Samples plotted at most in Fig. 10 (evenly thinned beyond).
MAX_PLOT_SAMPLES = 20_000


def _axis_of(config: Path | None) -> Axis:
    if config is None:
        return Axis()
    from roadtwin.config import load_site
    from roadtwin.store.common import axis_of_site

    site = load_site(config)
    a = axis_of_site(site.site, site.roadway)
    return Axis(a["axis_x0_m"], a["axis_y0_m"], a["axis_ux"], a["axis_uy"],  # type: ignore[arg-type]
                roadway=site.roadway)


#: The pose columns table2 reads (an archive's other message fields are not decoded).
TABLE2_POSE_COLUMNS = ("site", "machine", "t_ns", "x_m", "y_m", "z_m", "heading_deg",
                       "pitch_deg", "roll_deg", "quality")  # fmt: skip


def table2_job(
    source: str, reference: Path, out_dir: Path, *, machine: str | None = None,
    reference_epoch_ns: int = 0, group: str = "all", skip_s: float = 0.0,
    good_only: bool = False, max_ref_gap_s: float = MAX_REF_GAP_S,
    t0_ns: int | None = None, t1_ns: int | None = None, config: Path | None = None,
) -> dict[str, Path]:  # fmt: skip
    with Source(source, machine=machine, t0_ns=t0_ns, t1_ns=t1_ns) as src:
        pose = src.scan("pose", TABLE2_POSE_COLUMNS)
        machines = pose.select(pl.col("machine").unique()).collect()["machine"].to_list()
        if not machines:
            raise InputError("--source", "no poses in the source (or in the window asked for)")
        if len(machines) > 1:
            raise InputError("--machine", f"the source holds several machines {sorted(machines)}")
        ref = read_reference(reference, reference_epoch_ns, spill_dir=src.scratch)
        tab, aligned = table2(
            pose, ref, group=group, skip_s=skip_s, good_only=good_only,
            max_ref_gap_s=max_ref_gap_s, spill_dir=src.scratch,
        )  # fmt: skip
        matched = int(tab.filter(pl.col("group") == "all")["n"].max() or 0)
        if matched == 0:
            raise InputError("--reference", "no pose lies within the reference's time span "
                             "(check --reference-epoch-ns)")  # fmt: skip
        figures = {
            "machine": machines[0], "poses": src.rows["pose"], "matched": matched,
            "reference": str(reference), "group": group, "skip_s": skip_s,
        }  # fmt: skip
        written = report.write_report(
            out_dir, "table2", f"Pose error of {machines[0]} against {Path(reference).name}",
            figures, {"errors": tab},
            notes="Errors = pose - reference; x/y/z/xyz in metres, angles in degrees. "
            "max_abs, mean_abs, bias (mean), rmse, p95_abs per axis (docs/stats.md).",
        )  # fmt: skip
        step = matched // MAX_PLOT_SAMPLES + 1
        # the aligned frame is in time order (align sorts the poses; the pieces follow in time)
        al = (
            aligned.with_row_index("_row").filter(pl.col("_row") % step == 0).drop("_row")
            .collect(engine="streaming")
        )  # fmt: skip
        written["png:errors"] = report.plot_errors(al, Path(out_dir) / "table2_errors.png",
                                                   f"{machines[0]}: error per sample")  # fmt: skip
        ax = _axis_of(config)
        written["png:path"] = report.plot_path(
            al, Path(out_dir) / "table2_path.png", ref=al, axis=(ax.x0, ax.y0, ax.ux, ax.uy),
            title=f"{machines[0]}: path, plan view",
        )  # fmt: skip
    return written


def resolve_shift(config: Path, which: str, last_pose_ns: int | None) -> tuple[int, int, str]:
    """(t0_ns, t1_ns, label) of ``which``: "latest" (the shift of the last pose) or
    "YYYY-MM-DD:name" (local date and name in the [shifts] calendar)."""
    from roadtwin.config import load_site

    shifts = load_site(config).shifts
    if which == "latest":
        if last_pose_ns is None:
            raise InputError("--shift", "no poses: cannot tell the latest shift")
        inst = shifts.calendar(last_pose_ns, last_pose_ns + 1)[0]
    else:
        date, _, name = which.partition(":")
        import datetime as dt

        try:
            day = dt.date.fromisoformat(date)
        except ValueError:
            raise InputError(
                "--shift", f"expected latest or YYYY-MM-DD:name, got {which!r}"
            ) from None
        t = int(dt.datetime.combine(day, dt.time(12), tzinfo=dt.UTC).timestamp()) * 10**9
        cands = [
            s for s in shifts.calendar(t - 2 * 86_400 * 10**9, t + 2 * 86_400 * 10**9)
            if s.local_date == date and s.name == name
        ]  # fmt: skip
        if not cands:
            raise InputError("--shift", f"no shift {name!r} on {date} in the [shifts] calendar")
        inst = cands[0]
    return inst.start_ns, inst.end_ns, f"{inst.local_date} {inst.name}"


def shift_job(
    source: str, config: Path, out_dir: Path, *, machine: str, shift: str = "latest",
    cutting_var: str = CUTTING_VAR, cutting_above: float = CUTTING_ABOVE,
) -> dict[str, Path]:  # fmt: skip
    from roadtwin.config import load_site

    site = load_site(config)
    with Source(source, machine=machine) as probe:
        last = probe.scan("pose").select(pl.col("t_ns").max()).collect().item()
    t0, t1, label = resolve_shift(config, shift, last)
    with Source(source, machine=machine, t0_ns=t0, t1_ns=t1) as src:
        figures: dict[str, object] = {"machine": machine, "shift": label}
        figures.update(shift_pose_summary(src.scan("pose"), t0, t1, _axis_of(config),
                                          site.shifts.pose_gap_s))  # fmt: skip
        plc_tot, alarms = shift_plc_summary(src.scan("plc"), t0, t1, cutting_var, cutting_above)
        figures.update(plc_tot)
        figures.update(shift_commands(src.scan("command"), t0, t1))
        figures.update(shift_alarms(src.scan("alarm"), t0, t1))
        step = int(figures["poses"]) // MAX_PLOT_SAMPLES + 1  # type: ignore[call-overload]
        pose = src.scan("pose").sort("t_ns").gather_every(step).collect(engine="streaming")
        written = report.write_report(
            out_dir, "shift", f"Shift report {machine}, {label}", figures, {"alarms": alarms},
            notes="Times in seconds; availability = share of the shift with a good pose "
            "(docs/stats.md).",
        )  # fmt: skip
        ax = _axis_of(config)
        written["png:path"] = report.plot_path(pose, Path(out_dir) / "shift_path.png",
                                               axis=(ax.x0, ax.y0, ax.ux, ax.uy),
                                               title=f"{machine} {label}")  # fmt: skip
    return written


def health_job(
    source: str, out_dir: Path, *, t0_ns: int | None = None, t1_ns: int | None = None
) -> dict[str, Path]:
    with Source(source, t0_ns=t0_ns, t1_ns=t1_ns) as src:
        tab = positioning_health(src.scan("fix"))
        return report.write_report(
            out_dir, "health", "Positioning health per tag", {"fixes": src.rows["fix"]},
            {"tags": tab},
            notes="noise_*: sigma from second differences, sqrt(mean(d2^2)/6); "
            "filter_sigma_m: median sqrt(trace cov) (docs/stats.md).",
        )  # fmt: skip
