"""The JSON form: validation with field paths, conversion to SI and back, the summary."""

from __future__ import annotations

import copy
import json
import math
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from numpy.testing import assert_allclose

from twin_server.toolpath import (
    OrientationForm,
    ToolpathDocument,
    ToolpathError,
    load_toolpath,
    parse_toolpath_json,
    summarize,
    toolpath_from_document,
    toolpath_to_document,
    toolpath_to_json,
)
from twin_server.toolpath.schema import validate_document


def line_doc() -> dict[str, Any]:
    """A straight cubic 0 -> 30 mm in X, tool tilting from vertical to 10 deg about X."""
    tilt = math.radians(10.0)
    return {
        "name": "line",
        "degree": 3,
        "knots": [0, 0, 0, 0, 0.5, 1, 1, 1, 1],
        "tip_mm": [[0, 0, 0], [5, 0, 0], [15, 0, 0], [25, 0, 0], [30, 0, 0]],
        "orientation": {
            "form": "vector",
            "points": [[0, 0, -1]] * 3 + [[0, math.sin(tilt), -math.cos(tilt)]] * 2,
        },
        "feed_mm_per_s": 50,
    }


def with_change(path: str, value: Any) -> dict[str, Any]:
    """``line_doc()`` with the value at dotted ``path`` replaced (``"-"`` deletes a key)."""
    doc = copy.deepcopy(line_doc())
    *parents, last = path.split(".")
    node: Any = doc
    for part in parents:
        node = node[int(part)] if isinstance(node, list) else node[part]
    key: Any = int(last) if isinstance(node, list) else last
    if value == "-":
        del node[key]
    else:
        node[key] = value
    return doc


def test_valid_document_converts_to_si() -> None:
    doc = line_doc()
    doc["limits"] = {"tip_acceleration_mm_per_s2": 800.0, "chord_error_mm": 0.002}
    toolpath = parse_toolpath_json(json.dumps(doc))
    assert toolpath.name == "line"
    assert toolpath.path.form is OrientationForm.VECTOR
    assert_allclose(toolpath.path.tip.points[-1], [0.030, 0.0, 0.0], rtol=0, atol=1e-15)
    assert toolpath.path.feed_m_per_s == pytest.approx(0.05, rel=1e-15)
    assert toolpath.limits.tip_acceleration_max_m_per_s2 == pytest.approx(0.8, rel=1e-15)
    assert toolpath.limits.chord_error_max_m == pytest.approx(2e-6, rel=1e-15)
    assert toolpath.limits.tip_jerk_max_m_per_s3 is None
    assert_allclose(toolpath.path.tip.weights, np.ones(5))


def test_document_round_trip_is_exact_to_1e_9() -> None:
    for name in ("circle", "s-curve"):
        toolpath = load_toolpath(name)
        again = parse_toolpath_json(toolpath_to_json(toolpath))
        a = toolpath_to_document(toolpath).model_dump()
        b = toolpath_to_document(again).model_dump()
        assert a.keys() == b.keys()
        for key in ("knots", "tip_mm"):
            assert_allclose(np.asarray(b[key]), np.asarray(a[key]), rtol=1e-12, atol=1e-9)
        assert a["orientation"]["form"] == b["orientation"]["form"]
        assert b["feed_mm_per_s"] == pytest.approx(a["feed_mm_per_s"], rel=1e-12)


