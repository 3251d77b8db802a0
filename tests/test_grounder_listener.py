"""The listener grounder: it trains on generated scenes (loss falls, checkpoints resume),
the shipped model loads and reads instructions it was never shown, clarifications add
up, and misuse is a clear error."""

from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import torch

from orchestrator.app import build_plugins
from orchestrator.checkpoints import read_checkpoint, resume_path
from orchestrator.config import load_config
from orchestrator.types import BBox, CameraFrame, Detection, Grounding
from plugins.grounder.listener import ListenerGrounder
from plugins.grounder.listener.colours import colour_alias
from plugins.grounder.listener.distill import Teachers, ranking_loss
from plugins.grounder.listener.inference import LoadedListener, first_reading
from plugins.grounder.listener.model import (
    CHECKPOINT_FORMAT,
    Listener,
    ListenerConfig,
    collate,
)
from plugins.grounder.listener.neighbours import WordNeighbours, one_edit_apart
from plugins.grounder.listener.ranks import REPLY_LEAD
from plugins.grounder.listener.text import (
    Vocabulary,
    tokenize,
    without_hesitations,
    word_ngrams,
)
from plugins.grounder.listener.train import (
    COLOR_NAMES,
    AttributeHeads,
    GrounderTrainOptions,
    Scene,
    Sentence,
    TrainingError,
    batch_loss,
    colour_mates,
    detector_candidates,
    detector_proposer,
    load_split,
    lookalike_loss,
    make_batch,
    train,
    transfer_weights,
)

ROOT = Path(__file__).resolve().parents[1]
SHIPPED = ROOT / "models" / "grounder.pt"
SHIPPED_DETECTOR = ROOT / "models" / "detector.pt"


def test_words_read_lowercase_with_ordinals_spelt_out_and_misspellings_by_their_letters() -> None:
    assert tokenize("Put the RED can, please!") == ["put", "the", "red", "can", "please"]
    assert tokenize("the 2nd can, the 3rd box") == tokenize("the second can, the third box")
    right, typo = set(word_ngrams("yellow")), set(word_ngrams("yelow"))
    assert len(right & typo) >= len(typo) / 2
    vocab = Vocabulary.build(["the red can", "the red box"], min_count=2)
    ids, grams = vocab.encode(["the crimson can"])
    assert ids[0, 1] == 1  # unseen word: UNK id ...
    assert (grams[0, 1] > 0).sum() >= 5  # ... but its trigrams are still read


def test_appearance_reads_the_raised_object_not_the_floor_around_it() -> None:
    from orchestrator.scenario import PALETTE
    from plugins.grounder.listener.features import GEOMETRY_DIM, scene_features

    rgb = np.full((100, 100, 3), 200, np.uint8)  # a light floor
    heights = np.zeros((100, 100), np.float32)
    red = (np.array(PALETTE["red"]) * 0.8 * 255).astype(np.uint8)  # red, in shadow
    rgb[20:40, 10:90], heights[20:40, 10:90] = red, 0.5  # a long red bar
    rgb[60:80, 40:60], heights[60:80, 40:60] = 30, 1.0  # a black block
    rgb[85:95, 5:15], heights[85:95, 5:15] = 128, 0.2  # a grey cube, well lit
    rgb[85:95, 80:90], heights[85:95, 80:90] = 200, 0.2  # a white cube, a little shaded
    features = scene_features(rgb, heights, np.array([[5, 15, 90, 30], [35, 55, 30, 30],
                                                      [3, 83, 14, 14], [78, 83, 14, 14]]))
    geometry = features.geometry.numpy()
    assert geometry.shape == (4, GEOMETRY_DIM)
    votes = geometry[:, 14:25]  # palette votes, in PALETTE order
    names = list(PALETTE)
    assert names[votes[0].argmax()] == "red" and votes[0].max() > 0.9
    assert names[votes[1].argmax()] == "black"
    # grey is white in shadow too: the colour needing the least shading wins
    assert names[votes[2].argmax()] == "gray" and names[votes[3].argmax()] == "white"
    elongation = geometry[:, 26]
    assert elongation[0] < 0.4 < 0.8 < elongation[1]  # the bar is long, the block is not


def test_loss_falls_when_fitting_a_few_scenes(generated_scenes: Path) -> None:
    torch.manual_seed(0)
    torch.set_num_threads(1)
    scenes = load_split(generated_scenes / "train", progress=False)
    vocab = Vocabulary.build([s.text for sc in scenes for s in sc.sentences])
    model = Listener(ListenerConfig(vocab_size=len(vocab)))
    heads = AttributeHeads(model.config.joint_dim)
    optimizer = torch.optim.AdamW([*model.parameters(), *heads.parameters()], lr=3e-3)
    rng = np.random.default_rng(0)
    batch = make_batch(scenes[:3], vocab, 16, rng, jitter=False)
    # every picture's objects carry their kind, for the auxiliary loss
    assert (batch.kinds[batch.scenes.mask] >= 0).all()
    losses, kinds = [], []
    for _ in range(25):
        loss, parts = batch_loss(model, batch, hardest=0.0, attributes=heads)
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
        losses.append(float(loss.detach()))
        kinds.append(parts["kind"])
    assert "lookalike" in parts
    assert losses[-1] < 0.8 * losses[0]
    assert kinds[-1] < 0.5 * kinds[0]


