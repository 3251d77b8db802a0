"""The ssd-objectness detector: it learns from generated scenes (RGB, or RGB + a height
map from the depth), checkpoints resume where they stopped, the plugin returns scored
pixel boxes, NMS drops duplicates, AP50 is the VOC figure, and bad options, a missing
checkpoint or missing depth are refused clearly."""

from __future__ import annotations

import json
import shutil
from collections.abc import Iterator
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch

import plugins.detector.ssd as ssd_plugin
from orchestrator import cli
from orchestrator.checkpoints import read_checkpoint
from orchestrator.errors import PluginError
from orchestrator.registry import PluginRegistry, Plugins
from orchestrator.types import CameraFrame, CameraModel, Detection
from plugins.detector.ssd import SSDObjectnessDetector
from plugins.detector.ssd import train as train_module
from plugins.detector.ssd.detect import (
    CHECKPOINT_FORMAT,
    LoadedDetector,
    depth_tensor,
    image_tensor,
    network_input,
    predict,
)
from plugins.detector.ssd.metrics import average_precision
from plugins.detector.ssd.model import (
    DetectorConfig,
    SSDObjectness,
    anchors,
    beneath_spare,
    box_iou,
    cxcywh_to_xyxy,
    decode,
    demoting_nms,
    nms,
)
from plugins.detector.ssd.train import (
    TrainingError,
    TrainOptions,
    augment,
    batch_targets,
    box_quality,
    detection_loss,
    load_scenes,
    match_anchors,
    train,
)

SMALL = 128  # network input side for the tests: fast, and the anchors still fit


@pytest.fixture(scope="module")
def data_root(generated_scenes: Path) -> Path:
    return generated_scenes


@pytest.fixture(scope="module")
def trained(data_root: Path, tmp_path_factory: pytest.TempPathFactory) -> Iterator[Path]:
    """A one-epoch checkpoint with the default input: RGB + depth."""
    out = tmp_path_factory.mktemp("model") / "detector.pt"
    train(TrainOptions(data=str(data_root), out=str(out), epochs=1, batch_size=3,
                       image_size=SMALL, progress=False), log=lambda _: None)
    yield out


def test_loss_falls_when_overfitting_a_fixed_batch(data_root: Path) -> None:
    scenes = load_scenes(data_root / "train", SMALL)
    assert all(len(b) > 5 for b in scenes.boxes)  # every scene has objects to find
    config = DetectorConfig(image_size=SMALL)
    torch.manual_seed(0)
    model = SSDObjectness(config)
    optimizer = torch.optim.AdamW(model.parameters(), lr=3e-3)
    anchor_cxcywh = anchors(config)
    images = scenes.images[:2].float() / 255.0
    labels, targets = batch_targets(scenes.boxes[:2], anchor_cxcywh, cxcywh_to_xyxy(anchor_cxcywh))
    losses = []
    for _ in range(40):
        offsets, logits = model(images)
        loss, _, _ = detection_loss(offsets, logits, labels, targets)
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
        losses.append(float(loss.detach()))
    assert losses[-1] < 0.5 * losses[0], losses


