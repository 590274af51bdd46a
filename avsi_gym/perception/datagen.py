"""Segmentation data, collected the way the paper collected it (LUV), with domain randomisation.

Each *scene* is a fresh, settled AVSI episode (random vessel angle 0-30 deg,
shunt size, and every documented noise source: rim irregularity, holder
jitter); each scene is photographed from ``VIEWS_PER_SCENE`` randomised
*views*: lights, vessel / table / instrument colours, camera pose jitter,
instrument poses (occluding the rim), distractor objects, sensor noise. A view
is one sample: visible RGB, UV image, the LUV label, the ground-truth band,
structured-light depth, intrinsics and extrinsics.

Sample ``i`` of a split is view ``i % VIEWS_PER_SCENE`` of scene
``i // VIEWS_PER_SCENE``, and everything about it is drawn from
``SeedSequence([seed, split_id, scene])``: the validation split never shares a
seed with training, and any sample can be regenerated alone.
"""

from __future__ import annotations

import errno
import json
import os
import shutil
import sys
from collections.abc import Callable, Iterable, Iterator, Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path

import cv2
import gymnasium as gym
import mujoco
import numpy as np

from avsi_gym.perception.render import (
    ROI_CAMERA,
    Appearance,
    PerceptionCapture,
    capture,
    luv_label,
    structured_light_depth,
)
from avsi_gym.processes import pid_alive
from avsi_gym.scene.spec import MM, CameraSpec, NoiseSpec

FORMAT_VERSION = 1
VIEWS_PER_SCENE = 4
"""Views per settled scene: the scene (a model compile and 0.3 s of physics) is
the expensive part, a view is a few renders."""
SPLIT_IDS = {"train": 0, "val": 1}
SAMPLE_FILES = ("rgb.png", "uv.png", "mask.png", "gt.png", "depth.npy", "meta.json")

LATEX_PALETTE = np.array(
    [
        [0.93, 0.80, 0.30],  # the paper's yellow latex balloon
        [0.95, 0.88, 0.55],  # pale latex
        [0.86, 0.55, 0.52],  # tissue pink
        [0.70, 0.28, 0.25],  # vessel red
        [0.80, 0.62, 0.45],  # beige
    ]
)
DRAPE_PALETTE = np.array([[0.42, 0.45, 0.48], [0.25, 0.45, 0.55], [0.30, 0.50, 0.40], [0.55, 0.55, 0.55], [0.15, 0.15, 0.18]])


@dataclass(frozen=True)
class ViewSample:
    """One generated sample, ready to write."""

    capture: PerceptionCapture
    label: np.ndarray  # (H, W) bool, the LUV label
    depth: np.ndarray  # (H, W) float32 metres, structured-light noise, 0 = missing
    meta: dict


def sample_seed(seed: int, split: str, scene: int) -> np.random.SeedSequence:
    return np.random.SeedSequence([seed, SPLIT_IDS[split], scene])


def _make_scene_env(rng: np.random.Generator) -> gym.Env:
    env = gym.make(
        "AVSI/ShuntInsertion-v0",
        perception="oracle",
        vessel_angle_deg=float(rng.uniform(0.0, 30.0)),
        shunt_od_mm=float(rng.uniform(6.0, 15.0)),
        disable_env_checker=True,
    )
    env.reset(seed=int(rng.integers(2**31)))
    return env


def _jitter(colour: np.ndarray, rng: np.random.Generator, amount: float) -> np.ndarray:
    return np.clip(colour + rng.normal(scale=amount, size=3), 0.0, 1.0)


