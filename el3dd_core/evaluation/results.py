"""Evaluation results: the per-chain JSONL log (resumable, shardable) and CALVIN's summary.

Each finished chain is appended to ``chains-<i>-of-<n>.jsonl`` as one line and flushed, so an
interrupted evaluation loses at most the chains in flight. ``eval_config.json`` pins what the
log was produced with; resuming or merging under a different configuration is refused rather
than mixing results.

A summary states its protocol (env, chains, step budget, instruction set, seed) and 95 % intervals
for avg len and success@1 (``intervals``), recomputed from the chains whenever shards are merged.
"""

from __future__ import annotations

import json
import math
import os
from pathlib import Path

import numpy as np

from el3dd_core.io import write_json
from el3dd_core.tasks.symbolic import TASK_NAMES


class ResultsError(ValueError):
    pass


# What a folder evaluated before a pinned setting existed was evaluated with: before ``instructions``,
# every subtask was told el3dd's held-out desk sentence.
LEGACY = {"instructions": "desk"}


def with_legacy(config: dict) -> dict:
    """A pinned config with the settings that folders from before them ran with filled in. Older
    folders pinned a run folder as given, which then meant its ``final`` weights."""
    config = {**LEGACY, **config}
    run = Path(str(config.get("policy", "")))
    if run.is_absolute() and not (run / "processor.json").exists() and (run / "final" / "processor.json").exists():
        config["policy"] = str(run / "final")
    return config


def _instruction_set(name: str) -> str:
    from el3dd_core.tasks.instructions import INSTRUCTION_SET_NAMES

    return f"--instructions {name} ({INSTRUCTION_SET_NAMES.get(name, 'not an instruction set')})"


def chains_file(out: Path, shard: tuple[int, int]) -> Path:
    return Path(out) / f"chains-{shard[0]}-of-{shard[1]}.jsonl"


def read_chains(path: Path) -> list[dict]:
    """Finished chains of one log; a torn last line (the process died mid-write) is dropped."""
    if not path.exists():
        return []
    records, lines = [], path.read_text().split("\n")
    for n, line in enumerate(lines):
        if not line.strip():
            continue
        try:
            records.append(json.loads(line))
        except json.JSONDecodeError:
            if n >= len(lines) - 2:  # the last line: torn write
                break
            raise ResultsError(f"{path}:{n + 1}: not a JSON line") from None
    return records


class ChainLog:
    """Append-only JSONL of finished chains."""

    def __init__(self, path: Path):
        self.path = Path(path)
        self.done = {r["index"]: r for r in read_chains(self.path)}
        if self.path.exists():  # rewrite without a torn tail before appending
            tmp = self.path.with_suffix(".jsonl.tmp")
            tmp.write_text("".join(json.dumps(r) + "\n" for r in self.done.values()))
            os.replace(tmp, self.path)

    def append(self, record: dict) -> None:
        with open(self.path, "a") as f:
            f.write(json.dumps(record) + "\n")
            f.flush()
            os.fsync(f.fileno())
        self.done[record["index"]] = record


def write_context(out: Path, context: dict) -> None:
    """Add a numerics context (``el3dd_core.numerics``) to ``out/numerics.json``: id -> what it stands for."""
    contexts = read_contexts(out)
    contexts[context["id"]] = {k: v for k, v in context.items() if k != "id"}
    write_json(Path(out) / "numerics.json", contexts)


def read_contexts(folder: Path) -> dict[str, dict]:
    """``folder/numerics.json`` (empty for folders from before it); a broken one is an error, not ignored."""
    path = Path(folder) / "numerics.json"
    if not path.exists():
        return {}
    try:
        contexts = json.loads(path.read_text())
    except json.JSONDecodeError as e:
        raise ResultsError(f"{path}: not JSON ({e.msg})") from None
    if not isinstance(contexts, dict) or not all(isinstance(v, dict) for v in contexts.values()):
        raise ResultsError(f"{path}: not a map of numerics context ids to contexts")
    return contexts


def numerics_summary(records: list[dict], contexts: dict[str, dict]) -> dict[str, dict]:
    """Which contexts the chains ran in and how many each; chains of logs from before the stamp
    count under "unrecorded"."""
    counts: dict[str, int] = {}
    for r in records:
        key = r.get("numerics") or "unrecorded"
        counts[key] = counts.get(key, 0) + 1
    return {k: {**contexts.get(k, {}), "chains": c} for k, c in sorted(counts.items())}


