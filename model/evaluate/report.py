"""The evaluation's outputs: the table printed on stdout and the files written with ``--out``
(``per_image.csv``, ``sparsification.csv``, ``summary.json``; the error maps are written by the loop
as it goes, :mod:`model.evaluate.loop`)."""

from __future__ import annotations

import csv
import json
from collections.abc import Sequence
from dataclasses import asdict
from pathlib import Path
from typing import Any

from model.evaluate.loop import MethodResult

__all__ = ["format_table", "write_outputs"]


def format_table(results: Sequence[MethodResult], title: str) -> str:
    """A plain-text table of pooled metrics, one row per method."""
    header = (
        f"{'method':<28} {'pairs':>5} {'EPE px':>8} {'D1 %':>7} {'bad.5 %':>7} {'bad1 %':>7} "
        f"{'bad2 %':>7} {'bad3 %':>7} {'s/pair':>7}"
    )
    lines = [title, header, "-" * len(header)]
    for r in results:
        m = r.pooled
        lines.append(
            f"{r.method:<28} {len(r.per_image):>5} {m['epe']:>8.3f} {m['d1']:>7.2f} {m['bad0.5']:>7.2f} "
            f"{m['bad1']:>7.2f} "
            f"{m['bad2']:>7.2f} {m['bad3']:>7.2f} {r.seconds_per_pair:>7.2f}"
        )
    lines.append("(pooled over all valid pixels of all pairs; EPE = average error; D1: > 3 px and > 5 %)")
    spars = [r for r in results if r.sparsification is not None]
    if spars:
        lines.append("")
        lines.append("sparsification (EPE px after removing the most uncertain / the largest-error pixels):")
        fr = spars[0].sparsification.fractions if spars[0].sparsification else []
        lines.append(f"{'method':<28} {'curve':<7} " + " ".join(f"{100 * f:>6.0f}%" for f in fr) + "    AUSE")
        for r in spars:
            c = r.sparsification
            assert c is not None
            lines.append(
                f"{r.method:<28} {'model':<7} " + " ".join(f"{v:>7.3f}" for v in c.epe) + f" {c.ause_epe:>7.3f}"
            )
            lines.append(f"{'':<28} {'oracle':<7} " + " ".join(f"{v:>7.3f}" for v in c.oracle_epe))
    return "\n".join(lines)


def write_outputs(results: Sequence[MethodResult], out_dir: Path, meta: dict[str, Any]) -> None:
    """Write ``per_image.csv``, ``sparsification.csv`` and ``summary.json`` (``meta`` first) to ``out_dir``."""
    out_dir.mkdir(parents=True, exist_ok=True)
    rows = [row for r in results for row in r.per_image]
    if rows:
        with open(out_dir / "per_image.csv", "w", newline="") as f:
            writer = csv.DictWriter(f, fieldnames=list(rows[0].keys()))
            writer.writeheader()
            writer.writerows(rows)
    with open(out_dir / "sparsification.csv", "w", newline="") as f:
        spars_writer = csv.writer(f)
        spars_writer.writerow(["method", "removed_fraction", "epe", "bad3", "oracle_epe", "oracle_bad3"])
        for r in results:
            c = r.sparsification
            if c is None:
                continue
            for k, frac in enumerate(c.fractions):
                spars_writer.writerow([r.method, frac, c.epe[k], c.bad3[k], c.oracle_epe[k], c.oracle_bad3[k]])
    summary = {
        **meta,
        "aggregation": "pooled over all valid pixels of all pairs (KITTI devkit style); "
        "mean_of_images weights each pair equally",
        "methods": [
            {
                "method": r.method,
                "pooled": r.pooled,
                "mean_of_images": r.mean_of_images,
                "seconds_per_pair": r.seconds_per_pair,
                "sparsification": asdict(r.sparsification) if r.sparsification else None,
                "pixel_locking": r.pixel_locking,
                **r.notes,
            }
            for r in results
        ],
    }
    (out_dir / "summary.json").write_text(json.dumps(summary, indent=2, allow_nan=True))
