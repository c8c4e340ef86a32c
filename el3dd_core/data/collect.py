"""``el3dd collect``: scripted-expert chains on the desk or on calvin_env, recorded in CALVIN's on-disk layout.

The simulator is an evaluation env (``evaluation/envs.py``: the desk, or calvin_env through its adapter):
the expert reads its privileged state (``expert_world()``), every step renders the static and gripper
cameras, and the simulator's own oracle (calvin_env's ``Tasks`` on calvin_env) says where a subtask is done.

Layout written (CALVIN's dataset layout, mees/calvin ``dataset/README.md``): ``episode_%07d.npz``
per control step with CALVIN's keys,
``ep_start_end_ids.npy``, ``ep_lens.npy``, ``scene_info.npy``, ``statistics.yaml``,
``lang_annotations/auto_lang_ann.npy``, plus ``cameras.json`` and ``collect.json`` (our manifest).

Determinism and resumption: episode ``e`` draws everything from ``seed`` and ``e`` alone and owns
the frame ids ``[e * FRAMES_PER_EPISODE, (e + 1) * FRAMES_PER_EPISODE)``, so workers can finish
in any order. A finished episode leaves ``.episodes/ep_%06d.json`` (written last, atomically);
a resumed run skips those and redoes the rest. The index files are written once all are done.
"""

from __future__ import annotations

import json
import os
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Callable

import numpy as np

from el3dd_core.io import atomic_path, write_json
from el3dd_core.tasks.instructions import INSTRUCTION_SETS, training_sentences
from el3dd_core.tasks.symbolic import TASK_NAMES, initial_states, is_valid_chain, state_to_scene_obs

FRAMES_PER_EPISODE = 2000  # > 5 subtasks x 360 steps
MAX_EPISODES = 10_000_000 // FRAMES_PER_EPISODE - 1
FORMAT = "el3dd-collect/1"
SEGMENT_ENDS = ("success", "skill", "motion")
MOTION_PUSH_TRAVEL = 0.16  # segment_end="motion": the expert pushes a block this far (the default 0.13 ends at the threshold)


class CollectError(ValueError):
    """Bad arguments or an output folder that holds something else."""


