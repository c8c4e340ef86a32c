"""One policy evaluated with several `el3dd evaluate --seed`s on the same chains: each evaluation's CALVIN
numbers, their mean, spread and a 95 % interval, and how many chains ended at the same length in all of them.

Why: a closed loop amplifies the last bits of the arithmetic. A desk policy at 76 %, 1.62 gave 68 %, 1.40 when
it was evaluated again on another machine, and held to AVX2 kernels on one machine it ran a different course in
most chains (docs/evaluation.md, 'Parallel and distributed'). One 100-chain evaluation is one draw of what the
policy does; the sampling seed draws others. Their spread is the noise of one evaluation, apart from the spread
between training seeds (`desk_seeds.py`).

    python benchmarks/desk_eval_seeds.py RUN/eval-el3dd-p0.012 RUN/eval-el3dd-p0.012-seed1 RUN/eval-el3dd-p0.012-seed2

The folders must hold one evaluation each of the same policy, chains and settings, every chain finished, and
differ in the seed only. Otherwise it stops and names the folder and the problem.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from desk_seeds import TARGET, spread
from el3dd_core.evaluation.results import ResultsError, read_evaluation, summarize
from report import emit


def read(folder: Path) -> tuple[dict, dict[int, dict]]:
    try:
        cfg, records = read_evaluation(folder)
    except ResultsError as e:
        raise SystemExit(str(e)) from None
    missing = sorted(set(range(cfg.get("chains", 0))) - set(records))
    if missing:
        raise SystemExit(f"{folder}: {len(missing)} of {cfg['chains']} chains have no result yet (first: {missing[0]})")
    return cfg, records


def summarize_eval_seeds(folders: list[Path]) -> dict:
    runs = [read(f) for f in folders]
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


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("folders", type=Path, nargs="+", help="el3dd evaluate folders of one policy, one per --seed.")
    ap.add_argument("--out", type=Path)
    args = ap.parse_args()
    emit({"benchmark": "desk_eval_seeds", **summarize_eval_seeds(args.folders)}, args.out)


if __name__ == "__main__":
    main()
