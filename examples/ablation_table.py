"""The paper's ablation table from examples/ablation.sh's folder: ``python examples/ablation_table.py OUT``.

OUT holds the runs (``OUT/seedS/ROW``) and their evaluations (``OUT/eval/seedS/ROW``, ``el3dd evaluate``
folders) of the rows baseline, sbert, lseg, sbert_lseg, ldm, ldm_sbert and el3dd. From what has been
measured so far (evaluations with a results.json) it writes ``OUT/table.md`` and ``OUT/table.json`` and
prints the markdown:

- the table in the paper's format (model, S-BERT, LSeg, LDM, success at 1..5, Avg. Len.), each cell the mean
  over the training seeds measured with a 95 % interval over the seeds (Student's t); a row measured at one
  seed gives that seed's numbers with intervals over its chains instead (Wilson's for the success rates, a
  bootstrap for avg len). Rows not measured say why: the LSeg rows need LSeg's checkpoint.
- a paired test per component against the row without it, paired by (seed, chain) on the same chains: an
  exact McNemar test on first-subtask success pooled over the seeds, and a paired bootstrap over the pairs
  of the avg-len difference (10000 resamples, a fixed seed), with the smallest difference the design detects;
- the paper's orderings, pair by pair: whether they hold here and by how much;
- the protocol (env, chains, step budget, sentences, evaluation seed), the training seeds and budget, the
  text encoders and the hardware.

Every evaluation must share one protocol (everything evaluate pins but the policy): otherwise it stops and
names the folder. The statistics are el3dd's own (el3dd_core.evaluation.results) and benchmarks/desk_stats.py's.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path
from statistics import NormalDist

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "benchmarks"))

from desk_stats import exact_mcnemar, pair, significant, spread  # noqa: E402
from report import machine  # noqa: E402

from el3dd_core.evaluation.results import (  # noqa: E402
    BOOTSTRAP_RESAMPLES, BOOTSTRAP_SEED, Z_95, ResultsError, bootstrap_interval, read_contexts, read_evaluation,
    wilson_interval)
from el3dd_core.io import atomic_path, write_json  # noqa: E402
from el3dd_core.tasks.instructions import INSTRUCTION_SET_NAMES  # noqa: E402

# key, the paper's name, S-BERT, LSeg, LDM, the paper's avg len (its ablation table; None: no such row in the paper)
ROWS = [("baseline", "3DDA (baseline)", False, False, False, 3.34),
        ("sbert", "+ S-BERT", True, False, False, 3.37),
        ("lseg", "+ LSeg", False, True, False, 3.50),
        ("sbert_lseg", "+ S-BERT + LSeg", True, True, False, 3.58),
        ("ldm", "LDM", False, False, True, 3.90),
        ("ldm_sbert", "LDM + S-BERT", True, False, True, None),
        ("el3dd", "EL3DD", True, True, True, 4.09)]
NAMES = {key: name for key, name, *_ in ROWS}
PAPER = {key: row[-1] for key, *row in ROWS}
LSEG_ROWS = {key for key, _, _, lseg, _, _ in ROWS if lseg}
# One component added: (with, without, what the difference measures).
PAIRS = [("sbert", "baseline", "S-BERT on the baseline"),
         ("ldm", "baseline", "LDM on the baseline"),
         ("ldm_sbert", "ldm", "S-BERT on top of LDM"),
         ("ldm_sbert", "sbert", "LDM on top of S-BERT"),
         ("lseg", "baseline", "LSeg on the baseline"),
         ("sbert_lseg", "sbert", "LSeg on top of S-BERT"),
         ("sbert_lseg", "lseg", "S-BERT on top of LSeg"),
         ("el3dd", "ldm_sbert", "LSeg on top of LDM + S-BERT"),
         ("el3dd", "sbert_lseg", "LDM on top of S-BERT + LSeg")]
NEEDS_LSEG = "not measured: needs LSeg's demo_e200.ckpt"
# 80 % power at two-sided alpha 0.05: a difference of (z_0.975 + z_0.8) standard errors, about 2.8.
DETECTABLE_SE = Z_95 + NormalDist().inv_cdf(0.8)
# What one evaluation of CALVIN's 1000 chains resolves: chain lengths spread about 1.5, so its 95 % interval
# on avg len is about +-1.96 * 1.5 / sqrt(1000) = +-0.1.
CALVIN_NOISE = 0.1


# --- reading ---------------------------------------------------------------------------------------------------

def seeds_in(folder: Path) -> list[int]:
    return sorted(int(d.name[4:]) for d in folder.glob("seed*") if d.is_dir() and d.name[4:].isdigit())


def read_json(path: Path) -> dict | None:
    try:
        return json.loads(path.read_text())
    except (OSError, json.JSONDecodeError):
        return None


def policy_folder(run: Path) -> Path:
    return run / "final" if (run / "final").is_dir() else run / "final_ema"


def random_lseg(run: Path) -> bool:
    """Whether a run's LSeg backbone had no real weights (older ablations trained a tiny random one)."""
    config = read_json(policy_folder(run) / "config.json") or {}
    return config.get("backbone") == "lseg" and (config.get("backbone_weights") in (None, "random")
                                                 or config.get("lseg_size") == "tiny")


