"""The shipped Foxglove layout and docs/recording.md describe the topics that exist."""

from __future__ import annotations

import json
from pathlib import Path

from hil.recording.topics import TOPICS

DOCS = Path(__file__).resolve().parents[1] / "docs"


def _panel_ids(node) -> list[str]:
    if isinstance(node, str):
        return [node]
    return _panel_ids(node["first"]) + _panel_ids(node["second"])


def test_foxglove_layout_plots_existing_fields() -> None:
    layout = json.loads((DOCS / "foxglove_layout.json").read_text())
    configs = layout["configById"]
    assert sorted(_panel_ids(layout["layout"])) == sorted(configs)
    plotted = []
    for panel_id, config in configs.items():
        if panel_id.startswith("Plot!"):
            for path in config["paths"]:
                topic, _, field = path["value"].rpartition(".")
                assert topic in TOPICS, path["value"]
                assert field in TOPICS[topic]["properties"], path["value"]
                assert path["timestampMethod"] == "receiveTime"
                if path["enabled"]:
                    plotted.append(path["value"])
        elif panel_id.startswith("RawMessages!"):
            assert config["topicPath"] in TOPICS
    # The paper's Figs. 8-10: RTT above, reference and position, control below.
    for needed in (
        "/link/rtt.rtt_s",
        "/controller/reference.reference_m",
        "/plant/state.position_m",
        "/controller/command.u",
    ):
        assert needed in plotted


def test_recording_md_documents_every_topic_and_field() -> None:
    text = (DOCS / "recording.md").read_text()
    for topic, schema in TOPICS.items():
        assert f"`{topic}`" in text, topic
        for field in schema["properties"]:
            assert f"`{field}`" in text, f"{topic}.{field}"
