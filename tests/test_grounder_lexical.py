"""The lexical-baseline grounder on synthetic top-down RGB-D frames.

Frames are drawn with numpy: flat-topped discs (cans), domes (balls) and rectangles
(boxes) standing on a box floor, each closer to the camera than the floor, seen by a
pinhole camera built from pybullet's own view and projection matrices.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
import pybullet as p
import pytest

import plugins.grounder.lexical as lexical
from orchestrator.registry import PluginRegistry, Plugins
from orchestrator.types import (
    BBox,
    CameraFrame,
    CameraModel,
    Detection,
    Grounding,
    GroundTruth,
)
from plugins.grounder.lexical import PALETTE, LexicalGrounder, parse_instruction

WIDTH, HEIGHT = 640, 480
EYE_HEIGHT = 1.45  # camera above the table, metres
FLOOR_Z = 0.01  # box floor above the table
FLOOR_RGB = (0.55, 0.72, 0.76)
SHADE = 0.9  # faces toward the light show the palette colour times this


def make_camera() -> CameraModel:
    view = p.computeViewMatrix(
        cameraEyePosition=[0.0, 0.0, EYE_HEIGHT],
        cameraTargetPosition=[0.0, 0.0, 0.0],
        cameraUpVector=[0.0, 1.0, 0.0],
    )
    proj = p.computeProjectionMatrixFOV(40.0, WIDTH / HEIGHT, 0.3, 2.0)
    return CameraModel(WIDTH, HEIGHT, tuple(view), tuple(proj), 0.3, 2.0)


@dataclass
class Scene:
    """A floor seen from above; objects are drawn into rgb and depth as they are added."""

    camera: CameraModel = field(default_factory=make_camera)
    rgb: np.ndarray = field(init=False)
    depth: np.ndarray = field(init=False)
    boxes: list[BBox] = field(default_factory=list)

    def __post_init__(self) -> None:
        self.floor_depth = EYE_HEIGHT - FLOOR_Z
        self.rgb = np.empty((HEIGHT, WIDTH, 3), np.uint8)
        self.rgb[:] = np.round(np.array(FLOOR_RGB) * SHADE * 255).astype(np.uint8)
        self.depth = np.full((HEIGHT, WIDTH), self.floor_depth, np.float32)
        self.yy, self.xx = np.mgrid[0:HEIGHT, 0:WIDTH].astype(float)

    def pixels(self, metres: float) -> float:
        """Metres on the floor -> pixels."""
        u0, _ = self.camera.world_to_pixel((0.0, 0.0, FLOOR_Z))
        u1, _ = self.camera.world_to_pixel((metres, 0.0, FLOOR_Z))
        return u1 - u0

    def at(self, box: str, du: float = 0.0, dv: float = 0.0) -> tuple[float, float]:
        """Pixel centre of a box code's quadrant, shifted by (du, dv) metres (+v = image up)."""
        cx = WIDTH * (0.75 if box[1] == "r" else 0.25)
        cy = HEIGHT * (0.75 if box[0] == "b" else 0.25)
        return cx + self.pixels(du), cy - self.pixels(dv)

    def _paint(self, mask: np.ndarray, height_above_floor: np.ndarray | float,
               colour: str | tuple[float, float, float]) -> None:
        rgb = PALETTE[colour] if isinstance(colour, str) else colour
        self.rgb[mask] = np.round(np.array(rgb) * SHADE * 255).astype(np.uint8)
        depth = self.floor_depth - np.broadcast_to(height_above_floor, mask.shape)
        self.depth[mask] = depth[mask]
        ys, xs = np.nonzero(mask)
        self.boxes.append(BBox(float(xs.min()), float(ys.min()),
                               float(xs.max() - xs.min() + 1), float(ys.max() - ys.min() + 1)))

    def can(self, centre: tuple[float, float], colour: str, radius: float = 0.033,
            height: float = 0.12) -> None:
        r = self.pixels(radius)
        mask = (self.xx - centre[0]) ** 2 + (self.yy - centre[1]) ** 2 <= r * r
        self._paint(mask, height, colour)

    def ball(self, centre: tuple[float, float], colour: str, radius: float = 0.04) -> None:
        r_px = self.pixels(radius)
        rr = np.hypot(self.xx - centre[0], self.yy - centre[1]) / r_px * radius
        mask = rr <= radius
        dome = radius + np.sqrt(np.maximum(radius * radius - rr * rr, 0.0))
        self._paint(mask, dome, colour)

    def box(self, centre: tuple[float, float], colour: str, length: float = 0.16,
            width: float = 0.10, height: float = 0.05, angle_deg: float = 0.0,
            band: str | None = None) -> None:
        a = math.radians(angle_deg)
        along = (self.xx - centre[0]) * math.cos(a) + (self.yy - centre[1]) * math.sin(a)
        across = -(self.xx - centre[0]) * math.sin(a) + (self.yy - centre[1]) * math.cos(a)
        mask = (np.abs(along) <= self.pixels(length) / 2) & (
            np.abs(across) <= self.pixels(width) / 2)
        self._paint(mask, height, colour)
        if band is not None:  # a label of the secondary colour across the middle
            stripe = mask & (np.abs(along) <= self.pixels(length) / 8)
            self.rgb[stripe] = np.round(np.array(PALETTE[band]) * SHADE * 255).astype(np.uint8)

    def frame(self, truth: GroundTruth | None = None) -> CameraFrame:
        return CameraFrame(rgb=self.rgb.copy(), depth=self.depth.copy(), camera=self.camera,
                           truth=truth)

    def detections(self) -> list[Detection]:
        return [Detection(box=b, score=1.0) for b in self.boxes]