def test_an_ambiguous_sentence_is_penalised_only_when_a_look_alike_falls_far_behind() -> None:
    # one picture, two sentences, three objects; sentence 0 fits objects 0 and 2 (target 0)
    target = torch.tensor([[0, 1]])
    fits = torch.tensor([[[True, False, True], [False, True, False]]])
    close = torch.tensor([[[0.80, 0.10, 0.79], [0.0, 0.9, 0.0]]])
    assert float(lookalike_loss(close, target, fits)) == 0.0  # within the gap: no loss
    far = torch.tensor([[[0.80, 0.10, 0.30], [0.0, 0.9, 0.0]]])
    assert float(lookalike_loss(far, target, fits)) == pytest.approx(0.48)
    # a unique sentence has no look-alikes, whatever the other objects score
    assert float(lookalike_loss(far, target, torch.tensor([[[True, False, False],
                                                            [False, True, False]]]))) == 0.0


def test_the_colour_hinge_weighs_wrong_objects_of_the_targets_colour_and_another_kind(
        ) -> None:
    # a red duck asked for, beside a red cube, a blue duck, a red duck the sentence also
    # fits, and an object whose colour is its own look (unknown to the labels)
    colours = np.zeros((5, len(COLOR_NAMES)), np.float32)
    red, blue = COLOR_NAMES.index("red"), COLOR_NAMES.index("blue")
    colours[[0, 1, 3], red] = 1
    colours[2, blue] = 1
    colours[4] = -1
    boxes = np.array([[0, 0, 10, 10], [12, 0, 10, 10], [24, 0, 10, 10], [36, 0, 10, 10],
                      [48, 0, 10, 10]], np.float32)
    duck, cube = 0, 1
    scene = Scene("mates", np.zeros((64, 64, 3), np.uint8), np.zeros((64, 64), np.float16),
                  boxes, np.array([duck, cube, duck, duck, cube]), colours)
    scene.sentences = [Sentence("the red duck", 0, 0, [0, 3], [], False)]
    batch = make_batch([scene], Vocabulary.build(["the red duck"]), 1,
                       np.random.default_rng(0), jitter=False)
    wrong = batch.scenes.mask[:, None, :] & ~batch.fits
    assert colour_mates(batch, wrong)[0, 0].tolist() == [False, True, False, False, False]
    torch.manual_seed(0)
    model = Listener(ListenerConfig(vocab_size=8))
    model.eval()  # no word dropout: both readings score alike
    plain_loss, plain = batch_loss(model, batch)
    loss, weighed = batch_loss(model, batch, colour_weight=2.0)
    # an untrained network scores every object about alike: the cube is within the margin
    assert "colour_mates" not in plain and weighed["colour_mates"] > 0.05
    assert float(loss.detach()) == pytest.approx(float(plain_loss.detach())
                                             + 2 * weighed["colour_mates"])


def _two_object_scene() -> Scene:
    scene = Scene("two", np.zeros((64, 64, 3), np.uint8), np.zeros((64, 64), np.float16),
                  np.array([[0, 0, 20, 20], [40, 40, 20, 20]], np.float32),
                  np.array([0, 1]), np.full((2, 11), -1.0, np.float32))
    scene.sentences = [Sentence("the first", 0, 0, [0], [], True),
                       Sentence("the second", 1, 1, [1], ["the other one"], True)]
    return scene


def test_detector_boxes_are_labelled_by_the_object_they_box() -> None:
    scene = _two_object_scene()
    proposals = np.array([[1, 1, 19, 19],     # object 0, well boxed
                          [0, 0, 18, 20],     # object 0 again: a duplicate
                          [20, 20, 10, 10]],  # on nothing
                         np.float32)
    found = detector_candidates(scene, proposals)
    # object 1 was missed: its ground-truth box is appended so its sentences still train
    assert found.boxes.shape == (4, 4) and found.boxes[3].tolist() == [40, 40, 20, 20]
    assert found.primary.tolist() == [0, 3]
    assert found.owner.tolist() == [0, 0, -1, 1]
    nothing = detector_candidates(scene, np.zeros((0, 4), np.float32))  # every object missed
    assert nothing.boxes.tolist() == scene.boxes.tolist() and nothing.primary.tolist() == [0, 1]
    batch = make_batch([scene], Vocabulary.build(["the first", "the second", "the other one"]),
                       2, np.random.default_rng(0), jitter=False)
    assert batch.scenes.mask.sum() == 2  # without proposals: the truth, one box per object
    scene.proposals = proposals
    rng = np.random.default_rng(0)
    while True:  # half the pictures with proposals use them; draw until one does
        batch = make_batch([scene], Vocabulary.build(["the first", "the second"]), 2, rng,
                           jitter=False)
        if batch.scenes.mask.sum() == 4:
            break
    assert sorted(batch.target[0].tolist()) == [0, 3]  # each object's own box
    first = batch.target[0].tolist().index(0)  # the sentence about object 0
    # the duplicate is neither right nor wrong for a sentence about object 0 ...
    assert batch.neutral[0, first].tolist() == [False, True, False, False]
    # ... but a wrong box for one about object 1, like the box on nothing
    assert batch.neutral[0, 1 - first].tolist() == [False] * 4
    assert batch.kinds[0].tolist() == [0, 0, -100, 1]