def _randomise_look(model: mujoco.MjModel, base: dict[str, np.ndarray], rng: np.random.Generator) -> None:
    """Colours, lights and the camera pose, from the model's saved originals in ``base``."""
    latex = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_MATERIAL, "latex")
    table = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_MATERIAL, "table")
    model.mat_rgba[latex, :3] = _jitter(LATEX_PALETTE[rng.integers(len(LATEX_PALETTE))], rng, 0.05)
    model.mat_rgba[table, :3] = np.clip(_jitter(DRAPE_PALETTE[rng.integers(len(DRAPE_PALETTE))], rng, 0.05) * 2.0, 0, 1)  # x2: the checker texture is ~0.4 grey
    model.geom_rgba[:, :3] = np.clip(base["geom_rgba"][:, :3] * rng.uniform(0.6, 1.3, size=(model.ngeom, 1)), 0, 1)
    if rng.random() < 0.5:  # mount and holders in another plastic
        mount = np.isin(model.geom_bodyid, [b for b in range(model.nbody) if model.body(b).name.startswith(("vessel_mount", "holder"))])
        model.geom_rgba[mount, :3] = rng.random(3)
    model.light_pos[:] = base["light_pos"] + rng.normal(scale=0.15, size=base["light_pos"].shape)
    model.light_dir[:] = base["light_dir"] + rng.normal(scale=0.25, size=base["light_dir"].shape)
    model.light_diffuse[:] = base["light_diffuse"] * rng.uniform(0.4, 1.4, size=(model.nlight, 1))
    model.vis.headlight.ambient[:] = rng.uniform(0.05, 0.35)
    model.vis.headlight.diffuse[:] = rng.uniform(0.1, 0.5)
    cam = model.camera(ROI_CAMERA).id
    model.cam_pos[cam] = base["cam_pos"] + rng.normal(scale=3 * MM, size=3)
    tilt = np.zeros(4)
    axis = rng.normal(size=3)
    mujoco.mju_axisAngle2Quat(tilt, axis / np.linalg.norm(axis), float(np.deg2rad(rng.normal(scale=0.8))))
    q = np.zeros(4)
    mujoco.mju_mulQuat(q, tilt, base["cam_quat"])
    model.cam_quat[cam] = q / np.linalg.norm(q)  # MuJoCo does not renormalise camera quaternions


def _pose_instruments(env: gym.Env, base_qpos: np.ndarray, rng: np.random.Generator) -> None:
    """Put the arms where they are during the task: PSM1 near the rim, PSM2's shunt above it.

    Render-only: joint positions are set and kinematics recomputed, no physics steps.
    """
    sim = env.unwrapped.sim
    m, d = sim.model, sim.data
    q = m.jnt_qposadr
    d.qpos[:] = base_qpos  # every view starts from the settled scene, whatever the last one did
    mujoco.mj_forward(m, d)
    rim = sim.rim_points()
    centre = rim.mean(axis=0)
    targets = {
        "psm1": rim[rng.integers(len(rim))] + rng.normal(scale=4 * MM, size=3) + [0, 0, rng.uniform(0, 12 * MM)],
        "psm2": centre + rng.normal(scale=8 * MM, size=3) + [0, 0, rng.uniform(8 * MM, 30 * MM)],
    }
    for name, target in targets.items():
        if rng.random() < 0.25:  # sometimes the arm stays at its start pose
            continue
        for axis, value in zip("xyz", target - sim.base_pos[name]):
            d.qpos[q[m.joint(f"{name}_{axis}").id]] = value
        for angle in ("yaw", "pitch", "roll"):
            d.qpos[q[m.joint(f"{name}_{angle}").id]] = rng.normal(scale=0.4)
    sim._place_shunt_in_jaw()
    mujoco.mj_forward(m, d)


def _distractor_painter(rng: np.random.Generator, centre: np.ndarray):
    """Render-only objects around the vessel: gauze, clips, tool parts, odd colours."""
    n = int(rng.integers(0, 5))
    shapes = []
    for _ in range(n):
        kind = rng.choice([mujoco.mjtGeom.mjGEOM_SPHERE, mujoco.mjtGeom.mjGEOM_BOX, mujoco.mjtGeom.mjGEOM_CAPSULE])
        size = rng.uniform(1.5, 6.0, size=3) * MM
        offset = rng.uniform(-22, 22, size=3) * MM
        offset[2] = rng.uniform(-15, 5) * MM
        rgba = np.append(rng.random(3), 1.0).astype(np.float32)
        mat = np.zeros(9)
        mujoco.mju_quat2Mat(mat, _random_quat(rng))
        shapes.append((kind, size, centre + offset, mat, rgba))

    def decorate(scene: mujoco.MjvScene) -> None:
        for kind, size, pos, mat, rgba in shapes:
            if scene.ngeom >= scene.maxgeom:
                return
            g = scene.geoms[scene.ngeom]
            mujoco.mjv_initGeom(g, kind, size, pos, mat, rgba)
            g.category = mujoco.mjtCatBit.mjCAT_DECOR
            g.segid, g.objid = scene.ngeom, -1  # its own segment, not the band
            scene.ngeom += 1

    return decorate


