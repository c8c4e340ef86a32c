"""examples/ablation.sh: its stages, arguments and resumption with a stand-in el3dd that writes what each command
would (fast), and the whole script on a tiny budget with the real one (slow). The table it writes is tested on its
own in test_ablation_table.py."""

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

EXAMPLES = Path(__file__).resolve().parents[1] / "examples"
TESTS = Path(__file__).resolve().parent

# A stand-in for the el3dd command: logs its arguments and writes the folders train-vae, train-ldm and evaluate
# would (test_ablation_table's shapes). FAIL_ONCE=seedS/ROW stops that row's training once, after its first
# checkpoint, as an interruption would.
FAKE_EL3DD = f"""#!{sys.executable}
import json, os, sys
from pathlib import Path
sys.path.insert(0, {str(TESTS)!r})
from test_ablation_table import write_evaluation, write_run

cmd, args = sys.argv[1], sys.argv[2:]
with open(os.environ["EL3DD_LOG"], "a") as f:
    f.write(json.dumps([cmd] + args) + "\\n")
out = Path(args[args.index("--out") + 1])
value = lambda name, default=None: args[args.index(name) + 1] if name in args else default
if cmd == "train-vae":
    (out / "checkpoints").mkdir(parents=True, exist_ok=True)
    (out / "checkpoints" / "latest").write_text("step_00000020")
    (out / "train_config.json").write_text(json.dumps({{"train": {{"steps": 20, "seed": int(value("--seed"))}}}}))
    (out / "final").mkdir(exist_ok=True)
    (out / "final" / "model.safetensors").write_text("")
elif cmd == "train-ldm":
    seed = int(value("--seed"))
    write_run(out, out.name, seed, steps=int(value("--steps", 1000000)))
    marker = out.parent.parent / ("failed-" + out.parent.name + "-" + out.name)
    if os.environ.get("FAIL_ONCE") == out.parent.name + "/" + out.name and not marker.exists():
        marker.write_text("")
        sys.exit("interrupted")
    (out / "final" / "model.safetensors").write_text("")
elif cmd == "evaluate":
    seed = int(out.parent.name[4:])
    write_evaluation(out, [(i + seed + len(out.name)) % 4 for i in range(int(value("--chains")))])
"""


def run_script(tmp_path: Path, out: Path, **env) -> tuple[subprocess.CompletedProcess, list[list[str]]]:
    bin_dir = tmp_path / "bin"
    bin_dir.mkdir(exist_ok=True)
    fake = bin_dir / "el3dd"
    fake.write_text(FAKE_EL3DD)
    fake.chmod(0o755)
    log = tmp_path / "log.jsonl"
    log.write_text("")
    env = {"PATH": f"{bin_dir}:{Path(sys.executable).parent}:/usr/bin:/bin", "EL3DD_LOG": str(log),
           "HOME": str(tmp_path), **env}
    res = subprocess.run(["bash", str(EXAMPLES / "ablation.sh"), str(tmp_path / "data"), str(out)], env=env,
                         capture_output=True, text=True, timeout=600)
    return res, [json.loads(line) for line in log.read_text().splitlines()]


def where(cmd: list[str]) -> str:
    out = Path(cmd[cmd.index("--out") + 1])
    return f"{cmd[0]} {out.parent.name}/{out.name}"


