"""examples/ablation_table.py on synthetic ablation folders (OUT/seedS/ROW runs, OUT/eval/seedS/ROW evaluations,
shaped as train-ldm and el3dd evaluate write them): the means and t intervals over seeds, the single-seed intervals
over chains, the McNemar counts and paired bootstraps per component, the paper's orderings, the rows not measured
(the LSeg rows without LSeg's checkpoint, a random LSeg left out), the protocol, encoders, budget and hardware lines,
and the refusals (another protocol, nothing measured)."""

import importlib.util
import json
import subprocess
import sys
from pathlib import Path
from statistics import mean, stdev

import pytest

from el3dd_core.evaluation.results import bootstrap_interval, summarize, wilson_interval
from el3dd_core.tasks.symbolic import TASK_NAMES

ROOT = Path(__file__).resolve().parents[1]
SCRIPT = ROOT / "examples" / "ablation_table.py"
EVAL_CONFIG = {"calvin_config": None, "chains": 4, "env": "desk", "inference_steps": None, "instructions": "calvin",
               "plan_pace": 0.012, "replan_every": None, "seed": 0, "step_budget": 360}
CONTEXT = {"cpu": "Test CPU", "cpu_capability": "AVX2", "threads": 2, "torch": "2.0", "numpy": "2.0"}
MINILM = {"kind": "sbert", "model": "minilm"}
MPNET = {"kind": "sbert", "model": "mpnet"}
MINILM_NAME, MPNET_NAME = "sbert_all-MiniLM-L6-v2_packaged_", "sbert_all-mpnet-base-v2_packaged_"


@pytest.fixture(scope="module")
def table():
    spec = importlib.util.spec_from_file_location("ablation_table", SCRIPT)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def record(index: int, length: int) -> dict:
    """One chain as el3dd evaluate logs it: ``length`` subtasks solved, then one failed (below 5)."""
    tasks = [TASK_NAMES[(index + k) % len(TASK_NAMES)] for k in range(5)]
    subtasks = [{"task": t, "instruction": t, "success": k < length, "steps": 50} for k, t in enumerate(tasks[:length + 1])]
    return {"index": index, "chain": tasks, "success": length, "subtasks": subtasks, "error": None, "env_steps": 100,
            "seconds": 1.0, "numerics": "ctx", "instructions": EVAL_CONFIG["instructions"]}


def write_evaluation(folder: Path, lengths: list[int], **config) -> None:
    """An evaluation folder: eval_config.json, the chain log, numerics.json and results.json."""
    folder.mkdir(parents=True, exist_ok=True)
    cfg = {**EVAL_CONFIG, "chains": len(lengths), "policy": str(folder / "policy"), **config}
    (folder / "eval_config.json").write_text(json.dumps(cfg))
    records = [record(i, n) for i, n in enumerate(lengths)]
    (folder / "chains-0-of-1.jsonl").write_text("".join(json.dumps(r) + "\n" for r in records))
    (folder / "numerics.json").write_text(json.dumps({"ctx": CONTEXT}))
    (folder / "results.json").write_text(json.dumps(summarize(records, cfg | {"shard": [0, 1]})))


def write_run(run: Path, row: str, seed: int, steps: int = 15000, max_minutes=None, data: Path | None = None,
              text=(MINILM, MINILM_NAME), sbert=(MPNET, MPNET_NAME), lseg_weights: str = "demo_e200.ckpt") -> None:
    """A finished train-ldm run folder: train_config.json, final/ (config, processor), checkpoints/latest."""
    (run / "final").mkdir(parents=True, exist_ok=True)
    (run / "checkpoints").mkdir(exist_ok=True)
    (run / "checkpoints" / "latest").write_text(f"step_{steps:08d}\n")
    train = {"steps": steps, "max_minutes": max_minutes, "seed": seed, "recipe": "desk-cpu",
             "components": [c for c in ("sbert", "lseg") if c in row or row == "el3dd"]}
    (run / "train_config.json").write_text(json.dumps({"data": str(data) if data else "/nowhere", "train": train}))
    processor = {"text_embedding": text[1], "text_encoder": text[0]}
    if "sbert" in row or row == "el3dd":
        processor.update(sbert_embedding=sbert[1], sbert_encoder=sbert[0])
    (run / "final" / "processor.json").write_text(json.dumps(processor))
    lseg = "lseg" in row or row == "el3dd"
    config = {"backbone": "lseg" if lseg else "patch", "backbone_weights": lseg_weights if lseg else "openai",
              "lseg_size": "full"}
    (run / "final" / "config.json").write_text(json.dumps(config))


