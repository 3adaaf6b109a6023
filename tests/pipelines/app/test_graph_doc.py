"""docs/asset_graph.md (and the README's picture) are generated from the Definitions and current."""

from pipelines.app.graph_doc import DOC, README, readme_with_graph, render
from pipelines.definitions import defs


def test_asset_graph_doc_is_current():
    assert DOC.read_text() == render(defs), "run `uv run python -m pipelines.app.graph_doc`"


def test_readme_picture_is_current():
    assert README.read_text() == readme_with_graph(README.read_text(), render(defs))


def test_every_asset_and_check_is_drawn():
    text = render(defs)
    graph = defs.resolve_asset_graph()
    for key in graph.get_all_asset_keys():
        assert f'["{key.to_user_string()}' in text
        for c in graph.get(key).check_keys:
            assert f"`{c.name}`" in text
    for job in defs.jobs:
        assert f"`{job.name}`" in text
