"""The command line of training: ``python -m model.train [train|export] ...``.

Usage::

    python -m model.train --config configs/synthetic_cpu.yaml [--resume auto|PATH] [key=value ...]
    python -m model.train export --ckpt runs/synthetic_cpu/checkpoint_000500.ckpt \\
        --out weights/cfnet_synthetic.fp16.pt [--dtype fp16|bf16|fp32]

``train`` is the default subcommand, so the first line is ``python -m model.train train --config ...``
(the command line that runs and resumes long trainings, kept as it always was). ``key=value``
overrides any config entry (dotted keys reach nested ones, values are parsed as YAML), e.g.
``max_steps=10 train.length=100 augment.crop=[64,128]``.
"""

from __future__ import annotations

import argparse
import logging
import os
import sys
from collections.abc import Sequence

import torch

from model.checkpoint import export_weights
from model.train.config import load_config
from model.train.trainer import Trainer

__all__ = ["build_parser", "main", "parse_args"]

logger = logging.getLogger(__name__)

SUBCOMMANDS = ("train", "export")
EXPORT_DTYPES = {"fp16": torch.float16, "bf16": torch.bfloat16, "fp32": torch.float32}


def build_parser() -> argparse.ArgumentParser:
    """The parser of both subcommands (``train``, ``export``); see :func:`parse_args` for the default."""
    p = argparse.ArgumentParser(
        prog="python -m model.train",
        description="Train CFNet (see docs/training.md), or export a training checkpoint's weights.",
        epilog="Without a subcommand it trains: 'python -m model.train --config X' is 'python -m model.train train "
        "--config X'.",
    )
    sub = p.add_subparsers(dest="command", required=True, metavar="{train,export}")
    t = sub.add_parser(
        "train", help="train or resume a run (the default)", description="Train CFNet (see docs/training.md)."
    )
    t.add_argument("--config", help="YAML recipe (configs/*.yaml)")
    t.add_argument("--resume", help="'auto' (latest checkpoint of the run) or a checkpoint path")
    t.add_argument("overrides", nargs="*", help="key=value config overrides (dotted keys, YAML values)")
    e = sub.add_parser(
        "export", help="write a checkpoint's weights as a shippable file", description=export_weights.__doc__
    )
    e.add_argument("--ckpt", required=True, help="training checkpoint (checkpoint_XXXXXX.ckpt)")
    e.add_argument("--out", required=True, help="output file, e.g. weights/cfnet_synthetic.fp16.pt")
    e.add_argument("--dtype", choices=list(EXPORT_DTYPES), default="fp16")
    return p


def parse_args(argv: Sequence[str]) -> argparse.Namespace:
    """Parse ``argv``; a command line that names no subcommand is a ``train`` one.

    argparse cannot make a subcommand optional when the default one takes positional arguments
    (``key=value`` overrides would be read as a subcommand's name), so ``train`` is put in front here.
    """
    args = list(argv)
    if not args or args[0] not in (*SUBCOMMANDS, "-h", "--help"):
        args = ["train", *args]
    return build_parser().parse_args(args)


def _setup_logging() -> None:
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(levelname)s %(name)s: %(message)s", stream=sys.stdout)


def _export(a: argparse.Namespace) -> int:
    wid = export_weights(a.ckpt, a.out, EXPORT_DTYPES[a.dtype])
    sys.stdout.write(f"{a.out}: weights id {wid}, {os.path.getsize(a.out) / 1e6:.1f} MB\n")
    return 0


def _train(a: argparse.Namespace) -> int:
    if os.environ.get("OMP_WAIT_POLICY", "").upper() != "PASSIVE":
        # measured on 2 cores with one data worker: 15 s a step with spinning OpenMP threads, 2.2 s without
        logger.warning("OMP_WAIT_POLICY is not PASSIVE: spinning OpenMP threads starve the data workers")
    cfg = load_config(a.config, a.overrides)
    trainer = Trainer(cfg, resume=a.resume)
    logger.info(
        "run %s: %d steps, batch %d, max disparity %d, %s, device %s, %d threads, %d workers -> %s",
        cfg.name,
        trainer.total_steps,
        cfg.batch_size,
        cfg.max_disparity,
        trainer.activation,
        cfg.device,
        cfg.num_threads,
        cfg.num_workers,
        trainer.run_dir,
    )
    trainer.fit()
    return 0


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of ``python -m model.train``."""
    a = parse_args(sys.argv[1:] if argv is None else argv)
    _setup_logging()
    return _export(a) if a.command == "export" else _train(a)
