"""The ablation example's table writer, on results.json files shaped as el3dd evaluate writes them."""

import json
import subprocess
import sys
from pathlib import Path

import pytest

EXAMPLES = Path(__file__).resolve().parents[1] / "examples"


def _results(folder: Path, rates, avg):
    folder.mkdir(parents=True)
    (folder / "results.json").write_text(json.dumps({"success_rates": rates, "avg_len": avg, "chains": 10,
                                                     "config": {"env": "desk", "step_budget": 360, "seed": 0}}))


def test_table_has_the_papers_rows_and_columns(tmp_path):
    _results(tmp_path / "baseline", [0.9, 0.7, 0.5, 0.3, 0.1], 2.5)
    _results(tmp_path / "el3dd", [1.0, 0.9, 0.8, 0.7, 0.6], 4.0)
    out = subprocess.run([sys.executable, str(EXAMPLES / "ablation_table.py"), str(tmp_path)], capture_output=True,
                         text=True, check=True).stdout
    lines = out.splitlines()
    assert lines[0].startswith("| model | S-BERT | LSeg | LDM | 1 | 2 | 3 | 4 | 5 | Avg. Len.")
    assert lines[2] == "| 3DDA (baseline) |  |  |  | 90.0% | 70.0% | 50.0% | 30.0% | 10.0% | 2.50 | 10 |"
    assert lines[3].startswith("| EL3DD | x | x | x | 100.0% |") and "4.00" in lines[3]
    assert "360 env steps per subtask" in out


def test_table_without_results_fails_clearly(tmp_path):
    res = subprocess.run([sys.executable, str(EXAMPLES / "ablation_table.py"), str(tmp_path)], capture_output=True, text=True)
    assert res.returncode != 0 and "no results.json" in res.stderr


@pytest.mark.slow
def test_ablation_script_runs_all_six_rows(desk_h5, tmp_path):
    env = {"STEPS": "2", "VAE_STEPS": "20", "CHAINS": "1", "WORKERS": "1", "EXTRA_EVAL": "--step-budget 5",
           "PATH": str(Path(sys.executable).parent) + ":/usr/bin:/bin", "EL3DD_CACHE": str(tmp_path / "cache"),
           "HOME": str(tmp_path)}
    res = subprocess.run(["bash", str(EXAMPLES / "ablation.sh"), str(desk_h5), str(tmp_path / "abl")], env=env,
                         capture_output=True, text=True, timeout=900)
    assert res.returncode == 0, res.stderr[-2000:]
    table = (tmp_path / "abl" / "table.md").read_text().splitlines()
    assert len([line for line in table if line.startswith("| ") and "%" in line]) == 6
    # every row trains the desk-cpu recipe: what each run saved differs from it only by its row and the budget
    import json
    from dataclasses import asdict

    from el3dd_core.recipes import recipe

    want = json.loads(json.dumps(asdict(recipe("desk-cpu").train_config())))
    policy = json.loads(json.dumps(asdict(recipe("desk-cpu").policy_config())))
    for row in ("baseline", "sbert", "lseg", "sbert_lseg", "ldm", "el3dd"):
        saved = json.loads((tmp_path / "abl" / row / "train_config.json").read_text())["train"]
        assert {k for k in want if saved[k] != want[k]} <= {"steps", "components", "vae"}, row
        config = json.loads((tmp_path / "abl" / row / "final" / "config.json").read_text())
        lseg = {"backbone", "backbone_weights", "lseg_size"} if "lseg" in row or row == "el3dd" else set()
        assert {k for k in policy if config[k] != policy[k]} <= {"text_dim", "sbert_dim", "position_bounds", "diffusion", "vae"} | lseg, row
    vae = json.loads((tmp_path / "abl" / "vae" / "train_config.json").read_text())["train"]
    want_vae = json.loads(json.dumps(asdict(recipe("desk-cpu").vae_train_config())))
    assert {k for k in want_vae if vae[k] != want_vae[k]} == {"steps"}