def test_training_on_the_shipped_detectors_boxes(generated_scenes: Path, tmp_path: Path
                                                 ) -> None:
    propose = detector_proposer(SHIPPED_DETECTOR)
    scenes = load_split(generated_scenes / "train", progress=False, limit=2, proposer=propose)
    assert all(sc.proposals is not None and len(sc.proposals) >= 5 for sc in scenes)
    out = tmp_path / "grounder.pt"
    state = train(GrounderTrainOptions(data=str(generated_scenes), out=str(out), epochs=1,
                                       scenes_per_batch=3, sentences_per_scene=8,
                                       init=str(SHIPPED), detector=str(SHIPPED_DETECTOR),
                                       progress=False), log=open("/dev/null", "w"))  # noqa: SIM115
    assert state["options"]["detector"] == str(SHIPPED_DETECTOR)
    assert np.isfinite(state["history"][0]["loss"])
    # resuming without naming the detector goes on with its boxes
    state = train(GrounderTrainOptions(data=str(generated_scenes), out=str(out), epochs=2,
                                       scenes_per_batch=3, sentences_per_scene=8, resume=True,
                                       progress=False), log=open("/dev/null", "w"))  # noqa: SIM115
    assert state["epoch"] == 2 and state["options"]["detector"] == str(SHIPPED_DETECTOR)
    with pytest.raises(TrainingError, match="--detector .*nothing.pt"):
        train(GrounderTrainOptions(data=str(generated_scenes), detector="nothing.pt",
                                   progress=False))


def test_starting_from_a_trained_listener_keeps_what_it_knew(generated_scenes: Path,
                                                              tmp_path: Path) -> None:
    start = torch.load(SHIPPED, weights_only=False)
    vocab = Vocabulary.build(["grab the duck", "grab the zorblat", "the zorblat, the duck"])
    model = Listener(ListenerConfig(**{**start["config"], "vocab_size": len(vocab)}))
    transfer_weights(model, start, vocab)
    own, old = model.state_dict(), start["model"]
    duck, new_duck = start["vocab"].index("duck"), vocab.index["duck"]
    assert torch.equal(own["text.words.weight"][new_duck], old["text.words.weight"][duck])
    assert torch.equal(own["cnn.layers.0.0.weight"], old["cnn.layers.0.0.weight"])
    assert "zorblat" in vocab.index  # a new word gets a row of its own
    with pytest.raises(TrainingError, match="--init .*nothing.pt"):
        train(GrounderTrainOptions(data=str(generated_scenes), init="nothing.pt",
                                   progress=False))
    foreign = tmp_path / "foreign.pt"
    torch.save({"kind": "ssd-objectness"}, foreign)
    with pytest.raises(TrainingError, match="--resume .*not a checkpoint of the listener"):
        train(GrounderTrainOptions(data=str(generated_scenes), out=str(foreign), resume=True,
                                   progress=False))


def test_training_writes_a_checkpoint_that_resumes(generated_scenes: Path,
                                                   tmp_path: Path) -> None:
    out = tmp_path / "grounder.pt"
    # a new run from the shipped weights, on other data, then resumed without --init
    options = GrounderTrainOptions(data=str(generated_scenes), out=str(out), epochs=1,
                                   scenes_per_batch=3, sentences_per_scene=8,
                                   init=str(SHIPPED), progress=False)
    train(options, log=open("/dev/null", "w"))  # noqa: SIM115
    first = torch.load(out, weights_only=False)
    assert first["epoch"] == 1 and first["kind"] == "listener"
    assert {"val_top1", "val_destination", "loss", "kind", "color"} <= set(first["history"][0])
    assert first["init_history"] == torch.load(SHIPPED, weights_only=False)["history"]
    options = GrounderTrainOptions(data=str(generated_scenes), out=str(out), epochs=2,
                                   scenes_per_batch=3, sentences_per_scene=8, resume=True,
                                   progress=False)
    state = train(options, log=open("/dev/null", "w"))  # noqa: SIM115
    assert state["epoch"] == 2 and len(state["history"]) == 2
    assert state["options"]["init"] == str(SHIPPED) and state["init_history"]
    assert state["optimizer"] is None  # kept beside the checkpoint, never in it: small files
    assert not resume_path(out).exists()  # ... and gone after the last planned epoch
    grounder = ListenerGrounder({"checkpoint": str(out)})
    assert grounder.listener.members[0].meta["epoch"] == 2


