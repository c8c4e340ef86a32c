"""``el3dd evaluate``: CALVIN chains over W worker processes, sharded, resumable.

Chain i always runs with the same seeds in a fresh (desk) world, so results do not depend on the
shard split, on the order chains run in or on resuming. A learned policy's chains do depend on the
arithmetic's context, which a closed loop amplifies from the last bits: the CPU's vector instructions,
the torch build and the threads per worker (``worker_threads``: the cores split over the workers, so
``--workers`` changes it). Each chain is stamped with that context's id and ``numerics.json`` keeps
what the ids stand for (``el3dd_core.numerics``). Workers each own a simulator and a loaded agent;
a Python error inside a chain fails that chain with its reason, and a worker process that dies
is replaced, its chain retried once and then marked failed.
"""

from __future__ import annotations

import json
import os
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
from concurrent.futures.process import BrokenProcessPool
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Callable

from el3dd_core.evaluation.results import ChainLog, chains_file, check_config, read_contexts, summarize, write_context
from el3dd_core.evaluation.agents import REFERENCE_AGENTS
from el3dd_core.io import write_json


@dataclass
class EvalConfig:
    """policy: a policy folder, or expert | random | zero.
    env: desk | calvin. calvin_config: a CALVIN dataset split (its .hydra/merged_config.yaml) or None
        for calvin_env's own config.
    chains: CALVIN's first-N protocol chains (CALVIN's generator: 1000 is the benchmark).
    step_budget: env steps per subtask (CALVIN: 360; the 3DDA reference code allowed 1140).
    replan_every: steps of a predicted plan executed before planning again (None: the whole plan).
    inference_steps: denoising steps at inference (None: the policy's own).
    candidates: plans sampled per planning step; the medoid is executed (1: one sample, as 3DDA).
    inference: "eager" or "compiled" (``torch.compile`` of the denoiser: ~30 s to compile per
        worker, then faster steps; results match eager to rounding).
    plan_pace: metres per env step at which a plan's poses are executed: "policy" (the default: the
        policy's own, ``PolicyConfig.plan_pace``; the desk-cpu preset's is 0.012), None (one pose per
        step, as 3DDA) or a distance; see ``policy.pacing.paced_indices``.
    sampler: the reverse diffusion process (None: the policy's own, DDPM; "ddpm", "ddim", or
        "ddim-zero": DDIM from zero noise, one deterministic plan per observation); see
        ``diffusion.scheduler.inference_scheduler``.
    device: where a policy runs (``el3dd_core.devices``: auto, cpu, cuda, cuda:N). A GPU evaluation's
        plans agree with the CPU's to rounding, but a closed loop can amplify rounding, so a folder
        evaluated on a GPU resumes and merges with GPU shards only (CPU folders stay as they were).
    instructions: the sentence each subtask is told: "calvin" (the default: CALVIN's validation sentence
        of the task, ``new_playtable_validation.yaml``, as CALVIN's evaluation gives it) or "desk"
        (el3dd's held-out desk sentence, what evaluations gave before the option). Pinned: a folder
        from before the option was evaluated with "desk" and resumes only with it.
    shard: (i, n): this process evaluates chains i, i+n, i+2n, ...
    record: chain indices whose every step is recorded for ``el3dd visualize``.
    """

    policy: str
    env: str = "desk"
    calvin_config: str | None = None
    chains: int = 1000
    step_budget: int = 360
    replan_every: int | None = None
    inference_steps: int | None = None
    candidates: int = 1
    inference: str = "eager"
    seed: int = 0
    plan_pace: float | str | None = "policy"
    sampler: str | None = None
    device: str = "cpu"
    instructions: str = "calvin"
    shard: tuple[int, int] = (0, 1)
    record: tuple[int, ...] = ()

    def __post_init__(self):
        from el3dd_core.evaluation.envs import ENV_NAMES, EnvError

        if self.env not in ENV_NAMES:
            raise EnvError(f"unknown env {self.env!r}; choose from {', '.join(ENV_NAMES)}")
        if not 1 <= self.chains <= 1000:
            raise ValueError(f"chains must be in 1..1000 (CALVIN's protocol), got {self.chains}")
        if self.candidates < 1:
            raise ValueError(f"candidates must be >= 1, got {self.candidates}")
        from el3dd_core.policy.pacing import check_plan_pace

        check_plan_pace(self.plan_pace)
        from el3dd_core.diffusion.scheduler import SAMPLERS

        if self.sampler is not None and self.sampler not in SAMPLERS:
            raise ValueError(f"--sampler must be one of {', '.join(SAMPLERS)}, got {self.sampler!r}")
        if self.sampler == "ddim-zero" and self.candidates > 1:
            raise ValueError("--sampler ddim-zero draws one deterministic plan per observation: --candidates must be 1")
        if self.step_budget < 1:
            raise ValueError(f"step_budget must be >= 1, got {self.step_budget}")
        from el3dd_core.policy.inference import INFERENCE_MODES

        if self.inference not in INFERENCE_MODES:
            raise ValueError(f"inference must be one of {', '.join(INFERENCE_MODES)}, got {self.inference!r}")
        from el3dd_core.devices import check_device_name

        check_device_name(self.device)
        from el3dd_core.tasks.instructions import check_instruction_set

        check_instruction_set(self.instructions)
        i, n = self.shard
        if not (n >= 1 and 0 <= i < n):
            raise ValueError(f"shard must be i/n with 0 <= i < n, got {i}/{n}")
        bad = [r for r in self.record if not 0 <= r < self.chains]
        if bad:
            raise ValueError(f"recorded chain(s) {bad} outside 0..{self.chains - 1}")

    def resolved_plan_pace(self) -> float | None:
        """The pace the plans run at, and the one the workers' agents are given, so that what is pinned is
        what runs: "policy" read from the policy's config (None for the reference agents, which have no
        plans, and for a folder that is not a policy: loading it reports that)."""
        if self.plan_pace != "policy":
            return None if self.policy in REFERENCE_AGENTS else self.plan_pace
        if self.policy in REFERENCE_AGENTS:
            return None
        from el3dd_core.evaluation.agents import AgentError, resolve_policy_path

        try:
            raw = json.loads((resolve_policy_path(self.policy) / "config.json").read_text())
        except (AgentError, OSError, ValueError):
            return None
        return raw.get("plan_pace") if isinstance(raw, dict) else None  # PolicyConfig checks it on loading

    def pinned(self) -> dict:
        """What must match to resume or merge: everything that changes a chain's result. The shard
        is not part of it, so the shards of one evaluation may share a folder (as torchrun ranks do)."""
        d = asdict(self)
        d.pop("record")
        d.pop("shard")
        if self.inference == "eager":  # the default is left out: folders from before the option still resume
            d.pop("inference")
        if self.candidates == 1:
            d.pop("candidates")
        d["plan_pace"] = self.resolved_plan_pace()
        if d["plan_pace"] is None:
            d.pop("plan_pace")
        if self.sampler is None:
            d.pop("sampler")
        from el3dd_core.devices import resolve_device

        d.pop("device")  # the reference agents compute nothing on it
        if self.policy not in REFERENCE_AGENTS and resolve_device(self.device).type != "cpu":
            d["device"] = resolve_device(self.device).type
        if self.policy in REFERENCE_AGENTS:
            d["policy"] = self.policy
        else:  # the weights evaluated: a run folder's final_ema or final, as the agent resolves it
            from el3dd_core.evaluation.agents import AgentError, resolve_policy_path

            try:
                d["policy"] = str(resolve_policy_path(self.policy).resolve())
            except AgentError:
                d["policy"] = str(Path(self.policy).resolve())
        return d


