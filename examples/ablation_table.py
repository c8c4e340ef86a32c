"""The paper's ablation table from ``el3dd evaluate`` results: ``python ablation_table.py EVAL_DIR``.

EVAL_DIR holds one evaluation folder per row (baseline, sbert, lseg, sbert_lseg, ldm, el3dd),
each with its results.json. Rows that have not been evaluated are left out.
"""

import json
import sys
from pathlib import Path

ROWS = [("baseline", "3DDA (baseline)", "", "", ""), ("sbert", "+ S-BERT", "x", "", ""), ("lseg", "+ LSeg", "", "x", ""),
        ("sbert_lseg", "+ S-BERT + LSeg", "x", "x", ""), ("ldm", "+ LDM", "", "", "x"), ("el3dd", "EL3DD", "x", "x", "x")]


def main(eval_dir: Path) -> str:
    lines = ["| model | S-BERT | LSeg | LDM | 1 | 2 | 3 | 4 | 5 | Avg. Len. | chains |", "|---|---|---|---|---|---|---|---|---|---|---|"]
    for key, name, s, l, d in ROWS:
        path = eval_dir / key / "results.json"
        if not path.exists():
            continue
        r = json.loads(path.read_text())
        rates = " | ".join(f"{100 * x:.1f}%" for x in r["success_rates"])
        lines.append(f"| {name} | {s} | {l} | {d} | {rates} | {r['avg_len']:.2f} | {r['chains']} |")
    cfg = next((json.loads((eval_dir / k / "results.json").read_text())["config"] for k, *_ in ROWS
                if (eval_dir / k / "results.json").exists()), None)
    if cfg is None:
        raise SystemExit(f"{eval_dir}: no results.json in any row folder")
    lines.append("")
    lines.append(f"env {cfg['env']}, {cfg['step_budget']} env steps per subtask, seed {cfg['seed']}")
    return "\n".join(lines)


if __name__ == "__main__":
    if len(sys.argv) != 2:
        raise SystemExit(__doc__.splitlines()[0])
    print(main(Path(sys.argv[1])))
