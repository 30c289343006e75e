"""A signed stop under a flood of forged and unsigned commands (issue 22): how long until its
CommandResult is back, how long it took to reach the collector's command path (the bus: the
router, the link, and the collector's bus callback working through the flood queued ahead of
it), and how long the collector took from receiving it to its audit row.

Router, plc-sim, twin-store and plc-collector run as processes (`roadtwin service NAME`, the
rig of tests/command_flood.py); each round starts the cutter, publishes --flood forged or
unsigned commands from a session of their own and, once --stop-after are out, bob's signed
stop_cutting from another. Printed per round, then the median and the worst; the issue asks
for <= 1 s. No assertions (tests/test_hostile_commands.py asserts the behaviour).

    python tests/bench/bench_command_flood.py [--rounds 5] [--flood 5000] [--stop-after 1500]
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # tests/: the rig

from command_flood import ProcessRig, flood_with_stop


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--rounds", type=int, default=5)
    ap.add_argument("--flood", type=int, default=5000)
    ap.add_argument("--stop-after", type=int, default=1500)
    args = ap.parse_args()
    answered, audited, reached = [], [], []
    with tempfile.TemporaryDirectory(prefix="bench-command-flood-") as tmp:
        rig = ProcessRig(Path(tmp))
        try:
            rig.start()
            for n in range(1, args.rounds + 1):
                run = flood_with_stop(rig, args.flood, args.stop_after, tag=f"flood{n}")
                (row,) = rig.audit_rows(run.stop.command_id)
                audit_s = (row["decided_ns"] - row["received_ns"]) / 1e9
                reach_s = (row["received_ns"] - run.put_ns) / 1e9  # one host, one clock
                answered.append(run.latency_s)
                audited.append(audit_s)
                reached.append(reach_s)
                print(f"round {n}: {run.result.status}; {run.published} published in "
                      f"{run.flood_s:.2f} s ({run.sent_before_stop} before the stop); answered "
                      f"{run.latency_s * 1e3:.0f} ms after the put; put -> received by the collector "
                      f"{reach_s * 1e3:.0f} ms; received -> audited {audit_s * 1e3:.0f} ms",
                      flush=True)  # fmt: skip
                time.sleep(2.0)  # the recorder writes the round's summary; the next is apart
        finally:
            rig.close()
    print(f"stop answered: median {statistics.median(answered) * 1e3:.0f} ms, worst "
          f"{max(answered) * 1e3:.0f} ms (issue 22: <= 1000 ms); put -> received: median "
          f"{statistics.median(reached) * 1e3:.0f} ms, worst {max(reached) * 1e3:.0f} ms; "
          f"received -> audited: median {statistics.median(audited) * 1e3:.0f} ms, worst "
          f"{max(audited) * 1e3:.0f} ms")
    one, five, fifteen = os.getloadavg()
    print(f"load average at the end: {one:.1f} {five:.1f} {fifteen:.1f} (1, 5, 15 min)")
    print(f"rerun: python tests/bench/bench_command_flood.py --rounds {args.rounds} "
          f"--flood {args.flood} --stop-after {args.stop_after}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
