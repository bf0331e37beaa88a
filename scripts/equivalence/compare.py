#!/usr/bin/env python3
"""Compares the authors' trace (run_reference.py's CSV) with ours (a run's steps.csv) step by
step, no shift: the worst speed, position-error and x difference over the steps both have, and
the first step where speed differs by more than 0.05 m/s or the position error by more than 0.1 m.

Usage: compare.py NAME THEIRS.csv OURS/steps.csv  (prints one line of a Markdown table)
"""
import csv
import sys


def load(path):
    with open(path) as f:
        return {(int(r["step"]), r["vehicle"]): r for r in csv.DictReader(f)}


name, theirs, ours = sys.argv[1], load(sys.argv[2]), load(sys.argv[3])
common = sorted(set(theirs) & set(ours))
if not common:
    sys.exit(f"{name}: no step in common")
worst = {}
first = None
for k in common:
    d = {c: abs(float(theirs[k][c]) - float(ours[k][c])) for c in ("speed", "position_error", "x")}
    for c, v in d.items():
        if v > worst.get(c, (-1.0, None))[0]:
            worst[c] = (v, k)
    if first is None and (d["speed"] > 0.05 or d["position_error"] > 0.1):
        first = k
last = lambda rows: max(s for s, _ in rows)
cell = lambda c: f"{worst[c][0]:.4f} ({worst[c][1][1]} at {worst[c][1][0]})" if worst[c][0] > 0 else "0"
print(
    f"| {name} | {last(theirs)} / {last(ours)} | {cell('speed')} | {cell('position_error')} | "
    f"{cell('x')} | {'none' if first is None else f'{first[1]} at {first[0]}'} |"
)