def test_a_listener_retrained_at_another_crop_size_reads_crops_of_that_size(
        generated_scenes: Path, tmp_path: Path) -> None:
    out = tmp_path / "grounder.pt"
    state = train(GrounderTrainOptions(data=str(generated_scenes), out=str(out), epochs=1,
                                       scenes_per_batch=3, sentences_per_scene=8,
                                       init=str(SHIPPED), crop=48, word_dropout=0.2,
                                       progress=False), log=open("/dev/null", "w"))  # noqa: SIM115
    assert state["config"]["crop"] == 48 and state["config"]["word_dropout"] == 0.2
    grounder = ListenerGrounder({"checkpoint": str(out)})
    frame, detections, _ = _frame_and_boxes(generated_scenes)
    grounding = grounder.grounder_ground(sentences=["the red thing"], frame=frame,
                                         detections=detections)
    assert len(grounding.object_scores) == len(detections)
    assert grounder.listener.members[0]._seen is not None
    assert tuple(grounder.listener.members[0]._seen.batch.crops.shape[-2:]) == (48, 48)
    with pytest.raises(TrainingError, match="--crop must be 8 to 128"):
        train(GrounderTrainOptions(data=str(generated_scenes), crop=4, progress=False))
    with pytest.raises(TrainingError, match=r"--word-dropout must be in \[0, 1\)"):
        train(GrounderTrainOptions(data=str(generated_scenes), word_dropout=1.0,
                                   progress=False))


def test_train_command_refuses_a_folder_without_scenes(tmp_path: Path) -> None:
    (tmp_path / "train").mkdir()
    with pytest.raises(TrainingError, match="no scenes"):
        train(GrounderTrainOptions(data=str(tmp_path), out=str(tmp_path / "g.pt"),
                                   progress=False))
    with pytest.raises(TrainingError, match="saypick data generate"):
        train(GrounderTrainOptions(data=str(tmp_path / "nothing"), progress=False))
    with pytest.raises(TrainingError, match="--lr must be in"):
        train(GrounderTrainOptions(data=str(tmp_path), lr=0.0, progress=False))


def test_a_colour_name_never_learnt_reads_as_the_palette_colour_it_means() -> None:
    learnt = Vocabulary.build(["the red can", "the red box", "the maroon can"] * 2).words
    vocab = Vocabulary(learnt, aliases=colour_alias)
    assert torch.equal(vocab.encode(["the crimson can"])[0], vocab.encode(["the red can"])[0])
    assert torch.equal(vocab.encode(["crimsonish"])[1], vocab.encode(["red"])[1])
    # a word it learnt keeps its own id, even one the table knows
    assert vocab.encode(["maroon"])[0][0, 0] == vocab.index["maroon"] != vocab.index["red"]
    # a colour whose palette word it never learnt, and a word that is no colour: UNK
    assert vocab.encode(["navy", "gizmo"])[0][:, 0].tolist() == [1, 1]
    assert colour_alias("navy") == "blue" and colour_alias("table") is None


@pytest.mark.parametrize(("option", "unknown", "learnt"), [
    ("colour_names", "the crimson thing", "the red thing"),
    ("word_neighbours", "grab the telephone", "grab the phone"),
    ("drop_hesitations", "grab, uh, the the phone", "grab, the phone"),
])
def test_the_shipped_listener_reads_unlearnt_words_and_hesitations_as_typed_unless_told_not_to(
        shipped: ListenerGrounder, generated_scenes: Path, option: str, unknown: str,
        learnt: str) -> None:
    frame, detections, _ = _frame_and_boxes(generated_scenes)

    def scores(grounder: ListenerGrounder, text: str) -> list[float]:
        return list(grounder.grounder_ground(sentences=[text], frame=frame,
                                             detections=detections).object_scores)

    assert scores(shipped, unknown) == scores(shipped, learnt)
    literal = ListenerGrounder({option: False})
    assert scores(literal, learnt) == scores(shipped, learnt)
    assert not np.allclose(scores(literal, unknown), scores(shipped, unknown))


def test_a_spoken_sentence_reads_as_typed_without_hesitations_or_faltering_repeats() -> None:
    assert (without_hesitations("Um, put the uh the the red can in, er, the left box.")
            == "put the red can in, the left box.")
    assert without_hesitations("the, you know, red can") == "the, red can"
    # a doubled content word may be meant, and stays
    assert without_hesitations("on the right right away") == "on the right right away"
    assert without_hesitations("uh, hmm") == "uh, hmm"  # nothing else said: left as said


