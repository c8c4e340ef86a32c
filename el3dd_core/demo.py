"""``el3dd demo``: the whole pipeline on the desk, from nothing to a results table, in one command.

collect -> preprocess -> train-vae -> train-ldm (EL3DD latent + sbert, desk-cpu) -> evaluate on
held-out CALVIN-protocol chains -> a Rerun recording of one evaluated chain. Each stage writes
into its own folder under ``out`` and is skipped when its output is complete, or resumed when it
was interrupted, so running the demo again continues where it stopped.

The time budget is split over the stages in fixed shares; the training stage is the one that
absorbs it (``max_minutes``). On 2 cores, 30 minutes gives 60 episodes of data (about 5 minutes of
collecting) and 15 minutes of policy training. Why 60: until session 17 the demo collected 16
episodes, about two demonstrations per task, because more data had not helped the policies of early
sessions (200 episodes against 30); the hour's recipe since then (paraphrased instructions, four
noise draws, paced execution) was measured on 200 episodes, and collecting is now cheap (~4.7 s per
episode on two workers), so the demo spends the time the budget had left on data.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

from el3dd_core.io import write_json

PAPER_SBERT = "sentence-transformers/all-mpnet-base-v2"


@dataclass
class DemoConfig:
    """minutes: the whole budget. workers: simulator processes for collect and evaluate.
    chains: evaluation chains (CALVIN's generator). step_budget: env steps per subtask.
    episodes / train_minutes / vae_steps / chain_length: derived from the budget when None
    (set them to shrink the demo, as the end-to-end test does).
    ema_decay: the policy evaluated is the exponential moving average of its weights (``final_ema``);
    0 evaluates the last weights. Why: at batch 8 the last weights are a noisy point of the
    optimisation (the keypose error of a 60-minute desk policy jumped between 77 and 110 mm from
    one checkpoint to the next), and their average solved twice as many first subtasks (session 6).
    observations / noise_draws: train-ldm's ``--observations`` (the VAE is trained on the same) and
    ``--noise-draws``; "mixed" and 4 are the best desk hour's recipe (sessions 11 and 16).
    plan_pace: metres per env step at which the evaluated plans are executed (``evaluate --plan-pace``);
    None executes every pose of a plan, one per step, as 3DDA. Why 0.012: the desk expert's pace;
    one pose per step made the desk policies creep (session 17: 23 % -> 49 % success@1 for one policy).
    """

    minutes: float = 30.0
    workers: int = 2
    chains: int = 20
    step_budget: int = 360
    seed: int = 0
    episodes: int | None = None
    train_minutes: float | None = None
    vae_steps: int = 4000
    chain_length: int = 5
    ema_decay: float = 0.9997
    observations: str = "mixed"
    noise_draws: int = 4
    plan_pace: float | None = 0.012

    def __post_init__(self):
        if self.minutes <= 0:
            raise ValueError(f"--minutes must be positive, got {self.minutes}")
        if self.workers < 1 or self.chains < 1:
            raise ValueError("workers and chains must be >= 1")
        if not 0 <= self.ema_decay < 1:
            raise ValueError(f"ema_decay must be in [0, 1), got {self.ema_decay}")
        from el3dd_core.data.dataset import OBSERVATIONS

        if self.observations not in OBSERVATIONS:  # checked here, not after minutes of collecting
            raise ValueError(f"observations must be one of {', '.join(OBSERVATIONS)}, got {self.observations!r}")
        if self.noise_draws < 1:
            raise ValueError(f"noise_draws must be >= 1, got {self.noise_draws}")
        if self.plan_pace is not None and not self.plan_pace > 0:
            raise ValueError(f"plan_pace must be a positive distance per step in metres or None, got {self.plan_pace}")
        if self.episodes is None:  # see the module docstring
            self.episodes = max(2, int(self.minutes * self.workers))
        if self.train_minutes is None:  # half of it on the policy
            self.train_minutes = self.minutes * 0.5


def sentence_encoder() -> tuple[object, str]:
    """The paper's all-mpnet-base-v2 when it is on this machine, else the packaged MiniLM, and why."""
    from el3dd_core.encoders.text import EncoderError, load_sbert

    try:
        from huggingface_hub import try_to_load_from_cache

        cached = try_to_load_from_cache(PAPER_SBERT, "config.json")
    except Exception:  # noqa: BLE001 - no hub library or a broken cache: fall back
        cached = None
    if isinstance(cached, str):
        try:
            return load_sbert(PAPER_SBERT), f"S-BERT: {PAPER_SBERT} (the paper's)"
        except EncoderError:
            pass
    return load_sbert("minilm"), (f"S-BERT: {PAPER_SBERT} is not available offline; using the packaged "
                                  "all-MiniLM-L6-v2 (384-d) instead")


def run_demo(out: str | Path, cfg: DemoConfig, stage: Callable[[str, int | None], Callable], note: Callable[[str], None]) -> dict:
    """``stage(name, total)`` returns a progress callback for that stage; ``note`` prints a line."""
    from el3dd_core.data.collect import CollectConfig, check_out_dir, collect
    from el3dd_core.data.preprocess import PreprocessConfig, preprocess
    from el3dd_core.evaluation.runner import EvalConfig, evaluate
    from el3dd_core.policy.configuration import preset
    from el3dd_core.training.train_policy import TrainConfig, train
    from el3dd_core.training.train_vae import VAETrainConfig, train_vae
    from el3dd_core.visualization.rerun_log import VisualizeConfig, visualize
    from el3dd_core.visualization.sources import open_episode

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    summary_path = out / "demo.json"
    summary = json.loads(summary_path.read_text()) if summary_path.exists() else {}

    # 1. demonstrations
    ccfg = CollectConfig(episodes=cfg.episodes, seed=cfg.seed, chain_length=cfg.chain_length)
    check_out_dir(out / "raw", ccfg)
    tick = stage("collect", cfg.episodes)
    s = collect(out / "raw", ccfg, workers=cfg.workers, on_episode=lambda meta: tick(1))
    note(f"collect: {s['episodes']} expert episodes, {s['frames']} frames, {s['successful_subtasks']} annotated subtasks")

    # 2. preprocess with the sentence encoder
    encoder, why = sentence_encoder()
    note(why)
    from el3dd_core.data.calvin_split import read_segments, resolve_split

    tick = stage("preprocess", len(read_segments(resolve_split(out / "raw", "training"))))
    meta = preprocess(out / "raw", out / "data", PreprocessConfig(), workers=cfg.workers,
                      on_segment=lambda seg: tick(1), text_encoders=(encoder,))
    note(f"preprocess: {meta['segments']} segments, {meta['frames']} frames")

    # 3. trajectory VAE
    vae_dir = out / "vae"
    if not (vae_dir / "final" / "metrics.json").exists():
        vcfg = VAETrainConfig(steps=cfg.vae_steps, val_every=0, observations=cfg.observations)
        tick = stage("train-vae", vcfg.steps)
        r = train_vae(out / "data", vae_dir, vcfg, resume=(vae_dir / "train_config.json").exists(),
                      on_step=lambda step, log: tick(1))
        summary["vae"] = r["validation"]
    else:
        summary["vae"] = json.loads((vae_dir / "final" / "metrics.json").read_text())["validation"]
    v = summary["vae"]
    note("train-vae: " + (f"held-out reconstruction {v['val_pos_mm']:.1f} mm, {v['val_rot_deg']:.1f} deg, "
                          f"gripper {100 * v['val_gripper_acc']:.1f}%" if v else "trained (no held-out episodes)"))

    # 4. the EL3DD policy: latent diffusion + sbert (LSeg needs its checkpoint, which the demo cannot download)
    run = out / "policy"
    if not (run / "final" / "model.safetensors").exists():
        tcfg = TrainConfig(steps=1_000_000, batch_size=8, val_every=500, checkpoint_every=500, seed=cfg.seed,
                           components=("sbert",), vae=str(vae_dir), max_minutes=cfg.train_minutes,
                           ema_decay=cfg.ema_decay, memory_cache_gb=3.0,  # RAM for read samples (speed only)
                           instructions="paraphrases", observations=cfg.observations,
                           noise_draws=cfg.noise_draws)
        tick = stage("train-ldm", None)
        r = train(out / "data", run, tcfg, resume=(run / "train_config.json").exists(), policy_config=preset("desk-cpu"),
                  on_step=lambda step, log: tick(1, loss=log["loss"]))
        summary["train_steps"] = r["step"]
    note(f"train-ldm: EL3DD (latent diffusion + sbert), desk-cpu, {summary.get('train_steps', '?')} steps")

    # 5. evaluation on CALVIN-protocol chains with held-out instructions
    policy = run / "final_ema" if cfg.ema_decay and (run / "final_ema").exists() else run / "final"
    if cfg.ema_decay and policy.name == "final":  # a demo folder trained before the EMA was on
        note(f"evaluate: {run} has no EMA weights (trained without them); evaluating its last weights")
    summary["policy"] = str(policy)
    ecfg = EvalConfig(policy=str(policy), chains=cfg.chains, step_budget=cfg.step_budget, seed=cfg.seed, record=(0,),
                      plan_pace=cfg.plan_pace)
    tick = stage("evaluate", cfg.chains)
    res = evaluate(ecfg, out / "eval", workers=cfg.workers, on_chain=lambda r, extra: tick(1, avg_len=r["success"]))
    summary["results"] = {k: res[k] for k in ("chains", "success_rates", "avg_len", "errors")}
    pace = f"plans executed at {cfg.plan_pace} m per step" if cfg.plan_pace else "every plan pose, one per step"
    note(f"evaluate: {res['chains']} chains ({pace}), avg len {res['avg_len']:.2f}, "
         f"success@1 {100 * res['success_rates'][0]:.0f}%")

    # 6. a Rerun recording of chain 0
    rrd = out / "chain_0000.rrd"
    if not rrd.exists():
        ep = open_episode(out / "eval" / "recordings" / "chain_0000.h5")
        tick = stage("visualize", ep.num_frames)
        visualize(ep, VisualizeConfig(point_stride=8), save=rrd, on_frame=lambda t: tick(1))
    note(f"visualize: {rrd} (open it with: rerun {rrd})")
    summary.update(out=str(out), minutes=cfg.minutes, episodes=cfg.episodes, recording=str(rrd))
    write_json(summary_path, summary)
    return summary
