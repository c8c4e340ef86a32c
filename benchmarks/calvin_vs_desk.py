"""calvin_env beside the desk: each agent evaluated on both simulators over the same CALVIN chains, told
CALVIN's validation sentences on both, in one table and one JSON.

Rows: the bounds (the scripted expert, uniform random actions) and any ``--policy LABEL=RUN``: a policy
trained on the desk measures the gap between the desk and CALVIN's simulator (transfer); one trained on
``el3dd collect --env calvin`` data measures CALVIN's own quality. ``--envs`` limits the simulators (a
calvin-trained policy: ``--envs calvin``). Every evaluation goes to ``--work/LABEL-ENV`` and resumes there;
the report is rewritten after each one, so a long run records every result as soon as it is measured.

    python benchmarks/calvin_vs_desk.py --chains 100 --work runs/calvin-vs-desk \\
        --out benchmarks/results/calvin_vs_desk.json
    python benchmarks/calvin_vs_desk.py --chains 100 --work runs/calvin-vs-desk --rows none \\
        --policy desk-hour=runs/ablation/seed0/ldm_sbert --out benchmarks/results/calvin_vs_desk.json
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from el3dd_core.evaluation.envs import ENV_NAMES
from el3dd_core.evaluation.runner import EvalConfig, evaluate
from report import emit

BOUNDS = ("expert", "random")


def row(label: str, policy: str, env: str, res: dict) -> dict:
    return {"label": label, "policy": policy, "env": env, "chains": res["chains"], "errors": res["errors"],
            "success_rates": [round(x, 3) for x in res["success_rates"]], "avg_len": round(res["avg_len"], 3),
            "intervals": {k: (v if not isinstance(v, list) else [round(x, 3) for x in v])
                          for k, v in res["intervals"].items() if k in ("success_1", "avg_len")},
            "instructions": res.get("instructions", res["config"].get("instructions")),
            "chain_seconds": res.get("chain_seconds"), "env_steps": res.get("env_steps")}


def table(rows: list[dict]) -> str:
    lines = ["| agent | env | success@1 [95 %] | 2 | 3 | 4 | 5 | avg len [95 %] | chains |", "|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        s1 = r["intervals"]["success_1"]
        al = r["intervals"]["avg_len"]
        rates = " | ".join(f"{100 * x:.0f} %" for x in r["success_rates"][1:])
        lines.append(f"| {r['label']} | {r['env']} | {100 * r['success_rates'][0]:.0f} % [{100 * s1[0]:.0f}, {100 * s1[1]:.0f}] | "
                     f"{rates} | {r['avg_len']:.2f} [{al[0]:.2f}, {al[1]:.2f}] | {r['chains']} |")
    return "\n".join(lines)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--chains", type=int, default=100)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--work", type=Path, required=True, help="evaluation folders (resumed)")
    ap.add_argument("--rows", default="expert,random", help="bounds to evaluate: expert,random or none")
    ap.add_argument("--policy", action="append", default=[], metavar="LABEL=RUN", help="a trained run to evaluate too")
    ap.add_argument("--envs", default="desk,calvin", help="simulators, in order")
    ap.add_argument("--calvin-config", default=None)
    ap.add_argument("--out", type=Path, default=None)
    args = ap.parse_args()
    envs = [e for e in args.envs.split(",") if e]
    if any(e not in ENV_NAMES for e in envs):
        raise SystemExit(f"--envs: choose from {', '.join(ENV_NAMES)}")
    agents = [(b, b) for b in ([] if args.rows == "none" else args.rows.split(","))]
    if any(a not in BOUNDS for a, _ in agents):
        raise SystemExit(f"--rows: choose from {', '.join(BOUNDS)} or none")
    for spec in args.policy:
        label, _, run = spec.partition("=")
        if not run:
            raise SystemExit(f"--policy {spec!r}: give LABEL=RUN")
        agents.append((label, run))
    previous = json.loads(args.out.read_text()) if args.out is not None and args.out.exists() else {}
    rows = {(r["label"], r["env"]): r for r in previous.get("rows", [])}
    for label, policy in agents:
        for env in envs:
            cfg = EvalConfig(policy=policy, env=env, chains=args.chains,
                             calvin_config=args.calvin_config if env == "calvin" else None)
            res = evaluate(cfg, args.work / f"{label}-{env}", workers=args.workers)
            rows[(label, env)] = row(label, policy, env, res)
            ordered = sorted(rows.values(), key=lambda r: (r["label"], envs.index(r["env"]) if r["env"] in envs else 9))
            shared = {k: v for k, v in res["protocol"].items() if k not in ("env", "calvin_config")}  # env: per row
            report = {"benchmark": "calvin_vs_desk", "protocol": shared, "rows": ordered, "table": table(ordered)}
            emit(report, args.out)


if __name__ == "__main__":
    main()