def test_a_missing_checkpoint_or_a_bad_option_is_a_clear_error(tmp_path: Path) -> None:
    with pytest.raises(ValueError, match="saypick train grounder"):
        ListenerGrounder({"checkpoint": str(tmp_path / "none.pt")})
    with pytest.raises(ValueError, match="unknown option 'chekpoint'"):
        ListenerGrounder({"chekpoint": "x"})
    with pytest.raises(ValueError, match="'colour_names' must be true or false"):
        ListenerGrounder({"colour_names": "yes"})
    with pytest.raises(ValueError, match="'read_ranks' must be true or false"):
        ListenerGrounder({"read_ranks": 1})
    with pytest.raises(ValueError, match=r"'neighbour_similarity' must be a number in \[0, 1\]"):
        ListenerGrounder({"neighbour_similarity": 2})
    junk = tmp_path / "junk.pt"
    torch.save({"kind": "something else"}, junk)
    with pytest.raises(ValueError, match="not a checkpoint of the listener model"):
        ListenerGrounder({"checkpoint": str(junk)})
    text = tmp_path / "notes.txt"  # a file torch never wrote, named by mistake
    text.write_text("# my notes\n")
    with pytest.raises(ValueError, match=r"notes.txt: not a file torch saved"):
        ListenerGrounder({"checkpoint": str(text)})


# --- the shipped model ---------------------------------------------------------------


@pytest.fixture(scope="module")
def shipped() -> ListenerGrounder:
    return ListenerGrounder()  # the default checkpoint: models/grounder.pt


def _frame_and_boxes(generated_scenes: Path) -> tuple[CameraFrame, list[Detection], dict]:
    import cv2

    from orchestrator.types import CameraModel

    record = json.loads(next(iter(sorted((generated_scenes / "train").glob("train-*.json"))))
                        .read_text())
    name = record["name"]
    rgb = cv2.cvtColor(cv2.imread(str(generated_scenes / "train" / f"{name}.png")),
                       cv2.COLOR_BGR2RGB)
    depth = np.load(generated_scenes / "train" / f"{name}.depth.npz")["depth"].astype(np.float32)
    cam = record["camera"]
    camera = CameraModel(rgb.shape[1], rgb.shape[0], tuple(cam["view_matrix"]),
                         tuple(cam["projection_matrix"]), cam["near"], cam["far"])
    objects = [o for o in record["objects"] if o.get("bbox") and o["visible_px"] >= 30]
    detections = [Detection(BBox(*o["bbox"]), 1.0) for o in objects]
    return CameraFrame(rgb, depth, camera), detections, record


def test_the_shipped_model_scores_every_detection_and_clarifications_add_up(
        shipped: ListenerGrounder, generated_scenes: Path) -> None:
    frame, detections, _ = _frame_and_boxes(generated_scenes)
    first = shipped.grounder_ground(sentences=["the red thing"], frame=frame,
                                    detections=detections)
    # a reply without a rank (a rank in a reply counts among the candidates: ranks.py)
    reply = shipped.grounder_ground(sentences=["the one in the top left box"], frame=frame,
                                    detections=detections)
    both = shipped.grounder_ground(sentences=["the red thing", "the one in the top left box"],
                                   frame=frame, detections=detections)
    assert len(first.object_scores) == len(detections)
    assert all(-1.0 <= s <= 1.0 for s in first.object_scores)
    assert np.allclose(both.object_scores,
                       np.add(first.object_scores, reply.object_scores), atol=1e-5)
    assert set(first.destination_scores) == {"tl", "tr", "bl", "br"}
    assert sum(first.destination_scores.values()) == pytest.approx(1.0, abs=1e-5)


def test_the_loaded_listener_folds_its_batch_norms_without_changing_a_score(
        shipped: ListenerGrounder, generated_scenes: Path) -> None:
    frame, detections, _ = _frame_and_boxes(generated_scenes)
    member = shipped.listener.members[0]
    assert not any(isinstance(m, torch.nn.BatchNorm2d) for m in member.model.modules())
    data = read_checkpoint(SHIPPED, "listener", CHECKPOINT_FORMAT)
    network = Listener(ListenerConfig(**data["config"]))
    network.load_state_dict(data["model"])
    plain = LoadedListener(network.eval(), member.vocab, member.meta,
                           shifted_views=member.shifted_views,
                           dropped_words=member.dropped_words)
    boxes = [d.box.as_list() for d in detections]
    folded = member.ground(["the red thing"], frame.rgb, frame.depth, boxes)
    unfolded = plain.ground(["the red thing"], frame.rgb, frame.depth, boxes)
    assert np.allclose(folded[0], unfolded[0], atol=1e-5)
    assert np.allclose(folded[1], unfolded[1], atol=1e-5)


def test_shifted_views_give_each_candidate_the_mean_of_its_vectors_from_every_crop(
        shipped: ListenerGrounder, generated_scenes: Path) -> None:
    from plugins.grounder.listener.inference import VIEW_SHIFTS, FrameReading

    frame, detections, _ = _frame_and_boxes(generated_scenes)
    model = shipped.listener.members[0].model
    boxes = [d.box.as_list() for d in detections]
    read = FrameReading(frame.rgb, frame.depth, boxes)
    views = read.shifted_crops(model.config.crop)
    assert views.shape[:3] == (len(VIEW_SHIFTS), 1, len(boxes))
    batch = collate([read.features(model.config.crop)])
    with torch.no_grad():
        alone, relations = model.objects(batch)
        each = [alone] + [model.objects(replace(batch, crops=view))[0] for view in views]
        together, same_relations = model.objects(batch, views)
    assert torch.allclose(together, torch.stack(each).mean(0), atol=1e-5)
    assert torch.equal(relations, same_relations)  # relations read boxes, not crops
    assert not torch.allclose(together, alone, atol=1e-3)  # the other looks do move it
    # the plugin reads them by default; switched off, the crops as in training
    once = ListenerGrounder({"shifted_views": False})
    assert shipped.listener.members[0].shifted_views
    assert not once.listener.members[0].shifted_views
    a = shipped.grounder_ground(sentences=["the red thing"], frame=frame, detections=detections)
    b = once.grounder_ground(sentences=["the red thing"], frame=frame, detections=detections)
    assert a.object_scores != b.object_scores and all(np.isfinite(a.object_scores))
    with pytest.raises(ValueError, match="shifted_views"):
        ListenerGrounder({"shifted_views": "yes"})


