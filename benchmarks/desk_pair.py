"""Two evaluations of the same chains, paired: which first subtasks only A solved, only B, or both (an exact
McNemar test), the success rates over the common chains, and per task how often each solved it.

Why paired: two policies on CALVIN's same chains and seeds meet the same scenes and instructions, so the
chains only one of them solved carry the difference; over 100 chains an exact McNemar test on those is
sharper than comparing two success rates. What it does not see is the variance between training runs of
one recipe (docs/benchmarks.md, session 25): that needs two hours with different `--train-seed`s.

    python benchmarks/desk_pair.py runs/a/eval-el3dd-p0.012 runs/b/eval-el3dd-p0.012 --out pair.json
"""

from __future__ import annotations

import argparse
import json
from collections import Counter
from math import comb
from pathlib import Path

from el3dd_core.evaluation.results import ResultsError, read_chains
from report import emit

# What must match for two evaluations to have run the same chains from the same states.
SAME_CHAINS = ("env", "chains", "seed", "step_budget", "calvin_config")
SLOW_STEPS = 120  # a success after this many env steps is counted apart: the policy retried


def load(folder: Path) -> tuple[dict, dict[int, dict]]:
    """An `el3dd evaluate` folder's pinned config and its chain records by chain index."""
    try:
        config = json.loads((folder / "eval_config.json").read_text())
    except OSError:
        raise SystemExit(f"{folder}: no eval_config.json (not an `el3dd evaluate` output folder)") from None
    except json.JSONDecodeError as e:
        raise SystemExit(f"{folder / 'eval_config.json'}: not JSON ({e.msg})") from None
    records: dict[int, dict] = {}
    try:
        for f in sorted(folder.glob("chains-*.jsonl")):
            for rec in read_chains(f):
                records[rec["index"]] = rec
    except (ResultsError, KeyError, TypeError) as e:
        raise SystemExit(f"{folder}: unreadable chain record ({e})") from None
    return config, records


def exact_mcnemar(only_a: int, only_b: int) -> float:
    """Two-sided exact McNemar p-value: the discordant pairs as a fair-coin binomial."""
    m = only_a + only_b
    if m == 0:
        return 1.0
    return min(1.0, 2 * sum(comb(m, k) for k in range(min(only_a, only_b) + 1)) / 2 ** m)


def rates(successes: list[int]) -> dict:
    n = len(successes)
    return {"success": [round(sum(s >= k for s in successes) / n, 3) for k in range(1, 6)],
            "avg_len": round(sum(successes) / n, 3)}


def per_task(records: list[dict]) -> dict:
    solved, tried, slow = Counter(), Counter(), 0
    for rec in records:
        for sub in rec["subtasks"]:
            tried[sub["task"]] += 1
            if sub["success"]:
                solved[sub["task"]] += 1
                slow += sub["steps"] > SLOW_STEPS
    return {"solved": sum(solved.values()), "attempted": sum(tried.values()), f"solved_after_{SLOW_STEPS}_steps": slow,
            "tasks": {t: f"{solved[t]}/{tried[t]}" for t in sorted(tried)}}


def pair(a: tuple[dict, dict[int, dict]], b: tuple[dict, dict[int, dict]]) -> dict:
    (ca, ra), (cb, rb) = a, b
    differ = [k for k in SAME_CHAINS if ca.get(k) != cb.get(k)]
    if differ:
        raise ValueError(f"the two evaluations ran different chains ({', '.join(differ)} differ)")
    common = sorted(set(ra) & set(rb))
    if not common:
        raise ValueError("the two evaluations have no finished chain in common")
    sa, sb = [ra[i]["success"] for i in common], [rb[i]["success"] for i in common]
    only_a = sum(x >= 1 > y for x, y in zip(sa, sb))
    only_b = sum(y >= 1 > x for x, y in zip(sa, sb))
    return {"chains": len(common), "A": {"policy": ca.get("policy"), **rates(sa)},
            "B": {"policy": cb.get("policy"), **rates(sb)},
            "first_only_A": only_a, "first_only_B": only_b, "both": sum(x >= 1 and y >= 1 for x, y in zip(sa, sb)),
            "exact_mcnemar_p": round(exact_mcnemar(only_a, only_b), 4),
            "per_task": {"A": per_task([ra[i] for i in common]), "B": per_task([rb[i] for i in common])}}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("a", type=Path, help="An `el3dd evaluate` output folder.")
    ap.add_argument("b", type=Path, help="Another, of the same chains.")
    ap.add_argument("--out", type=Path)
    args = ap.parse_args()
    try:
        report = pair(load(args.a), load(args.b))
    except ValueError as e:
        raise SystemExit(f"{args.a} and {args.b}: {e}") from None
    emit({"benchmark": "desk_pair", "a": str(args.a), "b": str(args.b), **report}, args.out)


if __name__ == "__main__":
    main()