def test_stages_run_seed_by_seed_row_by_row_and_resume(tmp_path):
    out = tmp_path / "abl"
    res, log = run_script(tmp_path, out, SEEDS="0 1", STEPS="7", CHAINS="3", WORKERS="1", FAIL_ONCE="seed1/ldm")
    assert res.returncode != 0 and "LSEG_CKPT unset" in res.stdout
    rows = ("baseline", "sbert", "ldm", "ldm_sbert")
    seed0 = ["train-vae seed0/vae"] + [f"{c} {s}" for r in rows for c, s in
                                       (("train-ldm", f"seed0/{r}"), ("evaluate", f"seed0/{r}"))]
    assert [where(c) for c in log] == seed0 + ["train-vae seed1/vae", "train-ldm seed1/baseline", "evaluate seed1/baseline",
                                              "train-ldm seed1/sbert", "evaluate seed1/sbert", "train-ldm seed1/ldm"]
    by = {where(c): c for c in log}
    base = by["train-ldm seed0/baseline"]
    assert base[1] == str(tmp_path / "data") and base[base.index("--preset") + 1] == "desk-cpu"
    assert base[base.index("--seed") + 1] == "0" and by["train-ldm seed1/sbert"][by["train-ldm seed1/sbert"].index("--seed") + 1] == "1"
    assert " ".join(base).endswith("--steps 7 --set max_minutes=null") and "--components" not in base
    assert "--components sbert" in " ".join(by["train-ldm seed0/sbert"]) and "--vae" not in by["train-ldm seed0/sbert"]
    assert f"--vae {out}/seed1/vae" in " ".join(by["train-ldm seed1/ldm"])
    assert f"--vae {out}/seed0/vae --components sbert" in " ".join(by["train-ldm seed0/ldm_sbert"])
    assert by["train-vae seed1/vae"][by["train-vae seed1/vae"].index("--seed") + 1] == "1"
    ev = by["evaluate seed0/sbert"]
    assert ev[1] == str(out / "seed0" / "sbert") and " ".join(ev[2:]) == f"--env desk --chains 3 --workers 1 --out {out}/eval/seed0/sbert"
    assert not any("lseg" in " ".join(c) or "--resume" in c for c in log)
    table = (out / "table.md").read_text()  # rewritten after every evaluation: seed 0 and seed 1's first two rows
    assert "| + S-BERT | x |  |  |" in table and "| 2 |" in table and "not measured: needs LSeg's demo_e200.ckpt" in table
    assert json.loads((out / "table.json").read_text())["training_seeds"] == [0, 1]

    res, log = run_script(tmp_path, out, SEEDS="0 1", STEPS="7", CHAINS="3", WORKERS="1", FAIL_ONCE="seed1/ldm")
    assert res.returncode == 0, res.stderr[-2000:]
    assert [where(c) for c in log] == ["train-ldm seed1/ldm", "evaluate seed1/ldm", "train-ldm seed1/ldm_sbert",
                                       "evaluate seed1/ldm_sbert"]
    assert log[0][-1] == "--resume" and "--resume" not in log[2]
    table = json.loads((out / "table.json").read_text())
    assert [r["seeds"] for r in table["rows"] if r["measured"]] == [[0, 1]] * 4
    assert res.stdout.endswith((out / "table.md").read_text())


def test_a_started_run_without_a_checkpoint_starts_again(tmp_path):
    out = tmp_path / "abl"
    (out / "seed0" / "baseline").mkdir(parents=True)
    (out / "seed0" / "baseline" / "train_config.json").write_text("{}")
    res, log = run_script(tmp_path, out, SEEDS="0", STEPS="7", CHAINS="2", WORKERS="1", FAIL_ONCE="seed0/baseline")
    assert "stopped before its first checkpoint" in res.stderr and "--resume" not in log[1]
    assert [where(c) for c in log] == ["train-vae seed0/vae", "train-ldm seed0/baseline"]  # then stopped, as asked


def test_minutes_the_recipes_budget_and_the_lseg_rows(tmp_path):
    ckpt = tmp_path / "demo_e200.ckpt"
    ckpt.write_text("")
    out = tmp_path / "abl"
    res, log = run_script(tmp_path, out, SEEDS="3", MINUTES="5", CHAINS="2", LSEG_CKPT=str(ckpt), VAE_STEPS="30")
    assert res.returncode == 0, res.stderr[-2000:]
    trained = [where(c) for c in log if c[0] == "train-ldm"]
    assert trained == [f"train-ldm seed3/{r}" for r in ("baseline", "sbert", "lseg", "sbert_lseg", "ldm", "ldm_sbert", "el3dd")]
    by = {where(c): c for c in log}
    assert " ".join(by["train-ldm seed3/baseline"]).endswith("--max-minutes 5") and "max_minutes=null" not in by["train-ldm seed3/baseline"]
    assert " ".join(by["train-vae seed3/vae"]).endswith("--seed 3 --steps 30")
    lseg = f"--backbone-weights {ckpt} --set policy.lseg_size=full"
    assert f"--components lseg {lseg}" in " ".join(by["train-ldm seed3/lseg"])
    assert f"--vae {out}/seed3/vae --components lseg,sbert {lseg}" in " ".join(by["train-ldm seed3/el3dd"])
    assert "lseg" not in " ".join(by["train-ldm seed3/ldm_sbert"])
    assert "needs LSeg" not in (out / "table.md").read_text()

    # neither: the recipe's own budget (the stand-in stops there)
    res, log = run_script(tmp_path, tmp_path / "abl2", SEEDS="0", CHAINS="2", FAIL_ONCE="seed0/baseline")
    base = log[-1]
    assert where(base) == "train-ldm seed0/baseline"
    assert "--steps" not in base and "--max-minutes" not in base and "--set" not in base
    res = subprocess.run(["bash", str(EXAMPLES / "ablation.sh"), "d", "o"], env={**os.environ, "LSEG_CKPT": str(tmp_path / "none")},
                         capture_output=True, text=True, cwd=tmp_path)
    assert res.returncode == 2 and "no such file" in res.stderr


