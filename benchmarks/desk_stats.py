"""Statistics over desk evaluations: training seeds, paired evaluations, evaluation seeds.

`seeds`: a recipe over training seeds; `pair`: two evaluations of the same chains, paired; `eval-seeds`: one
policy over evaluation seeds.

    python benchmarks/desk_stats.py seeds desk_quality_seed0.json desk_quality_seed1.json ... --out seeds.json
    python benchmarks/desk_stats.py pair runs/a/eval-el3dd-p0.012 runs/b/eval-el3dd-p0.012 --out pair.json
    python benchmarks/desk_stats.py eval-seeds RUN/eval-el3dd-p0.012 RUN/eval-el3dd-p0.012-seed1 RUN/eval-el3dd-p0.012-seed2

seeds: one desk-quality recipe over several training seeds: each seed's CALVIN numbers, their mean, spread and a
95 % interval for the recipe's mean, and whether the mean meets the desk target. Why: whole tasks are learnt or
not from one hour to the next (docs/benchmarks.md, 'Desk quality'), so one hour says little about a recipe.
Three seeds of one desk recipe gave avg len 1.23 to 1.62. A pair of hours on the same chains (`pair`) asks
whether two hours differ; this asks what a user who runs the recipe should expect. The reports must be one
recipe: every setting they all record must be equal, except the training seed and what a run measures (its
seconds, steps, validation, its data's size where the simulator rounds differently between CPUs, its VAE's
metrics, the machine). Otherwise it stops and names the setting. `--may-differ steps,train_minutes_each` lets
named settings differ and lists each report's value: hours stopped at a step count matched to another frame's
hour are one recipe but for where they stopped.

pair: two evaluations of the same chains, paired: which first subtasks only A solved, only B, or both (an exact
McNemar test), the success rates over the common chains, and per task how often each solved it. Why paired: two
policies on CALVIN's same chains and seeds meet the same scenes and instructions, so the chains only one of them
solved carry the difference; over 100 chains an exact McNemar test on those is sharper than comparing two
success rates. What it does not see is the variance between training runs of one recipe (docs/benchmarks.md,
'Desk quality'): that needs two hours with different `--train-seed`s (`seeds`). Either side may also be a
`desk_quality.py` report (JSON) instead of a folder: its EL3DD policy's `chain_successes`, so that an hour whose
evaluation folder is gone still pairs with a new one. The benchmark evaluates with `el3dd evaluate`'s defaults
(seed 0, 360 steps per subtask, the desk) and the instruction set its `eval_instructions` names (reports from
before that field were told the desk's held-out sentences), which is what a report stands for; it has no subtask
records, so its per-task counts are empty. Two evaluations told different instruction sets do not pair.

eval-seeds: one policy evaluated with several `el3dd evaluate --seed`s on the same chains: each evaluation's
CALVIN numbers, their mean, spread and a 95 % interval, and how many chains ended at the same length in all of
them. Why: a closed loop amplifies the last bits of the arithmetic. A desk policy at 76 %, 1.62 gave 68 %, 1.40
when it was evaluated again on another machine, and held to AVX2 kernels on one machine it ran a different
course in most chains (docs/evaluation.md, 'Parallel and distributed'). One 100-chain evaluation is one draw of
what the policy does; the sampling seed draws others. Their spread is the noise of one evaluation, apart from the
spread between training seeds (`seeds`). The folders must hold one evaluation each of the same policy, chains and
settings, every chain finished, and differ in the seed only. Otherwise it stops and names the folder and the
problem.

Every report names the machine it was computed on (report.py's ``emit``).
"""

from __future__ import annotations

import argparse
import json
from math import comb
from pathlib import Path
from statistics import mean, stdev

from el3dd_core.evaluation.results import ResultsError, read_evaluation, summarize
from report import emit


# --- seeds: one recipe over training seeds -------------------------------------------------------------------

TARGET = {"success_1": 0.60, "avg_len": 1.5}  # the desk target: over 100 chains after <= 60 min on 2 cores
# What differs between hours of one recipe without changing the recipe.
MEASURED = {"train_seed", "seconds", "policies", "machine", "met", "data", "data_segments", "data_frames", "vae",
            "evaluations"}  # how many evaluations a report's numbers average (desk_quality.py --evaluations)
# Two-sided 95 % quantiles of Student's t, by degrees of freedom (seeds - 1).
T975 = {1: 12.706, 2: 4.303, 3: 3.182, 4: 2.776, 5: 2.571, 6: 2.447, 7: 2.365, 8: 2.306, 9: 2.262, 10: 2.228,
        12: 2.179, 15: 2.131, 20: 2.086, 30: 2.042}


def t975(df: int) -> float:
    """The quantile for ``df`` degrees of freedom; between tabulated ones the next smaller df's (wider)."""
    return T975[max(k for k in T975 if k <= df)]