@dataclass(frozen=True)
class CollectConfig:
    """episodes: recorded chains. seed: same seed, same data. chain_length: subtasks per chain (1..5).
    subtask_steps: the expert's step budget per subtask (CALVIN's 360).
    segment_end: where a subtask's annotation (and the expert's turn) ends. "success": on the step
        before the oracle first sees the task done. "skill": the expert finishes its skill (the
        whole slide, the release and the retreat) and the annotation covers it, as a CALVIN
        teleoperator's window runs on past the moment of success; the annotation ends on the last
        step after which the oracle still sees the task done. Why it exists:
        with "success" every demonstration stops exactly at the oracle's threshold (a drawer pushed
        12 of the 12 cm asked), so a policy that stops a little short of its target fails.
        "motion": past success the expert goes on to the end of the motion it is in (the drawer's or
        the slider's whole slide, the rest of a lift or a push), and no further: the release and the
        retreat that "skill" adds are left out, so the next subtask starts where the task's motion
        ended. Blocks are pushed 0.16 m instead of 0.13 (which ends 0-7 mm past CALVIN's 0.10).
        Why: policies plan keyposes to within a centimetre or two, and pushes and drawers that stop
        just short failed (docs/benchmarks.md, 'Desk quality').
    recoveries: the fraction of subtasks with a grasp (lift, rotate, unstack, drawer, slider, switch)
        whose expert first misses it: goes down 2-5 cm beside the grasp, closes (on nothing or an edge), then
        opens, backs off and does the task. The miss is recorded but outside the annotation, which
        starts on the closed, empty gripper, so a policy trained on the annotations learns the
        recovery and not the miss. Why: evaluated desk policies miss grasps by a few centimetres and
        then pull with an empty gripper for the rest of the subtask, a state their demonstrations
        never show (observed on the desk). 0 = none (the data of earlier versions).
    instructions: the sentences a subtask's annotation is drawn from, one at random per subtask:
        "calvin" (CALVIN's training annotations, ``new_playtable.yaml``, 7 to 20 per task; never one of
        CALVIN's validation sentences, which ``evaluate`` gives by default) or "desk" (el3dd's ten
        paraphrases per task; never its held-out sentences, which ``evaluate --instructions desk`` gives).
        Only the sentences depend on it: the chains, start states and frames are the same.
    env: "desk" (the built-in desk) or "calvin" (calvin_env, installed; scene D: CALVIN's evaluation scene).
    calvin_config: a CALVIN split folder or hydra yaml to build calvin_env from (default: calvin_env's own
        data-collection config), as ``el3dd evaluate --calvin-config``.
    """

    episodes: int
    seed: int = 0
    chain_length: int = 5
    subtask_steps: int = 360  # CALVIN's per-subtask budget
    segment_end: str = "success"
    recoveries: float = 0.0
    instructions: str = "calvin"
    env: str = "desk"
    calvin_config: str | None = None

    def __post_init__(self):
        from el3dd_core.evaluation.envs import EnvError, check_env_args

        try:
            check_env_args(self.env, self.calvin_config)
        except EnvError as e:
            raise CollectError(str(e)) from None
        if self.instructions not in INSTRUCTION_SETS:
            raise CollectError(f"--instructions must be {' or '.join(INSTRUCTION_SETS)}, got {self.instructions!r}")
        if not 0.0 <= self.recoveries <= 1.0:
            raise CollectError(f"--recoveries must be in 0..1, got {self.recoveries}")
        if self.segment_end not in SEGMENT_ENDS:
            raise CollectError(f"--segment-end must be {', '.join(SEGMENT_ENDS[:-1])} or {SEGMENT_ENDS[-1]}, "
                              f"got {self.segment_end!r}")
        if not 1 <= self.episodes <= MAX_EPISODES:
            raise CollectError(f"--episodes must be in 1..{MAX_EPISODES}, got {self.episodes}")
        if not 1 <= self.chain_length <= 5:
            raise CollectError(f"--chain-length must be in 1..5, got {self.chain_length}")
        if not 30 <= self.subtask_steps <= 900:
            raise CollectError(f"--subtask-steps must be in 30..900, got {self.subtask_steps}")


def sample_chain(rng: np.random.Generator, length: int) -> tuple[dict, list[str]]:
    """A random start state of CALVIN's 192 and a random valid chain (distinct categories)."""
    states = initial_states()
    while True:
        state = states[int(rng.integers(len(states)))]
        for _ in range(200):
            chain = [str(t) for t in rng.choice(TASK_NAMES, size=length, replace=False)]
            if is_valid_chain(state, chain):
                return state, chain


def _rel_action(target_pos, target_euler, g, robot_obs) -> np.ndarray:
    dpos = np.clip((np.asarray(target_pos) - robot_obs[:3]) / 0.02, -1, 1)
    deul = np.asarray(target_euler) - robot_obs[3:6]
    deul = (deul + np.pi) % (2 * np.pi) - np.pi
    return np.concatenate([dpos, np.clip(deul / 0.05, -1, 1), [g]])


def _holds(action, previous) -> bool:
    """The expert's action repeats the one before: its target has stopped moving (a settle, a gripper hold)."""
    return previous is not None and all(np.array_equal(np.asarray(a), np.asarray(b)) for a, b in zip(action, previous))


def _frame_path(out: Path, frame_id: int) -> Path:
    return out / f"episode_{frame_id:07d}.npz"


_TACTILE_RGB = np.zeros((160, 120, 6), np.uint8)
_TACTILE_DEPTH = np.zeros((160, 120, 2), np.float32)


CAMERAS_RECORDED = ("static", "gripper")
SCENE_INFO_KEY = {"desk": "desk", "calvin": "calvin_scene_D"}  # scene_info.npy's key: CALVIN names its scene


def make_collect_env(cfg: CollectConfig):
    from el3dd_core.evaluation.envs import make_env

    return make_env(cfg.env, cfg.calvin_config)