def test_iou_targets_rank_the_better_placed_of_two_boxes_first() -> None:
    """Trained with IoU targets, of two foreground anchors on one object the one whose
    box fits it better scores higher; trained with 1 as the target, both saturate."""
    config = DetectorConfig(image_size=SMALL)
    anchor_cxcywh = anchors(config)
    # a square object just where a square anchor sits: its 2:1 and 1:2 siblings match too
    square = torch.nonzero((anchor_cxcywh[:, 2] == anchor_cxcywh[:, 3])
                           & (anchor_cxcywh[:, 2] > 0.1)).ravel()[5]
    truth = cxcywh_to_xyxy(anchor_cxcywh[square])[None]
    labels, targets = match_anchors(cxcywh_to_xyxy(anchor_cxcywh), anchor_cxcywh, truth)
    good, bad = torch.nonzero(labels == 1).ravel()[:2]
    offsets = targets.clone()
    offsets[bad, 0] += 2.5  # its box slides sideways off the object
    quality = box_quality(offsets[None], targets[None], anchor_cxcywh)[0]
    assert quality[good] == pytest.approx(1.0, abs=1e-5)
    slid = cxcywh_to_xyxy(decode(offsets[bad], anchor_cxcywh[bad]))
    assert float(quality[bad]) == pytest.approx(float(box_iou(slid[None], truth)[0, 0]),
                                                abs=1e-5)
    assert 0.3 < quality[bad] < 0.7
    # only foreground anchors take the soft target: with every IoU 1 the loss is the hard
    # one, and whatever the other anchors' values, they change nothing
    logits = torch.randn(1, len(labels), 2, generator=torch.Generator().manual_seed(0))
    hard, _, _ = detection_loss(offsets[None], logits, labels[None], targets[None])
    ones = torch.where(labels == 1, 1.0, torch.rand(len(labels)))[None]
    soft, _, _ = detection_loss(offsets[None], logits, labels[None], targets[None], ones)
    assert float(soft) == pytest.approx(float(hard), rel=1e-5)
    scores = {}
    for soft in (True, False):
        logits = torch.zeros(1, len(labels), 2, requires_grad=True)
        optimizer = torch.optim.Adam([logits], lr=0.1)
        for _ in range(200):
            loss, _, _ = detection_loss(offsets[None], logits, labels[None], targets[None],
                                        quality[None] if soft else None)
            optimizer.zero_grad()
            loss.backward()
            optimizer.step()
        object_score = torch.softmax(logits.detach()[0], -1)[:, 1]
        scores[soft] = (float(object_score[good]), float(object_score[bad]))
    assert scores[True][0] > 0.95 and scores[True][0] - scores[True][1] > 0.2
    assert 0.3 < scores[True][1] < 0.7  # near its box's IoU
    assert min(scores[False]) > 0.95


def test_every_box_gets_a_foreground_anchor_even_a_tiny_one() -> None:
    config = DetectorConfig(image_size=SMALL)
    anchor_cxcywh = anchors(config)
    boxes = torch.tensor([[0.10, 0.10, 0.115, 0.12], [0.4, 0.4, 0.7, 0.6]])
    labels, targets = match_anchors(cxcywh_to_xyxy(anchor_cxcywh), anchor_cxcywh, boxes)
    assert (labels == 1).sum() >= 2
    assert torch.isfinite(targets).all()


def test_augmentation_moves_boxes_with_the_pixels() -> None:
    image = torch.zeros(1, 3, 64, 64)
    image[0, :, 8:20, 30:60] = 1.0  # a bright bar: x 30..60, y 8..20
    box = [torch.tensor([[30 / 64, 8 / 64, 60 / 64, 20 / 64]])]
    generator = torch.Generator().manual_seed(3)
    seen = set()
    for _ in range(12):
        out, boxes = augment(image, box, generator)
        x0, y0, x1, y1 = (boxes[0][0] * 64).round().int().tolist()
        seen.add((x0, y0, x1, y1))
        inside = out[0, :, y0:y1, x0:x1].mean()
        mask = torch.ones(64, 64, dtype=torch.bool)
        mask[y0:y1, x0:x1] = False
        assert inside > out[0][:, mask].mean() + 0.3
    assert len(seen) >= 4  # flips and quarter turns did happen


def test_augmentation_moves_the_height_channel_but_never_recolours_it() -> None:
    image = torch.full((1, 4, 64, 64), 0.5)
    image[0, 3] = 0.0
    image[0, 3, 8:20, 30:60] = 1.0  # a raised bar where the box is
    box = [torch.tensor([[30 / 64, 8 / 64, 60 / 64, 20 / 64]])]
    generator = torch.Generator().manual_seed(3)
    recoloured = False
    for _ in range(12):
        out, boxes = augment(image, box, generator)
        assert out.shape == (1, 4, 64, 64)
        x0, y0, x1, y1 = (boxes[0][0] * 64).round().int().tolist()
        expected = torch.zeros(64, 64)
        expected[y0:y1, x0:x1] = 1.0
        # only the small height noise: no brightness, contrast or lighting change
        assert (out[0, 3] - expected).abs().max() < 0.06
        assert 0.003 < (out[0, 3] - expected).std() < 0.02
        recoloured |= bool((out[0, :3] - 0.5).abs().max() > 0.05)
    assert recoloured  # while the RGB channels were jittered


