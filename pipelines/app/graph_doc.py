"""``docs/asset_graph.md`` generated from the Dagster Definitions, so the picture cannot drift from the code.

``uv run python -m pipelines.app.graph_doc`` rewrites the file; ``tests/pipelines/app/test_graph_doc.py``
fails when it is out of date. The graph is drawn as Mermaid (GitHub renders it), one subgraph
per asset group in the order data flows, checks listed under their asset, plus the jobs,
schedules and sensors that start runs.
"""

from __future__ import annotations

import sys
from pathlib import Path

DOC = Path(__file__).resolve().parents[2] / "docs" / "asset_graph.md"
README = DOC.parents[1] / "README.md"
BEGIN, END = (
    "<!-- asset-graph:begin (generated: uv run python -m pipelines.app.graph_doc) -->",
    "<!-- asset-graph:end -->",
)


def _node_id(key: str) -> str:
    return key.replace("/", "__")


def _order(graph, keys: list) -> list:
    """Asset keys in a topological order (parents first), ties by name: a stable drawing."""
    done: list = []
    seen: set = set()

    def visit(k) -> None:
        if k in seen:
            return
        seen.add(k)
        for p in sorted(graph.get(k).parent_keys, key=lambda x: x.to_user_string()):
            if p in graph.get_all_asset_keys():
                visit(p)
        done.append(k)

    for k in sorted(keys, key=lambda x: x.to_user_string()):
        visit(k)
    return done


def render(defs) -> str:
    """The Markdown page: the Mermaid graph and a table of assets with their checks and partitions."""
    graph = defs.resolve_asset_graph()
    keys = _order(graph, list(graph.get_all_asset_keys()))
    groups: dict[str, list] = {}
    for k in keys:
        groups.setdefault(graph.get(k).group_name or "default", []).append(k)
    lines = [
        "# The asset graph",
        "",
        "Generated from `pipelines.definitions.defs` by `uv run python -m pipelines.app.graph_doc`; do not edit",
        "by hand (`tests/pipelines/app/test_graph_doc.py` fails when it is out of date).",
        "",
        "```mermaid",
        "flowchart LR",
    ]
    for group, members in groups.items():
        lines.append(f"  subgraph {group}")
        for k in members:
            node = graph.get(k)
            label = k.to_user_string() + (" ⧉" if node.partitions_def is not None else "")
            lines.append(f'    {_node_id(k.to_user_string())}["{label}"]')
        lines.append("  end")
    for k in keys:
        for p in sorted(graph.get(k).parent_keys, key=lambda x: x.to_user_string()):
            lines.append(f"  {_node_id(p.to_user_string())} --> {_node_id(k.to_user_string())}")
    lines += ["```", "", "⧉ partitioned.", "", "| group | asset | partitions | checks (blocking ones marked *) |"]
    lines.append("|---|---|---|---|")
    specs = {c.key: c for c in _check_specs(defs)}
    for group, members in groups.items():
        for k in members:
            node = graph.get(k)
            parts = (
                type(node.partitions_def).__name__.replace("PartitionsDefinition", "") if node.partitions_def else ""
            )
            checks = ", ".join(
                f"`{c.name}`{'*' if specs.get(c) is not None and specs[c].blocking else ''}"
                for c in sorted(node.check_keys, key=lambda c: c.name)
            )
            lines.append(f"| {group} | `{k.to_user_string()}` | {parts} | {checks} |")
    lines += ["", "| starts runs | kind | what |", "|---|---|---|"]
    for job in sorted(defs.jobs or [], key=lambda j: j.name):
        lines.append(f"| `{job.name}` | job | {(job.description or '').strip()} |")
    for s in sorted(defs.schedules or [], key=lambda s: s.name):
        lines.append(f"| `{s.name}` | schedule `{s.cron_schedule}` | runs `{s.job_name}` |")
    for s in sorted(defs.sensors or [], key=lambda s: s.name):
        lines.append(f"| `{s.name}` | sensor | {(s.description or '').strip()} |")
    return "\n".join(lines) + "\n"


def readme_with_graph(readme: str, page: str) -> str:
    """The README with the Mermaid block of ``page`` between its asset-graph markers."""
    start, stop = page.index("```mermaid"), page.index("```\n", page.index("```mermaid") + 3) + 4
    if BEGIN not in readme or END not in readme:
        raise ValueError(f"{README.name}: the asset-graph markers are missing")
    head, rest = readme.split(BEGIN, 1)
    _, tail = rest.split(END, 1)
    return f"{head}{BEGIN}\n{page[start:stop]}{END}{tail}"


def _check_specs(defs) -> list:
    out = []
    for a in list(defs.assets or []) + list(defs.asset_checks or []):
        out.extend(getattr(a, "check_specs", []) or [])
    return out


def main(argv: list[str] | None = None) -> int:
    from pipelines.definitions import defs

    text = render(defs)
    readme = readme_with_graph(README.read_text(), text)
    if argv and argv[0] == "--check":
        stale = [p.name for p, t in ((DOC, text), (README, readme)) if not p.is_file() or p.read_text() != t]
        if stale:
            print(f"{', '.join(stale)} out of date: run `uv run python -m pipelines.app.graph_doc`", file=sys.stderr)
            return 1
        return 0
    DOC.write_text(text)
    README.write_text(readme)
    print(f"wrote {DOC} and the picture in {README}")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
