"""Draw the house from the code's imports: a Mermaid graph in docs/ARCHITECTURE.md (``make architecture``).

    python tools/import_graph.py            # rewrite the graph between the markers of docs/ARCHITECTURE.md
    python tools/import_graph.py --check    # exit 1 when the committed graph is not what the code imports

Every module of ``service``, ``model``, ``cfnet_geometry`` and ``cfnet_recordings`` is read by
grimp (what import-linter reads: imports inside functions count too) and folded into its node:
``service``'s and ``model``'s direct children (``service.grpc.edge`` is drawn as ``service.grpc``;
the server's shared pieces, its contract's bottom layer, as one node), and each neutral package
(``cfnet_geometry``, ``cfnet_recordings``) as one. An arrow
``a --> b`` means some module of ``a`` imports one of ``b``. The
nodes sit in the rooms of the contracts in ``pyproject.toml`` (``[tool.importlinter]``), which
``make lint`` checks; this picture only shows them.
"""

from __future__ import annotations

import argparse
import sys
from collections import defaultdict
from collections.abc import Sequence
from pathlib import Path

import grimp

REPO = Path(__file__).resolve().parents[1]
DOC = REPO / "docs" / "ARCHITECTURE.md"
BEGIN = "<!-- import-graph:begin (python tools/import_graph.py writes this block) -->"
END = "<!-- import-graph:end -->"
PACKAGES = ("service", "model", "cfnet_geometry", "cfnet_recordings")
#: The neutral packages: each imports nothing else of ours, and is drawn as one node.
NEUTRAL = ("cfnet_geometry", "cfnet_recordings")
#: The robot's room (client side) and what stands apart from the server's layers.
ROBOT = ("service.client", "service.ros2")
WIRE = ("service.wire",)
#: The server's shared pieces (the bottom layer of its contract), drawn as one node.
SHARED = frozenset(
    f"service.{m}"
    for m in ("batching", "uploads", "validation", "options", "metrics", "gpu_metrics", "settings", "errors", "logs")
)
SHARED_NODE = "service.shared"


def node_of(module: str) -> str:
    """The drawn node of a module: ``service.X`` / ``model.X`` (X a direct child), or the package."""
    parts = module.split(".")
    if parts[0] in NEUTRAL or len(parts) == 1:
        return parts[0]
    node = ".".join(parts[:2])
    return SHARED_NODE if node in SHARED else node


def edges(graph: grimp.ImportGraph) -> dict[str, set[str]]:
    """Node -> the nodes it imports (folded, without self-loops)."""
    out: dict[str, set[str]] = defaultdict(set)
    for module in sorted(graph.modules):
        source = node_of(module)
        out.setdefault(source, set())
        for imported in graph.find_modules_directly_imported_by(module):
            if imported.split(".")[0] in PACKAGES and node_of(imported) != source:
                out[source].add(node_of(imported))
    return out


def _room(node: str) -> str:
    if node.startswith(ROBOT):
        return "robot"
    if node.startswith(WIRE):
        return "wire"
    if node in NEUTRAL:
        return "neutral"
    return node.split(".")[0]


_ROOMS = {
    "robot": "the robot's room: imports itself, the wire and cfnet_recordings",
    "wire": "the wire: the contract both sides share",
    "service": "the server: __main__ -> main -> server -> http | grpc -> engine -> workers -> shared",
    "model": "model: torch; only service.workers.process imports it",
    "neutral": "neutral ground",
}


def _label(node: str) -> str:
    if node == SHARED_NODE:
        return "service: " + " · ".join(sorted(m.split(".")[1] for m in SHARED))
    return node


def _id(node: str) -> str:
    return node.replace(".", "_")


def mermaid(out: dict[str, set[str]]) -> str:
    """The graph as a Mermaid flowchart, nodes grouped by room, in a stable order."""
    lines = ["```mermaid", "flowchart TD"]
    by_room: dict[str, list[str]] = defaultdict(list)
    for node in sorted(out):
        if node in PACKAGES[:2] and not out[node]:
            continue  # a package's own __init__ that imports nothing
        by_room[_room(node)].append(node)
    for room, title in _ROOMS.items():
        if not by_room.get(room):
            continue
        lines.append(f'  subgraph {room}["{title}"]')
        lines.extend(f'    {_id(n)}["{_label(n)}"]' for n in by_room[room])
        lines.append("  end")
    for source in sorted(out):
        lines.extend(f"  {_id(source)} --> {_id(target)}" for target in sorted(out[source]))
    lines.append("```")
    return "\n".join(lines)


def render() -> str:
    sys.path.insert(0, str(REPO))
    graph = grimp.build_graph(*PACKAGES)
    return mermaid(edges(graph))


def _replace_block(text: str, block: str) -> str:
    head, sep, rest = text.partition(BEGIN)
    if not sep or END not in rest:
        raise SystemExit(f"{DOC} has no {BEGIN} ... {END} block")
    return head + BEGIN + "\n" + block + "\n" + END + rest.split(END, 1)[1]


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python tools/import_graph.py", description=__doc__.split("\n")[0])
    parser.add_argument("--check", action="store_true", help="exit 1 when docs/ARCHITECTURE.md's graph is stale")
    args = parser.parse_args(argv)
    text = DOC.read_text(encoding="utf-8")
    wanted = _replace_block(text, render())
    if args.check:
        if wanted != text:
            sys.stderr.write(f"{DOC.relative_to(REPO)}: the import graph is stale: run make architecture\n")
            return 1
        return 0
    DOC.write_text(wanted, encoding="utf-8")
    return 0


if __name__ == "__main__":
    sys.exit(main())
