"""`saypick data generate`: rendered scenes with ground truth and instructions, for training.

For each scene: sample it (`training.scenes`), build and settle it with the `pybullet`
robot backend, capture the camera frame, describe what settled (`training.instructions`)
and write, under `OUT/SPLIT/`:

* `NAME.yaml` -- the scenario, format 1, with its instructions (loads with `load_scenario`,
  so every generated scene is also an evaluation file);
* `NAME.png` -- the RGB image; `NAME.depth.npz` -- depth in metres (float16, key `depth`);
* `NAME.json` -- per object its image box from the segmentation, visible pixels, kind,
  colours and box, plus one record per instruction (ambiguous or not, candidates, and
  the facts its words state).

Scene `i` depends only on (split, seed, i): the same arguments write the same bytes, in
any order and with any number of workers. See docs/data.md.
"""

from __future__ import annotations

import io
import json
import multiprocessing
import time
import zipfile
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import yaml

from orchestrator.errors import TrainingError
from orchestrator.progress import ProgressBar
from orchestrator.scenario import parse_scenario
from orchestrator.types import Scenario
from training.instructions import Scene, generate_instructions, observe_scene
from training.scenes import (
    SPLITS,
    ZEROSHOT_KINDS,
    ZEROSHOT_UNKNOWN,
    is_zeroshot,
    sample_scene,
    scene_rng,
)

_FIXED_ZIP_TIME = (1980, 1, 1, 0, 0, 0)  # zip entries carry a date: fix it, for same bytes


@dataclass(frozen=True)
class SceneResult:
    name: str
    objects: int
    instructions: int
    ambiguous: int
    seconds: float


def scenario_yaml(scenario: Scenario, header: str = "") -> str:
    """Format-1 YAML text of a scenario, one flow mapping per object."""
    lines = [header] if header else []
    lines += ["format: 1", f"name: {scenario.name}", f"seed: {scenario.seed}", "objects:"]
    for o in scenario.objects:
        entry: dict[str, Any] = {"id": o.id, "shape": o.shape}
        if o.size is not None:
            entry["size"] = list(o.size)
        else:
            entry["scale"] = o.scale
        if o.color:
            entry["color"] = o.color[0] if len(o.color) == 1 else list(o.color)
        entry.update(box=o.box, at=list(o.at), yaw=o.yaw, pose=o.pose)
        if o.material != "rigid":
            entry["material"] = o.material
        flow = yaml.safe_dump(entry, default_flow_style=True, width=10_000, sort_keys=False)
        lines.append(f"  - {flow.strip()}")
    if not scenario.instructions:
        lines.append("instructions: []")
    else:
        rows = []
        for i in scenario.instructions:
            row: dict[str, Any] = {"text": i.text, "target": i.target,
                                   "destination": i.destination}
            if i.answers:
                row["answers"] = list(i.answers)
            rows.append(row)
        body = yaml.safe_dump({"instructions": rows}, sort_keys=False, width=10_000,
                              allow_unicode=True)
        lines.append(body.rstrip("\n"))
    return "\n".join(lines) + "\n"


def image_boxes(labels: np.ndarray, object_ids: tuple[str, ...]) -> dict[str, dict[str, Any]]:
    """Each object's tight pixel box [x, y, w, h] and visible pixel count, from the labels."""
    out: dict[str, dict[str, Any]] = {}
    for index, oid in enumerate(object_ids):
        ys, xs = np.nonzero(labels == index)
        if len(xs) == 0:
            out[oid] = {"bbox": None, "visible_px": 0}
            continue
        x0, y0 = int(xs.min()), int(ys.min())
        out[oid] = {"bbox": [x0, y0, int(xs.max()) - x0 + 1, int(ys.max()) - y0 + 1],
                    "visible_px": int(len(xs))}
    return out