def test_dropped_words_score_each_sentence_as_the_mean_of_its_readings_without_each_word(
        shipped: ListenerGrounder, generated_scenes: Path) -> None:
    from plugins.grounder.listener.inference import FrameReading
    from plugins.grounder.listener.text import UNK

    frame, detections, _ = _frame_and_boxes(generated_scenes)
    member = shipped.listener.members[0]
    assert member.dropped_words  # the plugin's default
    boxes = [d.box.as_list() for d in detections]
    sentence, short = "put the red rubber duck in the top left box", "red duck"
    read = FrameReading(frame.rgb, frame.depth, boxes)
    got = member.read_sentences([sentence, short], [None, None], read).scores
    # by hand: the sentence as said, then once with each word as training drops it
    ids, grams = member.vocab.encode([sentence])
    rows_ids, rows_grams = [ids[0]], [grams[0]]
    for k in range(int((ids[0] > 0).sum())):
        dropped_ids, dropped_grams = ids[0].clone(), grams[0].clone()
        dropped_ids[k], dropped_grams[k] = UNK, 0
        rows_ids.append(dropped_ids)
        rows_grams.append(dropped_grams)
    seen = member._read(read)
    with torch.no_grad():
        each = member.model.scores(seen.batch, torch.stack(rows_ids)[None],
                                   torch.stack(rows_grams)[None], seen.encoded)[0]
        ids, grams = member.vocab.encode([short])
        as_said = member.model.scores(seen.batch, ids[None], grams[None], seen.encoded)[0]
    assert np.allclose(got[0], each.mean(0).numpy(), atol=1e-5)
    assert not np.allclose(got[0], each[0].numpy(), atol=1e-3)  # the readings do move it
    assert np.allclose(got[1], as_said[0].numpy(), atol=1e-5)  # two words: read as said
    # switched off, each sentence is read once, as in training
    once = ListenerGrounder({"dropped_words": False})
    assert not once.listener.members[0].dropped_words
    alone = once.listener.members[0].read_sentences([sentence], [None], read).scores
    assert np.allclose(alone[0], each[0].numpy(), atol=1e-5)
    with pytest.raises(ValueError, match="dropped_words"):
        ListenerGrounder({"dropped_words": 1})


def test_a_box_named_as_where_the_target_lies_costs_the_other_boxes_candidates(
        shipped: ListenerGrounder, generated_scenes: Path) -> None:
    from plugins.grounder.listener.inference import SOURCE_BOX_COST

    frame, detections, _ = _frame_and_boxes(generated_scenes)
    assert shipped.listener.members[0].read_source_box  # the plugin's default
    plain = ListenerGrounder({"read_source_box": False})
    width, height = frame.rgb.shape[1], frame.rgb.shape[0]
    in_top_left = np.array([d.box.center[0] < width / 2 and d.box.center[1] < height / 2
                            for d in detections])
    assert in_top_left.any() and not in_top_left.all()
    # the box it goes to is the destination; the other box it names is where it lies
    sentence = "move the red thing from the top left box to the bottom right box"
    on = np.array(shipped.grounder_ground(sentences=[sentence], frame=frame,
                                          detections=detections).object_scores)
    off = np.array(plain.grounder_ground(sentences=[sentence], frame=frame,
                                         detections=detections).object_scores)
    assert np.allclose(on[in_top_left], off[in_top_left], atol=1e-5)
    assert np.allclose(on[~in_top_left], off[~in_top_left] - SOURCE_BOX_COST, atol=1e-5)
    # a sentence that names only where the object goes is read as before
    only = "move the red thing to the bottom right box"
    assert np.allclose(
        shipped.grounder_ground(sentences=[only], frame=frame,
                                detections=detections).object_scores,
        plain.grounder_ground(sentences=[only], frame=frame,
                              detections=detections).object_scores, atol=1e-5)
    with pytest.raises(ValueError, match="read_source_box"):
        ListenerGrounder({"read_source_box": "yes"})


