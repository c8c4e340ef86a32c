"""CALVIN-protocol evaluation on the desk: reference agents, a trained policy, resume, workers, shards."""

import json
import os
import shutil
import sys

import numpy as np
import pytest
from typer.testing import CliRunner

from el3dd_cli.main import app
from el3dd_core.evaluation import runner
from el3dd_core.evaluation.agents import AgentError, PolicyAgent, RandomAgent
from el3dd_core.evaluation.envs import DeskEvalEnv, EnvError
from el3dd_core.evaluation.results import ResultsError, merge, read_chains, summarize
from el3dd_core.evaluation.rollout import run_chain
from el3dd_core.evaluation.runner import EvalConfig, evaluate
from el3dd_core.tasks.instructions import EVAL_INSTRUCTIONS, TRAIN_INSTRUCTIONS, evaluation_sentences
from el3dd_core.tasks.symbolic import evaluation_chains


def _strip(records):
    """A chain's outcome: without its time, nor the id of the numerics context it ran in (the thread
    count, which the worker count sets, is part of it; a reference agent's chains do not depend on it)."""
    return [{k: v for k, v in r.items() if k not in ("seconds", "numerics")} for r in records]


@pytest.fixture(autouse=True)
def _chain_cache(tmp_path_factory, monkeypatch):
    monkeypatch.setenv("EL3DD_CACHE", str(tmp_path_factory.getbasetemp() / "el3dd-cache"))


def test_chains_read_from_the_cache_are_the_chains_drawn(tmp_path, monkeypatch):
    # Bug: states read back from the cache had sorted keys, which changed CALVIN's block
    # placement of every start state; an evaluation then ran other scenes than the first one on the machine.
    monkeypatch.setenv("EL3DD_CACHE", str(tmp_path / "cache"))
    first = evaluate(EvalConfig(policy="expert", chains=4, shard=(1, 4)), tmp_path / "drawn")
    assert (tmp_path / "cache" / "calvin_chains_4.json").exists()
    again = evaluate(EvalConfig(policy="expert", chains=4, shard=(1, 4)), tmp_path / "read")
    assert first["avg_len"] == again["avg_len"]
    assert _strip(read_chains(tmp_path / "drawn" / "chains-1-of-4.jsonl")) == _strip(read_chains(tmp_path / "read" / "chains-1-of-4.jsonl"))
    read, drawn = runner.cached_chains(4), evaluation_chains(4)
    assert read == list(drawn) and [list(s) for s, _ in read] == [list(s) for s, _ in drawn]


def test_expert_reaches_long_chains_and_summary_is_calvins(tmp_path):
    s = evaluate(EvalConfig(policy="expert", chains=3), tmp_path)
    assert s["avg_len"] >= 4.0 and s["errors"] == 0
    rates = s["success_rates"]
    assert all(a >= b for a, b in zip(rates, rates[1:]))
    records = read_chains(tmp_path / "chains-0-of-1.jsonl")
    assert [r["chain"] for r in records] == [list(c) for _, c in evaluation_chains(3)]
    assert s["avg_len"] == pytest.approx(np.mean([r["success"] for r in records]))
    first = records[0]["subtasks"]  # where each subtask began: the reset's home pose, then where the last one ended
    state, _ = evaluation_chains(3)[0]
    from el3dd_core.tasks.symbolic import state_to_scene_obs
    from el3dd_core.sim import layout as L

    home = state_to_scene_obs(state, L.DESK_SPOTS)[0][:6]
    np.testing.assert_allclose(first[0]["start_pose"][3:], home[3:], atol=2e-3)  # the reset's orientation
    assert np.linalg.norm(np.subtract(first[0]["start_pose"][:3], home[:3])) < 0.05
    assert all(len(sub["start_pose"]) == 6 for sub in first) and first[1]["start_pose"] != first[0]["start_pose"]
    assert json.loads((tmp_path / "results.json").read_text())["config"]["step_budget"] == 360


def test_summary_counts():
    recs = [{"success": 2, "subtasks": [{"task": "open_drawer", "success": True}, {"task": "turn_on_led", "success": True},
                                        {"task": "stack_block", "success": False}]},
            {"success": 0, "subtasks": [{"task": "open_drawer", "success": False}]}]
    s = summarize(recs, {})
    assert s["success_rates"] == [0.5, 0.5, 0.0, 0.0, 0.0] and s["avg_len"] == 1.0
    assert s["per_task"]["open_drawer"] == {"success": 1, "total": 2}