def read_seed_report(path: Path, policy: str) -> dict:
    try:
        report = json.loads(path.read_text())
        p = report["policies"][policy]
        return {"report": report, "train_seed": report["train_seed"], "success_rates": [float(x) for x in p["success_rates"]],
                "avg_len": float(p["avg_len"]), "chains": int(p["chains"]), "train_steps": p.get("train_steps"),
                "evaluations": len(p.get("evaluations", [])) or 1}
    except (OSError, ValueError, KeyError, TypeError) as e:
        raise SystemExit(f"{path}: not a desk_quality report with {policy}'s results ({e})") from None


# Per-run training settings that name the hour rather than the recipe: its seed and the folder of its VAE.
RUN_SPECIFIC = {"seed", "vae"}


def run_settings(runs: dict) -> dict:
    """``runs`` (each policy's train_config.json) as {"el3dd.training.lr": value, ...}, without the settings
    that differ between hours of one recipe (``RUN_SPECIFIC`` under ``training``)."""
    return {f"{name}.{part}.{k}": v for name, run in runs.items() for part, cfg in run.items()
            for k, v in cfg.items() if not (part == "training" and k in RUN_SPECIFIC)}


def check_one_recipe(paths: list[Path], runs: list[dict], may_differ: frozenset[str] = frozenset()) -> list[str]:
    """Stop when two reports differ in a setting not in ``may_differ``; -> the settings only some reports record
    (older ones)."""
    reports = [r["report"] for r in runs]
    common = set.intersection(*(set(r) for r in reports)) - MEASURED - may_differ
    for key in sorted(common):
        if key == "runs":  # name the run setting that differs, not the whole record
            flat = [run_settings(r[key]) for r in reports]
            for sub in sorted(set().union(*flat)):
                if any(f.get(sub) != flat[0].get(sub) for f in flat[1:]):
                    values = ", ".join(f"{p.name}: {f.get(sub)!r}" for p, f in zip(paths, flat))
                    raise SystemExit(f"not one recipe: runs differs in {sub} ({values})")
        elif any(r[key] != reports[0][key] for r in reports[1:]):
            values = ", ".join(f"{p.name}: {r['report'][key]!r}" for p, r in zip(paths, runs))
            raise SystemExit(f"not one recipe: {key} differs ({values})")
    seeds = [r["train_seed"] for r in runs]
    if len(set(seeds)) < len(seeds):
        raise SystemExit(f"two reports have the same training seed ({', '.join(f'{p.name}: {s}' for p, s in zip(paths, seeds))})")
    return sorted(set.union(*(set(r) for r in reports)) - common - MEASURED - may_differ)


def spread(values: list[float]) -> dict:
    """Mean, sample sd, and the t interval of the mean (none from one value)."""
    m = mean(values)
    if len(values) < 2:
        return {"mean": round(m, 4), "sd": None, "ci95": None}
    sd = stdev(values)
    half = t975(len(values) - 1) * sd / len(values) ** 0.5
    return {"mean": round(m, 4), "sd": round(sd, 4), "ci95": [round(m - half, 4), round(m + half, 4)]}


def summarize_seeds(paths: list[Path], policy: str = "el3dd", may_differ: frozenset[str] = frozenset()) -> dict:
    runs = [read_seed_report(p, policy) for p in paths]
    unchecked = check_one_recipe(paths, runs, may_differ)
    differing = {key: [r["report"].get(key) for r in runs] for key in sorted(may_differ)}
    s1, al = spread([r["success_rates"][0] for r in runs]), spread([r["avg_len"] for r in runs])
    per_position = [spread([r["success_rates"][k] for r in runs])["mean"] for k in range(len(runs[0]["success_rates"]))]
    met = [r["success_rates"][0] >= TARGET["success_1"] and r["avg_len"] >= TARGET["avg_len"] for r in runs]
    return {"policy": policy, "seeds": len(runs), "target": TARGET,
            "runs": [{"report": str(p), "train_seed": r["train_seed"], "train_steps": r["train_steps"], "chains": r["chains"],
                      "evaluations": r["evaluations"],
                      "success_rates": r["success_rates"], "avg_len": r["avg_len"], "met": m}
                     for p, r, m in zip(paths, runs, met)],
            "success_1": s1, "avg_len": al, "mean_success_rates": per_position,
            "seeds_meeting_target": sum(met),
            "mean_meets_target": s1["mean"] >= TARGET["success_1"] and al["mean"] >= TARGET["avg_len"],
            "settings_not_in_every_report": unchecked, "settings_allowed_to_differ": differing}


# --- pair: two evaluations of the same chains ----------------------------------------------------------------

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


# --- eval-seeds: one policy over evaluation seeds ------------------------------------------------------------

