"""Reader of the segmentation data set that ``avsi-data generate`` writes.

Layout (``avsi_gym.perception.datagen``)::

    <root>/dataset.json          {"version": 1, "width": W, "height": H, "roi_size_m": ..., ...}
    <root>/train/000000/rgb.png  visible-light image; mask.png: LUV label; gt.png: exact band; ...
    <root>/val/000000/...

Only folders named by digits are samples (the generator writes ``000123.tmp<pid>`` first and
renames it). A sample folder without the files this reader needs is skipped with a warning
naming it; a split with no usable sample is an error. Everything is loaded into memory as
uint8/bool arrays: 3,200 samples at 256x256 take about 1 GB.
"""

from __future__ import annotations

import json
import sys
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
from tqdm import tqdm

from avsi_gym.perception.segmenter import to_input_image

DATASET_VERSION = 1
NEEDED_FILES = ("rgb.png", "mask.png", "gt.png")


@dataclass
class SegSplit:
    """One split in memory: images as the network sees them, LUV labels and ground truth."""

    images: np.ndarray  # (N, H, W, C) uint8, C = 3 (rgb) or 1 (gray)
    labels: np.ndarray  # (N, H, W) bool, mask.png: the LUV label, the training target
    gt: np.ndarray  # (N, H, W) bool, gt.png: exact simulator segmentation, for measuring only
    names: list[str]
    folder: Path

    def __len__(self) -> int:
        return len(self.names)


def read_dataset_info(root: Path) -> dict:
    """``dataset.json`` of ``root``, checked for the fields the reader relies on."""
    path = Path(root) / "dataset.json"
    if not path.is_file():
        raise FileNotFoundError(f"{path} not found: is {root} a data set made by 'avsi-data generate'?")
    try:
        info = json.loads(path.read_text())
    except json.JSONDecodeError as exc:
        raise ValueError(f"{path} is not valid JSON: {exc}") from None
    if info.get("version") != DATASET_VERSION:
        raise ValueError(
            f"{path}: data set version {info.get('version')!r} is not supported (expected {DATASET_VERSION})"
        )
    for key in ("width", "height"):
        if not isinstance(info.get(key), int) or info[key] < 1:
            raise ValueError(f"{path}: '{key}' must be a positive integer, got {info.get(key)!r}")
    return info


def resolve_split(path: Path, default_split: str = "val") -> tuple[Path, Path]:
    """(data set root, split folder) from either a data set root or one of its split folders."""
    path = Path(path)
    if (path / "dataset.json").is_file():
        return path, path / default_split
    if (path.parent / "dataset.json").is_file():
        return path.parent, path
    raise FileNotFoundError(
        f"{path} is neither a data set root nor a split folder (no dataset.json in it or its parent)"
    )


def _read_sample(folder: Path, input_mode: str, shape: tuple[int, int]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """One sample's (image, label, gt); ValueError says what is wrong with it."""
    missing = [f for f in NEEDED_FILES if not (folder / f).is_file()]
    if missing:
        raise ValueError(f"missing {missing}")
    bgr = cv2.imread(str(folder / "rgb.png"), cv2.IMREAD_COLOR)
    label = cv2.imread(str(folder / "mask.png"), cv2.IMREAD_GRAYSCALE)
    gt = cv2.imread(str(folder / "gt.png"), cv2.IMREAD_GRAYSCALE)
    for name, image in (("rgb.png", bgr), ("mask.png", label), ("gt.png", gt)):
        if image is None:
            raise ValueError(f"{name} is not a readable image")
        if image.shape[:2] != shape:
            raise ValueError(f"{name} is {image.shape[1]}x{image.shape[0]}, dataset.json says {shape[1]}x{shape[0]}")
    rgb = cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)
    return to_input_image(rgb, input_mode), label > 127, gt > 127


def load_split(root: Path, split: str, input_mode: str = "rgb", progress: bool = False) -> SegSplit:
    """Every usable sample of ``root/split`` in index order; incomplete ones skipped with a warning."""
    info = read_dataset_info(root)
    folder = Path(root) / split
    if not folder.is_dir():
        raise FileNotFoundError(f"split folder {folder} not found")
    shape = (info["height"], info["width"])
    samples = sorted(p for p in folder.iterdir() if p.is_dir() and p.name.isdigit())
    images, labels, gts, names, skipped = [], [], [], [], []
    for sample in tqdm(samples, desc=f"load {split}", unit="sample", disable=not progress, leave=False):
        try:
            image, label, gt = _read_sample(sample, input_mode, shape)
        except ValueError as exc:
            skipped.append(f"{sample.name}: {exc}")
            continue
        images.append(image)
        labels.append(label)
        gts.append(gt)
        names.append(sample.name)
    if skipped:
        shown = "; ".join(skipped[:5]) + ("; ..." if len(skipped) > 5 else "")
        print(f"warning: {folder}: skipped {len(skipped)} incomplete sample(s): {shown}", file=sys.stderr)
    if not names:
        raise ValueError(f"{folder}: no usable samples (folders like 000000/ holding {', '.join(NEEDED_FILES)})")
    return SegSplit(np.stack(images), np.stack(labels), np.stack(gts), names, folder)