def ground(scene: Scene, *sentences: str, options: dict | None = None) -> Grounding:
    grounder = LexicalGrounder(options or {})
    return grounder.grounder_ground(sentences=list(sentences), frame=scene.frame(),
                                    detections=scene.detections())


def best(grounding: Grounding) -> int:
    return int(np.argmax(grounding.object_scores))


def best_box(grounding: Grounding) -> str:
    return max(grounding.destination_scores, key=grounding.destination_scores.__getitem__)


# --- target ------------------------------------------------------------------------


def test_the_red_can_is_the_red_disc_not_the_blue_disc_or_the_red_rectangle() -> None:
    scene = Scene()
    scene.box(scene.at("tl"), "red")
    scene.can(scene.at("tr"), "blue")
    scene.can(scene.at("bl"), "red")
    grounding = ground(scene, "the red can")
    assert best(grounding) == 2
    red_box, blue_can, red_can = grounding.object_scores
    assert red_can - max(red_box, blue_can) > 0.3


def test_box_location_picks_the_green_box_in_the_top_right() -> None:
    scene = Scene()
    scene.box(scene.at("tl"), "green")
    scene.box(scene.at("tr", du=-0.08), "green", angle_deg=30)
    scene.box(scene.at("tr", du=0.09), "red")
    scene.box(scene.at("br"), "green")
    grounding = ground(scene, "grab the green box in the top right")
    assert best(grounding) == 1
    # the top right box names where the target is, not where it goes
    assert set(grounding.destination_scores.values()) == {0.0}


def test_shape_alone_tells_a_ball_from_a_can_and_a_box() -> None:
    scene = Scene()
    scene.can(scene.at("tl"), "orange")
    scene.ball(scene.at("tr"), "orange")
    scene.box(scene.at("bl"), "orange", length=0.09, width=0.08)
    assert best(ground(scene, "the ball")) == 1
    assert best(ground(scene, "the cylinder")) == 0
    assert best(ground(scene, "pick up the carton")) == 2


def test_a_misspelt_colour_still_matches() -> None:
    scene = Scene()
    scene.ball(scene.at("tl"), "green")
    scene.ball(scene.at("br"), "yellow")
    assert best(ground(scene, "the yelow ball")) == 1
    assert best(ground(scene, "grab the purpel one")) in (0, 1)  # no purple: still an answer
    assert best(ground(scene, "the greeen ball")) == 0


