"""The figures of docs/design-study.md from study directories made by ``ctbot design study``.

    .venv/bin/python docs/make_design_study.py DIR [DIR ...]

Copies each study's ``study.png`` to ``docs/img/study-<design>-<chain>.png`` and draws
``docs/img/study-compare-fast.png``: the fast-chain studies side by side, one line per
design (the same seed: the same cases, design for design).
"""

from __future__ import annotations

import json
import shutil
import sys
from pathlib import Path

from ctbot.study.report import plot_settings
from ctbot.study.run import read_results

IMG = Path(__file__).resolve().parent / "img"


def main(dirs: list[str]) -> int:
    fast = []
    for d in map(Path, dirs):
        man = json.loads((d / "manifest.json").read_text())
        dst = IMG / f"study-{man['design']}-{man['chain']}.png"
        shutil.copyfile(d / "study.png", dst)
        print(f"{dst.relative_to(IMG.parent.parent)}")
        if man["chain"] == "fast":
            fast += [dict(r, series=man["design"]) for r in read_results(d)]
    if fast:
        n = len({r["case"] for r in fast})
        out = plot_settings(fast, IMG / "study-compare-fast.png", f"fast chain, seed 1, {n} cases per design "
                            "(the same cases for every design)", series="series")
        print(out.relative_to(IMG.parent.parent))
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
