"""The sim-oracle detector on real pybullet frames: one box per visible object, none for
hidden ones or slivers, and a clear refusal of frames without ground truth."""

from __future__ import annotations

from collections.abc import Iterator

import numpy as np
import pytest

import plugins.detector.sim_oracle as oracle_plugin
from orchestrator.registry import PluginRegistry, Plugins
from orchestrator.types import CameraFrame, GroundTruth, ObjectSpec, Scenario
from plugins.detector.sim_oracle import SimOracleDetector
from plugins.robot.pybullet.backend import PyBulletRobot


def obj(oid: str, box: str, at: tuple[float, float], size: tuple[float, ...],
        shape: str = "box", color: str = "red") -> ObjectSpec:
    return ObjectSpec(id=oid, shape=shape, size=size, scale=1.0, color=(color,), box=box, at=at)


SCENE = Scenario(
    name="oracle",
    seed=3,
    objects=(
        obj("cube", "tl", (0.0, 0.0), (0.04, 0.04, 0.04), color="green"),  # hidden below:
        obj("board", "tl", (0.0, 0.0), (0.22, 0.22, 0.02), color="blue"),  # ... this board
        obj("carton", "tr", (0.2, 0.1), (0.12, 0.1, 0.05)),
        obj("can", "bl", (-0.2, 0.2), (0.03, 0.1), shape="cylinder", color="yellow"),
        obj("ball", "br", (0.1, -0.1), (0.035,), shape="sphere", color="purple"),
        obj("lid", "br", (-0.3, 0.3), (0.08, 0.06, 0.02), color="white"),
    ),
    instructions=(),
)


@pytest.fixture(scope="module")
def frame() -> Iterator[CameraFrame]:
    robot = PyBulletRobot({})
    try:
        robot.robot_load_scenario(scenario=SCENE)
        yield robot.robot_capture()
    finally:
        robot.robot_close()


def test_registers_and_installs_as_a_detector() -> None:
    registry = PluginRegistry()
    registry.add_provider(oracle_plugin, origin="tests")
    plugins = Plugins()
    plugins.install(registry.get("detector", "sim-oracle", "plugins.detector"), {},
                    "plugins.detector")
    assert isinstance(plugins.instances["detector"], SimOracleDetector)


def test_every_visible_object_gets_one_box_holding_all_its_pixels(frame: CameraFrame) -> None:
    detections = SimOracleDetector({}).detector_detect(frame=frame)
    assert frame.truth is not None
    labels = frame.truth.labels
    ids = [d.truth_id for d in detections]
    assert sorted(ids) == sorted({"board", "carton", "can", "ball", "lid"})  # not the cube
    for det in detections:
        assert det.score == 1.0
        ys, xs = np.nonzero(labels == frame.truth.object_ids.index(det.truth_id))
        box = det.box
        assert box.x <= xs.min() and xs.max() < box.x + box.w
        assert box.y <= ys.min() and ys.max() < box.y + box.h
        # tight: the box is the pixels' own bounding box
        assert (box.x, box.y, box.w, box.h) == (
            xs.min(), ys.min(), xs.max() - xs.min() + 1, ys.max() - ys.min() + 1
        )


def test_slivers_of_a_few_pixels_are_skipped(frame: CameraFrame) -> None:
    labels = np.full(frame.rgb.shape[:2], -1, dtype=np.int32)
    labels[100:104, 200:205] = 0  # 20 pixels of object 0
    labels[300:340, 300:350] = 1  # a proper object
    synthetic = CameraFrame(frame.rgb, frame.depth, frame.camera,
                            GroundTruth(labels, ("peeking", "whole")))
    found = SimOracleDetector({}).detector_detect(frame=synthetic)
    assert [d.truth_id for d in found] == ["whole"]
    found = SimOracleDetector({"min_pixels": 10}).detector_detect(frame=synthetic)
    assert [d.truth_id for d in found] == ["peeking", "whole"]


def test_a_frame_without_truth_is_refused_saying_a_simulator_is_needed(
    frame: CameraFrame,
) -> None:
    real = CameraFrame(frame.rgb, frame.depth, frame.camera, truth=None)
    with pytest.raises(ValueError, match="simulator"):
        SimOracleDetector({}).detector_detect(frame=real)


def test_unknown_options_are_refused() -> None:
    with pytest.raises(ValueError, match=r"unknown option 'threshold'.*min_pixels"):
        SimOracleDetector({"threshold": 0.5})
    with pytest.raises(ValueError, match="min_pixels"):
        SimOracleDetector({"min_pixels": 0})