def test_synonyms_name_the_same_colour() -> None:
    scene = Scene()
    scene.box(scene.at("tl"), "gray")
    scene.box(scene.at("tr"), "purple")
    scene.box(scene.at("bl"), "brown")
    assert best(ground(scene, "the grey box")) == 0
    assert best(ground(scene, "the violet box")) == 1
    assert best(ground(scene, "the tan box")) == 2


def test_two_colour_words_pick_the_object_with_a_band() -> None:
    scene = Scene()
    scene.box(scene.at("tl"), "white")
    scene.box(scene.at("tr"), "white", band="red")
    scene.box(scene.at("bl"), "red")
    assert best(ground(scene, "the white and red box")) == 1


def test_size_words_compare_the_candidates() -> None:
    scene = Scene()
    scene.box(scene.at("tl"), "red", length=0.20, width=0.12, height=0.08)
    scene.box(scene.at("tr"), "red", length=0.06, width=0.05, height=0.05)
    scene.box(scene.at("bl"), "blue", length=0.04, width=0.04, height=0.03)
    assert best(ground(scene, "the small red box")) == 1
    assert best(ground(scene, "the big red box")) == 0


def test_a_landmark_picks_the_ball_next_to_it() -> None:
    scene = Scene()
    scene.ball(scene.at("tl", du=-0.08), "blue")
    scene.box(scene.at("tl", du=0.05), "yellow", length=0.10, width=0.07)
    scene.ball(scene.at("br"), "blue")
    grounding = ground(scene, "take the blue ball next to the yellow box")
    assert best(grounding) == 0
    assert grounding.object_scores[0] > grounding.object_scores[2]


def test_a_negated_clause_counts_against() -> None:
    scene = Scene()
    scene.ball(scene.at("tl"), "blue")
    scene.ball(scene.at("br"), "orange")
    assert best(ground(scene, "the ball, not the blue one")) == 1


def test_position_inside_a_box_and_among_the_candidates() -> None:
    scene = Scene()
    scene.can(scene.at("bl", du=-0.12, dv=0.12), "pink")
    scene.can(scene.at("bl", du=0.10, dv=-0.13), "pink")
    scene.can(scene.at("tr"), "pink")
    assert best(ground(scene, "the pink can on the left in the lower left box")) == 0
    assert best(ground(scene, "the lower one in the bottom left box")) == 1


# --- destination -------------------------------------------------------------------


@pytest.mark.parametrize(
    ("sentence", "code"),
    [
        ("put it in the lower left bin", "bl"),
        ("move the thing in the top left box to the top right one", "tr"),
        ("drop the red can into the upper-left tray", "tl"),
        ("the green cup goes in the box at the bottom on the right", "br"),
        ("place the ball in the left box at the top", "tl"),
        ("grab the can from the top right box and put it in the bottom left box", "bl"),
        ("put the sponge in the far right container", "tr"),
        ("toss it into the botom rigth basket", "br"),
        ("bring the mug over to the right top one please", "tr"),
    ],
)
def test_the_destination_is_the_box_the_object_goes_to(sentence: str, code: str) -> None:
    scene = Scene()
    scene.can(scene.at("tl"), "red")
    grounding = ground(scene, sentence)
    assert grounding.destination_scores[code] == 1.0
    assert sorted(grounding.destination_scores.values()) == [0.0, 0.0, 0.0, 1.0]


def test_a_source_box_is_evidence_about_the_target() -> None:
    scene = Scene()
    scene.can(scene.at("tl"), "red")
    scene.can(scene.at("tr"), "red")
    grounding = ground(scene, "move the thing in the top left box to the top right one")
    assert best(grounding) == 0
    assert best_box(grounding) == "tr"


def test_no_box_named_means_no_destination_preference() -> None:
    scene = Scene()
    scene.can(scene.at("tl"), "red")
    grounding = ground(scene, "the red can")
    assert grounding.destination_scores == {"tl": 0.0, "tr": 0.0, "bl": 0.0, "br": 0.0}


# --- several sentences -------------------------------------------------------------