@pytest.mark.slow
def test_ablation_script_trains_and_tabulates_the_rows_the_weights_allow(desk_h5, tmp_path):
    env = {"SEEDS": "0", "STEPS": "2", "VAE_STEPS": "20", "CHAINS": "1", "WORKERS": "1", "EXTRA_EVAL": "--step-budget 5",
           "PATH": str(Path(sys.executable).parent) + ":/usr/bin:/bin", "EL3DD_CACHE": str(tmp_path / "cache"),
           "HOME": str(tmp_path)}
    out = tmp_path / "abl"
    res = subprocess.run(["bash", str(EXAMPLES / "ablation.sh"), str(desk_h5), str(out)], env=env,
                         capture_output=True, text=True, timeout=1800)
    assert res.returncode == 0, res.stderr[-2000:]
    table = (out / "table.md").read_text().splitlines()
    assert len([line for line in table if line.startswith("| ") and "% [" in line]) == 4
    assert len([line for line in table if "not measured: needs LSeg's demo_e200.ckpt |" in line]) == 3 + 5  # rows, pairs
    assert any(line.startswith("Protocol: env desk, CALVIN's first 1 protocol chains") for line in table)
    assert any(line.startswith("Text tokens: S-BERT all-MiniLM-L6-v2 (the packaged copy)") for line in table)
    summary = json.loads((out / "table.json").read_text())
    assert summary["training_seeds"] == [0] and summary["protocol"]["step_budget"] == 5
    assert {(p["with"], p["without"]) for p in summary["pairs"] if p["measured"]} == \
        {("sbert", "baseline"), ("ldm", "baseline"), ("ldm_sbert", "ldm"), ("ldm_sbert", "sbert")}
    # every row trains the desk-cpu recipe: what each run saved differs from it only by its row and the budget
    from dataclasses import asdict

    from el3dd_core.recipes import recipe

    want = json.loads(json.dumps(asdict(recipe("desk-cpu").train_config())))
    policy = json.loads(json.dumps(asdict(recipe("desk-cpu").policy_config())))
    for row in ("baseline", "sbert", "ldm", "ldm_sbert"):
        saved = json.loads((out / "seed0" / row / "train_config.json").read_text())["train"]
        assert {k for k in want if saved[k] != want[k]} <= {"steps", "max_minutes", "components", "vae"}, row
        assert saved["steps"] == 2 and saved["max_minutes"] is None and saved["seed"] == 0
        config = json.loads((out / "seed0" / row / "final" / "config.json").read_text())
        assert {k for k in policy if config[k] != policy[k]} <= {"text_dim", "sbert_dim", "position_bounds", "diffusion", "vae"}, row
        assert (out / "eval" / "seed0" / row / "results.json").exists()
    assert not any((out / "seed0" / row).exists() for row in ("lseg", "sbert_lseg", "el3dd"))
    vae = json.loads((out / "seed0" / "vae" / "train_config.json").read_text())["train"]
    want_vae = json.loads(json.dumps(asdict(recipe("desk-cpu").vae_train_config())))
    assert {k for k in want_vae if vae[k] != want_vae[k]} == {"steps"}