def test_height_map_does_not_depend_on_the_camera_distance() -> None:
    def scene(floor: float) -> np.ndarray:
        depth = np.full((96, 96), floor, np.float32)
        depth[10:40, 10:40] = floor - 0.15  # an object 15 cm tall
        depth[60:70, 60:70] = floor - 1.0   # something far above everything: clipped
        depth[80:90, 0:10] = floor + 0.5    # a hole: clipped below
        depth[0, 95] = np.nan               # no reading
        return depth

    near, far = depth_tensor(scene(1.44), 48), depth_tensor(scene(2.3), 48)
    assert near.shape == (1, 48, 48) and near.dtype == torch.float16
    assert torch.allclose(near.float(), far.float(), atol=2e-3)
    height = near[0].float()
    assert height[10, 10] == pytest.approx(1.0, abs=2e-3)
    assert height[45, 45] == 0.0  # the floor
    assert height[32, 32] == 2.0 and height[42, 2] == -1.0
    assert torch.isfinite(height).all()
    bad = np.full((8, 8), np.inf, np.float32)
    assert (depth_tensor(bad, 8) == 0).all()
    with pytest.raises(ValueError, match=r"\(H, W\) depth map"):
        depth_tensor(np.zeros((8, 8, 1), np.float32), 8)


def test_training_with_depth_names_a_missing_depth_file(data_root: Path,
                                                        tmp_path: Path) -> None:
    record = next((data_root / "train").glob("train-*.json"))
    shutil.copy(record, tmp_path)
    shutil.copy(record.with_suffix(".png"), tmp_path)
    assert len(load_scenes(tmp_path, SMALL).names) == 1  # RGB only: no depth needed
    with pytest.raises(TrainingError, match=rf"{record.stem}\.depth\.npz: missing depth map"):
        load_scenes(tmp_path, SMALL, depth=True)
    scenes = load_scenes(data_root / "train", SMALL, depth=True)
    assert scenes.heights is not None and scenes.heights.shape == (6, 1, SMALL, SMALL)
    assert scenes.inputs(slice(0, 2)).shape == (2, 4, SMALL, SMALL)


def test_training_checkpoints_and_resume_continues_the_epoch_count(
        data_root: Path, trained: Path, tmp_path: Path) -> None:
    first = torch.load(trained, weights_only=False)
    assert first["config"]["in_channels"] == 4 and first["options"]["depth"] is True
    assert first["epoch"] == 1 and [h["epoch"] for h in first["history"]] == [1]
    assert 0.0 <= first["history"][0]["val_ap50"] <= 1.0
    out = tmp_path / "again.pt"
    out.write_bytes(trained.read_bytes())
    lines: list[str] = []
    result = train(TrainOptions(data=str(data_root), out=str(out), epochs=2, batch_size=3,
                                image_size=SMALL, resume=True, progress=False),
                   log=lines.append)
    assert result["epoch"] == 2
    again = torch.load(out, weights_only=False)
    assert [h["epoch"] for h in again["history"]] == [1, 2]
    assert any("from epoch 2" in line for line in lines)
    assert any(line.startswith("epoch 2/2: loss") and "val AP50" in line for line in lines)


