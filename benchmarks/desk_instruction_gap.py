"""How much a trained policy's plans move when it hears the held-out instruction instead of a training one.

Evaluation gives every subtask one held-out sentence the policy never heard (``--eval-instructions``,
as ``el3dd evaluate --instructions``: CALVIN's validation sentences by default, or ``desk``, el3dd's
held-out desk sentences); training gives paraphrases. This measures, on the expert's own states (images and poses the policy
was trained on, so vision is in distribution), the distance of the planned last pose (what decides
a subtask) to the next keypose twice: once with the episode's training instruction and once with
the task's held-out instruction. The difference per task is the policy's language gap; a task
whose held-out plans miss by centimetres fails in the closed loop however well it sees.

Why it exists (docs/benchmarks.md, 'Desk quality'): a seed-3 desk policy failed ``close_drawer`` from
the neutral pose in 4 of the 5 chains that start with it, in each of three evaluations; offline, the
expert's state there with a training sentence planned to within 1-2 cm of the point above the handle,
and with "grasp the handle and close the drawer" 5 cm short, towards where ``open_drawer``'s plans go.

Each state is planned with the same noise under both instructions (one generator seed per state),
so the gap is the instruction's doing, not the sampler's. ``--split held_out`` uses the
held-out episodes instead (vision out of distribution as well).

    python benchmarks/desk_instruction_gap.py --data D-h5 --policy RUN/el3dd/final_ema --out benchmarks/results/desk_instruction_gap.json
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import h5py
import numpy as np
import torch
from rich.progress import Progress, TimeElapsedColumn

from el3dd_core.policy.inference import Policy
from el3dd_core.tasks.instructions import evaluation_sentences
from el3dd_core.training.train_policy import split_files
from report import emit

CAMERAS = ("static", "gripper")
TASKS = set(evaluation_sentences("calvin"))


def observation(h: h5py.File, frame: int) -> dict:
    """The frame as the simulator's ``get_obs`` returns it (what ``Policy.predict`` takes)."""
    return {"rgb_obs": {f"rgb_{c}": h[f"rgb_{c}"][frame] for c in CAMERAS},
            "depth_obs": {f"depth_{c}": h[f"depth_{c}"][frame] for c in CAMERAS},
            "robot_obs": h["robot_obs"][frame],
            "cameras": {c: {"T_world_cam": h[f"T_world_cam_{c}"][frame], "intrinsics": h[f"intrinsics_{c}"][frame]}
                        for c in CAMERAS}}


def states(data: Path, files: list[str], per_task: int, intervals: int) -> list[tuple[str, str, int, np.ndarray]]:
    """(file, task, frame, next keypose xyz): the first ``intervals`` keypose-interval starts of the
    first ``per_task`` episodes of each task (the samples 3DDA trains on)."""
    out, seen = [], {}
    for f in sorted(files):
        with h5py.File(data / f, "r") as h:
            task = str(h.attrs["task"])
            if task not in TASKS or seen.get(task, 0) >= per_task:
                continue
            seen[task] = seen.get(task, 0) + 1
            starts, ends = h["targets/start"][:], h["targets/abs_xyz"][:, -1]
            for i in range(min(intervals, len(starts))):
                out.append((f, task, int(starts[i]), np.asarray(ends[i], dtype=np.float64)))
    return out


def stats(e: list[float]) -> dict:
    a = np.asarray(e)
    return {"n": int(len(a)), "median_mm": round(float(np.median(a)), 1), "mean_mm": round(float(a.mean()), 1),
            "over_30mm": round(float((a > 30).mean()), 3)}


def paired(train: list[float], held: list[float], margin: float = 20.0) -> dict:
    """How many states the held-out sentence made worse (or better) by more than ``margin`` mm: a
    median hides the few states where a sentence sends the plan elsewhere, and those fail subtasks."""
    d = np.asarray(held) - np.asarray(train)
    return {"worse_by_20mm": int((d > margin).sum()), "better_by_20mm": int((d < -margin).sum()),
            "mean_diff_mm": round(float(d.mean()), 1)}


