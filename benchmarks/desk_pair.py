"""Two evaluations of the same chains, paired: which first subtasks only A solved, only B, or both (an exact
McNemar test), the success rates over the common chains, and per task how often each solved it.

Why paired: two policies on CALVIN's same chains and seeds meet the same scenes and instructions, so the
chains only one of them solved carry the difference; over 100 chains an exact McNemar test on those is
sharper than comparing two success rates. What it does not see is the variance between training runs of
one recipe (docs/benchmarks.md, 'Desk quality'): that needs two hours with different `--train-seed`s.

    python benchmarks/desk_pair.py runs/a/eval-el3dd-p0.012 runs/b/eval-el3dd-p0.012 --out pair.json
    python benchmarks/desk_pair.py benchmarks/results/desk_quality_session24_fps_update.json runs/b/eval-el3dd-p0.012

Either side may also be a `desk_quality.py` report (JSON) instead of a folder: its EL3DD policy's
`chain_successes`, so that an hour whose evaluation folder is gone still pairs with a new one. The
benchmark evaluates with `el3dd evaluate`'s defaults (seed 0, 360 steps per subtask, the desk) and the
instruction set its `eval_instructions` names (reports from before that field were told the desk's held-out
sentences), which is what a report stands for; it has no subtask records, so its per-task counts are empty.
Two evaluations told different instruction sets do not pair.
"""

from __future__ import annotations

import argparse
import json
from math import comb
from pathlib import Path

from el3dd_core.evaluation.results import ResultsError, read_evaluation, summarize
from report import emit

# What must match for two evaluations to have run the same chains from the same states. The evaluation
# seed is not among them: it draws the policy's sampling noise on the same chains, so one policy under two
# seeds pairs too (how far one evaluation of it is from another, docs/benchmarks.md, 'Desk quality').
SAME_CHAINS = ("env", "chains", "step_budget", "calvin_config", "instructions")
SLOW_STEPS = 120  # a success after this many env steps is counted apart: the policy retried


# What `desk_quality.py`'s evaluations ran: `el3dd evaluate`'s defaults on the desk.
REPORT_EVALUATION = {"env": "desk", "seed": 0, "step_budget": 360, "calvin_config": None}


def read_report(path: Path, policy: str = "el3dd") -> tuple[dict, dict[int, dict]]:
    """A `desk_quality.py` report as ``read_evaluation``'s (config, {chain index: record}), records
    without subtasks."""
    try:
        report = json.loads(Path(path).read_text())
        successes = report["policies"][policy]["chain_successes"]
        config = {**REPORT_EVALUATION, "chains": int(report["chains"]), "policy": f"{path}:{policy}",
                  "instructions": report.get("eval_instructions", "desk")}  # desk: reports from before the option
        return config, {i: {"index": i, "success": int(n), "subtasks": []} for i, n in enumerate(successes)}
    except (OSError, ValueError, KeyError, TypeError) as e:
        raise ResultsError(f"{path}: not a desk_quality report with {policy}'s chain_successes ({e})") from None


def exact_mcnemar(only_a: int, only_b: int) -> float:
    """Two-sided exact McNemar p-value: the discordant pairs as a fair-coin binomial."""
    m = only_a + only_b
    if m == 0:
        return 1.0
    return min(1.0, 2 * sum(comb(m, k) for k in range(min(only_a, only_b) + 1)) / 2 ** m)


def significant(p: float, digits: int = 2) -> float:
    """``p`` to ``digits`` significant figures. Why not ``round(p, 4)``: a strong difference (42 chains
    against 9 gives 3.4e-06) came out as 0.0, a p-value no test can give."""
    return float(f"{p:.{digits}g}")


def side(config: dict, records: list[dict]) -> dict:
    """One evaluation over the common chains: CALVIN's numbers (``summarize``) and the late successes."""
    s = summarize(records, config)
    tasks = s["per_task"]
    slow = sum(sub["success"] and sub["steps"] > SLOW_STEPS for r in records for sub in r["subtasks"])
    return {"policy": config.get("policy"), "seed": config.get("seed", 0), "success": [round(x, 3) for x in s["success_rates"]],
            "avg_len": round(s["avg_len"], 3), "solved": sum(c["success"] for c in tasks.values()),
            "attempted": sum(c["total"] for c in tasks.values()), f"solved_after_{SLOW_STEPS}_steps": slow,
            "tasks": {t: f"{c['success']}/{c['total']}" for t, c in sorted(tasks.items())},
            "numerics": sorted({r.get("numerics") or "unrecorded" for r in records})}


def same_course(ra: dict[int, dict], rb: dict[int, dict], common: list[int]) -> int | None:
    """Chains whose subtasks both evaluations ended alike, step for step: all of them when the second repeats
    the first (same policy, seed and numerics context). None when a side is a report (no subtask records)."""
    course = lambda r: [(sub["task"], sub["success"], sub.get("steps")) for sub in r["subtasks"]]
    if not any(r["subtasks"] for r in ra.values()) or not any(r["subtasks"] for r in rb.values()):
        return None
    return sum(course(ra[i]) == course(rb[i]) for i in common)


def pair(a: tuple[dict, dict[int, dict]], b: tuple[dict, dict[int, dict]]) -> dict:
    """Two ``read_evaluation`` results paired over the chains both finished."""
    (ca, ra), (cb, rb) = a, b
    differ = [k for k in SAME_CHAINS if ca.get(k) != cb.get(k)]
    if differ:
        raise ValueError(f"the two evaluations ran different chains or sentences ({', '.join(differ)} differ)")
    common = sorted(set(ra) & set(rb))
    if not common:
        raise ValueError("the two evaluations have no finished chain in common")
    sa, sb = [ra[i]["success"] for i in common], [rb[i]["success"] for i in common]
    only_a = sum(x >= 1 > y for x, y in zip(sa, sb))
    only_b = sum(y >= 1 > x for x, y in zip(sa, sb))
    return {"chains": len(common), "A": side(ca, [ra[i] for i in common]), "B": side(cb, [rb[i] for i in common]),
            "first_only_A": only_a, "first_only_B": only_b, "both": sum(x >= 1 and y >= 1 for x, y in zip(sa, sb)),
            "exact_mcnemar_p": significant(exact_mcnemar(only_a, only_b)), "same_course": same_course(ra, rb, common)}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("a", type=Path, help="An `el3dd evaluate` output folder, or a desk_quality.py report (JSON).")
    ap.add_argument("b", type=Path, help="Another, of the same chains.")
    ap.add_argument("--out", type=Path)
    args = ap.parse_args()
    try:
        a, b = (read_report(p) if p.is_file() else read_evaluation(p) for p in (args.a, args.b))
    except (ResultsError, KeyError, TypeError) as e:  # ResultsError names its file; the others a bad record
        raise SystemExit(str(e) if isinstance(e, ResultsError) else f"unreadable chain record ({e})") from None
    try:
        report = pair(a, b)
    except ValueError as e:
        raise SystemExit(f"{args.a} and {args.b}: {e}") from None
    emit({"benchmark": "desk_pair", "a": str(args.a), "b": str(args.b), **report}, args.out)


if __name__ == "__main__":
    main()