def test_init_starts_a_new_run_from_a_detectors_weights_at_another_size(
        data_root: Path, trained: Path, tmp_path: Path) -> None:
    out = tmp_path / "bigger.pt"
    train(TrainOptions(data=str(data_root), out=str(out), epochs=1, batch_size=3,
                       image_size=SMALL + 32, init=str(trained), lr=1e-9, progress=False),
          log=lambda _: None)
    start, now = (torch.load(p, weights_only=False) for p in (trained, out))
    assert now["config"]["image_size"] == SMALL + 32 and now["epoch"] == 1
    assert now["config"]["in_channels"] == start["config"]["in_channels"]
    assert [(i["checkpoint"], i["epochs"], i["image_size"]) for i in now["init_history"]] == [
        (str(trained), 1, SMALL)]
    # a learning rate of ~0 leaves the convolutions where --init had them
    convs = [k for k, v in start["model"].items() if k.endswith("weight") and v.dim() == 4]
    assert convs and all(torch.allclose(now["model"][k], start["model"][k], atol=1e-6)
                         for k in convs)
    with pytest.raises(TrainingError, match="--init starts a new run and --resume"):
        train(TrainOptions(data=str(data_root), out=str(out), init=str(trained), resume=True))
    with pytest.raises(TrainingError, match=f"--init {tmp_path / 'none.pt'}"):
        train(TrainOptions(data=str(data_root), out=str(out), init=str(tmp_path / "none.pt"),
                           progress=False), log=lambda _: None)


def _frame(data_root: Path, name: str | None = None) -> CameraFrame:
    path = (data_root / "train" / name if name
            else next((data_root / "train").glob("train-*.json")))
    record = json.loads(path.read_text())
    bgr = cv2.imread(str(data_root / "train" / record["image"]))
    height, width = bgr.shape[:2]
    cam = record["camera"]
    camera = CameraModel(width, height, tuple(cam["view_matrix"]),
                         tuple(cam["projection_matrix"]), cam["near"], cam["far"])
    depth = np.load(data_root / "train" / record["depth"])["depth"].astype(np.float32)
    return CameraFrame(rgb=cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB), depth=depth, camera=camera)


def test_plugin_returns_sorted_pixel_boxes_inside_the_image(data_root: Path,
                                                             trained: Path) -> None:
    registry = PluginRegistry()
    registry.add_provider(ssd_plugin, origin="tests")
    plugins = Plugins()
    plugins.install(registry.get("detector", "ssd-objectness", "plugins.detector"),
                    {"checkpoint": str(trained), "score_threshold": 0.0, "max_detections": 7},
                    "plugins.detector")
    frame = _frame(data_root)
    found = plugins.detector.detector_detect(frame=frame)
    assert len(found) == 7  # threshold 0: the cap decides
    assert all(isinstance(d, Detection) and d.truth_id is None for d in found)
    scores = [d.score for d in found]
    assert scores == sorted(scores, reverse=True) and all(0 <= s <= 1 for s in scores)
    for d in found:
        assert d.box.w > 0 and d.box.h > 0
        assert 0 <= d.box.x and d.box.x + d.box.w <= 256 + 1e-3
        assert 0 <= d.box.y and d.box.y + d.box.h <= 256 + 1e-3
    # a frame of another size gets boxes in its own pixels
    big = CameraFrame(rgb=cv2.resize(frame.rgb, (512, 512)), depth=frame.depth,
                      camera=frame.camera)
    wide = SSDObjectnessDetector({"checkpoint": str(trained), "score_threshold": 0.0,
                                  "max_detections": 100}).detector_detect(frame=big)
    assert 256 < max(d.box.x + d.box.w for d in wide) <= 512 + 1e-3