def _random_quat(rng: np.random.Generator) -> np.ndarray:
    q = rng.normal(size=4)
    return q / np.linalg.norm(q)


def _sensor_noise(image: np.ndarray, rng: np.random.Generator, sigma: float) -> np.ndarray:
    noisy = image.astype(np.float32) + rng.normal(scale=sigma, size=image.shape)
    return np.clip(noisy, 0, 255).astype(np.uint8)


def render_view(env: gym.Env, renderer: mujoco.Renderer, base: dict, rng: np.random.Generator) -> ViewSample:
    """One randomised view of an already settled scene."""
    sim = env.unwrapped.sim
    _randomise_look(sim.model, base, rng)
    _pose_instruments(env, base["qpos"], rng)
    appearance = Appearance(
        paint_tint=float(rng.uniform(0.0, 0.3)), uv_ambient=float(rng.uniform(0.03, 0.12)), glow=float(rng.uniform(0.6, 1.0))
    )
    decorate = _distractor_painter(rng, sim.rim_points().mean(axis=0))
    cap = capture(renderer, sim.model, sim.data, sim.rim_points(), appearance, with_uv=True, decorate=decorate)
    rgb = _sensor_noise(cap.rgb, rng, float(rng.uniform(0.0, 6.0)))
    if rng.random() < 0.3:
        rgb = cv2.GaussianBlur(rgb, (3, 3), float(rng.uniform(0.3, 1.0)))
    uv = _sensor_noise(cap.uv, rng, float(rng.uniform(2.0, 8.0)))
    cap = replace(cap, rgb=rgb, uv=uv)
    depth = structured_light_depth(cap.depth, rng, NoiseSpec().depth_sigma)
    rim = sim.rim_points()
    meta = {
        "K": cap.K.tolist(),
        "T_world_cam": cap.T_world_cam.tolist(),
        "vessel_angle_deg": float(np.rad2deg(sim.spec.vessel_angle)),
        "shunt_od_mm": float(sim.spec.shunt.outer_diameter / MM),
        "rim_points_world": rim.tolist(),
        "fixed_points_world": sim.holder_points().tolist(),
        "appearance": {k: getattr(appearance, k) for k in ("paint_tint", "uv_ambient", "glow")},
    }
    return ViewSample(cap, luv_label(uv), depth, meta)


def _scene_originals(model: mujoco.MjModel, data: mujoco.MjData) -> dict[str, np.ndarray]:
    """What the views change, as it was after the settle, so each view starts from it."""
    cam = model.camera(ROI_CAMERA).id
    return {
        "qpos": data.qpos.copy(),
        "geom_rgba": model.geom_rgba.copy(),
        "light_pos": model.light_pos.copy(),
        "light_dir": model.light_dir.copy(),
        "light_diffuse": model.light_diffuse.copy(),
        "cam_pos": model.cam_pos[cam].copy(),
        "cam_quat": model.cam_quat[cam].copy(),
    }


def _tmp_name(index: int) -> str:
    """A writer's temp folder of sample ``index``; the pid tells debris of dead writers."""
    return f"{index:06d}.tmp{os.getpid()}"


def rim_files(sample: ViewSample) -> dict[str, np.ndarray]:
    """A rim sample's files: PNG images (RGB or single channel) and the depth array."""
    cap = sample.capture
    return {"rgb.png": cap.rgb, "uv.png": cap.uv, "mask.png": sample.label.astype(np.uint8) * 255,
            "gt.png": cap.band_gt.astype(np.uint8) * 255, "depth.npy": sample.depth}  # fmt: skip


def write_sample(folder: Path, sample: ViewSample, meta_extra: dict) -> bool:
    """Write a rim sample atomically (:func:`write_files`)."""
    return write_files(folder, rim_files(sample), {**sample.meta, **meta_extra})


def _write_file(path: Path, array: np.ndarray) -> None:
    if path.suffix == ".npy":
        np.save(path, array)
    elif array.ndim == 3:
        cv2.imwrite(str(path), cv2.cvtColor(array, cv2.COLOR_RGB2BGR))
    else:
        cv2.imwrite(str(path), array)