def write_row(out: Path, row: str, seed: int, lengths: list[int], **run) -> None:
    write_run(out / f"seed{seed}" / row, row, seed, **run)
    write_evaluation(out / "eval" / f"seed{seed}" / row, lengths)


def write_vae(out: Path, seed: int, steps: int = 4000) -> None:
    vae = out / f"seed{seed}" / "vae"
    (vae / "checkpoints").mkdir(parents=True, exist_ok=True)
    (vae / "checkpoints" / "latest").write_text(f"step_{steps:08d}\n")
    (vae / "train_config.json").write_text(json.dumps({"train": {"steps": steps, "seed": seed}}))


# Three seeds of four rows, 4 chains each.
LENGTHS = {"baseline": {0: [0, 1, 2, 0], 1: [1, 1, 0, 0], 2: [2, 0, 1, 1]},
           "sbert": {0: [1, 1, 2, 1], 1: [0, 2, 1, 0], 2: [2, 1, 1, 1]},
           "ldm": {0: [3, 2, 2, 1], 1: [2, 3, 1, 2], 2: [4, 2, 3, 1]},
           "ldm_sbert": {0: [3, 3, 2, 2], 1: [2, 3, 2, 2], 2: [5, 2, 3, 2]}}


@pytest.fixture()
def three_seeds(tmp_path):
    data = tmp_path / "data"
    data.mkdir()
    (data / "meta.json").write_text(json.dumps({"embeddings": [MINILM_NAME, MPNET_NAME]}))
    for row, by_seed in LENGTHS.items():
        for seed, lengths in by_seed.items():
            write_row(tmp_path, row, seed, lengths, data=data)
    for seed in LENGTHS["baseline"]:
        write_vae(tmp_path, seed)
    return tmp_path


def rows_of(t: dict) -> dict:
    return {r["key"]: r for r in t["rows"]}


def pairs_of(t: dict) -> dict:
    return {(p["with"], p["without"]): p for p in t["pairs"]}


def test_cells_are_means_over_seeds_with_student_t_intervals(table, three_seeds):
    t = table.build(three_seeds)
    row = rows_of(t)["ldm"]
    avg = [sum(LENGTHS["ldm"][s]) / 4 for s in (0, 1, 2)]
    half = 4.303 * stdev(avg) / 3 ** 0.5  # Student's t, 2 degrees of freedom
    assert row["seeds"] == [0, 1, 2] and row["avg_len"]["mean"] == pytest.approx(mean(avg), abs=1e-4)
    assert row["avg_len"]["ci95"] == pytest.approx([mean(avg) - half, mean(avg) + half], abs=1e-4)
    s2 = [sum(x >= 2 for x in LENGTHS["ldm"][s]) / 4 for s in (0, 1, 2)]
    assert row["success_rates"][1]["mean"] == pytest.approx(mean(s2), abs=1e-4)
    assert "Student t" in row["interval"]
    assert rows_of(t)["sbert"]["success_rates"][0]["ci95"][1] == 1.0  # the t interval is cut to 100 %
    md = table.render(t)
    line = next(x for x in md.splitlines() if x.startswith("| LDM |"))
    lo, hi = row["avg_len"]["ci95"]
    assert f"| {mean(avg):.2f} [{lo:.2f}, {hi:.2f}] | 3 | 3.90 |" in line
    assert md.splitlines()[0] == "| model | S-BERT | LSeg | LDM | 1 | 2 | 3 | 4 | 5 | Avg. Len. | seeds | paper Avg. Len. |"
    assert next(x for x in md.splitlines() if x.startswith("| LDM + S-BERT |")).startswith("| LDM + S-BERT | x |  | x |")