def read_measurement(folder: Path, seed: int) -> dict:
    """A finished evaluation: its results.json, pinned config and chain records by index."""
    results = read_json(folder / "results.json")
    if results is None:
        raise SystemExit(f"{folder}/results.json: not readable JSON")
    try:
        config, records = read_evaluation(folder)
    except ResultsError as e:
        raise SystemExit(str(e)) from None
    n = int(config["chains"])
    missing = sorted(set(range(n)) - set(records))
    if missing:
        raise SystemExit(f"{folder}: {len(missing)} of {n} chains have no record (first: {missing[0]}) though results.json exists")
    records = {i: records[i] for i in range(n)}
    return {"seed": seed, "folder": folder, "results": results, "config": config, "records": records,
            "lengths": [records[i]["success"] for i in range(n)]}


def read_all(out: Path) -> tuple[dict[str, dict[int, dict]], dict[str, str]]:
    """-> ({row: {seed: measurement}}, {row: why it is left out}) over OUT/eval/seed*/ROW."""
    measured: dict[str, dict[int, dict]] = {key: {} for key, *_ in ROWS}
    excluded: dict[str, str] = {}
    for seed in seeds_in(out / "eval"):
        for key, *_ in ROWS:
            folder = out / "eval" / f"seed{seed}" / key
            if not (folder / "results.json").exists():
                continue
            if key in LSEG_ROWS and random_lseg(out / f"seed{seed}" / key):
                excluded[key] = "not measured: trained with a random LSeg, which measures nothing about the paper's claim"
                continue
            measured[key][seed] = read_measurement(folder, seed)
    return measured, excluded


def check_one_protocol(measured: dict[str, dict[int, dict]]) -> dict:
    """The config every evaluation pinned, less its policy and shard; stops on the first that differs."""
    base, where = None, None
    for by_seed in measured.values():
        for m in by_seed.values():
            cfg = {k: v for k, v in m["config"].items() if k not in ("policy", "shard")}
            if base is None:
                base, where = cfg, m["folder"]
            elif cfg != base:
                diff = sorted(k for k in set(cfg) | set(base) if cfg.get(k) != base.get(k))
                raise SystemExit(f"{m['folder']}: evaluated with a different {', '.join(diff)} than {where}; every row "
                                 "at every seed must be evaluated on the same chains, sentences and seed")
    if base is None:
        raise SystemExit("no results.json in any OUT/eval/seedS/ROW folder: nothing measured yet")
    return base


# --- statistics --------------------------------------------------------------------------------------------------

def within(stat: dict, top: float) -> dict:
    """A t interval cut to what can be measured (0..1 for a rate, 0..5 for avg len): with few seeds it can
    reach past either end."""
    if stat["ci95"]:
        stat["ci95"] = [max(0.0, stat["ci95"][0]), min(top, stat["ci95"][1])]
    return stat