def test_grounding_the_same_frame_again_gives_what_a_fresh_frame_gives(
        shipped: ListenerGrounder, generated_scenes: Path) -> None:
    # clarifications reuse the frame's candidate features; the scores must not notice
    frame, detections, _ = _frame_and_boxes(generated_scenes)
    sentences = ["the red thing", "the one on the left"]
    first = shipped.grounder_ground(sentences=sentences, frame=frame, detections=detections)
    again = shipped.grounder_ground(sentences=sentences, frame=frame, detections=detections)
    assert again.object_scores == first.object_scores
    copied = CameraFrame(frame.rgb.copy(), frame.depth.copy(), frame.camera)
    fresh = shipped.grounder_ground(sentences=sentences, frame=copied, detections=detections)
    assert np.allclose(again.object_scores, fresh.object_scores, atol=1e-6)
    # fewer boxes on the same frame are a new candidate set, with its own relations
    fewer = shipped.grounder_ground(sentences=sentences, frame=copied,
                                    detections=detections[:-1])
    assert len(fewer.object_scores) == len(detections) - 1
    alone = ListenerGrounder({"checkpoint": str(SHIPPED)}).grounder_ground(
        sentences=sentences, frame=copied, detections=detections[:-1])
    assert np.allclose(fewer.object_scores, alone.object_scores, atol=1e-6)


def test_listeners_given_as_a_list_score_as_the_mean_of_each_alone(
        generated_scenes: Path, tmp_path: Path) -> None:
    frame, detections, _ = _frame_and_boxes(generated_scenes)
    config = load_config(ROOT / "config" / "ensemble.yaml")
    paths = config.plugins["grounder"].options["checkpoint"]
    assert len(paths) == 3
    # each read as the config reads them (one crop per candidate)
    options = {"shifted_views": config.plugins["grounder"].options["shifted_views"]}
    alone = [ListenerGrounder({"checkpoint": path, **options}) for path in paths]
    # as the config selects them: one reading of the frame shared by all three
    ensemble = build_plugins(config, kinds=("grounder",)).grounder

    def ground(grounder: Any, sentences: list[str]) -> Grounding:
        return grounder.grounder_ground(sentences=sentences, frame=frame,
                                        detections=detections)

    # no rank and no relation: those are read once, on the mean (below)
    sentences = ["put the small blue one in the top left box", "it is the one in the left box"]
    each = [ground(g, sentences) for g in alone]
    assert each[0].object_scores != each[1].object_scores  # several listeners, not one again
    together = ground(ensemble, sentences)
    assert np.allclose(together.object_scores,
                       np.mean([g.object_scores for g in each], axis=0), atol=1e-6)
    # the destination: the mean of the members' for the candidate all three put first
    each = [ground(g, sentences[:1]) for g in alone]
    together = ground(ensemble, sentences[:1])
    best = int(np.argmax(together.object_scores))
    assert [int(np.argmax(g.object_scores)) for g in each] == [best] * 3
    for code in ("tl", "tr", "bl", "br"):
        assert together.destination_scores[code] == pytest.approx(
            np.mean([g.destination_scores[code] for g in each]), abs=1e-6)
    # a rank is read once, on the mean: "the lower one" of the cans it would ask about
    cans = np.array(ground(ensemble, ["the can"]).object_scores)
    asked = [i for i in range(len(cans)) if cans[i] >= cans.max() - 0.05]
    assert len(asked) >= 3
    lowest = max(asked, key=lambda i: detections[i].box.y + detections[i].box.h / 2)
    replied = np.array(ground(ensemble, ["the can", "the lower one"]).object_scores)
    assert int(replied.argmax()) == lowest
    assert replied[lowest] - np.delete(replied, lowest).max() >= REPLY_LEAD - 1e-6
    with pytest.raises(ValueError, match="not an empty list"):
        ListenerGrounder({"checkpoint": []})
    with pytest.raises(ValueError, match=f"no checkpoint at {tmp_path / 'gone.pt'}"):
        ListenerGrounder({"checkpoint": [str(SHIPPED), str(tmp_path / "gone.pt")]})


# --- a student taught by teachers (distill.py) ----------------------------------------


def test_the_teachers_ranking_counts_the_gaps_not_the_level() -> None:
    scores = torch.tensor([[[0.5, 0.4, -0.2, -2.0]]])
    mask = torch.tensor([[[True, True, True, False]]])
    # the margin rule reads gaps: the same gaps at another level are the same ranking
    assert float(ranking_loss(scores, scores + 0.3, mask)) == pytest.approx(0.0, abs=1e-6)
    swapped = torch.tensor([[[0.4, 0.5, -0.2, -2.0]]])
    assert float(ranking_loss(scores, swapped, mask)) > 0.1
    # one candidate alone has no ranking to learn
    alone = torch.tensor([[[True, False, False, False]]])
    assert float(ranking_loss(scores, swapped, alone)) == 0.0


