"""Offline keypose errors of trained policies against two references that need no vision.

For each policy (a RUN/final folder) and for the dataset's train and held-out episodes, the error of
the sampled trajectory's last pose (the next keypose, which is what decides a subtask) is reported,
mean and median, for all samples, the fixed-object tasks (drawer, slider, LED, lightbulb: where the
target is a fixed part of the desk) and the rest (blocks). Two references:

- stay still: the gripper does not move (the error is the distance to the keypose);
- blind MLP: a 2-layer MLP from the instruction's S-BERT vector and the gripper's world pose and
  open state to the 19 relative positions, trained with L1 (batch 64) on the same
  training episodes, reported after it has seen 20k, 80k, 320k and 1.28M samples (``--mlp-samples``).
  It sees no image, so what it reaches is a bar any vision policy must clear.

``--candidates 1,4``: each policy is also measured with K sampled plans per observation, the medoid
kept (``el3dd evaluate --candidates K``), reported as ``POLICY@kK``; ``spread_mm`` is the mean
distance of the largest K's sampled end points to their mean: the policy's own uncertainty, since
the scripted expert is deterministic.

``--samplers ddpm,ddim-zero``: each policy is also measured with those reverse processes
(``el3dd evaluate --sampler``), reported as ``POLICY@SAMPLER`` (``POLICY@SAMPLER@kK`` with candidates);
the first sampler (default: the policy's own) is reported as ``POLICY``. ddim-zero is deterministic,
so it is measured with one candidate only.

Beside each policy's error, ``POLICY:span`` is the distance of its sampled last pose from the gripper
(what ``stay_still``'s error is for the keypose): a policy whose plans stop short has a span below
``stay_still``'s. ``by_task`` gives both per task (median, mm).

The number of training samples each model has seen is reported beside its errors (steps x batch),
because on 2 cores that, not the data, is what an hour buys.

    python benchmarks/desk_offline_errors.py --data DATA --policy RUN1/final RUN2/final --out benchmarks/results/desk_offline_errors.json
"""

from __future__ import annotations

import argparse
import copy
import json
import time
from pathlib import Path

import numpy as np
import torch

from el3dd_core.data.dataset import DatasetConfig, EpisodeDataset
from el3dd_core.diffusion.scheduler import SAMPLERS
from el3dd_core.policy.modeling import DiffuserActor, medoid_pick, repeat_batch
from el3dd_core.training.train_policy import _collate, split_files
from report import emit, run_of

FIXED_OBJECT_TASKS = {"open_drawer", "close_drawer", "move_slider_left", "move_slider_right", "turn_on_led",
                      "turn_off_led", "turn_on_lightbulb", "turn_off_lightbulb"}


def summary(err: np.ndarray, fixed: np.ndarray) -> dict:
    def stats(e):
        return {"n": int(len(e)), "mean_mm": round(float(e.mean()), 1), "median_mm": round(float(np.median(e)), 1)} if len(e) else {}

    return {"all": stats(err), "fixed_object": stats(err[fixed]), "blocks": stats(err[~fixed])}


def load_split(data: Path, files: list[str], embeddings: tuple[str, ...], n: int,
               observations: str = "keyposes") -> tuple[EpisodeDataset, np.ndarray]:
    ds = EpisodeDataset(data, DatasetConfig(embeddings=embeddings, observations=observations), files=files)
    return ds, np.random.default_rng(0).permutation(len(ds))[:n]