def row_statistics(by_seed: dict[int, dict]) -> dict:
    """Mean over the seeds with a t interval; at one seed its value with intervals over its chains."""
    runs = [by_seed[s] for s in sorted(by_seed)]
    per_seed = [{"seed": m["seed"], "success_rates": m["results"]["success_rates"], "avg_len": m["results"]["avg_len"],
                 "chains": m["results"]["chains"]} for m in runs]
    if len(runs) >= 2:
        rates = [within(spread([p["success_rates"][k] for p in per_seed]), 1) for k in range(5)]
        avg = within(spread([p["avg_len"] for p in per_seed]), 5)
        interval = "95 % Student t over training seeds, cut to the possible range"
    else:
        lengths, n = runs[0]["lengths"], len(runs[0]["lengths"])
        rates = [{"mean": per_seed[0]["success_rates"][k], "sd": None,
                  "ci95": wilson_interval(sum(x >= k + 1 for x in lengths), n)} for k in range(5)]
        avg = {"mean": per_seed[0]["avg_len"], "sd": None, "ci95": bootstrap_interval(lengths)}
        interval = (f"1 seed: 95 % Wilson over chains (success rates), bootstrap over chains "
                    f"({BOOTSTRAP_RESAMPLES} resamples, seed {BOOTSTRAP_SEED}) (avg len)")
    return {"seeds": [p["seed"] for p in per_seed], "per_seed": per_seed, "success_rates": rates, "avg_len": avg,
            "interval": interval}


def paired(with_row: dict[int, dict], without_row: dict[int, dict]) -> dict | None:
    """Two rows paired by (seed, chain) over the seeds both measured (None: none)."""
    seeds = sorted(set(with_row) & set(without_row))
    if not seeds:
        return None
    only_with = only_without = both = 0
    diffs, per_seed = [], []
    for s in seeds:
        a, b = with_row[s], without_row[s]
        p = pair((a["config"], a["records"]), (b["config"], b["records"]))
        only_with, only_without, both = only_with + p["first_only_A"], only_without + p["first_only_B"], both + p["both"]
        d = [a["records"][i]["success"] - b["records"][i]["success"] for i in sorted(a["records"])]
        diffs += d
        per_seed.append({"seed": s, "chains": p["chains"], "avg_len_difference": sum(d) / len(d),
                         "first_only_with": p["first_only_A"], "first_only_without": p["first_only_B"]})
    ci = bootstrap_interval(diffs)
    se = (ci[1] - ci[0]) / (2 * Z_95)  # None below: every pair differed alike, so the bootstrap has no spread
    out = {"seeds": seeds, "pairs": len(diffs), "first_only_with": only_with, "first_only_without": only_without,
           "first_both": both, "exact_mcnemar_p": significant(exact_mcnemar(only_with, only_without)),
           "avg_len_difference": sum(diffs) / len(diffs), "ci95_paired_bootstrap": ci, "standard_error": se,
           "smallest_detectable_difference": DETECTABLE_SE * se if se > 0 else None, "per_seed": per_seed}
    if len(seeds) >= 2:
        out["over_seeds"] = spread([p["avg_len_difference"] for p in per_seed])
    return out


def ordering(key_with: str, key_without: str, p: dict) -> dict:
    """Whether the paper's order of two rows holds here, from the paired bootstrap's interval."""
    paper = round(PAPER[key_with] - PAPER[key_without], 2)
    d, (lo, hi) = p["avg_len_difference"], p["ci95_paired_bootstrap"]
    if paper > 0 and lo > 0 or paper < 0 and hi < 0:
        verdict = "holds"
    elif paper > 0 and hi < 0 or paper < 0 and lo > 0:
        verdict = "reversed"
    elif d * paper > 0:
        verdict = "same direction, not resolved (the interval includes 0)"
    elif d == 0:
        verdict = "no difference here, not resolved (the interval includes 0)"
    else:
        verdict = "opposite direction, not resolved (the interval includes 0)"
    sdd = p["smallest_detectable_difference"]
    out = {"with": key_with, "without": key_without, "paper_difference": paper, "difference": d, "ci95": [lo, hi],
           "verdict": verdict, "paper_difference_detectable": None if sdd is None else abs(paper) >= sdd}
    if "over_seeds" in p:
        out["ci95_over_seeds"] = p["over_seeds"]["ci95"]
    return out