def test_results_do_not_depend_on_worker_count(tmp_path):
    one = evaluate(EvalConfig(policy="expert", chains=3, step_budget=120), tmp_path / "w1", workers=1)
    two = evaluate(EvalConfig(policy="expert", chains=3, step_budget=120), tmp_path / "w2", workers=2)
    a = sorted(read_chains(tmp_path / "w1" / "chains-0-of-1.jsonl"), key=lambda r: r["index"])
    b = sorted(read_chains(tmp_path / "w2" / "chains-0-of-1.jsonl"), key=lambda r: r["index"])
    assert _strip(a) == _strip(b) and one["avg_len"] == two["avg_len"]


def test_resume_never_reruns_a_finished_chain(tmp_path):
    cfg = EvalConfig(policy="random", chains=4, step_budget=20)
    full = evaluate(cfg, tmp_path / "full")
    out = tmp_path / "part"
    evaluate(cfg, out)
    log = out / "chains-0-of-1.jsonl"
    lines = log.read_text().splitlines()
    log.write_text(lines[0] + "\n" + lines[1][:17])  # one finished chain, one torn line
    ran = []
    resumed = evaluate(cfg, out, on_chain=lambda r, extra: ran.append((r["index"], bool(extra))))
    assert ran == [(0, True), (1, False), (2, False), (3, False)]
    assert _strip(read_chains(log)) == _strip(read_chains(tmp_path / "full" / "chains-0-of-1.jsonl"))
    assert resumed["avg_len"] == full["avg_len"]
    with pytest.raises(ResultsError, match="different step_budget"):
        evaluate(EvalConfig(policy="random", chains=4, step_budget=21), out)


def test_shards_merge_to_the_unsharded_result(tmp_path):
    base = dict(policy="random", chains=5, step_budget=15)
    whole = evaluate(EvalConfig(**base), tmp_path / "whole")
    evaluate(EvalConfig(**base, shard=(0, 2)), tmp_path / "s0")
    with pytest.raises(ResultsError, match="no result yet"):
        merge([tmp_path / "s0"], tmp_path / "m")
    evaluate(EvalConfig(**base, shard=(1, 2)), tmp_path / "s1")
    merged = merge([tmp_path / "s0", tmp_path / "s1"], tmp_path / "m")
    assert merged["success_rates"] == whole["success_rates"] and merged["per_task"] == whole["per_task"]
    assert merged["env_steps"] == whole["env_steps"]
    for i in (0, 1):  # torchrun-style: both shards in one folder
        evaluate(EvalConfig(**base, shard=(i, 2)), tmp_path / "same")
    assert merge([tmp_path / "same"], tmp_path / "same")["success_rates"] == whole["success_rates"]
    evaluate(EvalConfig(policy="zero", chains=5, step_budget=15, shard=(1, 2)), tmp_path / "z1")
    with pytest.raises(ResultsError, match="different policy"):
        merge([tmp_path / "s0", tmp_path / "z1"], tmp_path / "m2")


def test_a_crashing_chain_fails_alone():
    class Flaky(RandomAgent):
        def act(self, observe):
            raise RuntimeError("boom")

    env = DeskEvalEnv()
    state, chain = evaluation_chains(1)[0]
    r = run_chain(env, Flaky(), 0, state, chain, EVAL_INSTRUCTIONS, 10)
    env.close()
    assert r["success"] == 0 and r["error"] == "RuntimeError: boom"


def _die_on_chain_one(index, state, chain, record_path):
    if index == 1:
        os._exit(3)
    return _real_run_one(index, state, chain, record_path)


_real_run_one = runner._run_one


def test_a_dying_worker_marks_its_chain_failed_and_the_rest_go_on(tmp_path, monkeypatch):
    monkeypatch.setattr(runner, "_run_one", _die_on_chain_one)
    s = evaluate(EvalConfig(policy="zero", chains=4, step_budget=5), tmp_path, workers=2)
    recs = {r["index"]: r for r in read_chains(tmp_path / "chains-0-of-1.jsonl")}
    assert sorted(recs) == [0, 1, 2, 3] and s["errors"] == 1
    assert "worker process died" in recs[1]["error"] and recs[0]["error"] is None and recs[2]["error"] is None