def _until_given_up(actions):
    """The expert's actions until it finds the scene does not allow the task (a planned block fell off the
    table): the subtask then fails, and the episode ends there, as after any failed subtask."""
    from el3dd_core.sim.expert import ExpertGaveUp

    try:
        yield from actions
    except ExpertGaveUp:
        return


def record_episode(out: Path, cfg: CollectConfig, index: int, env=None) -> dict:
    """Roll out episode ``index`` and write its frames; returns its metadata (also saved). ``env``: an
    evaluation env of ``cfg.env`` to reuse (one is built and closed otherwise)."""
    from el3dd_core.sim.expert import Expert

    rng = np.random.default_rng([cfg.seed, index])
    state, chain = sample_chain(rng, cfg.chain_length)
    own_env = env is None
    env = env or make_collect_env(cfg)
    try:
        robot_obs, scene_obs = state_to_scene_obs(state, env.spots)
        # Vary the block yaws beyond CALVIN's hashed draw so that training sees more than 192 layouts.
        for i in range(3):
            scene_obs[11 + 6 * i] = rng.uniform(np.pi / 2 - np.pi / 8, np.pi / 2 + np.pi / 8)
        env.reset(robot_obs, scene_obs)
        obs = env.observe(CAMERAS_RECORDED)
        expert = Expert(env.expert_world(), push_travel=MOTION_PUSH_TRAVEL if cfg.segment_end == "motion" else Expert.PUSH_TRAVEL)
        first = index * FRAMES_PER_EPISODE
        frame = first
        annotations = []
        sentences = training_sentences(cfg.instructions)
        # The misses draw from their own stream, so the chains and sentences are those of recoveries=0.
        miss_rng = np.random.default_rng([cfg.seed, index, 1])

        def play(actions, task, start, budget) -> tuple[int, int | None]:
            """Record and execute up to ``budget`` actions; (steps, the last frame that left the task done)."""
            nonlocal frame, obs
            steps, last_done, previous = 0, None, None
            for action in _until_given_up(actions):
                if steps >= budget:
                    break
                if cfg.segment_end == "motion" and last_done is not None and _holds(action, previous):
                    break  # done, and the motion it was done in has come to rest
                previous = action
                pos, euler, g = (np.asarray(action[0], dtype=float), np.asarray(action[1], dtype=float),
                                 float(np.asarray(action[2]).reshape(-1)[0]))  # the expert's absolute actions
                robot = obs["robot_obs"]
                np.savez_compressed(
                    _frame_path(out, frame),
                    rgb_static=obs["rgb_obs"]["rgb_static"], rgb_gripper=obs["rgb_obs"]["rgb_gripper"],
                    rgb_tactile=_TACTILE_RGB, depth_static=obs["depth_obs"]["depth_static"],
                    depth_gripper=obs["depth_obs"]["depth_gripper"], depth_tactile=_TACTILE_DEPTH,
                    actions=np.concatenate([pos, euler, [g]]), rel_actions=_rel_action(pos, euler, g, robot),
                    robot_obs=robot, scene_obs=obs["scene_obs"],
                )
                frame += 1
                steps += 1
                env.step(action)
                obs = env.observe(CAMERAS_RECORDED)
                if env.completed(start, task):
                    last_done = frame - 1
                    if cfg.segment_end == "success":
                        break
            return steps, last_done

        for task in chain:
            start, start_frame = env.task_state(), frame
            expert._gripper = expert.env.gripper_action
            offset = expert.miss_offset(task, miss_rng) if miss_rng.random() < cfg.recoveries else None
            if offset is None:
                _, last_done = play(expert.actions(task), task, start, cfg.subtask_steps)
            else:  # the miss is recorded but left out of the annotation, which starts on the empty, closed gripper
                used, last_done = play(expert.missed_grasp(task, offset), task, start, cfg.subtask_steps)
                if last_done is None:
                    start_frame = frame
                    _, last_done = play(expert.recover(task), task, start, cfg.subtask_steps - used)
                else:  # the miss itself did the task (never seen so far): an ordinary demonstration
                    offset = None
            if last_done is None:
                break
            sentence = sentences[task][int(rng.integers(len(sentences[task])))]
            annotations.append({"task": task, "ann": sentence, "indx": [start_frame, last_done],
                                **({"recovery": [float(v) for v in offset]} if offset is not None else {})})
        meta = {"index": index, "start": first, "end": frame - 1, "initial_state": state, "chain": chain, "annotations": annotations}
        write_json(out / ".episodes" / f"ep_{index:06d}.json", meta)
        return meta
    finally:
        if own_env:
            env.close()


