"""Run every benchmark in this directory, one after the other, printing their figures.

    .venv/bin/python benchmarks/run_all.py [--quick]

Each benchmark prints its own figures beside its baseline; this only runs them in turn
(``bench_*.py``, alphabetical) and reports any that failed.
"""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path


def main(argv: list[str]) -> int:
    here = Path(__file__).resolve().parent
    failed = []
    for script in sorted(here.glob("bench_*.py")):
        print(f"\n======== {script.name} ========", flush=True)
        rc = subprocess.call([sys.executable, str(script), *argv])
        if rc != 0:
            failed.append(script.name)
    if failed:
        print(f"\nfailed: {', '.join(failed)}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    raise SystemExit(main(sys.argv[1:]))