def test_policy_renders_only_when_it_plans(tiny_policy):
    env = DeskEvalEnv()
    agent = PolicyAgent(tiny_policy, env.cameras, replan_every=5)
    calls = []
    observe = env.observe

    def counting(cameras=()):
        calls.append(tuple(cameras))
        return observe(cameras)

    env.observe = counting
    state, chain = evaluation_chains(1)[0]
    r = run_chain(env, agent, 0, state, chain, EVAL_INSTRUCTIONS, 23)
    env.close()
    assert r["error"] is None and r["subtasks"][0]["steps"] == 23
    rendering = [c for c in calls if c]  # the rollout reads each subtask's start pose without cameras
    assert rendering == [("static", "gripper")] * 5 and agent.plans == 5  # steps 0, 5, 10, 15, 20
    assert EVAL_INSTRUCTIONS[chain[0]] not in TRAIN_INSTRUCTIONS[chain[0]]


def test_policy_evaluation_and_recording(tiny_policy, tmp_path):
    import h5py

    s = evaluate(EvalConfig(policy=str(tiny_policy), chains=2, step_budget=12, inference_steps=2, record=(1,)), tmp_path)
    assert s["chains"] == 2 and s["errors"] == 0
    with h5py.File(tmp_path / "recordings" / "chain_0001.h5", "r") as h:
        assert h.attrs["format"] == "el3dd-eval-chain" and h.attrs["instruction_set"] == "calvin"
        calvin = evaluation_sentences("calvin")
        assert list(h.attrs["instructions"]) == [calvin[t] for t in h.attrs["chain"]]
        assert h["rgb_static"].shape == (13, 200, 200, 3) and h["depth_gripper"].shape == (13, 84, 84)
        assert h["plans"].shape[1:] == (19, 4) and h["plan_frames"][0] == 0


def test_candidates_are_pinned_and_plan_the_medoid(tiny_policy, tmp_path):
    one = EvalConfig(policy=str(tiny_policy), chains=1, step_budget=4, inference_steps=2)
    assert "candidates" not in one.pinned()  # folders evaluated before the option still resume
    four = EvalConfig(policy=str(tiny_policy), chains=1, step_budget=4, inference_steps=2, candidates=4)
    assert four.pinned()["candidates"] == 4
    evaluate(one, tmp_path / "e")
    with pytest.raises(ResultsError, match="candidates"):
        evaluate(four, tmp_path / "e")
    s = evaluate(four, tmp_path / "e4")
    assert s["chains"] == 1 and s["errors"] == 0
    env = DeskEvalEnv()
    agent = PolicyAgent(tiny_policy, env.cameras, inference_steps=2, candidates=3)
    state, chain = evaluation_chains(1)[0]
    r = run_chain(env, agent, 0, state, chain, EVAL_INSTRUCTIONS, 3)
    env.close()
    assert r["error"] is None and agent.plans == 1 and agent.last_plan.shape == (19, 4)


def test_sampler_is_pinned_and_ddim_zero_plans_the_same_from_any_seed(tiny_policy, tmp_path):
    default = EvalConfig(policy=str(tiny_policy), chains=1, step_budget=3, inference_steps=2)
    assert "sampler" not in default.pinned()  # folders evaluated before the option still resume
    zero = EvalConfig(policy=str(tiny_policy), chains=1, step_budget=3, inference_steps=2, sampler="ddim-zero")
    assert zero.pinned()["sampler"] == "ddim-zero"
    evaluate(default, tmp_path / "e")
    with pytest.raises(ResultsError, match="sampler"):
        evaluate(zero, tmp_path / "e")
    with pytest.raises(ValueError, match="candidates must be 1"):
        EvalConfig(policy=str(tiny_policy), sampler="ddim-zero", candidates=4)
    with pytest.raises(ValueError, match="--sampler must be one of"):
        EvalConfig(policy=str(tiny_policy), sampler="dpm")
    env = DeskEvalEnv()
    state, chain = evaluation_chains(1)[0]
    plans = {}
    for sampler in (None, "ddim-zero"):
        for seed in (0, 1):
            agent = PolicyAgent(tiny_policy, env.cameras, inference_steps=2, sampler=sampler)
            r = run_chain(env, agent, 0, state, chain, EVAL_INSTRUCTIONS, 1, seed=seed)
            assert r["error"] is None
            plans[sampler, seed] = agent.last_plan[:, :3]
    env.close()
    assert not np.allclose(plans[None, 0], plans[None, 1])  # DDPM: the seed draws the plan
    np.testing.assert_array_equal(plans["ddim-zero", 0], plans["ddim-zero", 1])


