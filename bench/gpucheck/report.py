"""The GPU check's results files: ``gpu_check.json`` (every number) and its Markdown report ``gpu_check.md``."""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any

from gpucheck.sections import SECTIONS

__all__ = ["render", "write_results"]


def _ms(stats: dict[str, Any] | None, key: str = "median_ms") -> str:
    return "" if not stats else f"{stats[key]:.2f}"


def _num(value: float | None, fmt: str) -> str:
    return "" if value is None else format(value, fmt)


def render(results: dict[str, Any]) -> str:
    """The Markdown report of a results dict (what ``gpu_check.md`` holds)."""
    s = results.get("sections", {})
    env = s.get("env", {}).get("info", {})
    lines = [f"# GPU check (issue 12), {results.get('started_utc', '?')} UTC, device {results.get('device')}", ""]
    if env:
        gpu = env.get("gpu") or "no GPU"
        lines += [f"{gpu}; {env.get('nvidia_smi', '')}; CPU {env.get('cpu')} ({env.get('cpu_count')} cores); "
                  f"torch {env.get('torch')}, CUDA {env.get('cuda_runtime')}, cuDNN {env.get('cudnn')}; "
                  f"NVML: {env.get('nvml')}", ""]  # fmt: skip
    cfg = results.get("config", {})
    lines += [f"Random weights (seed 0), max disparity {cfg.get('max_disparity')}, {cfg.get('activation')}; "
              f"textured random pair; times in ms.", ""]  # fmt: skip
    lines += ["| section | status | seconds | note |", "|---|---|---|---|"]
    for name in SECTIONS:
        e = s.get(name)
        if e is not None:
            lines.append(f"| {name} | {e.get('status')} | {e.get('seconds', '')} | {e.get('reason', '')} |")
    lines.append(f"\ntotal {results.get('total_s', '?')} s\n")

    t = s.get("tests", {})
    if t.get("counts") is not None:
        lines += ["## GPU tests (`pytest -m gpu`)", "", f"{t.get('summary', '')} — {t.get('counts')}", ""]
        bad = [c for c in t.get("cases", []) if c["outcome"] in ("failed", "error")]
        lines += [f"- FAILED {c['test']}: {c['detail'][:300]}" for c in bad]
        skipped = sorted({c["detail"][:120] for c in t.get("cases", []) if c["outcome"] == "skipped"})
        lines += [f"- skipped: {r}" for r in skipped[:5]] + [""]

    f = s.get("forward", {}).get("rows", [])
    if f:
        lines += ["## Forward, batch 1", "",
                  "| size | variant | mode | forward median / p99 (device) | predict_batch median / p99 (host to host) "
                  "| peak GiB | capture s | graph = eager bits | vs fp32: mean abs px / share > 1 px |",
                  "|---|---|---|---|---|---|---|---|---|"]  # fmt: skip
        for r in f:
            if r.get("status") != "ok":
                lines.append(f"| {r.get('size', '')} | {r.get('variant')} | {r.get('mode', '')} | {r.get('status')}: "
                             f"{r.get('reason', '')} | | | | | |")  # fmt: skip
                continue
            vs = r.get("vs_fp32") or {}
            agreement = f"{_num(vs.get('mean_abs_px'), '.4f')} / {_num(100 * vs['over_1px'], '.2f')} %" if vs else ""
            lines.append(
                f"| {r['size']} | {r['variant']} | {r['mode']} | {_ms(r['forward'])} / {_ms(r['forward'], 'p99_ms')} | "
                f"{_ms(r['predict_batch'])} / {_ms(r['predict_batch'], 'p99_ms')} | {_num(r.get('peak_gib'), '.2f')} | "
                f"{_num(r.get('capture_s'), '.2f')} | {r.get('graph_bits_equal_eager', '')} | {agreement} |"
            )
        lines.append("")

    acc = s.get("accuracy", {})
    if acc.get("rows"):
        lines += [
            f"## Accuracy: {acc.get('weights')} on the {acc.get('pair')} pair",
            "",
            "| variant | EPE px | bad 3 % | mean abs vs fp32 px | share > 1 px vs fp32 |",
            "|---|---|---|---|---|",
        ]
        for r in acc["rows"]:
            if r.get("status") != "ok":
                lines.append(f"| {r.get('variant')} | {r.get('status')}: {r.get('reason', '')} | | | |")
                continue
            share = r.get("over_1px_vs_fp32")
            share_text = "" if share is None else f"{100 * share:.2f} %"
            lines.append(f"| {r['variant']} | {r['epe']:.3f} | {r['bad3']:.2f} | "
                         f"{_num(r.get('mean_abs_vs_fp32'), '.4f')} | {share_text} |")  # fmt: skip
        lines.append("")

    tp = s.get("throughput", {}).get("rows", [])
    if tp:
        lines += ["## Throughput", "",
                  "| size | precision | mode | batch | pairs/s one at a time | pairs/s two in flight "
                  "| pairs/s device only | forward median ms | peak GiB |",
                  "|---|---|---|---|---|---|---|---|---|"]  # fmt: skip
        for r in tp:
            if r.get("status") != "ok":
                lines.append(f"| {r.get('size', '')} | {r.get('precision')} | {r.get('mode')} | {r.get('batch', '')} | "
                             f"{r.get('status')}: {r.get('reason', '')} | | | | |")  # fmt: skip
                continue
            peak = _num(r.get("peak_gib"), ".2f")
            lines.append(f"| {r['size']} | {r['precision']} | {r['mode']} | {r['batch']} | "
                         f"{r['pairs_per_s_one_at_a_time']:.1f} | {r['pairs_per_s_two_in_flight']:.1f} | "
                         f"{r['pairs_per_s_device']:.1f} | {_ms(r['forward'])} | {peak} |")  # fmt: skip
        lines.append("")

    sv = s.get("service", {})
    if sv.get("rows"):
        lines += ["## Service (bench/bench_service.py)", "", f"`{sv.get('command', '')}`", "",
                  "| measure | value | note |", "|---|---|---|"]  # fmt: skip
        lines += [f"| {a} | {b} | {c} |" for a, b, c in sv["rows"]] + [""]
    elif sv:
        lines += ["## Service", "", f"{sv.get('status')}: {sv.get('reason', '')} {sv.get('error', '')}", ""]

    cp = s.get("compile", {}).get("rows", [])
    if cp:
        lines += ["## torch.compile", "",
                  "| mode | size | precision | compile s | compiled median / p99 | eager median "
                  "(same process) | speed-up | status |", "|---|---|---|---|---|---|---|---|"]  # fmt: skip
        for r in cp:
            lines.append(f"| {r.get('mode')} | {r.get('size', '')} | {r.get('precision', '')} | "
                         f"{_num(r.get('compile_s'), '.1f')} | {_ms(r.get('compiled'))} / "
                         f"{_ms(r.get('compiled'), 'p99_ms')} | {_ms(r.get('eager'))} | "
                         f"{_num(r.get('speedup'), '.2f')}× | {r.get('status')} {r.get('reason', '')} |")  # fmt: skip
        lines.append("")

    trt = s.get("tensorrt", {})
    if trt:
        lines += ["## TensorRT (bench/gpu_trt.sh, issue 14)", "",
                  f"{trt.get('status')}: {trt.get('reason', '')}", ""]  # fmt: skip
        if trt.get("results"):
            lines += ["```json", json.dumps(trt["results"], indent=1)[:4000], "```", ""]
        elif trt.get("output_tail"):
            lines += ["```", trt["output_tail"][-2500:], "```", ""]

    lines += _goals(results)
    return "\n".join(lines) + "\n"