def write_files(folder: Path, files: dict[str, np.ndarray], meta: dict) -> bool:
    """Write a sample's ``files`` (name -> array: ``.png`` RGB or single channel, ``.npy``) and
    ``meta.json`` atomically: a temp folder renamed into place, so a crash never leaves half a sample.

    Returns False when another generator renamed the same sample into place first: it
    made the same bytes (same seed), so ours is dropped rather than raising.
    """
    tmp = folder.with_name(_tmp_name(int(folder.name)))
    shutil.rmtree(tmp, ignore_errors=True)
    try:
        tmp.mkdir(parents=True)
        for name, array in files.items():
            _write_file(tmp / name, array)
        (tmp / "meta.json").write_text(json.dumps(meta))
        try:
            tmp.rename(folder)
        except OSError as exc:
            if exc.errno not in (errno.ENOTEMPTY, errno.EEXIST):
                raise
            return False  # another generator's copy is in place
        return True
    finally:
        shutil.rmtree(tmp, ignore_errors=True)  # gone after the rename; ours when it failed


@dataclass(frozen=True)
class SampleLayout:
    """The files of one kind of sample and what :func:`sample_problem` checks in them."""

    files: tuple[str, ...]
    png_channels: dict[str, int]
    meta_fields: tuple[str, ...]


def sample_complete(folder: Path, layout: SampleLayout | None = None) -> bool:
    """Every file of a sample is there (``sample_problem`` also checks what is in them)."""
    files = SAMPLE_FILES if layout is None else layout.files
    return folder.is_dir() and all((folder / f).is_file() for f in files)


PNG_END = b"\x00\x00\x00\x00IEND\xaeB`\x82"
"""The last 12 bytes of every PNG: a file cut short (a full disk, a power loss) lacks them."""
META_FIELDS = ("K", "T_world_cam", "vessel_angle_deg", "shunt_od_mm", "rim_points_world", "fixed_points_world",
               "split", "index", "scene", "seed")  # fmt: skip
PNG_CHANNELS = {"rgb.png": 3, "uv.png": 3, "mask.png": 1, "gt.png": 1}
RIM_LAYOUT = SampleLayout(SAMPLE_FILES, PNG_CHANNELS, META_FIELDS)


def _png_problem(path: Path, size: int, channels: int) -> str | None:
    data = path.read_bytes()
    if not data.endswith(PNG_END):  # checked first: libpng would print an error for a cut file
        return f"{path.name} is cut short ({len(data)} bytes, no PNG end)"
    image = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_UNCHANGED)
    if image is None:
        return f"{path.name} does not decode"
    if image.shape[:2] != (size, size) or (image.shape[2] if image.ndim == 3 else 1) != channels:
        return f"{path.name} is {image.shape}, not {size}x{size}x{channels}"
    return None


def _meta_problem(path: Path, expected: dict, fields: Sequence[str]) -> str | None:
    try:
        meta = json.loads(path.read_text())
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        return f"meta.json is not JSON ({exc})"
    if not isinstance(meta, dict):
        return "meta.json is not a JSON object"
    missing = [k for k in fields if k not in meta]
    if missing:
        return f"meta.json lacks {', '.join(missing)}"
    wrong = {k: meta[k] for k, v in expected.items() if meta[k] != v}
    return f"meta.json is of another sample ({wrong})" if wrong else None


def _depth_problem(path: Path, size: int) -> str | None:
    try:
        depth = np.load(path, allow_pickle=False)
    except (OSError, ValueError, EOFError) as exc:
        return f"depth.npy does not load ({exc or 'empty'})"
    if depth.dtype != np.float32 or depth.shape != (size, size):
        return f"depth.npy is {depth.dtype} {depth.shape}, not float32 ({size}, {size})"
    return None


def sample_problem(folder: Path, size: int, expected_meta: dict, layout: SampleLayout = RIM_LAYOUT) -> str | None:
    """What is wrong with a sample folder, or None for one ``write_sample`` wrote whole.

    Decodes every PNG, loads the depth and parses meta.json (``expected_meta``: fields
    it must hold, e.g. its split, index and seed): files can be cut short or emptied by
    a full disk or a power loss even though the folder was renamed into place whole.
    """
    if not folder.is_dir():
        return "missing"
    missing = [f for f in layout.files if not (folder / f).is_file()]
    if missing:
        return f"lacks {', '.join(missing)}"
    try:
        problems = [_png_problem(folder / name, size, ch) for name, ch in layout.png_channels.items()]
        problems += [_depth_problem(folder / "depth.npy", size),
                     _meta_problem(folder / "meta.json", expected_meta, layout.meta_fields)]  # fmt: skip
    except OSError as exc:
        return f"cannot be read ({exc})"
    return next((p for p in problems if p), None)