_ENV = {}  # a pool worker's env, built once per process (calvin_env takes seconds to build)


def _worker(args) -> dict:
    out, cfg, index = args
    if cfg.env not in _ENV:
        _ENV[cfg.env] = make_collect_env(cfg)
    return record_episode(Path(out), cfg, index, env=_ENV[cfg.env])


LEGACY_INSTRUCTIONS = "desk"  # what a manifest from before --instructions was annotated with


def check_out_dir(out: Path, cfg: CollectConfig) -> None:
    manifest = out / "collect.json"
    if manifest.exists():
        try:
            have = json.loads(manifest.read_text())
        except json.JSONDecodeError as e:
            raise CollectError(f"{manifest}: not valid JSON ({e.msg})") from None
        if not isinstance(have, dict):
            raise CollectError(f"{manifest}: not an el3dd collect manifest")
        if have.get("format") != FORMAT or have.get("seed") != cfg.seed or have.get("chain_length") != cfg.chain_length \
                or have.get("subtask_steps") != cfg.subtask_steps \
                or have.get("segment_end", "success") != cfg.segment_end \
                or have.get("recoveries", 0.0) != cfg.recoveries:
            raise CollectError(f"{out}: holds a different dataset ({manifest.name} says seed={have.get('seed')}, "
                               f"chain_length={have.get('chain_length')}, segment_end={have.get('segment_end', 'success')}, "
                               f"recoveries={have.get('recoveries', 0.0)}); choose another --out")
        if have.get("env", "desk") != cfg.env:
            raise CollectError(f"{out}: holds a dataset collected on --env {have.get('env', 'desk')} ({manifest.name}), "
                               f"not {cfg.env}; choose another --out")
        had = have.get("instructions", LEGACY_INSTRUCTIONS)
        if had != cfg.instructions:
            raise CollectError(f"{out}: holds a dataset annotated with --instructions {had} ({manifest.name}), "
                               f"not {cfg.instructions}; resume with --instructions {had} or choose another --out")
    elif out.exists() and any(out.iterdir()):
        raise CollectError(f"{out}: folder is not empty and holds no el3dd collect manifest; choose another --out")


def collect(out: str | os.PathLike, cfg: CollectConfig, workers: int = 1,
            on_episode: Callable[[dict], None] | None = None) -> dict:
    """Record ``cfg.episodes`` episodes into ``out``; resumes an interrupted run. Returns a summary."""
    out = Path(out)
    check_out_dir(out, cfg)
    out.mkdir(parents=True, exist_ok=True)
    identity = {k: v for k, v in asdict(cfg).items() if k != "episodes"}
    write_json(out / "collect.json", {"format": FORMAT, **identity})
    done = {m["index"]: m for m in _finished(out)}
    todo = [i for i in range(cfg.episodes) if i not in done]
    for i in todo:  # frames of an interrupted episode are stale: remove them before redoing it
        for fid in range(i * FRAMES_PER_EPISODE, (i + 1) * FRAMES_PER_EPISODE):
            _frame_path(out, fid).unlink(missing_ok=True)
    for m in done.values():
        if on_episode:
            on_episode(m)
    if workers <= 1:
        env = make_collect_env(cfg) if todo else None
        try:
            for i in todo:
                m = record_episode(out, cfg, i, env=env)
                done[i] = m
                if on_episode:
                    on_episode(m)
        finally:
            if env is not None:
                env.close()
    else:
        import multiprocessing as mp

        with mp.get_context("spawn").Pool(workers) as pool:
            for m in pool.imap_unordered(_worker, [(str(out), cfg, i) for i in todo]):
                done[m["index"]] = m
                if on_episode:
                    on_episode(m)
    metas = [done[i] for i in sorted(done) if i < cfg.episodes]
    write_index(out, metas, cfg.env)
    return summarize(metas)


