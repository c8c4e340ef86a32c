"""Evaluation results: the per-chain JSONL log (resumable, shardable) and CALVIN's summary.

Each finished chain is appended to ``chains-<i>-of-<n>.jsonl`` as one line and flushed, so an
interrupted evaluation loses at most the chains in flight. ``eval_config.json`` pins what the
log was produced with; resuming or merging under a different configuration is refused rather
than mixing results.
"""

from __future__ import annotations

import json
import os
from pathlib import Path

from el3dd_core.io import write_json
from el3dd_core.tasks.symbolic import TASK_NAMES


class ResultsError(ValueError):
    pass


# What a folder evaluated before a pinned setting existed was evaluated with: before ``instructions``,
# every subtask was told el3dd's held-out desk sentence.
LEGACY = {"instructions": "desk"}


def with_legacy(config: dict) -> dict:
    """A pinned config with the settings that folders from before them ran with filled in."""
    return {**LEGACY, **config}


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


def summarize(records: list[dict], config: dict, contexts: dict[str, dict] | None = None) -> dict:
    """CALVIN's numbers: success rate of 1..5 subtasks in a row, average length, per-task counts,
    and the numerics contexts the chains ran in."""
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