# --- what the numbers were measured under ---------------------------------------------------------------------

def describe_encoder(spec: dict | None, name: str | None) -> str:
    spec = spec or {}
    if spec.get("kind") == "sbert":
        model = {"minilm": "all-MiniLM-L6-v2 (the packaged copy)",
                 "mpnet": "all-mpnet-base-v2 (from its registry wheels)"}.get(spec.get("model"), spec.get("model"))
        return f"S-BERT {model} (`{name}`)"
    if spec.get("kind") == "clip":
        return f"CLIP {spec.get('model')} text tokens, {spec.get('weights') or 'random'} weights (`{name}`)"
    return f"`{name}`"


def encoders(out: Path, measured: dict[str, dict[int, dict]]) -> dict:
    """The text embeddings each measured run read (its processor.json) and the dataset's (meta.json)."""
    text, sbert, datasets = {}, {}, set()
    for key, by_seed in measured.items():
        for seed in by_seed:
            run = out / f"seed{seed}" / key
            proc = read_json(policy_folder(run) / "processor.json") or {}
            text[describe_encoder(proc.get("text_encoder"), proc.get("text_embedding"))] = proc.get("text_encoder") or {}
            if proc.get("sbert_embedding"):
                sbert[describe_encoder(proc.get("sbert_encoder"), proc.get("sbert_embedding"))] = proc["sbert_encoder"]
            data = (read_json(run / "train_config.json") or {}).get("data")
            if data:
                datasets.add(str(data))
    dataset_embeddings = {d: (read_json(Path(d) / "meta.json") or {}).get("embeddings") for d in sorted(datasets)}
    return {"text_tokens": sorted(text), "text_kinds": sorted({v.get("kind", "?") for v in text.values()}),
            "sbert": sorted(sbert), "datasets": dataset_embeddings}


def budget(run: Path) -> dict:
    """A run's budget (its train_config.json) and the steps it trained (its last checkpoint)."""
    train = (read_json(run / "train_config.json") or {}).get("train", {})
    latest = run / "checkpoints" / "latest"
    trained = int(latest.read_text().strip().split("_")[-1]) if latest.exists() else None
    return {"steps": train.get("steps"), "max_minutes": train.get("max_minutes"), "recipe": train.get("recipe"),
            "seed": train.get("seed"), "trained_steps": trained}


def budgets(out: Path, measured: dict[str, dict[int, dict]]) -> dict:
    """Every measured run's budget, by row and seed; the VAEs' under "vae"."""
    rows = {key: {seed: budget(out / f"seed{seed}" / key) for seed in by_seed} for key, by_seed in measured.items() if by_seed}
    seeds = sorted({s for by_seed in measured.values() for s in by_seed})
    return {"rows": rows, "vae": {s: budget(out / f"seed{s}" / "vae") for s in seeds if (out / f"seed{s}" / "vae").exists()}}


def budget_line(budgets: dict) -> str:
    b = budgets["rows"]
    runs = [r for by_seed in b.values() for r in by_seed.values()]
    steps = sorted({r["steps"] for r in runs}, key=str)
    minutes = sorted({r["max_minutes"] for r in runs}, key=str)
    if minutes == [None]:
        budget = f"{', '.join(map(str, steps))} training steps per row, no wall-clock stop"
    else:
        budget = (f"a wall-clock budget of {', '.join(str(m) for m in minutes)} minutes per row "
                  f"(at most {', '.join(map(str, steps))} steps)")
    trained = "; ".join(f"{NAMES[k]} {'/'.join(str(by_seed[s]['trained_steps']) for s in sorted(by_seed))}"
                        for k, by_seed in b.items())
    recipes = sorted({str(r["recipe"]) for r in runs})
    vae = "/".join(str(v["trained_steps"]) for _, v in sorted(budgets["vae"].items()))
    return (f"recipe {', '.join(recipes)}; {budget}. Steps trained (by seed): {trained}"
            + (f"; the VAEs {vae}" if vae else ""))


def hardware(measured: dict[str, dict[int, dict]]) -> dict:
    """Where the evaluations ran (their numerics contexts) and where this table was written (report.py)."""
    contexts = {}
    for by_seed in measured.values():
        for m in by_seed.values():
            for c in read_contexts(m["folder"]).values():
                contexts[json.dumps(c, sort_keys=True)] = c
    return {"evaluations": list(contexts.values()), "table": machine()}