def read_finished(folder: Path) -> tuple[dict, dict[int, dict]]:
    try:
        cfg, records = read_evaluation(folder)
    except ResultsError as e:
        raise SystemExit(str(e)) from None
    missing = sorted(set(range(cfg.get("chains", 0))) - set(records))
    if missing:
        raise SystemExit(f"{folder}: {len(missing)} of {cfg['chains']} chains have no result yet (first: {missing[0]})")
    return cfg, records


def summarize_eval_seeds(folders: list[Path]) -> dict:
    runs = [read_finished(f) for f in folders]
    base = {k: v for k, v in runs[0][0].items() if k != "seed"}
    for folder, (cfg, _) in zip(folders[1:], runs[1:]):
        other = {k: v for k, v in cfg.items() if k != "seed"}
        diff = sorted(k for k in set(base) | set(other) if base.get(k) != other.get(k))
        if diff:
            raise SystemExit(f"{folder}: evaluated with a different {', '.join(diff)} than {folders[0]}")
    seeds = [cfg.get("seed", 0) for cfg, _ in runs]
    if len(set(seeds)) < len(seeds):
        raise SystemExit(f"two folders were evaluated with the same seed ({', '.join(f'{f}: {s}' for f, s in zip(folders, seeds))}); "
                         "they repeat each other rather than sample the policy again")
    summaries = [summarize([recs[i] for i in sorted(recs)], cfg) for cfg, recs in runs]
    chains = sorted(runs[0][1])
    same_length = sum(len({recs[i]["success"] for _, recs in runs}) == 1 for i in chains)
    s1 = spread([s["success_rates"][0] for s in summaries])
    al = spread([s["avg_len"] for s in summaries])
    return {"policy": base["policy"], "chains": len(chains), "evaluations": len(runs), "target": TARGET,
            "runs": [{"folder": str(f), "seed": seed, "success_rates": [round(x, 4) for x in s["success_rates"]],
                      "avg_len": round(s["avg_len"], 4), "errors": s["errors"], "numerics": sorted(s["numerics"])}
                     for f, seed, s in zip(folders, seeds, summaries)],
            "success_1": s1, "avg_len": al,
            "mean_success_rates": [round(sum(s["success_rates"][k] for s in summaries) / len(summaries), 4) for k in range(5)],
            "chains_same_length_in_all": same_length,
            "evaluations_meeting_target": sum(s["success_rates"][0] >= TARGET["success_1"] and s["avg_len"] >= TARGET["avg_len"]
                                              for s in summaries),
            "mean_meets_target": s1["mean"] >= TARGET["success_1"] and al["mean"] >= TARGET["avg_len"]}


def run_seeds(args: argparse.Namespace) -> dict:
    may_differ = frozenset(k for k in args.may_differ.split(",") if k)
    return summarize_seeds(args.reports, args.policy, may_differ)


def run_pair(args: argparse.Namespace) -> dict:
    try:
        a, b = (read_report(p) if p.is_file() else read_evaluation(p) for p in (args.a, args.b))
    except (ResultsError, KeyError, TypeError) as e:  # ResultsError names its file; the others a bad record
        raise SystemExit(str(e) if isinstance(e, ResultsError) else f"unreadable chain record ({e})") from None
    try:
        report = pair(a, b)
    except ValueError as e:
        raise SystemExit(f"{args.a} and {args.b}: {e}") from None
    return {"a": str(args.a), "b": str(args.b), **report}


def run_eval_seeds(args: argparse.Namespace) -> dict:
    return summarize_eval_seeds(args.folders)


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    sub = ap.add_subparsers(dest="statistic", required=True)
    s = sub.add_parser("seeds", help="One recipe over training seeds: the mean and its 95 %% interval.")
    s.add_argument("reports", type=Path, nargs="+", help="desk_quality.py reports (JSON) of one recipe, one per training seed.")
    s.add_argument("--policy", default="el3dd", help="Which of the reports' policies (el3dd or baseline).")
    s.add_argument("--may-differ", default="",
                   help="Comma-separated settings the reports may differ in (e.g. steps,train_minutes_each); "
                        "each report's value is listed.")
    s.set_defaults(run=run_seeds)
    p = sub.add_parser("pair", help="Two evaluations of the same chains: exact McNemar on first subtasks, per task.")
    p.add_argument("a", type=Path, help="An `el3dd evaluate` output folder, or a desk_quality.py report (JSON).")
    p.add_argument("b", type=Path, help="Another, of the same chains.")
    p.set_defaults(run=run_pair)
    e = sub.add_parser("eval-seeds", help="One policy over evaluation seeds: the spread of one evaluation.")
    e.add_argument("folders", type=Path, nargs="+", help="el3dd evaluate folders of one policy, one per --seed.")
    e.set_defaults(run=run_eval_seeds)
    for parser in (s, p, e):
        parser.add_argument("--out", type=Path)
    args = ap.parse_args(argv)
    emit({"benchmark": "desk_stats", "statistic": args.statistic, **args.run(args)}, args.out)


if __name__ == "__main__":
    main()
