"""Round four's levers, one at a time (issue 23): short runs from the same weights on the same
stream, each scored on the held-out suite, in one table.

    OMP_WAIT_POLICY=PASSIVE setsid nohup .venv/bin/python bench/levers.py >> runs/levers/log.txt 2>&1 &
    .venv/bin/python bench/levers.py --report          # the table of what has finished

``configs/levers/round4.yaml`` names the base recipe, the suite and each lever's overrides. For every lever
in order: train ``max_steps`` steps into ``runs/levers/<lever>/`` (``--resume auto``, so a stopped
run continues where it was), then score the final checkpoint on every set of the suite and write
``runs/levers/<lever>/suite.json``. A lever whose ``suite.json`` exists is not run again. The table
gives each set's EPE, bad-1, bad-3 and gross share, the suite score (mean EPE of the sets), its
difference from the control with the standard error of the per-pair paired differences, and the
seconds per step on this machine. Round two's weights, the runs' start, are written from git
history to ``runs/w/r2.fp16.pt`` when missing.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import yaml

ROOT = Path(__file__).resolve().parent.parent
#: the commit before round three's weights replaced round two's (ee5e8f628fc3)
ROUND_TWO = ("20e6898^", "weights/cfnet_synthetic.fp16.pt")


def _ensure_round_two(path: Path) -> None:
    if path.is_file():
        return
    path.parent.mkdir(parents=True, exist_ok=True)
    blob = subprocess.run(
        ["git", "show", f"{ROUND_TWO[0]}:{ROUND_TWO[1]}"], cwd=ROOT, check=True, capture_output=True
    ).stdout
    path.write_bytes(blob)


def _latest_checkpoint(run: Path) -> Path | None:
    found = sorted(run.glob("checkpoint_*.ckpt"))
    return found[-1] if found else None


def _seconds_per_step(run: Path) -> float:
    rates = []
    for line in (run / "metrics.jsonl").read_text().splitlines():
        rec = json.loads(line)
        if "steps_per_s" in rec and rec["steps_per_s"] > 0:
            rates.append(1.0 / rec["steps_per_s"])
    return float(np.median(rates)) if rates else float("nan")


def run_lever(
    name: str, overrides: list[str], cfg: dict, out_root: Path, threads: int, train_threads: int | None
) -> Path:
    run = out_root / name
    result = run / "suite.json"
    if result.is_file():
        return result
    run.mkdir(parents=True, exist_ok=True)
    py = sys.executable
    env = dict(os.environ, OMP_WAIT_POLICY="PASSIVE")
    base = yaml.safe_load((ROOT / cfg["base"]).read_text())
    steps = int(base["max_steps"])
    ck = _latest_checkpoint(run)
    if ck is None or int(ck.stem.split("_")[1]) < steps:
        cmd = [py, "-m", "model.train", "--config", cfg["base"], *overrides, f"name={name}", f"out_dir={run}"]
        if train_threads is not None:  # a machine shared with other work: one thread stalls less at barriers
            cmd.append(f"num_threads={train_threads}")
        subprocess.run([*cmd, "--resume", "auto"], cwd=ROOT, env=env, check=True)
    ck = _latest_checkpoint(run)
    assert ck is not None
    suite_cmd = [py, "-m", "model.evaluate.suite", "--suite", cfg["suite"], "--method", f"{name}={ck}"]
    subprocess.run(
        [*suite_cmd, "--threads", str(threads), "--out", str(run / "suite_out")], cwd=ROOT, env=env, check=True
    )
    doc = json.loads((run / "suite_out" / "suite.json").read_text())
    doc["seconds_per_step"] = _seconds_per_step(run)
    doc["overrides"] = overrides
    doc["checkpoint"] = str(ck)
    result.write_text(json.dumps(doc, indent=1))
    return result


def report(cfg: dict, out_root: Path) -> str:
    docs = {}
    for name in cfg["levers"]:
        path = out_root / name / "suite.json"
        if path.is_file():
            docs[name] = json.loads(path.read_text())
    if not docs:
        return "no lever has finished"
    sets = list(next(iter(docs.values()))["sets"])
    control = docs.get("control")
    head = [
        "lever",
        "s/step",
        *[f"{s} EPE / bad-1 / bad-3 / >20px" for s in sets],
        "suite EPE",
        "Δ vs control (± s.e.)",
    ]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for name, doc in docs.items():
        res = next(iter(doc["results"].values()))
        cells = [name, f"{doc['seconds_per_step']:.1f}"]
        for s in sets:
            m = res[s]["metrics"]
            cells.append(f"{m['epe']:.3f} / {m['bad1']:.1f} / {m['bad3']:.1f} / {res[s]['gross']:.2f}")
        score = float(np.mean([res[s]["metrics"]["epe"] for s in sets]))
        cells.append(f"{score:.3f}")
        if control is not None and name != "control":
            ctrl = next(iter(control["results"].values()))
            # per-pair differences, each set's pairs weighted 1/len(sets)/n as in the suite score
            diffs = np.concatenate(
                [(np.array(res[s]["per_image_epe"]) - np.array(ctrl[s]["per_image_epe"])) / len(sets) for s in sets]
            )
            n_per_set = len(res[sets[0]]["per_image_epe"])
            delta = float(diffs.sum() / n_per_set)
            se = float(np.sqrt(len(diffs)) * diffs.std(ddof=1) / n_per_set)
            cells.append(f"{delta:+.3f} ± {se:.3f}")
        else:
            cells.append("—")
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--levers", type=Path, default=ROOT / "configs/levers/round4.yaml")
    p.add_argument("--out", type=Path, default=ROOT / "runs/levers")
    p.add_argument("--only", help="comma-separated levers to run (default: all, in order)")
    p.add_argument("--threads", type=int, default=2, help="torch threads of the suite's scoring")
    p.add_argument("--train-threads", type=int, default=None, help="override the recipe's num_threads")
    p.add_argument("--report", action="store_true", help="print the table of finished levers and exit")
    a = p.parse_args()
    cfg = yaml.safe_load(a.levers.read_text())
    if not a.report:
        _ensure_round_two(ROOT / "runs/w/r2.fp16.pt")
        names = list(cfg["levers"]) if not a.only else a.only.split(",")
        for name in names:
            t0 = time.time()
            run_lever(name, list(cfg["levers"][name]), cfg, a.out, a.threads, a.train_threads)
            print(f"{time.strftime('%H:%M:%S')} lever {name} done in {time.time() - t0:.0f} s", flush=True)
    print(report(cfg, a.out))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