def test_clarification_sentences_add_up_and_break_a_tie() -> None:
    scene = Scene()
    scene.can(scene.at("tl"), "red")
    scene.can(scene.at("br"), "red")
    scene.box(scene.at("tr"), "blue")
    first = ground(scene, "grab the red can and put it in the top right box")
    assert first.object_scores[0] == pytest.approx(first.object_scores[1], abs=1e-6)
    answer = ground(scene, "the one in the bottom right box")
    both = ground(scene, "grab the red can and put it in the top right box",
                  "the one in the bottom right box")
    assert best(both) == 1
    assert both.object_scores[1] - both.object_scores[0] > 0.5
    assert both.object_scores == pytest.approx(
        [a + b for a, b in zip(first.object_scores, answer.object_scores, strict=True)])
    assert both.destination_scores["tr"] == 1.0


def test_one_sentence_scores_each_detection_in_order_within_minus_one_to_one() -> None:
    scene = Scene()
    scene.can(scene.at("tl"), "red")
    scene.ball(scene.at("tr"), "white")
    scene.box(scene.at("bl"), "black", band="yellow")
    for sentence in ["the red can", "not the white ball but the black and yellow box",
                     "the small thing next to the can in the top left corner", ""]:
        scores = ground(scene, sentence).object_scores
        assert len(scores) == 3
        assert all(-1.0 <= s <= 1.0 for s in scores)
    assert ground(scene, "").object_scores == (0.0, 0.0, 0.0)
    empty = LexicalGrounder({}).grounder_ground(
        sentences=["the red can"], frame=scene.frame(), detections=[])
    assert empty.object_scores == ()


def test_truth_fields_are_never_read() -> None:
    scene = Scene()
    scene.can(scene.at("tl"), "red")
    scene.can(scene.at("br"), "blue")
    wrong = GroundTruth(labels=np.ones((HEIGHT, WIDTH), np.int32), object_ids=("x", "y"))
    liar = [Detection(d.box, d.score, truth_id="y") for d in scene.detections()]
    grounder = LexicalGrounder({})
    honest = grounder.grounder_ground(sentences=["the red can"], frame=scene.frame(),
                                      detections=scene.detections())
    fooled = grounder.grounder_ground(sentences=["the red can"], frame=scene.frame(wrong),
                                      detections=liar)
    assert honest == fooled
    assert best(honest) == 0


# --- words ---------------------------------------------------------------------------


def test_common_words_are_not_corrected_into_attributes() -> None:
    # grab/gray, pick/pink, thing/thin, hold/gold are one letter apart
    terms = parse_instruction("grab the pink thing, hold it and pick the one that's left").target
    attributes = [(t.kind, t.value) for t in terms if t.kind in {"color", "shape", "type"}]
    assert attributes == [("color", ("pink", "only"))]


def test_a_request_with_can_is_not_a_can() -> None:
    terms = parse_instruction("can you grab the red ball").target
    assert ("type", "cylinder") not in [(t.kind, t.value) for t in terms]
    assert ("type", "sphere") in [(t.kind, t.value) for t in terms]


# --- options and registration ------------------------------------------------------


def test_unknown_option_names_the_key_and_the_allowed_ones() -> None:
    with pytest.raises(ValueError) as info:
        LexicalGrounder({"threshold": 0.5})
    message = str(info.value)
    assert "threshold" in message
    for allowed in ("box_pitch_m", "fuzzy_min_length", "comparative_margin"):
        assert allowed in message
    with pytest.raises(ValueError, match="box_pitch_m"):
        LexicalGrounder({"box_pitch_m": "wide"})


def test_plugin_registers_and_answers_through_pluggy() -> None:
    registry = PluginRegistry()
    registry.add_provider(lexical, origin="plugins.grounder.lexical")
    info = registry.get("grounder", "lexical-baseline", "grounder")
    assert info.cls is LexicalGrounder
    plugins = Plugins()
    plugins.install(info, {"fuzzy_min_length": 5}, "grounder")
    scene = Scene()
    scene.ball(scene.at("tl"), "blue")
    scene.ball(scene.at("br"), "red")
    grounding = plugins.grounder.grounder_ground(
        sentences=["put the red ball in the top left box"], frame=scene.frame(),
        detections=scene.detections())
    assert best(grounding) == 1
    assert best_box(grounding) == "tl"