def _finished(out: Path) -> list[dict]:
    d = out / ".episodes"
    return [json.loads(p.read_text()) for p in sorted(d.glob("ep_*.json"))] if d.exists() else []


def summarize(metas: list[dict]) -> dict:
    frames = sum(m["end"] - m["start"] + 1 for m in metas)
    subtasks = sum(len(m["chain"]) for m in metas)
    ok = sum(len(m["annotations"]) for m in metas)
    recovered = sum("recovery" in a for m in metas for a in m["annotations"])
    return {"episodes": len(metas), "frames": frames, "subtasks": subtasks, "successful_subtasks": ok,
            "recoveries": recovered}


def _sentence_embeddings(sentences: list[str]) -> np.ndarray | None:
    """CALVIN stores MiniLM embeddings (N, 1, 384) with the annotations; the packaged model is offline."""
    from el3dd_core.encoders.text import EncoderError, SBertEncoder

    try:
        model = SBertEncoder.packaged_minilm()
    except (EncoderError, ImportError):
        return None
    return model.encode(sentences)[:, None, :]


def write_index(out: Path, metas: list[dict], env: str = "desk") -> None:
    """CALVIN's index files, from the finished episodes (all written atomically)."""
    from el3dd_core.calvin_scene import CAMERAS, STATIC_T_WORLD_CAM, T_TCP_CAM

    ranges = np.array([[m["start"], m["end"]] for m in metas if m["end"] >= m["start"]], dtype=np.int64).reshape(-1, 2)
    with atomic_path(out / "ep_start_end_ids.npy", ".npy") as tmp:
        np.save(tmp, ranges)
    with atomic_path(out / "ep_lens.npy", ".npy") as tmp:
        np.save(tmp, ranges[:, 1] - ranges[:, 0] + 1)
    with atomic_path(out / "scene_info.npy", ".npy") as tmp:
        np.save(tmp, {SCENE_INFO_KEY[env]: [int(ranges[:, 0].min()), int(ranges[:, 1].max())]} if len(ranges) else {})
    anns = [a for m in metas for a in m["annotations"]]
    lang = {"ann": [a["ann"] for a in anns], "task": [a["task"] for a in anns]}
    emb = _sentence_embeddings(lang["ann"]) if anns else None
    if emb is not None:
        lang["emb"] = emb
    payload = {"language": lang, "info": {"indx": [tuple(a["indx"]) for a in anns], "episodes": []}}
    with atomic_path(out / "lang_annotations" / "auto_lang_ann.npy", ".npy") as tmp:
        np.save(tmp, payload, allow_pickle=True)
    _write_statistics(out, ranges)
    write_json(out / "cameras.json", {
        name: {"width": s.width, "height": s.height, "fov": s.fov_deg, "near": s.near, "far": s.far,
               "intrinsics": s.intrinsics.tolist(),
               **({"T_world_cam": STATIC_T_WORLD_CAM.tolist()} if name == "static" else {"T_tcp_cam": T_TCP_CAM.tolist()})}
        for name, s in CAMERAS.items()
    })


def _write_statistics(out: Path, ranges: np.ndarray) -> None:
    import yaml

    robot, scene, acts = [], [], []
    for start, end in ranges:
        for fid in range(start, end + 1):
            with np.load(_frame_path(out, fid)) as z:
                robot.append(z["robot_obs"])
                scene.append(z["scene_obs"])
                acts.append(z["actions"])
    if not robot:
        return
    robot, scene, acts = np.array(robot), np.array(scene), np.array(acts)

    def norm(x):
        return [{"_target_": "calvin_agent.utils.transforms.NormalizeVector",
                 "mean": x.mean(0).tolist(), "std": x.std(0).tolist()}]

    stats = {"robot_obs": norm(robot), "scene_obs": norm(scene),
             "act_min_bound": acts.min(0).tolist(), "act_max_bound": acts.max(0).tolist()}
    with atomic_path(out / "statistics.yaml") as tmp:
        tmp.write_text(yaml.safe_dump(stats, sort_keys=False))

