"""Adaptation on a rendered new camera (issue 24, measure step 1): every setting is chosen here.

    OMP_WAIT_POLICY=PASSIVE nice -n 10 .venv/bin/python bench/adapt_newcamera.py      # run what is missing
    .venv/bin/python bench/adapt_newcamera.py --report                                 # the table

``configs/adapt/newcamera.yaml`` is the domain and the base settings. Each variant below is that
recipe with a few overrides: ``python -m model.adapt``'s own :class:`~model.adapt.Adapter` adapts
the shipped weights on the domain's unlabeled pairs (seed 24100) into ``runs/adapt/newcamera/<variant>/``
(resumable: a stopped variant continues from its checkpoint), then the result is scored with labels
on :data:`SCORING` pairs of the same domain that adaptation never saw (seed 24200), beside the
starting weights and StereoSGBM. A refused variant (worse on its own held-out pairs) is scored
anyway from its last checkpoint, marked as refused, to show whether the label-free check was right.

The rule that picks the settings (written after the first two variants had run, before the third
finished): the lowest labeled EPE among the variants whose bad-1, bad-2 and bad-3 are each no
worse than the start's; none passing, the start stays (no setting is recommended).

The table: EPE, bad-1/2/3 pooled over the scoring pairs' pixels, the EPE's change from the start
with the standard error of the per-pair paired differences, the label-free held-out metrics
before -> after, and CPU seconds per step (this process, the data worker excluded).
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import sys
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

RECIPE = ROOT / "configs" / "adapt" / "newcamera.yaml"
#: the shipped weights' search range (their metadata's), for every CFNet and for SGBM
MAX_DISPARITY = 96
OUT = ROOT / "runs" / "adapt" / "newcamera"
#: labeled pairs of the domain that no variant adapts on: the recipe's source at another seed
SCORING = {"seed": 24200, "length": 16}
#: name → overrides of the recipe, run in this order ("photometric+sgbm" is the recipe as it stands:
#: the variant the rule below chose)
VARIANTS: dict[str, list[str]] = {
    "photometric": ["losses.proxy=0"],
    "photometric+sgbm": ["losses.proxy=0.05"],
    "photometric+sgbm+gate": ["losses.proxy=0.05", "losses.gate_px=2.0"],
}


def _scoring_set() -> Any:
    import yaml

    from model.data.datasets import build_dataset

    source = dict(yaml.safe_load(RECIPE.read_text())["source"])
    return build_dataset({**source, **SCORING})


def _score(weights: Path | None, dataset: Any, max_disparity: int, threads: int) -> dict[str, Any]:
    from model.evaluate.baselines import SGBMMatcher
    from model.evaluate.cli import cfnet_method
    from model.evaluate.suite import score_set

    if weights is None:
        method = SGBMMatcher(max_disparity=max_disparity)
    else:
        method, _ = cfnet_method(str(weights), MAX_DISPARITY, None, "cpu", threads, 0)
    s = score_set(dataset, method)
    return {"metrics": s.metrics, "per_image_epe": s.per_image_epe, "pairs": s.pairs}


def _run_variant(name: str, overrides: list[str], dataset: Any) -> dict[str, Any] | None:
    """Adapt and score one variant; None when a signal stopped it (run the script again to go on)."""
    import torch

    from model.adapt import Adapter, AdaptRefusedError, load_adapt_config
    from model.checkpoint import WeightsMeta, write_weights

    folder = OUT / name
    cfg = load_adapt_config(RECIPE, [*overrides, f"name=newcamera-{name}", f"out_dir={folder}"])
    weights = folder / "weights.fp16.pt"
    adapter = Adapter(cfg, resume="auto")
    refused: list[str] = []
    try:
        if adapter.run(weights) is None:
            return None
    except AdaptRefusedError as e:
        refused = e.reasons
    report = json.loads((folder / "report.json").read_text())
    scored = weights
    if refused:  # score the refused weights anyway, to judge the refusal
        scored = folder / "refused.fp16.pt"
        net = adapter.net
        meta = WeightsMeta(adapter.activation, adapter.cfg.max_disparity, adapter.step, "refused", adapter.parent_id)
        write_weights(scored, net, meta)
    torch.set_num_threads(cfg.num_threads)
    return {
        "variant": name,
        "overrides": overrides,
        "refused": refused,
        "lineage": report["lineage"],
        "cpu_s_per_step": report["cpu_s_per_step"],
        "load_average": os.getloadavg(),
        "labeled": _score(scored, dataset, MAX_DISPARITY, cfg.num_threads),
    }


def _report() -> str:
    base = json.loads((OUT / "baselines.json").read_text())
    start_epe = np.asarray(base["start"]["per_image_epe"])
    lines = [
        f"Labeled scoring pairs: {base['start']['pairs']} of the new camera (seed {SCORING['seed']}), "
        "never adapted on; pooled over pixels.",
        "",
        "| weights | EPE px | Δ EPE vs start (± s.e., paired) | bad-1 % | bad-2 % | bad-3 % | held-out label-free "
        "before → after: photometric, L-R inconsistent %, off SGBM % | CPU s/step |",
        "|---|---|---|---|---|---|---|---|",
    ]

    def row(name: str, r: dict[str, Any], extra: str = "", cpu: str = "") -> str:
        m = r["metrics"]
        d = np.asarray(r["per_image_epe"]) - start_epe
        delta = "—" if name == "start (shipped)" else f"{d.mean():+.3f} ± {d.std(ddof=1) / np.sqrt(len(d)):.3f}"
        return (f"| {name} | {m['epe']:.3f} | {delta} | {m['bad1']:.2f} | {m['bad2']:.2f} | {m['bad3']:.2f} "
                f"| {extra} | {cpu} |")  # fmt: skip

    lines.append(row("start (shipped)", base["start"]))
    lines.append(row("StereoSGBM", base["sgbm"]))
    for name in VARIANTS:
        path = OUT / name / "result.json"
        if not path.is_file():
            continue
        r = json.loads(path.read_text())
        b, a = r["lineage"]["heldout_before"], r["lineage"]["heldout_after"]
        held = (
            f"{b['photometric']:.4f} → {a['photometric']:.4f}, {b['lr_inconsistent']:.1f} → "
            f"{a['lr_inconsistent']:.1f}, {b['sgbm_disagree']:.1f} → {a['sgbm_disagree']:.1f}"
        )
        if r["refused"]:
            held += " (refused)"
        cpu = "" if r["cpu_s_per_step"] is None else f"{r['cpu_s_per_step']:.1f}"
        lines.append(row(f"adapted: {name}", r["labeled"], held, cpu))
    return "\n".join(lines)


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--report", action="store_true", help="print the table of what has finished")
    p.add_argument("--only", help="run only this variant")
    a = p.parse_args()
    if a.report:
        sys.stdout.write(_report() + "\n")
        return 0
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(levelname)s %(name)s: %(message)s", stream=sys.stdout)
    import cv2
    import torch

    cv2.setNumThreads(1)
    torch.set_num_threads(2)
    OUT.mkdir(parents=True, exist_ok=True)
    dataset = _scoring_set()
    base_path = OUT / "baselines.json"
    if not base_path.is_file():
        base = {
            "start": _score(ROOT / "weights" / "cfnet_synthetic.fp16.pt", dataset, MAX_DISPARITY, 2),
            "sgbm": _score(None, dataset, MAX_DISPARITY, 2),
        }
        base_path.write_text(json.dumps(base, indent=1))
    for name, overrides in VARIANTS.items():
        if a.only and name != a.only:
            continue
        path = OUT / name / "result.json"
        if path.is_file():
            continue
        result = _run_variant(name, overrides, dataset)
        if result is None:
            return 4
        path.write_text(json.dumps(result, indent=1))
        logging.info("%s: labeled EPE %.3f px", name, result["labeled"]["metrics"]["epe"])
    sys.stdout.write(_report() + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