def hardware_line(hw: dict) -> str:
    evals = "; ".join(sorted({f"{c.get('cpu', '?')} ({c.get('cpu_capability', '?')}), {c.get('threads', '?')} threads "
                              f"per worker, torch {c.get('torch', '?')}" for c in hw["evaluations"]})) or "not recorded"
    t = hw["table"]
    here = f"{t.get('cpu')}, {t.get('logical_cpus')} logical CPUs" + (f", {', '.join(t['gpus'])}" if t.get("gpus") else "")
    return f"evaluations ran on {evals}; the table was written on {here}"


# --- the report ---------------------------------------------------------------------------------------------------

def percent(stat: dict) -> str:
    ci = stat["ci95"]
    return f"{100 * stat['mean']:.1f}%" + (f" [{100 * ci[0]:.1f}, {100 * ci[1]:.1f}]" if ci else "")


def length(stat: dict) -> str:
    ci = stat["ci95"]
    return f"{stat['mean']:.2f}" + (f" [{ci[0]:.2f}, {ci[1]:.2f}]" if ci else "")


def signed(x: float) -> str:
    return f"{x:+.2f}"


def detectable(p: dict) -> str:
    sdd = p["smallest_detectable_difference"]
    return "— (no spread in the differences)" if sdd is None else f"{sdd:.2f}"


def not_measured(out: Path, key: str, excluded: dict[str, str]) -> str:
    if key in excluded:
        return excluded[key]
    if key in LSEG_ROWS and not any((out / f"seed{s}" / key).exists() for s in seeds_in(out)):
        return NEEDS_LSEG
    return "not measured yet"


def build(out: Path) -> dict:
    measured, excluded = read_all(out)
    protocol = check_one_protocol(measured)
    rows = []
    for key, name, s, l, d, paper in ROWS:
        row = {"key": key, "model": name, "sbert": s, "lseg": l, "ldm": d, "paper_avg_len": paper}
        if measured[key]:
            row.update(measured=True, **row_statistics(measured[key]))
        else:
            row.update(measured=False, note=not_measured(out, key, excluded))
        rows.append(row)
    pairs = []
    for a, b, what in PAIRS:
        p = paired(measured[a], measured[b])
        entry = {"with": a, "without": b, "measures": what, "measured": p is not None}
        if p is None:
            missing = [k for k in (a, b) if not measured[k]]
            entry["note"] = (NEEDS_LSEG if any(not_measured(out, k, excluded) == NEEDS_LSEG for k in missing)
                             else "not measured yet" if missing else "no seed with both rows measured")
        else:
            entry.update(p)
            if PAPER[a] is not None and PAPER[b] is not None:
                entry["paper_ordering"] = ordering(a, b, p)
        pairs.append(entry)
    detectable = [p["smallest_detectable_difference"] for p in pairs if p["measured"] and p["smallest_detectable_difference"]]
    return {"protocol": {**protocol, "instruction_set": INSTRUCTION_SET_NAMES.get(protocol.get("instructions"), "?")},
            "training_seeds": sorted({s for by_seed in measured.values() for s in by_seed}),
            "training": budgets(out, measured), "encoders": encoders(out, measured), "rows": rows, "pairs": pairs,
            "smallest_detectable_difference": {"min": min(detectable), "max": max(detectable)} if detectable else None,
            "method": {"rows": "mean over training seeds, 95 % Student t interval; one seed: Wilson (success) and "
                               "percentile bootstrap over chains (avg len)",
                       "pairs": f"paired by (seed, chain): exact McNemar on first-subtask success pooled over seeds; "
                                f"percentile bootstrap of the mean avg-len difference over the pairs ({BOOTSTRAP_RESAMPLES} "
                                f"resamples, numpy default_rng({BOOTSTRAP_SEED})); smallest detectable difference "
                                f"{DETECTABLE_SE:.2f} x the standard error (the interval's width / {2 * Z_95:.2f}): 80 % "
                                f"power at two-sided alpha 0.05"},
            "hardware": hardware(measured)}