def test_plan_pace_executes_as_many_poses_as_the_path_needs(tiny_policy, tmp_path):
    from el3dd_core.evaluation.agents import RAD_PER_METRE, paced_indices

    tcp = np.array([0.1, -0.2, 0.5, np.pi, 0.0, 0.3])
    still = np.tile(tcp[3:], (19, 1))
    line = tcp[:3] + np.linspace(0, 1, 20)[1:, None] * np.array([0.19, 0.0, 0.0])
    assert paced_indices(tcp, line, still, None) == list(range(19))  # 3DDA: every pose, one per step
    fast = paced_indices(tcp, line, still, 0.012)  # 19 cm at 1.2 cm per step: 16 steps
    assert len(fast) == 16 and fast[-1] == 18 and fast == sorted(set(fast))
    short = tcp[:3] + np.linspace(0, 1, 20)[1:, None] * np.array([0.0, 0.002, 0.0])
    assert paced_indices(tcp, short, still, 0.012) == [18]  # a 2 mm plan: straight to its end
    turn = np.tile(tcp[3:], (19, 1))
    turn[:, 2] += np.linspace(0, 1, 20)[1:] * 0.06 * 4.5  # 0.27 rad in place: 5 steps at 0.06 rad per step
    assert RAD_PER_METRE * 0.012 == pytest.approx(0.06) and len(paced_indices(tcp, np.tile(tcp[:3], (19, 1)), turn, 0.012)) == 5
    cfg = EvalConfig(policy=str(tiny_policy), chains=1, step_budget=6, inference_steps=2, plan_pace=0.012)
    assert cfg.pinned()["plan_pace"] == 0.012 and "plan_pace" not in EvalConfig(policy="random").pinned()
    env = DeskEvalEnv()
    agent = PolicyAgent(tiny_policy, env.cameras, inference_steps=2, plan_pace=10.0)  # every plan one step long
    state, chain = evaluation_chains(1)[0]
    r = run_chain(env, agent, 0, state, chain, EVAL_INSTRUCTIONS, 4)
    env.close()
    assert r["error"] is None and agent.plans == 4


def test_policy_on_other_cameras_is_refused(tiny_policy, tmp_path):
    bad = tmp_path / "bad"
    shutil.copytree(tiny_policy / "final", bad)
    proc = json.loads((bad / "processor.json").read_text())
    proc["cameras"] = ["static", "tactile"]
    (bad / "processor.json").write_text(json.dumps(proc))
    with pytest.raises(AgentError, match="tactile"):
        PolicyAgent(bad, DeskEvalEnv.cameras)
    proc["cameras"], proc["camera_shapes"] = ["static", "gripper"], {"static": [128, 128], "gripper": [84, 84]}
    (bad / "processor.json").write_text(json.dumps(proc))
    r = evaluate(EvalConfig(policy=str(bad), chains=1, step_budget=3), tmp_path / "e")
    assert r["errors"] == 1 and "128x128" in read_chains(tmp_path / "e" / "chains-0-of-1.jsonl")[0]["error"]