Z_95 = 1.959963984540054  # the standard normal's 97.5 % quantile
BOOTSTRAP_RESAMPLES = 10_000
BOOTSTRAP_SEED = 0
INTERVAL_METHOD = (f"95 %: success_1 Wilson score interval over chains; avg_len percentile bootstrap over chains "
                   f"({BOOTSTRAP_RESAMPLES} resamples, numpy default_rng({BOOTSTRAP_SEED}))")


def wilson_interval(successes: int, n: int, z: float = Z_95) -> list[float] | None:
    """The Wilson score interval of a success rate: ``successes`` of ``n`` chains (None for no chains).

    Why Wilson rather than the normal (Wald) interval p +- z sqrt(p(1-p)/n): success@1 of a weak policy
    is near 0 and of the expert near 1, where Wald's interval has zero width at 0 or 1 and leaves [0, 1];
    Wilson's stays inside [0, 1], has close to its nominal coverage down to a few chains, and is what
    inverting the score test gives."""
    if n <= 0:
        return None
    p = successes / n
    centre = (p + z * z / (2 * n)) / (1 + z * z / n)
    half = z / (1 + z * z / n) * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n))
    return [max(0.0, centre - half), min(1.0, centre + half)]


def bootstrap_interval(values, resamples: int = BOOTSTRAP_RESAMPLES, seed: int = BOOTSTRAP_SEED,
                       level: float = 0.95) -> list[float] | None:
    """The percentile bootstrap interval of the mean of ``values`` (one per chain; None for none).

    Each resample draws len(values) chains with replacement; a resample's mean depends only on how many
    of each distinct value it drew, so the counts are drawn at once (multinomial with the observed
    frequencies), which is the same bootstrap at the cost of ``resamples`` x 6 numbers for CALVIN's
    lengths 0..5. ``default_rng(seed)`` fixes it: a summary and its recomputation from the same chains
    (a merge, a resume) give the same interval.

    Why a bootstrap rather than a t interval: a chain's length is bounded to 0..5 and far from normal
    (it piles up at 0 for a weak policy and at 5 for the expert), and at the tens to hundreds of chains
    a desk evaluation runs, a t interval is symmetric about a skewed mean and can leave [0, 5]; the
    percentile bootstrap stays within the lengths observed and follows the skew. From 100 chains on the
    two agree to about 0.01; at 20 the bootstrap is a little narrower (it resamples with the observed
    spread, not the n - 1 corrected one), the percentile bootstrap's known optimism at few chains.
    Neither widens when every chain has the same length: then the interval is the point, and only more
    chains (or another seed) say more."""
    v = np.asarray(values, dtype=np.float64)
    n = len(v)
    if n == 0:
        return None
    levels, counts = np.unique(v, return_counts=True)
    draws = np.random.default_rng(seed).multinomial(n, counts / n, size=resamples)
    means = draws @ levels / n
    lo, hi = np.quantile(means, [(1 - level) / 2, (1 + level) / 2])
    return [float(lo), float(hi)]


def intervals(records: list[dict]) -> dict:
    """95 % intervals over the chains: ``avg_len`` (bootstrap) and ``success_1`` (Wilson)."""
    lengths = [r["success"] for r in records]
    return {"avg_len": bootstrap_interval(lengths), "success_1": wilson_interval(sum(l >= 1 for l in lengths), len(lengths)),
            "level": 0.95, "method": INTERVAL_METHOD}


def protocol(config: dict, chains: int) -> dict:
    """What the numbers were measured under: env, chains (``chains`` evaluated of CALVIN's first
    ``protocol_chains``), step budget, instruction set, the sampling seed, and the shard when sharded."""
    config = with_legacy(config)
    out = {"env": config.get("env"), "chains": chains, "protocol_chains": config.get("chains", chains),
           "step_budget": config.get("step_budget"), "instructions": config["instructions"], "seed": config.get("seed")}
    if config.get("calvin_config") is not None:
        out["calvin_config"] = config["calvin_config"]
    shard = config.get("shard")
    if shard is not None and shard[1] > 1:
        out["shard"] = list(shard)
    return out


