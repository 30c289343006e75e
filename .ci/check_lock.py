"""Print every installed distribution's version and fail unless each pin of the lock file is
installed at exactly its version (so what CI tested is what the lock says).

    python3 .ci/check_lock.py constraints.txt
"""

from __future__ import annotations

import re
import sys
from importlib import metadata
from pathlib import Path

PIN = re.compile(r"^([A-Za-z0-9][A-Za-z0-9._-]*)==([^\s;#]+)")


def canonical(name: str) -> str:
    """PEP 503 normalised name."""
    return re.sub(r"[-_.]+", "-", name).lower()


def main(lock: str) -> int:
    pins = {}
    for line in Path(lock).read_text("utf-8").splitlines():
        m = PIN.match(line.strip())
        if m:
            pins[canonical(m.group(1))] = m.group(2)
    installed = {canonical(d.metadata["Name"]): d.version for d in metadata.distributions()}
    for name in sorted(installed):
        print(f"{name}=={installed[name]}")
    wrong = [f"{n}: locked {v}, installed {installed.get(n, 'nothing')}"
             for n, v in sorted(pins.items()) if installed.get(n) != v]
    if wrong:
        print(f"{lock} is not what was installed:\n  " + "\n  ".join(wrong), file=sys.stderr)
        return 1
    print(f"{len(pins)} pins of {lock}: all installed at their locked versions")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1] if len(sys.argv) > 1 else "constraints.txt"))