def test_lseg_rows_are_not_measured_without_the_checkpoint(table, three_seeds):
    t = table.build(three_seeds)
    rows, pairs = rows_of(t), pairs_of(t)
    for key in ("lseg", "sbert_lseg", "el3dd"):
        assert not rows[key]["measured"] and rows[key]["note"] == "not measured: needs LSeg's demo_e200.ckpt"
    assert pairs[("lseg", "baseline")]["note"] == "not measured: needs LSeg's demo_e200.ckpt"
    md = table.render(t)
    assert "| + LSeg |  | x |  | not measured: needs LSeg's demo_e200.ckpt |  |  |  |  |  | 0 | 3.50 |" in md
    assert "| EL3DD | x | x | x | not measured: needs LSeg's demo_e200.ckpt |" in md
    assert "Not measured here: + LSeg over 3DDA (baseline)" in md


def test_a_row_not_yet_evaluated_and_an_lseg_row_in_training(table, three_seeds):
    import shutil

    shutil.rmtree(three_seeds / "eval" / "seed2" / "ldm_sbert")
    shutil.rmtree(three_seeds / "eval" / "seed0" / "ldm_sbert")
    shutil.rmtree(three_seeds / "eval" / "seed1" / "ldm_sbert")
    write_run(three_seeds / "seed0" / "lseg", "lseg", 0)  # trained with the checkpoint, not evaluated yet
    t = table.build(three_seeds)
    rows, pairs = rows_of(t), pairs_of(t)
    assert rows["ldm_sbert"]["note"] == "not measured yet" and rows["lseg"]["note"] == "not measured yet"
    assert pairs[("ldm_sbert", "ldm")]["note"] == "not measured yet"
    # a row measured at fewer seeds pairs over the seeds both rows have
    shutil.rmtree(three_seeds / "eval" / "seed2" / "sbert")
    t = table.build(three_seeds)
    assert rows_of(t)["sbert"]["seeds"] == [0, 1] and pairs_of(t)[("sbert", "baseline")]["seeds"] == [0, 1]


def test_an_lseg_row_with_a_random_lseg_is_left_out(table, three_seeds):
    write_row(three_seeds, "lseg", 0, [1, 1, 1, 1], lseg_weights="random")
    row = rows_of(table.build(three_seeds))["lseg"]
    assert not row["measured"] and "random LSeg" in row["note"]


def test_mcnemar_counts_and_paired_bootstrap_are_pooled_over_seed_and_chain(table, three_seeds):
    from desk_stats import exact_mcnemar, significant  # ablation_table put benchmarks/ on the path

    p = pairs_of(table.build(three_seeds))[("sbert", "baseline")]
    a, b = LENGTHS["sbert"], LENGTHS["baseline"]
    only_with = sum(x >= 1 > y for s in a for x, y in zip(a[s], b[s]))
    only_without = sum(y >= 1 > x for s in a for x, y in zip(a[s], b[s]))
    both = sum(x >= 1 and y >= 1 for s in a for x, y in zip(a[s], b[s]))
    assert (p["first_only_with"], p["first_only_without"], p["first_both"]) == (only_with, only_without, both) == (4, 1, 6)
    assert p["exact_mcnemar_p"] == significant(exact_mcnemar(4, 1)) == 0.38
    diffs = [x - y for s in a for x, y in zip(a[s], b[s])]
    assert p["pairs"] == 12 and p["avg_len_difference"] == pytest.approx(mean(diffs))
    ci = bootstrap_interval(diffs)  # el3dd's own bootstrap: 10000 resamples, default_rng(0)
    assert p["ci95_paired_bootstrap"] == ci
    assert p["smallest_detectable_difference"] == pytest.approx(2.8016 * (ci[1] - ci[0]) / 3.92, rel=1e-3)
    per_seed = [mean(x - y for x, y in zip(a[s], b[s])) for s in (0, 1, 2)]
    half = 4.303 * stdev(per_seed) / 3 ** 0.5
    assert p["over_seeds"]["ci95"] == pytest.approx([mean(per_seed) - half, mean(per_seed) + half], abs=1e-4)