def render(t: dict) -> str:
    proto = t["protocol"]
    lines = ["| model | S-BERT | LSeg | LDM | 1 | 2 | 3 | 4 | 5 | Avg. Len. | seeds | paper Avg. Len. |",
             "|---|---|---|---|---|---|---|---|---|---|---|---|"]
    mark = lambda b: "x" if b else ""
    for r in t["rows"]:
        head = f"| {r['model']} | {mark(r['sbert'])} | {mark(r['lseg'])} | {mark(r['ldm'])} |"
        paper = "" if r["paper_avg_len"] is None else f"{r['paper_avg_len']:.2f}"
        if r["measured"]:
            cells = " | ".join(percent(x) for x in r["success_rates"])
            seeds = str(len(r["seeds"])) if len(r["seeds"]) > 1 else "1 seed"
            lines.append(f"{head} {cells} | {length(r['avg_len'])} | {seeds} | {paper} |")
        else:
            lines.append(f"{head} {r['note']} |  |  |  |  |  | 0 | {paper} |")
    lines += ["", "Each cell: the mean over the training seeds measured, with its 95 % interval over the seeds (Student's "
                  "t); a row of 1 seed gives that seed's numbers with 95 % intervals over its chains (Wilson's for the "
                  f"success rates, a bootstrap of {BOOTSTRAP_RESAMPLES} resamples for avg len). A t interval is cut "
                  "to the possible range (0 to 100 %, 0 to 5). paper Avg. Len.: the EL3DD paper's ablation table, on "
                  "CALVIN; it has no LDM + S-BERT row."]
    enc = t["encoders"]
    if enc["text_kinds"] == ["sbert"]:
        every = " in every row" if len(enc["text_tokens"]) == 1 else ""
        text = (f"Text tokens: {' / '.join(enc['text_tokens'])}{every}, an S-BERT sentence vector in place of "
                "CLIP's per-token features (no CLIP text weights can be had offline)")
    else:
        text = f"Text tokens: {' / '.join(enc['text_tokens'])}"
    if len(enc["text_tokens"]) > 1:
        text += " (the rows differ in their text tokens: they are not one comparison)"
    lines.append("")
    lines.append(text + ".")
    if enc["sbert"]:
        same = set(enc["sbert"]) == set(enc["text_tokens"])
        lines.append(f"S-BERT (the S-BERT rows): {' / '.join(enc['sbert'])}"
                     + (": the same model as the text tokens, so + S-BERT combines it with itself and tests the "
                        "mechanism only." if same else "."))
    for data, names in enc["datasets"].items():
        lines.append(f"Dataset {data}: embeddings {', '.join(names) if names else 'unknown (no meta.json)'}.")
    calvin = f", CALVIN config {proto['calvin_config']}" if proto.get("calvin_config") else ""
    lines += ["", f"Protocol: env {proto.get('env')}{calvin}, CALVIN's first {proto.get('chains')} protocol chains (5 "
                  f"subtasks each), {proto.get('step_budget')} env steps per subtask, --instructions "
                  f"{proto.get('instructions')} ({proto['instruction_set']}), evaluation seed {proto.get('seed')}, "
                  f"plan pace {proto.get('plan_pace')}: the same for every row and seed.",
              f"Training seeds: {', '.join(map(str, t['training_seeds']))} (each its own VAE); "
              f"{budget_line(t['training'])}.",
              f"Hardware: {hardware_line(t['hardware'])}."]
    lines += ["", "## Paired tests per component", "",
              "| component | with | without | seeds | pairs | first subtask: only with / only without / both | exact "
              "McNemar p | Δ avg len [95 % paired bootstrap] | Δ over seeds [95 % t] | smallest detectable Δ |",
              "|---|---|---|---|---|---|---|---|---|---|"]
    for p in t["pairs"]:
        head = f"| {p['measures']} | {NAMES[p['with']]} | {NAMES[p['without']]} |"
        if not p["measured"]:
            lines.append(f"{head} {p['note']} |  |  |  |  |  |  |")
            continue
        lo, hi = p["ci95_paired_bootstrap"]
        seeds = p.get("over_seeds")
        over = f"{signed(seeds['mean'])} [{signed(seeds['ci95'][0])}, {signed(seeds['ci95'][1])}]" if seeds else "1 seed"
        lines.append(f"{head} {len(p['seeds'])} | {p['pairs']} | {p['first_only_with']} / {p['first_only_without']} / "
                     f"{p['first_both']} | {p['exact_mcnemar_p']} | {signed(p['avg_len_difference'])} [{signed(lo)}, "
                     f"{signed(hi)}] | {over} | {detectable(p)} |")
    lines += ["", "Paired by (seed, chain): both rows of a pair trained with the same seed and evaluated on the same "
                  "chain. McNemar counts the chains whose first subtask only one of the two solved, pooled over the "
                  f"seeds. The bootstrap resamples the pairs ({BOOTSTRAP_RESAMPLES} resamples, fixed seed): it says how "
                  "surely these trained policies differ on these chains; the interval over seeds (2 seeds or more) "
                  "also holds the spread between training runs. Smallest detectable Δ: the avg-len difference this "
                  f"design finds with 80 % power at two-sided α = 0.05, {DETECTABLE_SE:.2f} × the standard error of "
                  f"the paired difference (its bootstrap interval's width / {2 * Z_95:.2f})."]
    lines += ["", "## The paper's orderings", ""]
    for p in t["pairs"]:
        o = p.get("paper_ordering")
        if o is None:
            continue
        lo, hi = o["ci95"]
        seeds = f"; over seeds {signed(p['over_seeds']['mean'])} [{signed(o['ci95_over_seeds'][0])}, " \
                f"{signed(o['ci95_over_seeds'][1])}]" if "ci95_over_seeds" in o else ""
        small = "" if o["paper_difference_detectable"] in (True, None) else \
            f" The paper's difference is below the smallest this design detects ({detectable(p)})."
        lines.append(f"- {NAMES[o['with']]} over {NAMES[o['without']]}: paper {signed(o['paper_difference'])} "
                     f"({PAPER[o['with']]:.2f} against {PAPER[o['without']]:.2f}); here {signed(o['difference'])} "
                     f"[{signed(lo)}, {signed(hi)}]{seeds}: {o['verdict']}.{small}")
    unpaired = [f"{NAMES[p['with']]} over {NAMES[p['without']]}" for p in t["pairs"]
                if not p["measured"] and PAPER[p["with"]] is not None and PAPER[p["without"]] is not None]
    if unpaired:
        lines.append(f"- Not measured here: {'; '.join(unpaired)}.")
    sdd = t["smallest_detectable_difference"]
    gain = PAPER["sbert"] - PAPER["baseline"]
    noise = (f"The paper's S-BERT gain, {signed(gain)}, is below CALVIN's own evaluation noise (about ±{CALVIN_NOISE} "
             "avg len, the 95 % interval of one 1000-chain evaluation)")
    if sdd:
        span = f"{sdd['min']:.2f}" if round(sdd["min"], 2) == round(sdd["max"], 2) else f"{sdd['min']:.2f} to {sdd['max']:.2f}"
        verdict = (" and below the smallest difference this design detects: neither the paper's table nor this one "
                   "resolves it" if sdd["min"] > gain else ": the paper's table does not resolve it")
        lines += ["", f"Smallest avg-len difference this design detects (80 % power, α = 0.05): {span}, by pair. "
                      f"{noise}{verdict}."]
    else:
        lines += ["", "Smallest avg-len difference this design detects: not known yet (no paired difference measured "
                      f"so far has any spread). {noise}: the paper's table does not resolve it."]
    return "\n".join(lines) + "\n"


def main(out: Path) -> str:
    table = build(out)
    text = render(table)
    write_json(out / "table.json", json.loads(json.dumps(table, default=str)))
    with atomic_path(out / "table.md") as tmp:
        tmp.write_text(text)
    return text


if __name__ == "__main__":
    if len(sys.argv) != 2 or sys.argv[1].startswith("-"):
        raise SystemExit("usage: python examples/ablation_table.py OUT (examples/ablation.sh's folder)")
    print(main(Path(sys.argv[1])), end="")