def _debris_pid(name: str) -> int | None:
    """The writer pid in a temp folder's name (``000012.tmp345``, ``000012.tmp345.broken``)."""
    _, sep, rest = name.partition(".tmp")
    digits = rest.split(".")[0]
    return int(digits) if sep and digits.isdigit() else None


def remove_debris(split_dir: Path, indices: Sequence[int]) -> None:
    """Temp folders of ``indices`` left by writers that died (a live generator's are kept)."""
    for i in indices:
        for tmp in split_dir.glob(f"{i:06d}.tmp*"):
            pid = _debris_pid(tmp.name)
            if pid is not None and (pid == os.getpid() or not pid_alive(pid)):
                shutil.rmtree(tmp, ignore_errors=True)


def _discard(folder: Path, problem: str) -> None:
    """Move a broken sample out of the way (atomically: a second generator may be looking) and delete it."""
    print(f"{folder}: {problem}; regenerating it", file=sys.stderr)
    aside = folder.with_name(_tmp_name(int(folder.name)) + ".broken")
    shutil.rmtree(aside, ignore_errors=True)
    try:
        folder.rename(aside)
    except FileNotFoundError:
        return  # another generator moved it first
    shutil.rmtree(aside, ignore_errors=True)


def _rim_view(env: gym.Env, renderer: mujoco.Renderer, base: dict, rng: np.random.Generator) -> tuple[dict, dict]:
    sample = render_view(env, renderer, base, rng)
    return rim_files(sample), sample.meta


@dataclass(frozen=True)
class DataKind:
    """One kind of data set: what each view renders and writes (the rim's, or the tools' of
    :mod:`avsi_gym.perception.tool_data`); scenes, seeds, resuming and atomic writes are shared."""

    name: str
    layout: SampleLayout
    originals: Callable[[mujoco.MjModel, mujoco.MjData], dict]
    """What the views change, as it was after the settle (each view starts from it)."""
    render_view: Callable[[gym.Env, mujoco.Renderer, dict, np.random.Generator], tuple[dict, dict]]
    """One randomised view: its files (name -> array) and its meta."""
    info: dict = field(default_factory=dict)
    """Fields of dataset.json beyond the shared ones (the rim's has none, as before kinds)."""


RIM = DataKind("rim", RIM_LAYOUT, _scene_originals, _rim_view)


def scene_indices(scene: int, n_samples: int) -> list[int]:
    """The sample indices of ``scene`` in a split of ``n_samples``."""
    return list(range(scene * VIEWS_PER_SCENE, min((scene + 1) * VIEWS_PER_SCENE, n_samples)))


def scene_problems(root: Path, split: str, scene: int, n_samples: int, seed: int, kind: DataKind = RIM) -> dict[int, str]:
    """The samples of one scene that are missing or broken, each with what is wrong (dead
    writers' temporary folders are removed first)."""
    indices = scene_indices(scene, n_samples)
    remove_debris(root / split, indices)
    size = CameraSpec().roi_px
    problems = {i: sample_problem(root / split / f"{i:06d}", size, {"split": split, "index": i, "seed": seed}, kind.layout)
                for i in indices}  # fmt: skip
    return {i: p for i, p in problems.items() if p}


def render_scene(split: str, scene: int, n_samples: int, seed: int, kind: DataKind, indices: Sequence[int]) -> Iterator[tuple[int, dict, dict]]:
    """Render the views ``indices`` of one scene: ``(index, files, meta)`` each, nothing written.

    The whole scene is drawn from its seed and every view from its own, so a view is the same
    whichever others are rendered with it (resuming renders exactly what was missing).
    """
    scene_seq, *view_seqs = sample_seed(seed, split, scene).spawn(1 + VIEWS_PER_SCENE)
    env = _make_scene_env(np.random.default_rng(scene_seq))
    cam = CameraSpec()
    renderer = mujoco.Renderer(env.unwrapped.sim.model, cam.roi_px, cam.roi_px)
    try:
        base = kind.originals(env.unwrapped.sim.model, env.unwrapped.sim.data)
        for i in scene_indices(scene, n_samples):
            view_rng = np.random.default_rng(view_seqs[i % VIEWS_PER_SCENE])  # every view's, drawn or not
            if i not in indices:
                continue
            files, meta = kind.render_view(env, renderer, base, view_rng)
            yield i, files, {**meta, "split": split, "index": i, "scene": scene, "seed": seed}
    finally:
        renderer.close()
        env.close()