def test_each_component_pairs_with_the_row_without_it(table, three_seeds):
    pairs = pairs_of(table.build(three_seeds))
    measured = {k for k, p in pairs.items() if p["measured"]}
    assert measured == {("sbert", "baseline"), ("ldm", "baseline"), ("ldm_sbert", "ldm"), ("ldm_sbert", "sbert")}
    assert pairs[("ldm_sbert", "ldm")]["measures"] == "S-BERT on top of LDM"
    assert pairs[("ldm_sbert", "sbert")]["measures"] == "LDM on top of S-BERT"
    assert "paper_ordering" not in pairs[("ldm_sbert", "ldm")]  # the paper has no LDM + S-BERT row


def test_the_papers_orderings_say_whether_they_hold_and_by_how_much(table, three_seeds):
    t = table.build(three_seeds)
    pairs = pairs_of(t)
    ldm = pairs[("ldm", "baseline")]["paper_ordering"]
    assert ldm["paper_difference"] == 0.56 and ldm["ci95"][0] > 0 and ldm["verdict"] == "holds"
    sbert = pairs[("sbert", "baseline")]["paper_ordering"]
    assert sbert["paper_difference"] == 0.03 and sbert["paper_difference_detectable"] is False
    md = table.render(t)
    line = next(x for x in md.splitlines() if x.startswith("- LDM over 3DDA (baseline)"))
    d = pairs[("ldm", "baseline")]["avg_len_difference"]
    assert line.startswith(f"- LDM over 3DDA (baseline): paper +0.56 (3.90 against 3.34); here {d:+.2f} [") and ": holds." in line
    assert "The paper's difference is below the smallest this design detects" in \
        next(x for x in md.splitlines() if x.startswith("- + S-BERT over 3DDA"))
    assert "Smallest avg-len difference this design detects (80 % power, α = 0.05):" in md
    assert "S-BERT gain, +0.03, is below CALVIN's own evaluation noise (about ±0.1" in md


def test_orderings_reversed_and_unresolved(table, tmp_path):
    for seed in (0, 1):
        write_row(tmp_path, "baseline", seed, [3, 3, 3, 3, 2, 3])
        write_row(tmp_path, "ldm", seed, [1, 1, 1, 1, 2, 1])  # below the baseline on every chain
        write_row(tmp_path, "sbert", seed, [3, 4, 2, 3, 2, 3])
    pairs = pairs_of(table.build(tmp_path))
    assert pairs[("ldm", "baseline")]["paper_ordering"]["verdict"] == "reversed"
    assert pairs[("sbert", "baseline")]["paper_ordering"]["verdict"].endswith("not resolved (the interval includes 0)")


def test_one_seed_gives_wilson_and_bootstrap_intervals_over_chains(table, tmp_path):
    lengths = [0, 1, 3, 5, 2, 0, 1, 1]
    write_row(tmp_path, "baseline", 0, lengths)
    write_row(tmp_path, "sbert", 0, [1, 1, 3, 5, 2, 1, 0, 1])
    t = table.build(tmp_path)
    row = rows_of(t)["baseline"]
    assert row["success_rates"][0]["ci95"] == wilson_interval(6, 8)
    assert row["success_rates"][2]["ci95"] == wilson_interval(2, 8)
    assert row["avg_len"] == {"mean": sum(lengths) / 8, "sd": None, "ci95": bootstrap_interval(lengths)}
    assert row["interval"].startswith("1 seed")
    p = pairs_of(t)[("sbert", "baseline")]
    assert "over_seeds" not in p and p["seeds"] == [0]
    md = table.render(t)
    assert next(x for x in md.splitlines() if x.startswith("| 3DDA (baseline) |")).endswith("| 1 seed | 3.34 |")
    assert "| 1 seed |" in next(x for x in md.splitlines() if x.startswith("| S-BERT on the baseline |"))


