"""The test suite on a busy machine: `python -m tests.busy [N] [pytest args]` starts N CPU burners at
normal priority (default 2), runs pytest beside them, stops them, and exits with pytest's code."""

from __future__ import annotations

import os
import subprocess
import sys

from ui.bench import burners


def main(argv: list[str]) -> int:
    n = int(argv.pop(0)) if argv and argv[0].isdigit() else 2
    with burners(n):
        print(f"tests beside {n} CPU burners", flush=True)
        code = subprocess.call([sys.executable, "-m", "pytest", *argv])
        load = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")
    print(f"tests beside {n} CPU burners: exit {code}, load average at the end {load:.1f}", flush=True)
    return code


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
