"""The command line of adaptation: ``python -m model.adapt``.

Usage::

    python -m model.adapt --weights weights/cfnet_synthetic.fp16.pt --bag /data/fleet7/run1 --bag /data/fleet7/run2 \\
        --out weights/fleet7.fp16.pt [--config configs/adapt/fleet.yaml] [--resume auto] [key=value ...]
    python -m model.adapt --weights weights/cfnet_synthetic.fp16.pt --pairs /data/fleet7/pairs --out ...

``--pairs DIR`` is a folder with ``left/`` and ``right/`` (pairs matched by file name, in name
order); ``--bag PATH`` a rosbag2 recording of the rectified images and their camera_info (repeat
for several; ``--left-topic`` etc. name the topics, as the client's ``--bag`` does). ``--config``
is a YAML recipe of :class:`model.adapt.config.AdaptConfig` (without one, the defaults: the
settings chosen on the rendered new camera, docs/adapt.md); ``key=value`` overrides any entry
(``steps=50 losses.proxy=0.5``). The run's checkpoints and ``report.json`` go to
``runs/adapt/<name>`` (``name`` defaults to the output file's name); ``--resume auto`` goes on from
its latest checkpoint, and SIGTERM or Ctrl-C checkpoint and stop.

Exit status: 0 the weights were written; 2 the input cannot be used (a recording that is
unreadable, corrupt, of mixed sizes or too short; weights that cannot be read; a bad setting),
nothing written; 3 the adapted weights score worse than the start on the held-out pairs, refused
and not written (the reasons are printed and in report.json); 4 stopped by a signal before the
last step, checkpointed (resume to finish).
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import sys
from collections.abc import Sequence
from pathlib import Path

from model.adapt.adapter import Adapter, AdaptRefusedError
from model.adapt.config import load_adapt_config
from model.adapt.sources import RecordingError
from model.checkpoint import CheckpointError

__all__ = ["EXIT_INPUT", "EXIT_REFUSED", "EXIT_STOPPED", "build_parser", "main"]

logger = logging.getLogger(__name__)

EXIT_INPUT = 2
EXIT_REFUSED = 3
EXIT_STOPPED = 4


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="python -m model.adapt",
        description="Adapt CFNet's weights to a fleet's cameras from unlabeled rectified pairs (docs/adapt.md).",
    )
    p.add_argument("--config", help="YAML adaptation recipe (configs/adapt/*.yaml)")
    p.add_argument("--weights", help="the starting weights (overrides the recipe's)")
    inputs = p.add_mutually_exclusive_group()
    inputs.add_argument("--pairs", help="a folder with left/ and right/ of rectified pairs")
    inputs.add_argument(
        "--bag", action="append", help="a rosbag2 recording (its folder, with metadata.yaml); repeat for several"
    )
    p.add_argument("--left-topic", help="with --bag: the left rectified image topic (default /stereo/left/image_rect)")
    p.add_argument("--right-topic", help="with --bag: the right one (default /stereo/right/image_rect)")
    p.add_argument("--left-info-topic", help="with --bag: the left camera_info topic (default: beside the image's)")
    p.add_argument("--right-info-topic", help="with --bag: the right camera_info topic (default: beside the image's)")
    p.add_argument("--out", required=True, help="the adapted weights file to write, e.g. weights/fleet7.fp16.pt")
    p.add_argument("--resume", help="'auto' (the run's latest checkpoint) or a checkpoint path")
    p.add_argument("overrides", nargs="*", help="key=value recipe overrides (dotted keys, YAML values)")
    return p


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of ``python -m model.adapt``; returns the exit status (module docstring)."""
    a = build_parser().parse_args(sys.argv[1:] if argv is None else argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(levelname)s %(name)s: %(message)s", stream=sys.stdout)
    if os.environ.get("OMP_WAIT_POLICY", "").upper() != "PASSIVE":
        logger.warning("OMP_WAIT_POLICY is not PASSIVE: spinning OpenMP threads starve the data workers")
    overrides = list(a.overrides)
    if a.weights:
        overrides.append(f"weights={a.weights}")
    if a.pairs:
        overrides.append(f"source={json.dumps({'type': 'folder', 'root': str(a.pairs)})}")
    if a.bag:
        bag = {"type": "rosbag2", "paths": [str(p) for p in a.bag]}
        for key in ("left_topic", "right_topic", "left_info_topic", "right_info_topic"):
            if getattr(a, key):
                bag[key] = getattr(a, key)
        overrides.append(f"source={json.dumps(bag)}")  # JSON is YAML
    elif any(getattr(a, k) for k in ("left_topic", "right_topic", "left_info_topic", "right_info_topic")):
        build_parser().error("the topic options go with --bag")
    if not any(o.startswith("name=") for o in overrides):
        overrides.insert(0, f"name={Path(a.out).name.split('.')[0]}")
    try:
        cfg = load_adapt_config(a.config, overrides)
        import cv2

        # the main process runs SGBM for the held-out check: no pool beside torch's threads
        cv2.setNumThreads(1)
        adapter = Adapter(cfg, resume=a.resume)
    except (RecordingError, CheckpointError, ValueError, FileNotFoundError) as e:
        sys.stderr.write(f"python -m model.adapt: {e}\nnothing was written\n")
        return EXIT_INPUT
    logger.info(
        "adapting %s (weights id %s, %s, max disparity %d) for %d steps of %d crop(s) %dx%d, %d threads, %d workers",
        cfg.weights, adapter.parent_id, adapter.activation, adapter.cfg.max_disparity, adapter.total_steps,
        cfg.batch_size, cfg.crop[1], cfg.crop[0], cfg.num_threads, cfg.num_workers,
    )  # fmt: skip
    try:
        result = adapter.run(a.out)
    except AdaptRefusedError as e:
        sys.stderr.write("python -m model.adapt: the adapted weights score worse than the start on the held-out "
                         "pairs, so they were not written:\n" + "".join(f"  - {r}\n" for r in e.reasons)
                         + f"report: {e.report}\n")  # fmt: skip
        return EXIT_REFUSED
    except RecordingError as e:  # a pair that could not be read late (a file changed under the run)
        sys.stderr.write(f"python -m model.adapt: {e}\nno weights were written\n")
        return EXIT_INPUT
    if result is None:
        sys.stderr.write(f"python -m model.adapt: stopped at step {adapter.step}; run again with --resume auto\n")
        return EXIT_STOPPED
    before, after = result.lineage.heldout_before, result.lineage.heldout_after
    sys.stdout.write(
        f"{result.out}: weights id {result.weights_id} (parent {result.lineage.parent_weights_id}, "
        f"{result.lineage.steps} steps on {result.lineage.pairs} pairs)\n"
        f"held-out ({int(after['pairs'])} pairs), before -> after: photometric {before['photometric']:.4f} -> "
        f"{after['photometric']:.4f}, left-right inconsistent {before['lr_inconsistent']:.2f} -> "
        f"{after['lr_inconsistent']:.2f} %, off confident SGBM {before['sgbm_disagree']:.2f} -> "
        f"{after['sgbm_disagree']:.2f} %\n"
    )
    return 0
