"""``el3dd demo``: the whole pipeline on the desk (or on calvin_env), from nothing to a results table, in one command.

collect (annotated with CALVIN's training sentences) -> preprocess -> train-vae -> train-ldm (EL3DD
latent + sbert, desk-cpu) -> evaluate on CALVIN-protocol chains, each subtask told CALVIN's validation
sentence -> a Rerun recording of one evaluated chain. (A demo folder collected before the instruction
sets existed resumes with the desk's sentences, for collecting and evaluating alike.) Each stage writes
into its own folder under ``out`` and is skipped when its output is complete, or resumed when it
was interrupted, so running the demo again continues where it stopped.

The budget fixes the data (two episodes per minute) and caps the policy's training at half of it;
the training stage is the one that absorbs a slow machine: it gets what the budget leaves after the
stages before it (as timed, across resumes) and an estimate of the evaluation's time, up to the cap.
On 2 cores of the machine the demo was tuned on, 30 minutes gives 60 episodes of data (about 5 minutes of
collecting) and the full 15 minutes of training; a CPU that collects at half that speed trains for less
and still ends near 30 minutes. Why 60: older versions of the demo collected 16
episodes, about two demonstrations per task, because more data had not helped the desk's early
recipes (200 episodes against 30); the hour's recipe now (paraphrased instructions, several
noise draws, paced execution) was measured on 200 episodes, and collecting is now cheap (~4.7 s per
episode on two workers), so the demo spends the time the budget had left on data.

``env="calvin"`` runs every simulator stage in calvin_env instead (collect and evaluate; its scene D, its
own oracle). calvin_env renders its two cameras in ~65 ms a step, and collecting renders every step, so an
episode costs about five desk episodes: the data is one episode per worker and two minutes, and the
evaluation's estimate is a smaller share of a collected episode's time (evaluation renders once per plan).
"""

from __future__ import annotations

import json
import time
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

from el3dd_core.io import write_json

PAPER_SBERT = "sentence-transformers/all-mpnet-base-v2"


@dataclass
class DemoConfig:
    """minutes: the whole budget. workers: simulator processes for collect and evaluate.
    chains: evaluation chains (CALVIN's generator). step_budget: env steps per subtask.
    episodes / vae_steps / chain_length: derived from the budget, or the recipe's, when None (set them
    to shrink the demo, as the end-to-end test does). train_minutes: a fixed training time; None fits it
    to the budget (``training_minutes``).
    recipe: what the VAE and the policy train with (``el3dd_core.recipes``): everything but the time
    budget is the recipe's, and evaluation runs the policy's plans at its own pace, its EMA weights
    when it trained with them.
    env: "desk" or "calvin" (calvin_env, installed); calvin_config: its ``--calvin-config``.
    """

    minutes: float = 30.0
    workers: int = 2
    chains: int = 20
    step_budget: int = 360
    seed: int = 0
    episodes: int | None = None
    train_minutes: float | None = None
    vae_steps: int | None = None
    chain_length: int = 5
    recipe: str = "desk-cpu"
    env: str = "desk"
    calvin_config: str | None = None

    # Per env: collected episodes per worker-minute of the budget, and evaluated chain seconds per collected
    # episode second (see training_minutes).
    EPISODES_PER_WORKER_MINUTE = {"desk": 1.0, "calvin": 0.5}
    EVAL_PER_COLLECT = {"desk": 2.0, "calvin": 0.9}

    def __post_init__(self):
        from el3dd_core.evaluation.envs import check_env_args

        check_env_args(self.env, self.calvin_config)  # an EnvError, a ValueError
        if self.minutes <= 0:
            raise ValueError(f"--minutes must be positive, got {self.minutes}")
        if self.workers < 1 or self.chains < 1:
            raise ValueError("workers and chains must be >= 1")
        from el3dd_core.recipes import recipe

        recipe(self.recipe)  # checked here, not after minutes of collecting
        if self.vae_steps is not None and self.vae_steps < 1:
            raise ValueError(f"vae_steps must be >= 1, got {self.vae_steps}")
        if self.episodes is None:  # see the module docstring
            self.episodes = max(2, int(self.minutes * self.workers * self.EPISODES_PER_WORKER_MINUTE[self.env]))
        if self.train_minutes is not None and not self.train_minutes > 0:
            raise ValueError(f"train_minutes must be positive or None, got {self.train_minutes}")

    def training_minutes(self, spent_s: float, collect_s_per_episode: float) -> float:
        """The policy's training time: ``train_minutes`` when set, else what the budget leaves after
        ``spent_s`` (the stages before training) and the evaluation's estimate, at most half the budget
        and at least a minute. Why the estimate is 2 x a collected episode's seconds per chain on the desk:
        both are the simulator's stepping on the same workers; the machine the demo was tuned on took 7.8 s
        per evaluated (paced) chain against 4.5 s per collected episode. On calvin_env, 0.9 x: collecting
        renders every step, evaluation once per plan (measured: 10.0 s per evaluated chain against 11.3 s
        per collected episode on two workers). Plus 30 s for the recording, and 45 s for
        what no stage times (start-up, loading models between stages, exit): a measured demo spent 44.5 s of its
        29.85 minutes outside its stages, so without them the demo ended on its budget's edge."""
        if self.train_minutes is not None:
            return self.train_minutes
        reserve_s = max(120.0, self.EVAL_PER_COLLECT[self.env] * self.chains * collect_s_per_episode) + 30.0 + 45.0
        left_min = (60 * self.minutes - spent_s - reserve_s) / 60
        cap = self.max_train_minutes
        return max(min(1.0, cap), min(cap, left_min))

    @property
    def max_train_minutes(self) -> float:
        """At most half the budget goes to the policy: ``train_minutes`` when set."""
        return self.train_minutes if self.train_minutes is not None else 0.5 * self.minutes