def test_the_ranking_is_the_detections_without_the_score_cut(data_root: Path) -> None:
    """AP50 is measured on detector_rank: the grounder's boxes must be its head."""
    frame = _frame(data_root)
    ranking = SSDObjectnessDetector({}).detector_rank(frame=frame)  # the shipped model
    scores = [d.score for d in ranking]
    assert len(ranking) > 10 and scores == sorted(scores, reverse=True)
    assert min(scores) >= 0.01
    middle = min(len(scores) // 2, 50)  # under the default cap of 100 detections
    cut = (scores[middle] + scores[middle + 1]) / 2
    assert scores[middle] > cut > scores[middle + 1]
    found = SSDObjectnessDetector({"score_threshold": cut}).detector_detect(frame=frame)
    head = [d for d in ranking if d.score >= cut]
    assert 0 < len(found) < len(ranking)
    assert [d.box.as_list() for d in found] == [d.box.as_list() for d in head]


def test_the_plugin_reads_a_frame_as_training_measures_it(data_root: Path) -> None:
    """detect() builds its input standardized, runs the network with its batch norms
    folded into the convolutions and decodes only the boxes above the cut: shortcuts
    that must not change a box from the plain path training's AP50 takes."""
    plugin = SSDObjectnessDetector({})  # the shipped model
    loaded = plugin.detector
    assert not any(isinstance(m, torch.nn.BatchNorm2d) for m in loaded.model.modules())
    data = read_checkpoint(plugin.checkpoint, "ssd-objectness", CHECKPOINT_FORMAT)
    network = SSDObjectness(DetectorConfig.from_dict(data["config"]))
    network.load_state_dict(data["model"])
    frame = _frame(data_root)
    side = loaded.config.image_size
    plain = network_input(image_tensor(frame.rgb, side)[None],
                          depth_tensor(frame.depth, side)[None])
    boxes, scores = predict(network.eval(), loaded.anchor_boxes, plain, 0.05, 0.5, 100)[0]
    found = loaded.detect(frame.rgb, 0.05, 0.5, depth=frame.depth)
    assert len(found) == len(boxes) > 5
    height, width = frame.rgb.shape[:2]
    expected = (boxes * torch.tensor([width, height, width, height])).tolist()
    for (box, score), (x0, y0, x1, y1), s in zip(found, expected, scores.tolist(),
                                                 strict=True):
        assert np.allclose(box, [x0, y0, x1 - x0, y1 - y0], atol=1e-3)
        assert score == pytest.approx(s, abs=1e-5)


def test_a_depth_checkpoint_needs_the_depth(data_root: Path, trained: Path) -> None:
    detector = LoadedDetector.from_checkpoint(trained)
    frame = _frame(data_root)
    assert detector.config.in_channels == 4
    assert len(detector.detect(frame.rgb, 0.0, max_detections=5, depth=frame.depth)) == 5
    with pytest.raises(ValueError, match="trained on RGB \\+ depth.*needs the frame's depth"):
        detector.detect(frame.rgb, 0.0)


def test_a_checkpoint_from_before_depth_loads_as_rgb_only(data_root: Path,
                                                          tmp_path: Path) -> None:
    config = DetectorConfig(image_size=SMALL)
    saved = config.to_dict()
    del saved["in_channels"]  # written before the field existed
    path = tmp_path / "old.pt"
    torch.save({"format": CHECKPOINT_FORMAT, "kind": "ssd-objectness", "config": saved,
                "model": SSDObjectness(config).state_dict(), "epoch": 1}, path)
    detector = LoadedDetector.from_checkpoint(path)
    assert detector.config.in_channels == 3
    frame = _frame(data_root)
    without = detector.detect(frame.rgb, 0.0, max_detections=5)
    assert len(without) == 5
    assert detector.detect(frame.rgb, 0.0, max_detections=5, depth=frame.depth) == without


def test_train_command_takes_depth_on_by_default() -> None:
    parser = cli.build_parser()
    assert parser.parse_args(["train", "detector"]).depth is True
    assert parser.parse_args(["train", "detector", "--no-depth"]).depth is False


def test_train_command_trains_with_iou_targets_and_resume_keeps_them(
        data_root: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    calls = []
    real = train_module.box_quality

    def counted(*args: torch.Tensor) -> torch.Tensor:
        calls.append(1)
        return real(*args)

    monkeypatch.setattr(train_module, "box_quality", counted)
    out = tmp_path / "iou.pt"
    common = ["train", "detector", "--data", str(data_root), "--out", str(out),
              "--batch-size", "3", "--image-size", str(SMALL), "--quiet"]
    assert cli.main([*common, "--epochs", "1", "--iou-targets"]) == 0
    steps = len(calls)
    assert steps > 0  # every step's loss used the boxes' IoU
    saved = torch.load(out, map_location="cpu", weights_only=False)
    assert saved["options"]["iou_targets"] is True
    assert np.isfinite(saved["history"][0]["loss"])
    # resumed without the flag, the run goes on as it started
    assert cli.main([*common, "--epochs", "2", "--resume"]) == 0
    assert len(calls) == 2 * steps
    saved = torch.load(out, map_location="cpu", weights_only=False)
    assert saved["epoch"] == 2 and saved["options"]["iou_targets"] is True


def test_nms_keeps_the_best_of_overlapping_boxes() -> None:
    boxes = torch.tensor([[0.0, 0.0, 10.0, 10.0], [20.0, 20.0, 30.0, 30.0],
                          [1.0, 1.0, 11.0, 11.0], [0.0, 0.0, 10.0, 30.0]])
    scores = torch.tensor([0.8, 0.7, 0.9, 0.6])
    # box 2 beats its duplicate 0 (IoU 0.68); box 3 overlaps 2 by only 0.29
    assert nms(boxes, scores, 0.45).tolist() == [2, 1, 3]
    assert nms(boxes, scores, 0.2).tolist() == [2, 1]


def test_nms_demotes_a_neighbour_in_a_pile_and_drops_a_second_box_on_one_object() -> None:
    boxes = torch.tensor([[0.0, 0.0, 10.0, 10.0],    # the best box
                          [0.0, 2.9, 10.0, 12.9],    # an object beside it: IoU 0.55
                          [0.5, 0.5, 10.5, 10.5],    # the same object again: IoU 0.82
                          [30.0, 0.0, 40.0, 10.0]])  # far away
    scores = torch.tensor([0.9, 0.8, 0.85, 0.3])
    overlap = float(box_iou(boxes[:1], boxes[1:2])[0, 0])
    assert 0.5 < overlap < 0.6
    assert nms(boxes, scores, 0.5).tolist() == [0, 3]  # plain NMS loses the neighbour
    kept, demoted = demoting_nms(boxes, scores, 0.5, 0.6, 0.0)
    assert kept.tolist() == [0, 1, 3]  # ... this keeps it, scored below the far box
    assert demoted.tolist() == pytest.approx([0.9, 0.8 * (1 - overlap), 0.3], abs=1e-6)
    assert demoting_nms(boxes, scores, 0.5, 0.6, 0.4)[0].tolist() == [0]  # under the floor
    same, _ = demoting_nms(boxes, scores, 0.5, 0.5, 0.0)
    assert same.tolist() == nms(boxes, scores, 0.5).tolist()
    with pytest.raises(ValueError, match="'nms_drop_iou' \\(0.4\\) must be at least 'nms_iou'"):
        SSDObjectnessDetector({"nms_drop_iou": 0.4})


def test_nms_asks_about_the_boxes_it_would_drop_and_demotes_the_ones_spared() -> None:
    boxes = torch.tensor([[0.0, 0.0, 10.0, 10.0],    # the best box
                          [0.0, -2.9, 10.0, 7.1],    # an object beside it: IoU 0.55
                          [0.5, 0.5, 10.5, 10.5],    # IoU 0.82: dropped, unless spared
                          [1.0, 1.0, 11.0, 11.0],    # IoU 0.68, scored under the floor
                          [30.0, 0.0, 40.0, 10.0]])  # far away
    scores = torch.tensor([0.9, 0.8, 0.85, 0.05, 0.3])
    asked = []

    def spare_all(kept: int, weaker: torch.Tensor, kept_score: float,
                  weaker_scores: torch.Tensor) -> torch.Tensor:
        asked.append((kept, weaker.tolist(), kept_score, weaker_scores.tolist()))
        return torch.ones(len(weaker), dtype=torch.bool)

    kept, demoted = demoting_nms(boxes, scores, 0.5, 0.6, 0.1, spare_all)
    # only the boxes over the drop overlap and over the floor are asked about
    assert asked == [(0, [2], pytest.approx(0.9), [pytest.approx(0.85)])]
    # spared, the nested box is demoted as the most overlapping pile neighbour would be
    beside = float(box_iou(boxes[:1], boxes[1:2])[0, 0])
    assert kept.tolist() == [0, 1, 2, 4]
    assert demoted.tolist() == pytest.approx([0.9, 0.8 * (1 - beside), 0.85 * 0.4, 0.3],
                                             abs=1e-6)
    refused = demoting_nms(boxes, scores, 0.5, 0.6, 0.1,
                           lambda kept, weaker, *_: torch.zeros(len(weaker), dtype=torch.bool))
    plain = demoting_nms(boxes, scores, 0.5, 0.6, 0.1)
    assert refused[0].tolist() == plain[0].tolist() == [0, 1, 4]
    assert refused[1].tolist() == plain[1].tolist()


def test_the_box_of_an_object_beneath_a_kept_one_is_demoted_and_a_second_box_dropped(
        ) -> None:
    # a block lying on a carton of about its size: the carton shows around it, so its box
    # frames the block's and overlaps it by 0.64, over the drop
    boxes = torch.tensor([[30.0, 30.0, 50.0, 50.0],    # the block, best
                          [28.0, 28.0, 53.0, 53.0],    # the carton: 1.56 times the area
                          [29.0, 29.0, 51.8, 51.8],    # the block again, a little loose
                          [32.0, 33.0, 52.0, 53.0]])   # the block again, shifted
    scores = torch.tensor([0.9, 0.7, 0.8, 0.6])
    overlaps = box_iou(boxes[:1], boxes)[0]
    assert overlaps[1:].min() > 0.6  # every one over the drop: plain demoting NMS drops all
    assert demoting_nms(boxes, scores, 0.5, 0.6, 0.1)[0].tolist() == [0]
    kept, demoted = demoting_nms(boxes, scores, 0.5, 0.6, 0.1, beneath_spare(boxes))
    assert kept.tolist() == [0, 1]
    assert demoted.tolist() == pytest.approx([0.9, 0.7 * 0.4], abs=1e-6)
    # it answers for the pair, not for the order: a smaller box under a larger kept one
    # is a second box, never an object beneath
    assert not beneath_spare(boxes)(1, torch.tensor([0]), 0.7, torch.tensor([0.9])).any()


def _read(detector: LoadedDetector, frame: CameraFrame, keep_beneath: bool) -> list[float]:
    found = detector.detect(frame.rgb, ssd_plugin.RANK_FLOOR, 0.5, ssd_plugin.RANK_LIMIT,
                            depth=frame.depth, drop_iou=0.6, keep_beneath=keep_beneath)
    return [v for b, s in found for v in (b[0], b[1], s)]


def _ranked(plugin: SSDObjectnessDetector, frame: CameraFrame) -> list[float]:
    return [v for d in plugin.detector_rank(frame=frame) for v in (d.box.x, d.box.y, d.score)]


def test_keep_beneath_is_the_plugins_default_and_can_be_turned_off(data_root: Path) -> None:
    default = SSDObjectnessDetector()
    off = SSDObjectnessDetector({"nms_keep_beneath": False})
    differs = 0
    for record in sorted((data_root / "train").glob("train-*.json")):
        frame = _frame(data_root, record.name)
        kept = _read(default.detector, frame, True)
        dropped = _read(default.detector, frame, False)
        assert _ranked(default, frame) == pytest.approx(kept)
        assert _ranked(off, frame) == pytest.approx(dropped)
        differs += kept != dropped
    assert differs  # generated piles hold objects on objects of about their size


def test_ap50_matches_the_hand_computed_example() -> None:
    truths = [[[0, 0, 10, 10], [20, 0, 10, 10]], [[0, 0, 10, 10]]]
    detections = [
        [([0, 0, 10, 10], 0.9),     # hit
         ([1, 0, 10, 10], 0.8),     # the same object again (IoU 0.82): a false positive
         ([50, 50, 10, 10], 0.7)],  # nothing there
        [([0, 0, 10, 10], 0.6)],    # hit; the second object of frame 0 is never found
    ]
    # ranked: TP FP FP TP -> recall 1/3 1/3 1/3 2/3, precision 1 .5 .33 .5;
    # envelope 1 .5 .5 .5 -> AP = 1/3 * 1 + 1/3 * 0.5
    assert average_precision(detections, truths) == pytest.approx(0.5, abs=1e-12)
    assert average_precision([[(b, 1.0) for b in t] for t in truths], truths) == 1.0
    assert average_precision([[], []], truths) == 0.0


def test_a_missing_checkpoint_says_how_to_train_one(tmp_path: Path) -> None:
    with pytest.raises(ValueError, match="no checkpoint at .*nope.pt.*saypick train detector"):
        SSDObjectnessDetector({"checkpoint": str(tmp_path / "nope.pt")})
    registry = PluginRegistry()
    registry.add_provider(ssd_plugin, origin="tests")
    with pytest.raises(PluginError, match="ssd-objectness.*saypick train detector"):
        Plugins().install(registry.get("detector", "ssd-objectness", "plugins.detector"),
                          {"checkpoint": str(tmp_path / "nope.pt")}, "plugins.detector")


def test_unknown_or_bad_options_are_refused(trained: Path) -> None:
    with pytest.raises(ValueError, match="unknown option 'threshold'.*allowed: checkpoint, "
                                         "flip, max_detections, nms_drop_iou, nms_iou, "
                                         "nms_keep_beneath, score_threshold"):
        SSDObjectnessDetector({"threshold": 0.5})
    with pytest.raises(ValueError, match="'nms_iou' must be a number in"):
        SSDObjectnessDetector({"checkpoint": str(trained), "nms_iou": 1.5})
    with pytest.raises(ValueError, match="'flip' must be true or false, not 'yes'"):
        SSDObjectnessDetector({"checkpoint": str(trained), "flip": "yes"})
    with pytest.raises(ValueError, match="'nms_keep_beneath' must be true or false, not 1"):
        SSDObjectnessDetector({"checkpoint": str(trained), "nms_keep_beneath": 1})


def test_with_flip_a_mirrored_picture_gets_the_mirrored_boxes(data_root: Path) -> None:
    # every anchor reads the picture and its mirror image: the detector is then exactly
    # symmetric, where one reading alone is not
    frame = _frame(data_root)
    width = frame.rgb.shape[1]
    mirrored = CameraFrame(rgb=np.ascontiguousarray(frame.rgb[:, ::-1]),
                           depth=np.ascontiguousarray(frame.depth[:, ::-1]), camera=frame.camera)

    def boxes(flip: bool, seen: CameraFrame, mirror: bool) -> np.ndarray:
        found = SSDObjectnessDetector({"flip": flip}).detector_detect(frame=seen)
        return np.array([(width - d.box.x - d.box.w if mirror else d.box.x, d.box.y,
                          d.box.w, d.box.h) for d in found])

    def same(a: np.ndarray, b: np.ndarray) -> bool:  # the same boxes, in any order
        return len(a) == len(b) and all(np.abs(b - box).max(1).min() < 0.05 for box in a)

    assert len(boxes(True, frame, False)) >= 5
    assert same(boxes(True, frame, False), boxes(True, mirrored, True))
    assert not same(boxes(False, frame, False), boxes(False, mirrored, True))


def test_train_command_refuses_a_folder_without_scenes(tmp_path: Path,
                                                       capsys: pytest.CaptureFixture) -> None:
    code = cli.main(["train", "detector", "--data", str(tmp_path), "--out",
                     str(tmp_path / "d.pt"), "--quiet"])
    assert code == cli.EXIT_INPUT
    assert "saypick data generate" in capsys.readouterr().err
    assert not (tmp_path / "d.pt").exists()