def _write_npz(path: Path, **arrays: np.ndarray) -> None:
    """np.savez_compressed, but with fixed entry dates so that equal arrays give equal bytes."""
    with zipfile.ZipFile(path, "w", compression=zipfile.ZIP_DEFLATED) as zf:
        for key, array in arrays.items():
            buffer = io.BytesIO()
            np.lib.format.write_array(buffer, np.asarray(array), allow_pickle=False)
            info = zipfile.ZipInfo(f"{key}.npy", date_time=_FIXED_ZIP_TIME)
            info.compress_type = zipfile.ZIP_DEFLATED
            zf.writestr(info, buffer.getvalue())


class SceneWriter:
    """One pybullet robot that builds, renders and writes scenes one after another."""

    def __init__(self, out_dir: str | Path, split: str, seed: int, image_size: int = 512):
        from plugins.robot.pybullet import PyBulletRobot

        if split not in SPLITS:
            raise ValueError(f"split '{split}' must be one of {', '.join(SPLITS)}")
        self.folder = Path(out_dir) / split
        self.folder.mkdir(parents=True, exist_ok=True)
        self.split, self.seed = split, seed
        self.robot = PyBulletRobot({"image_width": image_size, "image_height": image_size})

    def close(self) -> None:
        self.robot.robot_close()

    def write(self, index: int) -> SceneResult:
        start = time.perf_counter()
        sampled = sample_scene(self.split, self.seed, index)
        # build the scene from its own YAML text, exactly as an evaluation would load it
        bare = parse_scenario(scenario_yaml(sampled.scenario), sampled.scenario.name)
        self.robot.robot_load_scenario(bare)
        frame = self.robot.robot_capture()
        truth = frame.truth
        assert truth is not None  # the pybullet backend always labels its frames
        things = observe_scene(self.robot, sampled.kinds, truth.labels, truth.object_ids)
        scene = Scene(things, frame.rgb.shape[0] * frame.rgb.shape[1])
        rng = scene_rng(self.split, self.seed, index)
        rng = np.random.default_rng(rng.integers(0, 2**63 - 1) ^ 0x5EED)  # words' own stream
        specs, meta = generate_instructions(scene, rng)
        scenario = Scenario(bare.name, bare.seed, bare.objects, tuple(specs))
        header = (f"# generated by `saypick data generate --split {self.split} --seed "
                  f"{self.seed}`, scene {index}")
        text = scenario_yaml(scenario, header)
        parse_scenario(text, f"{bare.name}.yaml")  # refuse to write a file the loader refuses

        name = bare.name
        (self.folder / f"{name}.yaml").write_text(text, encoding="utf-8")
        cv2.imwrite(str(self.folder / f"{name}.png"), cv2.cvtColor(frame.rgb, cv2.COLOR_RGB2BGR))
        _write_npz(self.folder / f"{name}.depth.npz", depth=frame.depth.astype(np.float16))
        boxes = image_boxes(truth.labels, truth.object_ids)
        targets = {t.id for t in scene.targets}
        objects = []
        for t in things:
            objects.append({
                "id": t.id, "kind": t.kind.name, "shape": t.spec.shape,
                "colors": list(t.colors) if t.colors else None,
                "box": t.box, "placed_in": t.spec.box, "material": t.spec.material,
                "position": [round(v, 4) for v in t.pos],
                "aabb": [[round(v, 4) for v in t.lo], [round(v, 4) for v in t.hi]],
                "sides": [round(v, 4) for v in t.sides],
                "axis_up": [round(v, 4) for v in t.axis_up],
                "zeroshot": is_zeroshot(t.kind.name, t.spec.shape), "targetable": t.id in targets,
                **boxes[t.id],
            })
        record = {
            "name": name, "split": self.split, "seed": self.seed, "index": index,
            "image": f"{name}.png", "depth": f"{name}.depth.npz",
            "image_size": [int(frame.rgb.shape[1]), int(frame.rgb.shape[0])],
            "camera": {"view_matrix": list(frame.camera.view_matrix),
                       "projection_matrix": list(frame.camera.projection_matrix),
                       "near": frame.camera.near, "far": frame.camera.far},
            "objects": objects, "instructions": meta,
        }
        (self.folder / f"{name}.json").write_text(json.dumps(record, indent=1) + "\n",
                                                  encoding="utf-8")
        return SceneResult(name, len(things), len(specs), sum(m["ambiguous"] for m in meta),
                           time.perf_counter() - start)