def started_training(run: Path, fresh):
    """``fresh`` (a TrainConfig), or, for a half-trained demo policy in ``run``, the options it was started
    with where a resume must keep them. Why: train-ldm refuses to resume with other options, and a demo
    folder begun by an older version (another rate, batch or augmentation) should finish as it began, not
    stop with that error."""
    started = run / "train_config.json"
    if not started.exists():
        return fresh
    from dataclasses import fields, replace

    from el3dd_core.training.train_policy import RESUME_FIXED_FIELDS, started_options

    have = started_options(started)
    names = {f.name for f in fields(fresh)}
    keep = {k: (tuple(v) if isinstance(v, list) else v) for k, v in have.items()
            if k in RESUME_FIXED_FIELDS and k in names and k not in ("vae", "seed", "components")}
    return replace(fresh, **keep)


def sentence_encoder() -> tuple[object, str]:
    """The paper's all-mpnet-base-v2 when it is on this machine (the hub's cache, or its registry wheels:
    ``encoders.paper_sbert``), else the packaged MiniLM, and why."""
    from el3dd_core.encoders import paper_sbert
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
    if paper_sbert.available():
        try:
            return load_sbert("mpnet"), f"S-BERT: {PAPER_SBERT} (the paper's, from its registry wheels)"
        except EncoderError:
            pass
    return load_sbert("minilm"), (f"S-BERT: {PAPER_SBERT} is not available offline; using the packaged "
                                  "all-MiniLM-L6-v2 (384-d) instead")


@contextmanager
def _timed(summary: dict, name: str, path: Path):
    """Add this run's seconds of a stage to ``summary["stage_seconds"]``, interrupted or not, and save it,
    so that a resumed demo still knows what the budget has spent."""
    t0 = time.monotonic()
    try:
        yield
    finally:
        secs = summary.setdefault("stage_seconds", {})
        secs[name] = round(secs.get(name, 0.0) + time.monotonic() - t0, 1)
        write_json(path, summary)


def _instruction_set(raw: Path) -> str:
    """calvin, or the set an existing collection in ``raw`` was annotated with (desk before the option)."""
    from el3dd_core.data.collect import LEGACY_INSTRUCTIONS

    try:
        have = json.loads((raw / "collect.json").read_text())
    except (OSError, ValueError):
        return "calvin"  # none yet (a broken manifest is collect's to report)
    return have.get("instructions", LEGACY_INSTRUCTIONS) if isinstance(have, dict) else "calvin"