@pytest.mark.parametrize("args,problem", [
    (["nowhere"], "no such file"),
    (["{empty}"], "holds no el3dd policy"),
    (["random", "--env", "gazebo"], "unknown env"),
    (["random", "--chains", "0"], "chains must be"),
    (["random", "--shard", "2/2"], "shard must be"),
    (["random", "--inference", "fast"], "inference must be"),
    (["random", "--candidates", "0"], "candidates must be"),
    (["random", "--shard", "x"], "--shard must look like"),
    (["random", "--plan-pace", "0"], "--plan-pace must be 'policy', 'none' or a positive"),
    (["random", "--sampler", "euler"], "--sampler must be one of"),
    (["random", "--sampler", "ddim-zero", "--candidates", "2"], "--candidates must be 1"),
    (["random", "--instructions", "held-out"], "--instructions must be calvin or desk, got 'held-out'"),
])
def test_cli_bad_input(tmp_path, args, problem):
    (tmp_path / "empty").mkdir()
    args = [a.replace("{empty}", str(tmp_path / "empty")) for a in args]
    res = CliRunner().invoke(app, ["evaluate", *args, "--out", str(tmp_path / "o")])
    assert res.exit_code == 1, res.output
    assert problem in res.output and "Traceback" not in res.output


def test_calvin_env_absent_names_what_to_install(monkeypatch):
    pytest.importorskip("pybullet")
    monkeypatch.setitem(sys.modules, "calvin_env", None)  # absent, even where it is installed
    from el3dd_core.evaluation.envs import make_env

    with pytest.raises(EnvError, match="pip install"):
        make_env("calvin")


def test_cli_runs_and_merges(tmp_path):
    r = CliRunner()
    for i in range(2):
        res = r.invoke(app, ["evaluate", "zero", "--chains", "2", "--step-budget", "3", "--shard", f"{i}/2",
                             "--out", str(tmp_path / f"s{i}")])
        assert res.exit_code == 0, res.output
    res = r.invoke(app, ["merge-eval", str(tmp_path / "s0"), str(tmp_path / "s1"), "--out", str(tmp_path / "m")])
    assert res.exit_code == 0 and "Avg. Len." in res.output
    assert json.loads((tmp_path / "m" / "results.json").read_text())["chains"] == 2