def test_teachers_read_a_training_batch_as_the_plugin_reads_the_frame(
        generated_scenes: Path) -> None:
    paths = [str(SHIPPED), str(ROOT / "models" / "grounder-b.pt")]  # 32 and 48 px crops
    teachers = Teachers(paths)
    scenes = load_split(generated_scenes / "train", progress=False, limit=2)
    vocab = teachers.members[0].vocab
    batch = make_batch(scenes, vocab, 6, np.random.default_rng(0), jitter=False)
    taught = teachers.read(batch)
    frame, detections, record = _frame_and_boxes(generated_scenes)
    assert record["name"] == scenes[0].name
    assert int(batch.scenes.mask[0].sum()) == len(detections)
    # the network's reading: ranks, relations, shifted crops and dropped words, read
    # outside it, are not what is taught
    ensemble = ListenerGrounder({"checkpoint": paths, "read_ranks": False,
                                 "read_relations": False, "shifted_views": False,
                                 "dropped_words": False})
    for j, text in enumerate(batch.texts[0]):
        alone = ensemble.grounder_ground(sentences=[text], frame=frame, detections=detections)
        n = len(alone.object_scores)
        # the same boxes (the truth) in the same order; heights kept as float16 in training
        assert np.allclose(taught.scores[0, j, :n].numpy(), alone.object_scores, atol=1e-3)
    assert torch.allclose(taught.destination.sum(-1)[batch.valid], torch.tensor(1.0))


def test_a_student_learns_the_teachers_scores(generated_scenes: Path, tmp_path: Path) -> None:
    torch.manual_seed(0)
    torch.set_num_threads(1)
    teachers = Teachers([str(SHIPPED)])
    scenes = load_split(generated_scenes / "train", progress=False, limit=3)
    vocab = teachers.members[0].vocab
    student = Listener(ListenerConfig(vocab_size=len(vocab)))  # knows nothing yet
    optimizer = torch.optim.AdamW(student.parameters(), lr=3e-3)
    batch = make_batch(scenes, vocab, 12, np.random.default_rng(0), jitter=False)
    taught = teachers.read(batch)
    gaps = []
    for _ in range(60):
        loss, parts = batch_loss(student, batch, hardest=0.0, teacher=taught)
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
        gaps.append(parts["taught"])
    assert {"taught", "taught_clarified", "taught_destination"} <= set(parts)
    assert gaps[-1] < 0.5 * gaps[0]
    # the command: the teachers are recorded and a resumed run goes on with them
    out = tmp_path / "student.pt"
    log = open("/dev/null", "w")  # noqa: SIM115
    state = train(GrounderTrainOptions(data=str(generated_scenes), out=str(out), epochs=1,
                                       scenes_per_batch=3, sentences_per_scene=8,
                                       init=str(SHIPPED), teachers=[str(SHIPPED)],
                                       progress=False), log=log)
    assert np.isfinite(state["history"][0]["taught"])
    state = train(GrounderTrainOptions(data=str(generated_scenes), out=str(out), epochs=2,
                                       scenes_per_batch=3, sentences_per_scene=8,
                                       resume=True, progress=False), log=log)
    assert state["options"]["teachers"] == [str(SHIPPED)] and "taught" in state["history"][1]
    with pytest.raises(TrainingError, match="--teacher .*nothing.pt: no such file"):
        train(GrounderTrainOptions(data=str(generated_scenes), teachers=["nothing.pt"],
                                   progress=False))
    with pytest.raises(TrainingError, match="--distill-weight must be 0 or more"):
        train(GrounderTrainOptions(data=str(generated_scenes), teachers=[str(SHIPPED)],
                                   distill_weight=-1.0, progress=False))


def test_an_unknown_word_reads_as_the_learnt_word_nearest_in_meaning() -> None:
    learnt = Vocabulary.build(["put the phone in the box", "the book", "the red mug",
                               "the big phne", "the gray thing"] * 2).words
    neighbours = WordNeighbours(learnt)
    assert neighbours("telephone") == "phone" and neighbours("novel") == "book"
    assert neighbours("phnoe") is None  # one swap from "phone": a misspelling, for trigrams
    assert neighbours("crimson") is None  # colour names are the colour table's
    assert neighbours("phone") is None  # learnt: its own vector
    assert neighbours("zqxjv") is None  # nothing learnt is close enough
    assert "phne" not in neighbours._targets and "red" not in neighbours._targets
    vocab = Vocabulary(learnt, aliases=first_reading([colour_alias, neighbours]))
    assert torch.equal(vocab.encode(["the telephone"])[0], vocab.encode(["the phone"])[0])
    assert torch.equal(vocab.encode(["the crimson mug"])[1], vocab.encode(["the red mug"])[1])
    assert one_edit_apart("mug", "jug") and one_edit_apart("phone", "phnoe")
    assert not one_edit_apart("phone", "pohen")


def test_unreadable_encoder_files_leave_unknown_words_unknown(
        monkeypatch: pytest.MonkeyPatch, caplog: pytest.LogCaptureFixture,
        tmp_path: Path) -> None:
    from plugins.grounder.listener import sentence

    monkeypatch.setattr(sentence, "model_dir", lambda: tmp_path)  # a folder with no model
    sentence.shared_encoder.cache_clear()
    try:
        neighbours = WordNeighbours(["<pad>", "<unk>", "the", "phone"])
        assert neighbours("telephone") is None
        assert "cannot read the sentence encoder" in caplog.text
    finally:
        sentence.shared_encoder.cache_clear()  # the next test loads the real one again
