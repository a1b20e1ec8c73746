"""The Foxglove layout of config/foxglove_layout.json, in the format the Foxglove app
exports and imports (``configById`` + a mosaic ``layout``): the arm in 3D from
``/robot_description`` and ``/tf``; K against K_max; the safety power; command against
nominal for the wrist joint; the diagnostics. Written by ``tools/update_docs.py``; a test
checks the file is what this says, and that every path names a field the stack sends."""

import json
from pathlib import Path

from kecbf_ros.contract import (
    BASE_FRAME,
    COLLISION_BODY,
    DIAGNOSTICS,
    GROUND_TRUTH,
    GROUND_TRUTH_FIELDS,
    HUMAN_POINT,
    NOMINAL_TORQUE,
    PANDA_JOINTS,
    ROBOT_DESCRIPTION,
    STATUS,
    STATUS_FIELDS,
    TORQUE_COMMAND,
)

WRIST = len(PANDA_JOINTS) - 1  # the seventh joint, the one that moves fastest in the tour
COLOURS = {"k": "#1f77b4", "k_max": "#d62728", "truth": "#2ca02c", "nominal": "#9467bd"}


def topic_path(topic: str, field: str) -> str:
    """A Foxglove message path; the stack's relative topic names are quoted."""
    name = topic if topic.startswith("/") else f'"{topic}"'
    return f"{name}.{field}"


def _series(topic: str, field: str, label: str, colour: str) -> dict:
    return {"value": topic_path(topic, field), "label": label, "color": colour,
            "enabled": True, "timestampMethod": "headerStamp" if "effort" in field
            else "receiveTime"}


def _plot(title: str, series: list[dict], y_label: str) -> dict:
    return {"title": title, "paths": series, "showXAxisLabels": True,
            "showYAxisLabels": True, "showLegend": True, "legendDisplay": "floating",
            "isSynced": True, "xAxisVal": "timestamp", "followingViewWidth": 10,
            "yAxisLabel": y_label}


def layout() -> dict:
    status = {name: f"data[{i}]" for i, name in enumerate(STATUS_FIELDS)}
    truth = {name: f"data[{i}]" for i, name in enumerate(GROUND_TRUTH_FIELDS)}
    wrist = f"effort[{WRIST}]"
    panels = {
        "3D!arm": {
            "followMode": "follow-pose", "followTf": BASE_FRAME,
            "cameraState": {"distance": 2.2, "phi": 60, "thetaOffset": 135, "perspective": True,
                            "target": [0, 0, 0.4], "targetOffset": [0, 0, 0],
                            "targetOrientation": [0, 0, 0, 1], "fovy": 45, "near": 0.01,
                            "far": 100},
            "scene": {"meshUpAxis": "z_up", "transforms": {"showLabel": False}},
            # the collision scenario's body and the person's point the filter aims at
            "topics": {COLLISION_BODY: {"visible": True},
                       HUMAN_POINT: {"visible": True, "pointSize": 8}},
            "layers": {
                "grid": {"layerId": "foxglove.Grid", "instanceId": "grid", "visible": True,
                         "frameLocked": True, "label": "Grid", "size": 2, "divisions": 20},
                "arm": {"layerId": "foxglove.Urdf", "instanceId": "arm", "label": "Arm",
                        "visible": True, "sourceType": "topic", "topic": ROBOT_DESCRIPTION,
                        "controlMode": "transforms", "displayMode": "auto",
                        "fallbackColor": "#d0d0d8"},
            },
        },
        "Plot!energy": _plot("Kinetic energy [J]: K against K_max", [
            _series(STATUS, status["kinetic_energy"], "K (filter)", COLOURS["k"]),
            _series(STATUS, status["k_max"], "K_max", COLOURS["k_max"]),
            _series(GROUND_TRUTH, truth["kinetic_energy"], "K (plant)", COLOURS["truth"]),
        ], "J"),
        "Plot!power": _plot("Safety power [W] (never > 0: damping only)", [
            _series(STATUS, status["safety_power"], "safety power", COLOURS["k"]),
        ], "W"),
        "Plot!status": _plot("The gate's status code (docs/nodes.md: 0 inactive, 1 active, "
                             "2 infeasible, 6 saturated, 7 stale state, 8 fault)", [
            _series(STATUS, status["status"], "status", COLOURS["k"]),
        ], "code"),
        "Plot!wrist": _plot(f"{PANDA_JOINTS[WRIST]}: command against nominal [Nm]", [
            _series(TORQUE_COMMAND, wrist, "command", COLOURS["k"]),
            _series(NOMINAL_TORQUE, wrist, "nominal", COLOURS["nominal"]),
        ], "Nm"),
        "DiagnosticSummary!stack": {"topicToRender": DIAGNOSTICS, "minLevel": 0,
                                    "pinnedIds": [], "hardwareIdFilter": "",
                                    "sortByLevel": True},
    }
    mosaic = {
        "direction": "row", "splitPercentage": 50, "first": "3D!arm",
        "second": {"direction": "column", "splitPercentage": 25, "first": "Plot!energy",
                   "second": {"direction": "column", "splitPercentage": 33,
                              "first": {"direction": "row", "splitPercentage": 50,
                                        "first": "Plot!power", "second": "Plot!status"},
                              "second": {"direction": "column", "splitPercentage": 50,
                                         "first": "Plot!wrist",
                                         "second": "DiagnosticSummary!stack"}}},
    }
    return {"configById": panels, "globalVariables": {}, "userNodes": {},
            "playbackConfig": {"speed": 1.0}, "layout": mosaic}


def layout_json() -> str:
    return json.dumps(layout(), indent=2) + "\n"


def layout_path() -> Path:
    from kecbf_ros.paths import config_dir

    return config_dir() / "foxglove_layout.json"