def test_workers_never_oversubscribe_the_threads_they_were_given():
    """Bug: each worker took cpu_count // W torch threads even under OMP_NUM_THREADS=1, so two
    evaluations side by side ran 12x slower."""
    import torch

    from el3dd_core.evaluation.runner import worker_threads

    before = torch.get_num_threads()
    try:
        torch.set_num_threads(1)
        assert worker_threads(1) == 1
        torch.set_num_threads(max(2, os.cpu_count() or 2))
        assert worker_threads(2) == max(1, (os.cpu_count() or 1) // 2)
    finally:
        torch.set_num_threads(before)


def test_chains_are_stamped_with_the_numerics_context_and_merges_keep_every_context(tmp_path, monkeypatch):
    """A learned policy's chains change course with the CPU's vector kernels and threads, so each
    chain says where it ran, and a folder resumed or merged across machines lists every context."""
    from el3dd_cli.evaluate import numerics_note

    base = dict(policy="random", chains=4, step_budget=5)
    s = evaluate(EvalConfig(**base, shard=(0, 2)), tmp_path / "s0")
    (only,) = s["numerics"]
    ctx = json.loads((tmp_path / "s0" / "numerics.json").read_text())[only]
    assert s["numerics"][only]["chains"] == 2 and ctx["torch"] and "threads" in ctx and "cpu_capability" in ctx
    assert {r["numerics"] for r in read_chains(tmp_path / "s0" / "chains-0-of-2.jsonl")} == {only}
    assert numerics_note(s) is None
    monkeypatch.setenv("MKL_CBWR", "AVX2")  # another machine's kernels, as far as the record goes
    evaluate(EvalConfig(**base, shard=(1, 2)), tmp_path / "s1")
    merged = merge([tmp_path / "s0", tmp_path / "s1"], tmp_path / "m")
    assert len(merged["numerics"]) == 2 and sorted(c["chains"] for c in merged["numerics"].values()) == [2, 2]
    other = next(c for k, c in merged["numerics"].items() if k != only)
    assert other["kernel_variables"] == {"MKL_CBWR": "AVX2"}
    assert set(json.loads((tmp_path / "m" / "numerics.json").read_text())) == set(merged["numerics"])
    assert "2 numerics contexts" in numerics_note(merged)
    log = tmp_path / "s0" / "chains-0-of-2.jsonl"  # a log from before the stamp
    log.write_text("".join(json.dumps({k: v for k, v in r.items() if k != "numerics"}) + "\n" for r in read_chains(log)))
    assert merge([tmp_path / "s0", tmp_path / "s1"], tmp_path / "m2")["numerics"]["unrecorded"] == {"chains": 2}
    (tmp_path / "s1" / "numerics.json").write_text("[1, 2")
    with pytest.raises(ResultsError, match="numerics.json: not JSON"):
        merge([tmp_path / "s0", tmp_path / "s1"], tmp_path / "m3")


def test_subtasks_hear_calvins_validation_sentences_by_default_and_results_say_so(tmp_path):
    calvin, desk = evaluation_sentences("calvin"), evaluation_sentences("desk")
    for name, sentences in (("calvin", calvin), ("desk", desk)):
        cfg = EvalConfig(policy="zero", chains=2, step_budget=2, **({} if name == "calvin" else {"instructions": name}))
        s = evaluate(cfg, tmp_path / name)
        assert s["instructions"] == s["config"]["instructions"] == name == cfg.pinned()["instructions"]
        results = json.loads((tmp_path / name / "results.json").read_text())
        assert results["instructions"] == name and results["config"]["instructions"] == name
        for r in read_chains(tmp_path / name / "chains-0-of-1.jsonl"):
            assert r["instructions"] == name
            assert [sub["instruction"] for sub in r["subtasks"]] == [sentences[sub["task"]] for sub in r["subtasks"]]
    assert EvalConfig(policy="zero").instructions == "calvin"
    assert sum(calvin[t] != desk[t] for t in calvin) == 22


def test_another_instruction_set_neither_resumes_nor_merges(tmp_path):
    base = dict(policy="zero", chains=2, step_budget=2)
    evaluate(EvalConfig(**base), tmp_path / "c")
    with pytest.raises(ResultsError, match=r"holds an evaluation with --instructions calvin \(CALVIN's validation "
                                           r"sentences\), not --instructions desk .*--instructions calvin$"):
        evaluate(EvalConfig(**base, instructions="desk"), tmp_path / "c")
    # A folder from before the option was told the desk's sentences: it resumes with desk, not calvin.
    old = tmp_path / "old"
    evaluate(EvalConfig(**base, instructions="desk", shard=(1, 2)), old)
    cfg = json.loads((old / "eval_config.json").read_text())
    (old / "eval_config.json").write_text(json.dumps({k: v for k, v in cfg.items() if k != "instructions"}))
    with pytest.raises(ResultsError, match="holds an evaluation with --instructions desk"):
        evaluate(EvalConfig(**base, shard=(1, 2)), old)
    assert evaluate(EvalConfig(**base, instructions="desk", shard=(1, 2)), old)["instructions"] == "desk"
    evaluate(EvalConfig(**base, shard=(0, 2)), tmp_path / "c0")
    with pytest.raises(ResultsError, match=r"old: evaluated with --instructions desk .* with --instructions calvin"):
        merge([tmp_path / "c0", old], tmp_path / "m")
    evaluate(EvalConfig(**base, instructions="desk", shard=(0, 2)), tmp_path / "d0")
    assert merge([tmp_path / "d0", old], tmp_path / "m")["instructions"] == "desk"
    res = CliRunner().invoke(app, ["merge-eval", str(tmp_path / "c0"), str(old), "--out", str(tmp_path / "m2")])
    lines = [ln for ln in res.output.splitlines() if ln.strip()]
    assert res.exit_code == 1 and len(lines) == 1 and "--instructions desk" in lines[0] and "Traceback" not in res.output


def test_cli_names_the_instruction_set(tmp_path):
    r = CliRunner()
    res = r.invoke(app, ["evaluate", "zero", "--chains", "1", "--step-budget", "2", "--out", str(tmp_path / "c")])
    assert res.exit_code == 0, res.output
    assert "--instructions calvin (CALVIN's validation sentences)" in res.output
    res = r.invoke(app, ["evaluate", "zero", "--chains", "1", "--step-budget", "2", "--instructions", "desk",
                         "--out", str(tmp_path / "c")])
    lines = [ln for ln in res.output.splitlines() if ln.strip()]
    assert res.exit_code == 1 and len(lines) == 1 and "use another --out or --instructions calvin" in lines[0]