def test_a_pair_that_never_differs_has_no_detectable_difference(table, tmp_path):
    write_row(tmp_path, "baseline", 0, [1, 2, 0])
    write_row(tmp_path, "sbert", 0, [1, 2, 0])
    t = table.build(tmp_path)
    p = pairs_of(t)[("sbert", "baseline")]
    assert p["avg_len_difference"] == 0 and p["smallest_detectable_difference"] is None
    assert t["smallest_detectable_difference"] is None
    md = table.render(t)
    assert "no spread in the differences" in md and "detects: not known yet" in md
    assert "S-BERT gain, +0.03, is below CALVIN's own evaluation noise" in md


def test_the_output_names_protocol_seeds_budget_encoders_and_hardware(table, three_seeds):
    md = table.render(table.build(three_seeds))
    assert ("Protocol: env desk, CALVIN's first 4 protocol chains (5 subtasks each), 360 env steps per subtask, "
            "--instructions calvin (CALVIN's validation sentences), evaluation seed 0") in md
    assert "Training seeds: 0, 1, 2 (each its own VAE); recipe desk-cpu; 15000 training steps per row, no wall-clock stop." in md
    assert "3DDA (baseline) 15000/15000/15000" in md and "the VAEs 4000/4000/4000" in md
    assert ("Text tokens: S-BERT all-MiniLM-L6-v2 (the packaged copy) (`sbert_all-MiniLM-L6-v2_packaged_`) in every row, "
            "an S-BERT sentence vector in place of CLIP's per-token features (no CLIP text weights can be had offline).") in md
    assert "S-BERT (the S-BERT rows): S-BERT all-mpnet-base-v2 (from its registry wheels)" in md
    assert f"embeddings {MINILM_NAME}, {MPNET_NAME}" in md
    assert "Hardware: evaluations ran on Test CPU (AVX2), 2 threads per worker, torch 2.0; the table was written on " in md


def test_a_clock_budget_and_sbert_with_itself_are_named(table, tmp_path):
    for row in ("baseline", "sbert"):
        write_row(tmp_path, row, 0, [1, 0, 2], steps=1_000_000, max_minutes=60.0, sbert=(MINILM, MINILM_NAME))
    md = table.render(table.build(tmp_path))
    assert "a wall-clock budget of 60.0 minutes per row (at most 1000000 steps)" in md
    assert "the same model as the text tokens, so + S-BERT combines it with itself" in md


def test_another_protocol_is_refused_naming_the_folder(table, three_seeds):
    write_evaluation(three_seeds / "eval" / "seed1" / "ldm", LENGTHS["ldm"][1], step_budget=120)
    with pytest.raises(SystemExit, match=r"seed1/ldm: evaluated with a different step_budget"):
        table.build(three_seeds)


def test_the_script_writes_table_md_and_json(three_seeds):
    res = subprocess.run([sys.executable, str(SCRIPT), str(three_seeds)], capture_output=True, text=True, check=True)
    assert (three_seeds / "table.md").read_text() == res.stdout
    t = json.loads((three_seeds / "table.json").read_text())
    assert t["training_seeds"] == [0, 1, 2] and [r["key"] for r in t["rows"]][:2] == ["baseline", "sbert"]
    assert t["protocol"]["instruction_set"] == "CALVIN's validation sentences" and "cpu" in t["hardware"]["table"]


def test_nothing_measured_fails_clearly(tmp_path):
    res = subprocess.run([sys.executable, str(SCRIPT), str(tmp_path)], capture_output=True, text=True)
    assert res.returncode != 0 and "nothing measured yet" in res.stderr
    assert not (tmp_path / "table.md").exists()