def run_demo(out: str | Path, cfg: DemoConfig, stage: Callable[[str, int | None], Callable], note: Callable[[str], None]) -> dict:
    """``stage(name, total)`` returns a progress callback for that stage; ``note`` prints a line."""
    from el3dd_core.data.collect import CollectConfig, check_out_dir, collect
    from el3dd_core.data.preprocess import PreprocessConfig, preprocess
    from el3dd_core.evaluation.runner import EvalConfig, evaluate
    from el3dd_core.policy.folders import policy_folder
    from el3dd_core.recipes import recipe
    from el3dd_core.training.train_policy import train
    from el3dd_core.training.train_vae import train_vae
    from el3dd_core.visualization.rerun_log import VisualizeConfig, visualize
    from el3dd_core.visualization.sources import open_episode

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    rec = recipe(cfg.recipe)
    summary_path = out / "demo.json"
    summary = json.loads(summary_path.read_text()) if summary_path.exists() else {}

    # 1. demonstrations
    instructions = _instruction_set(out / "raw")
    ccfg = CollectConfig(episodes=cfg.episodes, seed=cfg.seed, chain_length=cfg.chain_length, instructions=instructions,
                         env=cfg.env, calvin_config=cfg.calvin_config)
    check_out_dir(out / "raw", ccfg)
    tick = stage("collect", cfg.episodes)
    with _timed(summary, "collect", summary_path):
        s = collect(out / "raw", ccfg, workers=cfg.workers, on_episode=lambda meta: tick(1))
    note(f"collect: {s['episodes']} expert episodes on {cfg.env}, {s['frames']} frames, {s['successful_subtasks']} annotated subtasks")

    # 2. preprocess with the sentence encoder
    encoder, why = sentence_encoder()
    note(why)
    from el3dd_core.data.calvin_split import read_segments, resolve_split

    tick = stage("preprocess", len(read_segments(resolve_split(out / "raw", "training"))))
    with _timed(summary, "preprocess", summary_path):
        meta = preprocess(out / "raw", out / "data", PreprocessConfig(), workers=cfg.workers,
                          on_segment=lambda seg: tick(1), text_encoders=(encoder,))
    note(f"preprocess: {meta['segments']} segments, {meta['frames']} frames")

    # 3. trajectory VAE
    vae_dir = out / "vae"
    if not (vae_dir / "final" / "metrics.json").exists():
        vcfg = rec.vae_train_config(val_every=0, seed=cfg.seed, **({"steps": cfg.vae_steps} if cfg.vae_steps else {}))
        tick = stage("train-vae", vcfg.steps)
        with _timed(summary, "train-vae", summary_path):
            r = train_vae(out / "data", vae_dir, vcfg, rec.vae_config(),
                          resume=(vae_dir / "train_config.json").exists(), on_step=lambda step, log: tick(1))
        summary["vae"] = r["validation"]
    else:
        summary["vae"] = json.loads((vae_dir / "final" / "metrics.json").read_text())["validation"]
    v = summary["vae"]
    note("train-vae: " + (f"held-out reconstruction {v['val_pos_mm']:.1f} mm, {v['val_rot_deg']:.1f} deg, "
                          f"gripper {100 * v['val_gripper_acc']:.1f}%" if v else "trained (no held-out episodes)"))

    # 4. the EL3DD policy: latent diffusion + sbert (LSeg needs its checkpoint, which the demo cannot download)
    run = out / "policy"
    if not (run / "final" / "model.safetensors").exists():
        secs = summary.get("stage_seconds", {})
        if "train_minutes" not in summary:  # fixed when training first starts; a resume keeps it
            before = sum(secs.get(k, 0.0) for k in ("collect", "preprocess", "train-vae"))
            summary["train_minutes"] = round(cfg.training_minutes(before, secs.get("collect", 0.0) / cfg.episodes), 2)
            write_json(summary_path, summary)
        left = max(0.05, summary["train_minutes"] - secs.get("train-ldm", 0.0) / 60)  # a resume trains the rest
        note(f"train-ldm: {left:.1f} of {summary['train_minutes']:.1f} minutes of training left in the budget")
        tcfg = started_training(run, rec.train_config(seed=cfg.seed, components=("sbert",), vae=str(vae_dir),
                                                      max_minutes=left))
        # the policy plans in its VAE's rotation frame: the preset's, or "relative" in a demo folder whose VAE
        # was trained by an older version, before the desk-cpu preset planned in "yaw-relative"
        policy_config = rec.policy_config()
        policy_config.rotation_target = json.loads((vae_dir / "final" / "config.json").read_text()).get("rotation_target", "relative")
        tick = stage("train-ldm", None)
        with _timed(summary, "train-ldm", summary_path):
            r = train(out / "data", run, tcfg, resume=(run / "train_config.json").exists(),
                      policy_config=policy_config, on_step=lambda step, log: tick(1, loss=log["loss"]))
        summary["train_steps"] = r["step"]
    note(f"train-ldm: EL3DD (latent diffusion + sbert), the {cfg.recipe} recipe, {summary.get('train_steps', '?')} steps")

    # 5. evaluation on CALVIN-protocol chains, told the validation sentences of the data's instruction set
    policy = policy_folder(run)  # final_ema when the run trained with the EMA, else final
    summary["policy"] = str(policy)
    ecfg = EvalConfig(policy=str(policy), chains=cfg.chains, step_budget=cfg.step_budget, seed=cfg.seed, record=(0,),
                      instructions=instructions, env=cfg.env, calvin_config=cfg.calvin_config)
    pace = ecfg.resolved_plan_pace()
    tick = stage("evaluate", cfg.chains)
    with _timed(summary, "evaluate", summary_path):
        res = evaluate(ecfg, out / "eval", workers=cfg.workers, on_chain=lambda r, extra: tick(1, avg_len=r["success"]))
    summary["results"] = {k: res[k] for k in ("chains", "success_rates", "avg_len", "errors")}
    pace = f"plans executed at {pace} m per step" if pace else "every plan pose, one per step"
    note(f"evaluate: {res['chains']} chains ({pace}), avg len {res['avg_len']:.2f}, "
         f"success@1 {100 * res['success_rates'][0]:.0f}%")

    # 6. a Rerun recording of chain 0
    rrd = out / "chain_0000.rrd"
    if not rrd.exists():
        ep = open_episode(out / "eval" / "recordings" / "chain_0000.h5")
        tick = stage("visualize", ep.num_frames)
        with _timed(summary, "visualize", summary_path):
            visualize(ep, VisualizeConfig(point_stride=8), save=rrd, on_frame=lambda t: tick(1))
    note(f"visualize: {rrd} (open it with: rerun {rrd})")
    summary.update(out=str(out), env=cfg.env, minutes=cfg.minutes, episodes=cfg.episodes, recording=str(rrd))
    write_json(summary_path, summary)
    return summary