def blind_mlps(train: list[dict], sbert: str, milestones: list[int], seed: int = 0) -> dict[int, torch.nn.Module]:
    """The blind MLP (batch 64, AdamW 1e-3, L1), copied when it has seen each number of samples."""
    x = torch.stack([torch.cat([s[f"text_{sbert}"].flatten(), s["curr_gripper"][0, :10]]) for s in train])
    y = torch.stack([s["trajectory"][:, :3].flatten() for s in train]) * 10  # decimetres: O(1) targets
    torch.manual_seed(seed)
    net = torch.nn.Sequential(torch.nn.Linear(x.shape[1], 256), torch.nn.ReLU(), torch.nn.Linear(256, 256), torch.nn.ReLU(),
                              torch.nn.Linear(256, y.shape[1]))
    opt = torch.optim.AdamW(net.parameters(), 1e-3)
    g, seen, out = torch.Generator().manual_seed(seed), 0, {}
    for target in sorted(milestones):
        while seen < target:
            i = torch.randint(0, len(x), (64,), generator=g)
            loss = (net(x[i]) - y[i]).abs().mean()
            opt.zero_grad()
            loss.backward()
            opt.step()
            seen += 64
        out[target] = copy.deepcopy(net).eval()
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", type=Path, required=True, help="A preprocessed desk dataset with an S-BERT embedding.")
    ap.add_argument("--policy", type=Path, nargs="*", default=[],
                    help="Trained policy folders (RUN/final, or RUN/checkpoints/step_N for a learning curve).")
    ap.add_argument("--samples", type=int, default=512, help="Samples per split (train, held-out).")
    ap.add_argument("--mlp-train-samples", type=int, default=4000,
                    help="Distinct training samples the blind MLP fits (the policies train on all of them).")
    ap.add_argument("--mlp-samples", default="20000,80000,320000,1280000",
                    help="Report the blind MLP after it has seen each of these numbers of training samples.")
    ap.add_argument("--candidates", default="1",
                    help="Comma list of K: each policy's error with the medoid of K sampled plans (1: one sample).")
    ap.add_argument("--samplers", default="own",
                    help="Comma list of reverse processes: own (the policy's scheduler), " + ", ".join(SAMPLERS) + ".")
    ap.add_argument("--observations", default="keyposes", choices=("keyposes", "frames"),
                    help="Which states to score: the starts of keypose intervals (3DDA's samples) or every frame.")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--out", type=Path)
    args = ap.parse_args()
    ks = sorted({int(k) for k in args.candidates.split(",")})
    if ks[0] < 1:
        raise SystemExit(f"--candidates must be >= 1, got {args.candidates}")
    samplers = [s.strip() for s in args.samplers.split(",") if s.strip()]
    bad = [s for s in samplers if s != "own" and s not in SAMPLERS]
    if bad or not samplers or len(set(samplers)) != len(samplers):
        raise SystemExit(f"--samplers must be distinct names among own, {', '.join(SAMPLERS)}; got {args.samplers!r}")
    runs = [(sp, k) for sp in samplers for k in ks if not (sp == "ddim-zero" and k > 1)]
    torch.set_num_threads(args.threads)
    meta = json.loads((args.data / "meta.json").read_text())
    sbert = next((e for e in meta["embeddings"] if e.startswith("sbert")), None)
    if sbert is None:
        raise SystemExit(f"{args.data}: has no S-BERT embedding (preprocess with --text-encoders sbert)")
    train_files, val_files = split_files(meta["files"], 0.1)
    policies = []
    for p in args.policy:
        run = run_of(p)
        text = json.loads((run / "train_config.json").read_text())["text_embedding"]
        policies.append((p, DiffuserActor.from_pretrained(p).eval(), text))
    embeddings = tuple(sorted({sbert} | {t for _, _, t in policies}))
    ds_fit, idx_fit = load_split(args.data, train_files, (sbert,), args.mlp_train_samples)
    fit = [ds_fit[int(i)] for i in idx_fit]
    t0 = time.perf_counter()
    mlps = blind_mlps(fit, sbert, [int(v) for v in args.mlp_samples.split(",")])
    report = {"benchmark": "desk_offline_errors", "data": str(args.data), "threads": args.threads,
              "samplers": samplers, "observations": args.observations, "metric": "distance of the sampled trajectory's last pose to the next keypose",
              "blind_mlp_train_seconds": round(time.perf_counter() - t0, 1), "splits": {}}
    for split, files in (("train", train_files), ("held_out", val_files)):
        ds, idx = load_split(args.data, files, embeddings, args.samples, args.observations)
        names = {(str(p), sp, k): str(p) + ("" if sp == samplers[0] else f"@{sp}") + ("" if k == 1 else f"@k{k}")
                 for p, _, _ in policies for sp, k in runs}
        rows: dict[str, list] = {"stay_still": [], **{f"blind_mlp@{n}": [] for n in mlps}, **{v: [] for v in names.values()}}
        spread: dict[str, list] = {str(p): [] for p, _, _ in policies}
        fixed, tasks = [], []
        for c in range(0, len(idx), 32):
            b = _collate(ds, idx[c : c + 32])
            goal = b["trajectory"][:, -1, :3]
            fixed += [t in FIXED_OBJECT_TASKS for t in b["task"]]
            tasks += list(b["task"])
            rows["stay_still"].append(goal.norm(dim=-1))
            with torch.no_grad():
                x = torch.cat([b[f"text_{sbert}"].flatten(1), b["curr_gripper"][:, 0, :10]], -1)
                for n, mlp in mlps.items():
                    rows[f"blind_mlp@{n}"].append((mlp(x).view(len(goal), -1, 3)[:, -1] / 10 - goal).norm(dim=-1))
            for p, m, text in policies:
                inp = m.prepare_inputs(b["pcd"], b["curr_gripper"], b[f"text_{text}"], b.get(f"text_{text}_mask"),
                                       b.get("rgb"), None, b[f"text_{sbert}"] if m.cfg.sbert_dim else None)
                for sp, k in runs:  # the K draws of el3dd evaluate --candidates K, drawn once for the medoid and the spread
                    sampler = None if sp == "own" else sp
                    xyz = m.sample(repeat_batch(inp, k), torch.Generator().manual_seed(c), sampler=sampler)["xyz"]
                    end = xyz[medoid_pick(xyz, k), -1]
                    rows[names[(str(p), sp, k)]].append((end - goal).norm(dim=-1))
                    rows.setdefault(names[(str(p), sp, k)] + ":span", []).append(end.norm(dim=-1))
                    if k == ks[-1] > 1 and sp == samplers[0]:
                        ends = xyz[:, -1].view(len(goal), k, 3)
                        spread[str(p)].append((ends - ends.mean(1, keepdim=True)).norm(dim=-1).mean(1))
        fixed_arr = np.array(fixed)
        report["splits"][split] = {k: summary(torch.cat(v).numpy() * 1000, fixed_arr) for k, v in rows.items()}
        task_arr = np.array(tasks)
        report.setdefault("by_task", {})[split] = {
            t: {"n": int((task_arr == t).sum()), **{k: round(float(np.median(torch.cat(v).numpy()[task_arr == t])) * 1000, 1)
                                                  for k, v in rows.items() if k == "stay_still" or ":" in k or k in names.values()}}
            for t in sorted(set(tasks))}
        if ks[-1] > 1:
            report.setdefault("spread_mm", {})[split] = {p: round(float(torch.cat(v).mean()) * 1000, 1)
                                                         for p, v in spread.items()}
    for p, _, _ in policies:
        run = run_of(p)
        state_file = p / "trainer_state.json"  # present in a checkpoint folder
        latest = run / "checkpoints" / "latest"
        if not state_file.exists() and latest.exists():  # RUN/final: the weights of the latest checkpoint
            state_file = run / "checkpoints" / latest.read_text().strip() / "trainer_state.json"
        if state_file.exists():
            batch = json.loads((run / "train_config.json").read_text())["train"]["batch_size"]
            report.setdefault("samples_seen", {})[str(p)] = json.loads(state_file.read_text())["step"] * batch
    emit(report, args.out)


if __name__ == "__main__":
    main()
