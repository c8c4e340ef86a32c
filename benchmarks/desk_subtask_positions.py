"""Do later subtasks of a chain fail more than first ones? Per task, success as a chain's first subtask and
as a later one, from the chain records of `el3dd evaluate` (EVAL/chains-*.jsonl).

A later subtask starts wherever the policy left the arm and the scene when the oracle saw the previous one
done, not where a demonstration's expert did; if that hurt, later subtasks would be solved less often than
the same tasks are as first subtasks. The report compares the later successes with the count expected
from each task's first-subtask rate (tasks never seen first are left out of both).

    python benchmarks/desk_subtask_positions.py runs/eval-paced runs/eval-200 --out positions.json
"""

from __future__ import annotations

import argparse
import json
import math
from collections import Counter
from pathlib import Path

from report import emit


def _read_chains(folder: Path) -> list[dict]:
    files = sorted(folder.glob("chains-*.jsonl"))
    if not files:
        raise SystemExit(f"{folder}: no chains-*.jsonl (not an `el3dd evaluate` output folder)")
    chains = []
    for f in files:
        for n, line in enumerate(f.read_text().splitlines(), 1):
            try:
                chains.append(json.loads(line))
            except json.JSONDecodeError as e:
                raise SystemExit(f"{f}:{n}: not a JSON chain record ({e.msg})") from None
    return chains


def positions(chains: list[dict]) -> dict:
    """First-subtask and later-subtask success per task, and the later count the first rates predict."""
    won = {"first": Counter(), "later": Counter()}
    tried = {"first": Counter(), "later": Counter()}
    for c in chains:
        for i, s in enumerate(c["subtasks"]):
            where = "first" if i == 0 else "later"
            tried[where][s["task"]] += 1
            won[where][s["task"]] += bool(s["success"])
    rate = {t: won["first"][t] / n for t, n in tried["first"].items()}
    seen = [t for t in tried["later"] if t in rate]
    later_n = sum(tried["later"][t] for t in seen)
    later_won = sum(won["later"][t] for t in seen)
    expected = sum(tried["later"][t] * rate[t] for t in seen)
    # Spread of the expected count if each later subtask succeeded independently at its task's first rate.
    sd = math.sqrt(sum(tried["later"][t] * rate[t] * (1 - rate[t]) for t in seen))
    return {
        "chains": len(chains),
        "first": {"success": sum(won["first"].values()), "total": sum(tried["first"].values())},
        "later": {"success": later_won, "total": later_n, "expected_from_first_rates": round(expected, 1),
                  "expected_sd": round(sd, 1)},
        "per_task": {t: {"first": [won["first"][t], tried["first"][t]], "later": [won["later"][t], tried["later"][t]]}
                     for t in sorted(set(tried["first"]) | set(tried["later"]))},
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("evals", type=Path, nargs="+", help="`el3dd evaluate` output folders.")
    ap.add_argument("--out", type=Path)
    args = ap.parse_args()
    emit({"benchmark": "desk_subtask_positions",
          "evaluations": {str(e): positions(_read_chains(e)) for e in args.evals}}, args.out)


if __name__ == "__main__":
    main()