@pytest.mark.parametrize(
    ("path", "value", "where", "phrase"),
    [
        ("tip_mm.3", [1, 2], "tip_mm.3.2", "Field required"),
        ("tip_mm.1.0", "5", "tip_mm.1.0", "valid number"),
        ("feed_mm_per_s", 0, "feed_mm_per_s", "greater than or equal to 0.001"),
        ("feed_mm_per_s", "-", "feed_mm_per_s", "Field required"),
        ("feed", 50, "feed", "unknown field"),
        ("degree", 0, "degree", "greater than or equal to 1"),
        ("format_version", 2, "format_version", "Input should be 1"),
        ("orientation.points.4", [0, 0, float("nan")], "orientation.points.4.2", "finite"),
        ("orientation.form", "angles", "orientation", "does not match any of the expected tags"),
        ("orientation.points", [[0, 0, -1]] * 4, "orientation.points", "one per tip control"),
        ("orientation.points.0", [0, 0, 0], "orientation.points.0", "zero vector"),
        ("weights", [1, 1, -2, 1, 1], "weights.2", "greater than 0"),
        ("weights", [1, 1, 1], "weights", "one per control point"),
        ("knots", [0, 0, 0, 0, 0.5, 1, 1, 1], "knots", "#knots = #points + degree + 1"),
        ("knots", [0, 0, 0, 0.1, 0.5, 1, 1, 1, 1], "knots", "clamped"),
        ("knots", [0, 0, 0, 0, 0.7, 0.5, 1, 1, 1], "knots", "non-decreasing"),
        ("tip_mm", [[0, 0, 0], [1, 0, 0]], "tip_mm", "degree 3 needs at least 4"),
    ],
)
def test_invalid_documents_name_the_field(path: str, value: Any, where: str, phrase: str) -> None:
    doc = with_change(path, value)
    with pytest.raises(ToolpathError) as info:
        toolpath_from_document(validate_document(doc))
    assert info.value.where == where, str(info.value)
    assert phrase in str(info.value)
    assert str(info.value).startswith(where)


def test_second_point_distance_is_checked_at_the_control_points() -> None:
    doc = line_doc()
    tips = np.asarray(doc["tip_mm"], dtype=float)
    second = tips + np.array([0.0, 0.0, -20.0])
    second[2, 2] = -25.0
    doc["orientation"] = {
        "form": "second_point",
        "distance_mm": 20.0,
        "points_mm": second.tolist(),
    }
    with pytest.raises(ToolpathError) as info:
        parse_toolpath_json(json.dumps(doc))
    assert info.value.where == "orientation.points_mm.2"
    second[2, 2] = -20.1  # within 1 %
    doc["orientation"]["points_mm"] = second.tolist()
    toolpath = parse_toolpath_json(json.dumps(doc))
    assert toolpath.second_point_distance_m == pytest.approx(0.02)
    assert_allclose(toolpath.path.orientation([0.0])[0], [0.0, 0.0, -1.0], atol=1e-15)


def test_json_syntax_error_has_no_field_but_a_position() -> None:
    with pytest.raises(ToolpathError) as info:
        parse_toolpath_json('{"name": "x",')
    assert info.value.where is None
    assert "Invalid JSON" in str(info.value)
    assert "line 1 column" in str(info.value)


def test_schema_documents_units_and_forms() -> None:
    schema = ToolpathDocument.model_json_schema()
    for key in ("tip_mm", "feed_mm_per_s", "knots", "degree", "orientation"):
        assert key in schema["properties"]
    assert set(schema["required"]) >= {"name", "degree", "knots", "tip_mm", "orientation"}
    assert {"VectorOrientation", "SecondPointOrientation"} <= set(schema["$defs"])


def test_summary_of_the_circle() -> None:
    circle = load_toolpath("circle")
    summary = summarize(circle)
    assert summary.length_m == pytest.approx(2 * math.pi * 0.02, rel=1e-12)
    assert summary.machining_time_s == pytest.approx(summary.length_m / 0.05, rel=1e-15)
    assert_allclose(summary.bounds_min_m, [-0.02, -0.02, 0.0], atol=1e-9)
    assert_allclose(summary.bounds_max_m, [0.02, 0.02, 0.0], atol=1e-9)


def test_the_documented_example_is_valid(repo_root: Path) -> None:
    text = (repo_root / "docs" / "toolpaths.md").read_text(encoding="utf-8")
    example = text.split("```json\n", 1)[1].split("```", 1)[0]
    toolpath = parse_toolpath_json(example)
    assert toolpath.name == "quarter-circle"
    assert summarize(toolpath).length_m == pytest.approx(math.pi / 2 * 0.02, rel=1e-12)
    assert toolpath.limits.tip_acceleration_max_m_per_s2 == pytest.approx(1.0)
    end = toolpath.path.orientation([1.0])[0]
    assert math.degrees(math.acos(-end[2])) == pytest.approx(10.0, abs=0.01)