def _goals(results: dict[str, Any]) -> list[str]:
    """The GPU goals on an H100 (docs/gpu.md), read off the results (CUDA runs only)."""
    if not str(results.get("device", "")).startswith("cuda"):
        return ["## Goals", "", "(a CPU dry run: the goals are about an H100)", ""]
    s = results.get("sections", {})
    out = ["## Goals (issue 12, on an H100)", ""]
    fwd = [r for r in s.get("forward", {}).get("rows", []) if r.get("status") == "ok" and r.get("size") == "384x1248"
           and r.get("variant") == "bf16"]  # fmt: skip
    if fwd:
        best = min(fwd, key=lambda r: r["forward"]["median_ms"])
        ms = best["forward"]["median_ms"]
        verdict = "met" if ms <= 15 else "not met"
        out.append(f"- 384×1248 bf16 forward ≤ 15 ms: {ms:.2f} ms ({best['mode']}) — {verdict}")
    tp = [r for r in s.get("throughput", {}).get("rows", [])
          if r.get("status") == "ok" and r.get("precision") == "bf16"]  # fmt: skip
    if tp:
        best = max(tp, key=lambda r: r["pairs_per_s_two_in_flight"])
        fps = best["pairs_per_s_two_in_flight"]
        verdict = "met" if fps >= 100 else "not met"
        out.append(f"- ≥ 100 frames/s batched (bf16, 384×1248): {fps:.1f} pairs/s (batch {best['batch']}, "
                   f"{best['mode']}, two in flight) — {verdict}")  # fmt: skip
    svc = s.get("service", {})
    if svc.get("service") and svc.get("predictor"):
        p50, fwd_s = svc["service"]["c1_p50_s"], svc["predictor"]["forward_s"]
        over = 100 * (p50 / fwd_s - 1)
        verdict = "met" if over <= 5 else "not met"
        out.append(f"- service p50 at concurrency 1 within 5 % of the forward: HTTP p50 {1e3 * p50:.2f} ms vs "
                   f"predict_batch {1e3 * fwd_s:.2f} ms (+{over:.1f} %) — {verdict}")  # fmt: skip
    return [*out, ""]


def write_results(results: dict[str, Any], out_dir: Path) -> None:
    """Write ``gpu_check.json`` (every number) and ``gpu_check.md`` (:func:`render`) atomically into ``out_dir``."""
    files = (("gpu_check.json", json.dumps(results, indent=1, default=str)), ("gpu_check.md", render(results)))
    for name, text in files:
        tmp = out_dir / f".{name}.tmp"
        tmp.write_text(text)
        os.replace(tmp, out_dir / name)
