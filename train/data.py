"""``avsi-data generate``: LUV-style segmentation data from the simulator.

    avsi-data generate --n 3200 --val 805 --out data/ [--kind rim|tools] [--workers W] [--seed S]
                       [--backend ray [--address HOST:PORT]]

Writes ``data/dataset.json`` and one folder per sample under ``data/train/`` and
``data/val/``: the rim's LUV-labelled views (``--kind rim``, the default; format:
``avsi_gym.perception.datagen``) or crops of the shunt and the instruments with their classes
(``--kind tools``; ``avsi_gym.perception.tool_data``). Re-running the same
command resumes: finished samples are kept, missing or broken ones (a PNG cut
short, a meta.json that does not parse, an empty depth file) are made again,
and a sample is never half written. Two generators on one folder share the
work: they write the same bytes, and the first to rename a sample into place wins.

``--backend ray`` renders each scene that lacks a sample as a Ray task on a cluster
(:mod:`avsi_gym.distributed`); the task returns the rendered views and this process writes
them, so the workers need no access to ``--out``. The bytes are those of the local backend.
"""

from __future__ import annotations

import argparse
import multiprocessing as mp
import sys
from collections.abc import Sequence
from contextlib import closing, nullcontext
from pathlib import Path

from tqdm import tqdm

from avsi_gym.cli import non_negative_int, positive_int
from avsi_gym.distributed import RayUnavailable, add_backend_arguments, check_backend_arguments, ray_session, run_tasks
from avsi_gym.perception.datagen import (
    VIEWS_PER_SCENE,
    generate_scene,
    render_scene,
    scene_indices,
    scene_problems,
    write_dataset_json,
    write_samples,
)
from avsi_gym.perception.tool_data import KINDS


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="avsi-data", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = parser.add_subparsers(dest="command", required=True)
    gen = sub.add_parser("generate", help="render training and validation samples")
    gen.add_argument("--n", type=non_negative_int, default=3200, help="training samples (default 3200, as the paper)")
    gen.add_argument("--val", type=non_negative_int, default=805, help="held-out samples (default 805, as the paper)")
    gen.add_argument("--out", type=Path, required=True, help="dataset folder")
    gen.add_argument("--workers", type=positive_int, default=None,
                     help="processes (default: all cores); with --backend ray, scenes at once (default: all the cluster takes)")  # fmt: skip
    gen.add_argument("--seed", type=int, default=0, help="base seed; validation seeds never overlap training")
    gen.add_argument("--kind", choices=sorted(KINDS), default="rim",
                     help="rim: the paper's LUV-labelled rim views (default); tools: the shunt and instruments")  # fmt: skip
    gen.add_argument("--no-progress", action="store_true", help="no progress bar")
    add_backend_arguments(gen, "scene")
    return parser


def _job(args: tuple[str, str, int, int, int, str]) -> tuple[int, int]:
    root, split, scene, n, seed, kind = args
    return generate_scene(Path(root), split, scene, n, seed, KINDS[kind]), len(scene_indices(scene, n))


def _render(split: str, scene: int, n: int, seed: int, kind: str, indices: list[int]) -> list[tuple[int, dict, dict]]:
    """A Ray task: the views ``indices`` of one scene, rendered."""
    return list(render_scene(split, scene, n, seed, KINDS[kind], indices))


def _generate_on_ray(ray, out: Path, jobs: list[tuple[str, str, int, int, int, str]], workers: int | None, bar: tqdm) -> int:
    """Check every scene here, render the ones that lack samples as Ray tasks, write what they return."""
    problems = {}
    for _, split, scene, n, seed, kind in jobs:
        problems[split, scene] = scene_problems(out, split, scene, n, seed, KINDS[kind])
        if not problems[split, scene]:
            bar.update(len(scene_indices(scene, n)))
    todo = [(split, scene, n, seed, kind, sorted(problems[split, scene]))
            for _, split, scene, n, seed, kind in jobs if problems[split, scene]]  # fmt: skip
    written = 0
    stream = run_tasks(ray, _render, todo, in_flight=workers)
    with closing(stream):
        for k, samples in stream:
            split, scene, n = todo[k][:3]
            written += write_samples(out, split, samples, problems[split, scene])
            bar.update(len(scene_indices(scene, n)))
    return written


def generate(out: Path, n_train: int, n_val: int, workers: int | None, seed: int, progress: bool = True, kind: str = "rim",
             ray=None) -> int:  # fmt: skip
    """Make every missing sample of a data set of ``kind`` (rim or tools); returns how many were written this run.

    ``workers``: processes (None: all cores); with ``ray`` (a connected ``ray`` module), scenes
    rendered at once on the cluster (None: as many as it takes)."""
    write_dataset_json(out, n_train, n_val, seed, KINDS[kind])
    jobs = [
        (str(out), split, scene, n, seed, kind)
        for split, n in (("train", n_train), ("val", n_val))
        for scene in range(-(-n // VIEWS_PER_SCENE))
    ]
    written = 0
    bar = tqdm(total=n_train + n_val, unit="sample", disable=not progress, desc="avsi-data")
    if ray is not None:
        written = _generate_on_ray(ray, out, jobs, workers, bar)
    elif (workers or mp.cpu_count()) == 1:
        results = map(_job, jobs)
        for w, n in results:
            written += w
            bar.update(n)
    else:
        # spawn: each worker gets its own EGL context and MuJoCo state.
        with mp.get_context("spawn").Pool(workers or mp.cpu_count()) as pool:
            for w, n in pool.imap_unordered(_job, jobs):
                written += w
                bar.update(n)
    bar.close()
    return written


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(sys.argv[1:] if argv is None else argv)
    check_backend_arguments(parser, args)
    try:
        with ray_session(args.address, num_cpus=args.workers) if args.backend == "ray" else nullcontext() as ray:
            written = generate(args.out, args.n, args.val, args.workers, args.seed, progress=not args.no_progress,
                               kind=args.kind, ray=ray)  # fmt: skip
    except RayUnavailable as exc:
        print(f"avsi-data generate: error: {exc}", file=sys.stderr)
        return 2
    except ValueError as exc:  # --out holds a data set of other settings
        print(f"avsi-data generate: error: {exc}", file=sys.stderr)
        return 2
    except OSError as exc:  # a full disk, an --out that cannot be written: the samples written stay
        print(f"avsi-data generate: error: {exc}; rerun the same command to resume", file=sys.stderr)
        return 1
    kept = args.n + args.val - written
    print(f"{args.out}: {args.n} train + {args.val} val samples of {args.kind} ({written} written now, {kept} already there)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