# --- many scenes, with workers and a progress bar ------------------------------------

_worker: SceneWriter | None = None


def _init_worker(out_dir: str, split: str, seed: int, image_size: int) -> None:
    global _worker
    _worker = SceneWriter(out_dir, split, seed, image_size)


def _work(index: int) -> SceneResult:
    assert _worker is not None
    return _worker.write(index)


def scene_records(folder: str | Path) -> list[Path]:
    """The `NAME.json` records of a split folder written by `generate`, in scene order;
    a folder without any is a TrainingError saying how to make them."""
    folder = Path(folder)
    records = sorted(p for p in folder.glob("*.json") if not p.name.startswith("manifest-"))
    if not records:
        raise TrainingError(f"{folder}: no scenes (NAME.json + NAME.png) here; make some with "
                            f"`saypick data generate --split {folder.name}`")
    return records


def read_depth(path: Path, scene: str) -> np.ndarray:
    """A scene's `NAME.depth.npz` (metres, key 'depth'), or a TrainingError naming it."""
    if not path.is_file():
        raise TrainingError(f"{path}: missing depth map for {scene} (every scene needs "
                            f"NAME.depth.npz beside it, as `saypick data generate` writes; "
                            f"the detector trains on RGB only with --no-depth)")
    try:
        with np.load(path) as archive:
            return archive["depth"]
    except (OSError, ValueError, KeyError) as exc:
        raise TrainingError(f"{path}: unreadable depth map for {scene} (expected an .npz "
                            f"with key 'depth'): {exc}") from exc


def generate(out_dir: str | Path, split: str, scenes: int, seed: int = 0,
             image_size: int = 512, start: int = 0, workers: int = 1,
             progress: bool = True) -> dict[str, Any]:
    """Write scenes `start .. start + scenes - 1` of a split; return a summary (counts,
    ambiguous share, wall seconds per scene). Also writes `OUT/SPLIT/manifest-SEED.json`."""
    if split not in SPLITS:
        raise ValueError(f"split '{split}' must be one of {', '.join(SPLITS)}")
    if scenes < 1 or workers < 1 or start < 0:
        raise ValueError("scenes and workers must be at least 1, start at least 0")
    indices = list(range(start, start + scenes))
    bar = ProgressBar(scenes, f"{split}", unit="scene") if progress else None
    results: list[SceneResult] = []
    t0 = time.perf_counter()
    if workers == 1:
        writer = SceneWriter(out_dir, split, seed, image_size)
        try:
            for index in indices:
                results.append(writer.write(index))
                if bar:
                    bar.update(len(results))
        finally:
            writer.close()
    else:
        context = multiprocessing.get_context("spawn")
        with context.Pool(workers, _init_worker, (str(out_dir), split, seed, image_size)) as pool:
            for result in pool.imap_unordered(_work, indices):
                results.append(result)
                if bar:
                    bar.update(len(results))
    if bar:
        bar.finish()
    wall = time.perf_counter() - t0
    results.sort(key=lambda r: r.name)
    n_instr = sum(r.instructions for r in results)
    n_amb = sum(r.ambiguous for r in results)
    manifest = {
        "split": split, "seed": seed, "start": start, "scenes": [r.name for r in results],
        "objects": sum(r.objects for r in results), "instructions": n_instr,
        "ambiguous": n_amb, "image_size": image_size,
        "zeroshot_kinds": {"kinds": list(ZEROSHOT_KINDS),
                           "unknown": f"{ZEROSHOT_UNKNOWN[0]}-{ZEROSHOT_UNKNOWN[-1]}"},
    }
    folder = Path(out_dir) / split
    name = f"manifest-{seed}-{start}-{start + scenes - 1}.json"
    (folder / name).write_text(json.dumps(manifest, indent=1) + "\n", encoding="utf-8")
    return {**manifest, "folder": str(folder), "wall_seconds": wall,
            "seconds_per_scene": wall / scenes,
            "ambiguous_share": n_amb / n_instr if n_instr else 0.0}