def summarize(records: list[dict], config: dict, contexts: dict[str, dict] | None = None) -> dict:
    """CALVIN's numbers: success rate of 1..5 subtasks in a row, average length, per-task counts,
    the numerics contexts the chains ran in, the protocol and 95 % intervals (``intervals``)."""
    n = len(records)
    lengths = [r["success"] for r in records]
    per_task = {t: {"success": 0, "total": 0} for t in TASK_NAMES}
    for r in records:
        for s in r["subtasks"]:
            per_task[s["task"]]["total"] += 1
            per_task[s["task"]]["success"] += int(s["success"])
    return {
        "chains": n,
        "success_rates": [sum(l >= k for l in lengths) / n if n else 0.0 for k in range(1, 6)],
        "avg_len": sum(lengths) / n if n else 0.0,
        "per_task": {t: c for t, c in per_task.items() if c["total"]},
        "errors": sum(r.get("error") is not None for r in records),
        "env_steps": sum(r.get("env_steps", 0) for r in records),
        "chain_seconds": sum(r.get("seconds", 0.0) for r in records),
        "numerics": numerics_summary(records, contexts or {}),
        "instructions": with_legacy(config)["instructions"],
        "protocol": protocol(config, n),
        "intervals": intervals(records),
        "config": config,
    }


def check_config(out: Path, config: dict) -> None:
    """Pin the configuration of ``out``; a different one is refused (shards may differ in shard only)."""
    path = Path(out) / "eval_config.json"
    if path.exists():
        old = with_legacy(json.loads(path.read_text()))
        if old["instructions"] != config.get("instructions", old["instructions"]):
            raise ResultsError(f"{out}: holds an evaluation with {_instruction_set(old['instructions'])}, not "
                               f"{_instruction_set(config['instructions'])}; use another --out or "
                               f"--instructions {old['instructions']}")
        diff = sorted(k for k in set(old) | set(config) if old.get(k) != config.get(k))
        if diff:
            raise ResultsError(f"{out}: holds an evaluation with a different {', '.join(diff)}; "
                               "use another --out or the same settings")
    else:
        write_json(path, config)


def read_evaluation(folder: Path) -> tuple[dict, dict[int, dict]]:
    """An evaluation folder's pinned config and its finished chains (all shards' logs) by chain index."""
    folder = Path(folder)
    cfg_path = folder / "eval_config.json"
    if not cfg_path.exists():
        raise ResultsError(f"{folder}: no eval_config.json (not an el3dd evaluation folder)")
    try:
        cfg = json.loads(cfg_path.read_text())
    except json.JSONDecodeError as e:
        raise ResultsError(f"{cfg_path}: not JSON ({e.msg})") from None
    if not isinstance(cfg, dict):
        raise ResultsError(f"{cfg_path}: not an evaluation config")
    cfg = with_legacy(cfg)
    records: dict[int, dict] = {}
    for f in sorted(folder.glob("chains-*-of-*.jsonl")):
        for r in read_chains(f):
            records.setdefault(r["index"], r)
    return cfg, records


def merge(dirs: list[Path], out: Path) -> dict:
    """Merge the shard logs of one evaluation (any number of folders) into ``out/results.json``."""
    configs, records, contexts = [], {}, {}
    for d in dirs:
        cfg, found = read_evaluation(d)
        contexts.update(read_contexts(d))
        configs.append((Path(d), cfg))
        for i, r in found.items():
            records.setdefault(i, r)
    base = {k: v for k, v in configs[0][1].items() if k != "shard"}
    for d, cfg in configs[1:]:
        other = {k: v for k, v in cfg.items() if k != "shard"}
        if other["instructions"] != base["instructions"]:
            raise ResultsError(f"{d}: evaluated with {_instruction_set(other['instructions'])}, {configs[0][0]} with "
                               f"{_instruction_set(base['instructions'])}; merge the shards of one evaluation")
        if other != base:
            diff = sorted(k for k in set(base) | set(other) if base.get(k) != other.get(k))
            raise ResultsError(f"{d}: evaluated with a different {', '.join(diff)} than {configs[0][0]}")
    stamped = sorted({r["instructions"] for r in records.values() if "instructions" in r} - {base["instructions"]})
    if stamped:  # a log copied in from another evaluation
        raise ResultsError(f"chains told --instructions {stamped[0]} are in folders pinned to --instructions "
                           f"{base['instructions']}; merge evaluations of one instruction set")
    missing = sorted(set(range(base["chains"])) - set(records))
    if missing:
        raise ResultsError(f"{len(missing)} of {base['chains']} chains have no result yet (first: {missing[0]}); "
                           "finish every shard before merging")
    summary = summarize([records[i] for i in sorted(records)], base, contexts)
    for context in contexts.items():
        write_context(out, {"id": context[0], **context[1]})
    write_json(Path(out) / "results.json", summary)
    return summary