def cached_chains(n: int) -> list[tuple[dict, tuple]]:
    """CALVIN's chains (46 s to draw 1000 on one CPU core), kept in ~/.cache/el3dd after the first time.
    The cache's JSON has sorted keys; its states come back in CALVIN's key order (``calvin_ordered``), so
    that a chain's record is the same whether its chains were drawn or read."""
    from el3dd_core.tasks.symbolic import calvin_ordered, evaluation_chains

    cache = Path(os.environ.get("EL3DD_CACHE", Path.home() / ".cache" / "el3dd")) / f"calvin_chains_{n}.json"
    try:
        data = json.loads(cache.read_text())
        return [(calvin_ordered(s), tuple(c)) for s, c in data]
    except (OSError, ValueError, TypeError, AttributeError):  # unreadable or not a cache of chains: draw again
        pass
    chains = evaluation_chains(n)
    try:
        write_json(cache, [[s, list(c)] for s, c in chains])
    except OSError:
        pass
    return chains


def worker_threads(workers: int) -> int:
    """Torch threads per worker: the cores split over the workers, never more than this process
    may use (OMP_NUM_THREADS / torch.set_num_threads), because oversubscribed OpenMP threads
    spin against each other (two 2-thread evaluations on 2 cores ran 12x slower than one)."""
    import torch

    return max(1, min((os.cpu_count() or 1) // max(1, workers), torch.get_num_threads()))


# ----------------------------------------------------------------------------- worker side
_WORKER: dict = {}


def _init_worker(cfg: EvalConfig, threads: int) -> None:
    import torch

    from el3dd_core.evaluation.agents import make_agent
    from el3dd_core.evaluation.envs import make_env
    from el3dd_core.tasks.instructions import evaluation_sentences

    torch.set_num_threads(threads)
    env = make_env(cfg.env, cfg.calvin_config)
    _WORKER.update(cfg=cfg, env=env, agent=make_agent(cfg.policy, env, cfg.replan_every, cfg.inference_steps, cfg.inference,
                                                                   cfg.candidates, cfg.resolved_plan_pace(), cfg.sampler, cfg.device),
                   instructions=evaluation_sentences(cfg.instructions))


def _run_one(index: int, state: dict, chain: tuple, record_path: str | None) -> dict:
    from el3dd_core.evaluation.rollout import ChainRecorder, run_chain

    w = _WORKER
    recorder = ChainRecorder() if record_path else None
    result = run_chain(w["env"], w["agent"], index, state, chain, w["instructions"], w["cfg"].step_budget,
                       w["cfg"].seed, recorder)
    if recorder is not None and recorder.frames:
        recorder.write(Path(record_path), result, w["instructions"], w["cfg"].instructions)
    return result


# ----------------------------------------------------------------------------- parent side
def check_agent(cfg: EvalConfig) -> None:
    """Fail fast in the parent on a bad policy or simulator, before any worker starts."""
    from el3dd_core.evaluation.agents import AgentError, resolve_policy_path
    from el3dd_core.evaluation.envs import DeskEvalEnv, check_env

    check_env(cfg.env, cfg.calvin_config)
    if cfg.policy not in REFERENCE_AGENTS:
        from el3dd_core.devices import resolve_device
        from el3dd_core.evaluation.agents import PolicyAgent

        try:
            resolve_device(cfg.device)
        except ValueError as e:
            raise AgentError(f"--device: {e}") from None
        from el3dd_core.policy.modeling import CheckpointError

        try:
            PolicyAgent(resolve_policy_path(cfg.policy), ("static", "gripper") if cfg.env == "calvin" else DeskEvalEnv.cameras,
                        cfg.replan_every, cfg.inference_steps, plan_pace=cfg.resolved_plan_pace(), sampler=cfg.sampler)
        except CheckpointError as e:
            raise AgentError(str(e)) from None


def evaluate(cfg: EvalConfig, out: str | Path, workers: int = 1,
             on_chain: Callable[[dict, dict], None] | None = None, on_start: Callable[[int, int], None] | None = None) -> dict:
    """Run (or resume) this shard's chains; writes the JSONL log and ``results-<i>-of-<n>.json``
    (``results.json`` too when unsharded). Returns the summary."""
    out = Path(out)
    check_agent(cfg)
    out.mkdir(parents=True, exist_ok=True)
    check_config(out, cfg.pinned())
    all_chains = cached_chains(cfg.chains)
    i, n = cfg.shard
    mine = list(range(i, cfg.chains, n))
    log = ChainLog(chains_file(out, cfg.shard))
    todo = [k for k in mine if k not in log.done]
    if on_start is not None:
        on_start(len(mine), len(mine) - len(todo))
    for k in mine:
        if k in log.done and on_chain is not None:
            on_chain(log.done[k], {"resumed": True})
    record_dir = out / "recordings"
    threads = worker_threads(workers)
    context = _context(cfg, threads)
    write_context(out, context)

    def keep(result: dict) -> None:
        log.append({**result, "numerics": context["id"], "instructions": cfg.instructions})

    def record_path(k: int) -> str | None:
        return str(record_dir / f"chain_{k:04d}.h5") if k in cfg.record else None

    if workers <= 1:
        _init_worker(cfg, threads)
        try:
            for k in todo:
                state, chain = all_chains[k]
                result = _run_one(k, state, chain, record_path(k))
                keep(result)
                if on_chain is not None:
                    on_chain(result, {})
        finally:
            _WORKER["env"].close()
    else:
        _run_pool(cfg, todo, all_chains, workers, threads, record_path, keep, on_chain)

    summary = summarize([log.done[k] for k in mine if k in log.done], cfg.pinned() | {"shard": [i, n]},
                        read_contexts(out))
    write_json(out / f"results-{i}-of-{n}.json", summary)
    if n == 1:
        write_json(out / "results.json", summary)
    return summary


def _context(cfg: EvalConfig, threads: int) -> dict:
    """The numerics context the workers compute in: they inherit this process's build and environment."""
    from el3dd_core.devices import resolve_device
    from el3dd_core.numerics import numerics_context

    device = "cpu" if cfg.policy in REFERENCE_AGENTS else str(resolve_device(cfg.device))
    return numerics_context(device, threads)


def _run_pool(cfg, todo, all_chains, workers, threads, record_path, keep, on_chain) -> None:
    """Run ``todo`` over a process pool. When a worker process dies, the chains that were in
    flight are re-run one by one in a pool of their own: the one that kills its worker alone is
    marked failed, the innocent ones get their normal result."""

    import multiprocessing as mp

    from el3dd_core.devices import resolve_device

    # CUDA cannot be initialised again in a forked child: GPU workers start fresh interpreters
    learned = cfg.policy not in REFERENCE_AGENTS
    context = mp.get_context("spawn") if learned and resolve_device(cfg.device).type == "cuda" else None

    def finish(result: dict) -> None:
        keep(result)
        if on_chain is not None:
            on_chain(result, {})

    def drain(queue: list[int], n: int) -> list[int]:
        """Run the queue; -> the chains in flight if a worker died (the rest stay queued)."""
        running = {}
        with ProcessPoolExecutor(n, initializer=_init_worker, initargs=(cfg, threads), mp_context=context) as pool:
            try:
                while queue or running:
                    while queue and len(running) < n:
                        k = queue.pop()
                        running[pool.submit(_run_one, k, *all_chains[k], record_path(k))] = k
                    done, _ = wait(running, return_when=FIRST_COMPLETED)
                    for fut in done:
                        result = fut.result()  # raises BrokenProcessPool; fut stays in running
                        running.pop(fut)
                        finish(result)
            except BrokenProcessPool:
                pool.shutdown(wait=True, cancel_futures=True)
                return list(running.values())
        return []

    queue = list(reversed(todo))
    while queue:
        for k in drain(queue, workers):
            if drain([k], 1):
                state, chain = all_chains[k]
                finish({"index": k, "initial_state": state, "chain": list(chain), "success": 0, "subtasks": [],
                        "error": "the worker process died during this chain", "env_steps": 0, "seconds": 0.0})
