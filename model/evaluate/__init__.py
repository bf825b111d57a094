"""Evaluating CFNet checkpoints and classical baselines on any dataset reader.

The loop and its metrics (:mod:`~model.evaluate.loop`), the baselines (:mod:`~model.evaluate.baselines`:
StereoSGBM), the colour maps (:mod:`~model.evaluate.visualize`), the table and files
(:mod:`~model.evaluate.report`) and the command line (:mod:`~model.evaluate.cli`, ``python -m
model.evaluate``; docs/training.md), and the held-out suite (:mod:`~model.evaluate.suite`, ``python -m
model.evaluate.suite``). The names below are the package's public API.
"""

from model.evaluate.baselines import SGBMMatcher, fill_invalid_background
from model.evaluate.cli import main
from model.evaluate.loop import Method, MethodResult, evaluate
from model.evaluate.report import format_table, write_outputs
from model.evaluate.visualize import disparity_colors, error_colors

__all__ = [
    "Method",
    "MethodResult",
    "SGBMMatcher",
    "disparity_colors",
    "error_colors",
    "evaluate",
    "fill_invalid_background",
    "format_table",
    "main",
    "write_outputs",
]
