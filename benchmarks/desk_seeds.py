"""One desk-quality recipe over several training seeds: each seed's CALVIN numbers, their mean, spread and a 95 %
interval for the recipe's mean, and whether the mean meets the desk target.

Why: whole tasks are learnt or not from one hour to the next (docs/benchmarks.md, 'Desk quality'), so one hour
says little about a recipe. Three seeds of one desk recipe gave avg len 1.23 to 1.62. A pair of hours
on the same chains (`desk_pair.py`) asks whether two hours differ. This asks what a user who runs the recipe
should expect.

    python benchmarks/desk_seeds.py benchmarks/results/desk_quality_session35_ddp_lr6e-4.json \
        benchmarks/results/desk_quality_session35_ddp_lr6e-4_seed1.json ... --out seeds.json

The reports must be one recipe: every setting they all record must be equal, except the training seed and
what a run measures (its seconds, steps, validation, its data's size where the simulator rounds differently
between CPUs, its VAE's metrics, the machine). Otherwise it stops and names the setting. `--may-differ
steps,train_minutes_each` lets named settings differ and lists each report's value: hours stopped at a step count
matched to another frame's hour are one recipe but for where they stopped.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from statistics import mean, stdev

from report import emit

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


def read(path: Path, policy: str) -> dict:
    try:
        report = json.loads(path.read_text())
        p = report["policies"][policy]
        return {"report": report, "train_seed": report["train_seed"], "success_rates": [float(x) for x in p["success_rates"]],
                "avg_len": float(p["avg_len"]), "chains": int(p["chains"]), "train_steps": p.get("train_steps"),
                "evaluations": len(p.get("evaluations", [])) or 1}
    except (OSError, ValueError, KeyError, TypeError) as e:
        raise SystemExit(f"{path}: not a desk_quality report with {policy}'s results ({e})") from None


def check_one_recipe(paths: list[Path], runs: list[dict], may_differ: frozenset[str] = frozenset()) -> list[str]:
    """Stop when two reports differ in a setting not in ``may_differ``; -> the settings only some reports record
    (older ones)."""
    reports = [r["report"] for r in runs]
    common = set.intersection(*(set(r) for r in reports)) - MEASURED - may_differ
    for key in sorted(common):
        if any(r[key] != reports[0][key] for r in reports[1:]):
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
    runs = [read(p, policy) for p in paths]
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


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("reports", type=Path, nargs="+", help="desk_quality.py reports (JSON) of one recipe, one per training seed.")
    ap.add_argument("--policy", default="el3dd", help="Which of the reports' policies (el3dd or baseline).")
    ap.add_argument("--may-differ", default="",
                    help="Comma-separated settings the reports may differ in (e.g. steps,train_minutes_each); "
                         "each report's value is listed.")
    ap.add_argument("--out", type=Path)
    args = ap.parse_args()
    may_differ = frozenset(k for k in args.may_differ.split(",") if k)
    emit({"benchmark": "desk_seeds", **summarize_seeds(args.reports, args.policy, may_differ)}, args.out)


if __name__ == "__main__":
    main()