def write_samples(root: Path, split: str, samples: Iterable[tuple[int, dict, dict]], problems: dict[int, str]) -> int:
    """Write rendered samples in place of the missing or broken ones; returns how many were written."""
    written = 0
    for i, files, meta in samples:
        folder = root / split / f"{i:06d}"
        if problems[i] != "missing":
            _discard(folder, problems[i])
        written += write_files(folder, files, meta)
    return written


def generate_scene(root: Path, split: str, scene: int, n_samples: int, seed: int, kind: DataKind = RIM) -> int:
    """Write the missing or broken samples of one scene; returns how many were written.

    The whole scene is re-drawn from its seed, so resuming regenerates exactly
    the samples an interrupted run would have written. Safe beside another
    generator on the same folder: both write the same bytes, the first rename wins.
    """
    problems = scene_problems(root, split, scene, n_samples, seed, kind)
    if not problems:
        return 0
    return write_samples(root, split, render_scene(split, scene, n_samples, seed, kind, sorted(problems)), problems)


def write_dataset_json(root: Path, n_train: int, n_val: int, seed: int, kind: DataKind = RIM) -> None:
    cam = CameraSpec()
    info = {
        "version": FORMAT_VERSION,
        "width": cam.roi_px,
        "height": cam.roi_px,
        "roi_size_m": cam.roi_size,
        "seed": seed,
        "n_train": n_train,
        "n_val": n_val,
        "views_per_scene": VIEWS_PER_SCENE,
        "files": list(kind.layout.files),
        **kind.info,
    }
    root.mkdir(parents=True, exist_ok=True)
    path = root / "dataset.json"
    if path.exists():
        try:
            old = json.loads(path.read_text())
        except json.JSONDecodeError as exc:
            raise ValueError(f"{path} is not valid JSON ({exc}); move it aside to regenerate it") from None
        clash = {k: (old.get(k), v) for k, v in info.items() if k in ("version", "width", "height", "seed") and old.get(k) != v}
        if old.get("kind", "rim") != kind.name:  # the rim's dataset.json has no kind
            clash["kind"] = (old.get("kind", "rim"), kind.name)
        if clash:
            raise ValueError(f"{root} holds a dataset made with other settings {clash}; use another --out")
    # Atomic: a second generator on the folder reads it, and must never see it half written.
    tmp = path.with_name(f".dataset.json.tmp{os.getpid()}")
    try:
        tmp.write_text(json.dumps(info, indent=2))
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)


def read_sample(folder: Path) -> dict:
    """One sample back as arrays: rgb, uv (RGB uint8), mask, gt (bool), depth, meta."""
    folder = Path(folder)
    if not sample_complete(folder):
        missing = [f for f in SAMPLE_FILES if not (folder / f).is_file()]
        raise FileNotFoundError(f"{folder} is not a complete sample (missing {missing})")
    rgb = cv2.cvtColor(cv2.imread(str(folder / "rgb.png"), cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB)
    uv = cv2.cvtColor(cv2.imread(str(folder / "uv.png"), cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB)
    return {
        "rgb": rgb,
        "uv": uv,
        "mask": cv2.imread(str(folder / "mask.png"), cv2.IMREAD_GRAYSCALE) > 127,
        "gt": cv2.imread(str(folder / "gt.png"), cv2.IMREAD_GRAYSCALE) > 127,
        "depth": np.load(folder / "depth.npy"),
        "meta": json.loads((folder / "meta.json").read_text()),
    }


def sample_folders(split_dir: Path, layout: SampleLayout | None = None) -> list[Path]:
    """The complete samples of a split folder, in index order."""
    return sorted(p for p in Path(split_dir).iterdir() if p.name.isdigit() and sample_complete(p, layout))