def score(policy: Policy, data: Path, todo: list, bar: Progress, name: str, eval_instructions: str = "calvin") -> dict:
    """One policy's errors on every state under both sentences, per task and the states it lost most on."""
    held_out = evaluation_sentences(eval_instructions)
    rows = []  # (task, training mm, held-out mm) per state, in ``todo``'s order
    job = bar.add_task(name, total=len(todo))
    for n, (f, task, frame, target) in enumerate(todo):
        with h5py.File(data / f, "r") as h:
            obs, trained_on = observation(h, frame), str(h.attrs["instruction"])
        mm = []
        for sentence in (trained_on, held_out[task]):
            end = policy.predict(obs, sentence, torch.Generator().manual_seed(n))["xyz"][-1]
            mm.append(1000 * float(np.linalg.norm(end - target)))
        rows.append((task, *mm))
        bar.advance(job)
    by_task = {}
    for t in sorted({r[0] for r in rows}):
        a, b = [r[1] for r in rows if r[0] == t], [r[2] for r in rows if r[0] == t]
        by_task[t] = {"training": stats(a), "held_out": stats(b), **paired(a, b)}
    a, b = [r[1] for r in rows], [r[2] for r in rows]
    worst = sorted(zip(todo, a, b), key=lambda r: r[1] - r[2])[:10]
    return {"all": {"training": stats(a), "held_out": stats(b), **paired(a, b)},
            "most_worse_tasks": sorted(((t, e["worse_by_20mm"]) for t, e in by_task.items() if e["worse_by_20mm"]),
                                       key=lambda x: -x[1])[:8],
            "worst_states": [{"file": f, "task": t, "frame": fr, "training_mm": round(x, 1), "held_out_mm": round(y, 1)}
                             for (f, t, fr, _), x, y in worst],
            "by_task": by_task}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", type=Path, required=True, help="A preprocessed desk dataset.")
    ap.add_argument("--policy", type=Path, nargs="+", required=True, help="Trained policy folders (RUN/el3dd/final_ema).")
    ap.add_argument("--split", choices=("train", "held_out"), default="train")
    ap.add_argument("--episodes-per-task", type=int, default=4)
    ap.add_argument("--intervals", type=int, default=4, help="Keypose intervals scored per episode (its first N).")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--eval-instructions", choices=("calvin", "desk"), default="calvin",
                    help="The evaluation sentences, as el3dd evaluate --instructions: calvin (CALVIN's validation "
                         "sentences, its default) or desk (el3dd's held-out desk sentences).")
    ap.add_argument("--out", type=Path)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    meta_path = args.data / "meta.json"
    if not meta_path.exists():
        raise SystemExit(f"{args.data}: not a preprocessed dataset (no meta.json)")
    meta = json.loads(meta_path.read_text())
    train, held = split_files(meta["files"], 0.1)
    todo = states(args.data, train if args.split == "train" else held, args.episodes_per_task, args.intervals)
    report = {"benchmark": "desk_instruction_gap", "data": str(args.data), "split": args.split, "states": len(todo),
              "eval_instructions": args.eval_instructions,
              "metric": "distance (mm) of the planned last pose to the next keypose, same state and noise, "
                        "with the episode's training instruction and with the task's held-out one",
              "policies": {}}
    t0 = time.perf_counter()
    with Progress(*Progress.get_default_columns(), TimeElapsedColumn(), transient=True) as bar:
        for p in args.policy:
            report["policies"][str(p)] = score(Policy.from_pretrained(p), args.data, todo, bar, str(p), args.eval_instructions)
    report["seconds"] = round(time.perf_counter() - t0, 1)
    emit(report, args.out)


if __name__ == "__main__":
    main()
