"""``bimloc-pipeline``: the offline pipeline's command line, one subcommand per stage.

    bimloc-pipeline rooms      MODEL.ifc [--out DIR]   -> DIR/spaces.json
    bimloc-pipeline viewpoints MODEL.ifc [--out DIR]   -> DIR/poses.csv
    bimloc-pipeline render     MODEL.ifc [--out DIR]   -> DIR/{rgb,depth,semantic}/
    bimloc-pipeline queries    MODEL.ifc [--out DIR]   -> DIR/queries/ (--queries-dir NAME: DIR/NAME/)
    bimloc-pipeline dataset    MODEL.ifc [--out DIR]   -> DIR/manifest.json (+ validation, --tar)
    bimloc-pipeline all        MODEL.ifc --preset tiny --out DIR
    bimloc-pipeline mesh       MODEL.ifc --out DIR     -> DIR/mesh.ply (+ manifest.mesh, validation)
    bimloc-pipeline coverage   MODEL.ifc [--samples N] -> how many photo poses have a keyframe like them
    bimloc-pipeline register   CAPTURE --pairs PAIRS.csv --out DIR  -> DIR: the capture in BIM coordinates
    bimloc-pipeline capture-sim MODEL.ifc --poses POSES.csv --out DIR -> DIR: a simulated phone capture
    bimloc-pipeline train      DATASET --preset cpu --out DIR   -> DIR/<tag>.onnx, model card, report
    bimloc-pipeline evaluate   MODEL.onnx|CKPT.pt DATASET --out DIR  -> DIR/evaluation.json + plots
    bimloc-pipeline export     CHECKPOINT.pt --out FILE.onnx    -> FILE.onnx + FILE.model-card.json

``DIR`` (default ``out/<model-stem>-<preset>``) is itself a keyframe dataset (format v1), and
``DIR/queries`` the matching query dataset. ``train``/``evaluate``/``export`` (PoseNet, torch)
live in the same environment: torch runs with bpy's numpy 1.26.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import logging
import sys
import time
from pathlib import Path

from .presets import PRESETS, CameraConfig, Preset, get_preset

log = logging.getLogger("bimloc_pipeline")

STAGES = ("rooms", "viewpoints", "render", "queries", "dataset", "all")
POSENET_STAGES = ("train", "evaluate", "export")
MESH_STAGE = "mesh"
COVERAGE_STAGE = "coverage"
REGISTER_STAGE = "register"
CAPTURE_SIM_STAGE = "capture-sim"


def directory_name(text: str) -> str:
    """A directory directly under ``--out``: one path component, no ``..``."""
    if text in ("", ".", "..") or "/" in text or "\\" in text:
        raise argparse.ArgumentTypeError(f"{text!r} must name a directory directly under --out")
    return text


def apply_overrides(preset: Preset, args: argparse.Namespace) -> tuple[Preset, dict]:
    """Command-line overrides of a preset; returns the new preset and what changed."""
    changed: dict[str, object] = {}
    cam = preset.camera
    if args.width or args.height:
        w = args.width or cam.width
        h = args.height or round(w * cam.height / cam.width)
        cam = CameraConfig(w, h, cam.hfov_deg)
        changed.update(width=w, height=h)
    vp = preset.viewpoints
    for key in (
        "spacing",
        "orientations",
        "offset",
        "max_positions",
        "corner_distance",
        "inner_fallback_share",
    ):
        value = getattr(args, key)
        if value is not None:
            vp = dataclasses.replace(vp, **{key: value})
            changed[key] = value
    q = preset.queries
    if args.queries is not None:
        q = dataclasses.replace(q, count=args.queries)
        changed["queries"] = args.queries
    query_camera = preset.query_camera
    if getattr(args, "query_width", None):
        base = query_camera or cam
        qw = args.query_width
        query_camera = CameraConfig(qw, round(qw * base.height / base.width), base.hfov_deg)
        changed["query_width"] = qw
    if getattr(args, "query_texture_seed", None) is not None:
        q = dataclasses.replace(q, texture_seed=args.query_texture_seed)
        changed["query_texture_seed"] = args.query_texture_seed
    if getattr(args, "query_samples", None):
        q = dataclasses.replace(q, render=dataclasses.replace(q.render, samples=args.query_samples))
        changed["query_samples"] = args.query_samples
    seed = preset.seed if args.seed is None else args.seed
    if args.seed is not None:
        changed["seed"] = args.seed
    # queries follow the keyframe camera unless the preset gives them their own
    return (
        dataclasses.replace(
            preset, camera=cam, query_camera=query_camera, viewpoints=vp, queries=q, seed=seed
        ),
        changed,
    )


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="bimloc-pipeline", description=__doc__.split("\n\n")[0])
    sub = parser.add_subparsers(dest="stage", required=True)
    helps = {
        "all": "run every stage",
        COVERAGE_STAGE: "measure the viewpoint layout's coverage (no rendering)",
    }
    for stage in (*STAGES, COVERAGE_STAGE):
        p = sub.add_parser(stage, help=helps.get(stage, f"run the {stage} stage"))
        p.add_argument("model", type=Path, help="the IFC file (IFC2X3 or IFC4)")
        p.add_argument("--preset", default="demo", choices=sorted(PRESETS), help="named configuration")
        p.add_argument("--out", type=Path, help="output directory (default out/<model-stem>-<preset>)")
        p.add_argument("--overwrite", action="store_true", help="re-render frames that already exist")
        p.add_argument("--tar", action="store_true", help="also pack the keyframes as <out>.tar")
        p.add_argument("--seed", type=int, help="override the preset's seed")
        p.add_argument("--width", type=int, help="override the image width (height keeps the aspect)")
        p.add_argument("--height", type=int, help="override the image height")
        p.add_argument(
            "--query-width",
            type=int,
            dest="query_width",
            help="image width of the query photos (same field of view and aspect; default: the keyframes')",
        )
        p.add_argument(
            "--query-samples", type=int, dest="query_samples", help="path-tracing samples per query pixel"
        )
        if stage in ("queries", "dataset", "all"):
            p.add_argument(
                "--query-texture-seed",
                type=int,
                dest="query_texture_seed",
                help="seed of the queries' surface patterns (default: the keyframes'); poses and tints stay",
            )
            p.add_argument(
                "--queries-dir",
                type=directory_name,
                default="queries",
                dest="queries_dir",
                help="the query set's directory under --out (default queries), e.g. queries-retextured",
            )
        p.add_argument("--spacing", type=float, help="override the viewpoint spacing (m)")
        p.add_argument("--offset", type=float, help="override the inward offset (m)")
        p.add_argument("--orientations", type=int, help="override the orientations per position")
        p.add_argument("--max-positions", type=int, dest="max_positions", help="keep the first N positions")
        p.add_argument(
            "--corner-distance",
            type=float,
            dest="corner_distance",
            help="a view into each room corner from this far from both walls (m)",
        )
        p.add_argument(
            "--inner-fallback-share",
            type=float,
            dest="inner_fallback_share",
            help="an inner loop at this share of the inradius in rooms too narrow for the preset's",
        )
        p.add_argument("--queries", type=int, help="override the number of query views")
        if stage == COVERAGE_STAGE:
            p.add_argument(
                "--samples",
                type=int,
                default=300,
                help="photo poses, drawn off the layout's wall and inner loops (the added corner views "
                "and narrow rooms' loops left out), so that layouts with the same loops are compared "
                "on the same photos (default 300)",
            )
            p.add_argument(
                "--photos",
                type=Path,
                help="a query set (manifest.json, poses.csv): measure its photos, one row each, "
                "instead of drawing photo poses",
            )
            p.add_argument(
                "--keyframes",
                type=Path,
                help="with --photos: an existing keyframe set's poses and camera instead of the "
                "preset's layout",
            )
        p.add_argument("-v", "--verbose", action="store_true")
    p = sub.add_parser(MESH_STAGE, help="write DIR/mesh.ply (and manifest.mesh) into an existing dataset")
    p.add_argument("model", type=Path, help="the IFC file the dataset was rendered from")
    p.add_argument("--out", type=Path, required=True, help="the keyframe dataset's directory")
    p.add_argument("--no-validate", action="store_false", dest="validate", help="skip the validation")
    p.add_argument("-v", "--verbose", action="store_true")
    add_posenet_parsers(sub)
    add_capture_parsers(sub)
    return parser


def add_capture_parsers(sub) -> None:
    from .capture import CaptureConfig
    from .register import RegistrationConfig, Up

    reg, sim = RegistrationConfig(), CaptureConfig()
    p = sub.add_parser(
        REGISTER_STAGE, help="bring a capture (a keyframe set in its own frame) into BIM coordinates"
    )
    p.add_argument("capture", type=Path, help="a keyframe dataset whose poses are in the capture's frame")
    p.add_argument(
        "--pairs",
        type=Path,
        required=True,
        help="CSV: capture_x,capture_y,capture_z,bim_x,bim_y,bim_z[,name]",
    )
    p.add_argument(
        "--out", type=Path, required=True, help="the registered dataset's directory (must be empty)"
    )
    p.add_argument(
        "--up",
        choices=[u.value for u in Up],
        default=reg.up.value,
        help="the capture's up axis: y (ARKit/ARCore) or z: solve yaw + translation; none: a full rotation",
    )
    p.add_argument(
        "--max-residual-m",
        type=float,
        default=reg.max_residual_m,
        dest="max_residual_m",
        help="refuse when a pair lands further than this from its BIM point (m)",
    )
    p.add_argument(
        "--allow-scale", action="store_true", dest="allow_scale", help="solve and apply a scale too"
    )
    p.add_argument(
        "--spaces", type=Path, help="a spaces.json in BIM coordinates to put into the registered set"
    )
    p.add_argument(
        "--compare-to", type=Path, dest="compare_to", help="poses.csv in BIM coordinates: report the error"
    )
    p.add_argument("--overwrite", action="store_true", help="replace --out if it exists")
    p.add_argument("-v", "--verbose", action="store_true")
    p = sub.add_parser(
        CAPTURE_SIM_STAGE, help="simulate a phone's RGB-D capture of the building at given poses"
    )
    p.add_argument("model", type=Path, help="the IFC file")
    p.add_argument("--poses", type=Path, required=True, help="poses.csv (format v1) in BIM coordinates")
    p.add_argument("--out", type=Path, required=True, help="the capture's directory")
    p.add_argument(
        "--preset", default="demo", choices=sorted(PRESETS), help="camera field of view, render settings"
    )
    for flag, kind, helptext in (
        ("width", int, "RGB width (the preset camera's field of view and aspect)"),
        ("texture-seed", int, "seed of the surface patterns (the 'real building': as --query-texture-seed)"),
        ("depth-width", int, "depth map width (same aspect; a phone's is 256 beside 1920)"),
        ("depth-sigma-m", float, "depth noise, metres (manifest depth.sigma_m)"),
        ("depth-holes", float, "fraction of depth pixels zeroed in small blobs"),
        ("pair-noise-m", float, "noise of the pairs' capture coordinates, metres per axis"),
        ("pair-count", int, "how many room corners go into pairs.csv"),
        ("seed", int, "seed of the capture frame, the pairs and the depth noise"),
    ):
        dest = flag.replace("-", "_")
        p.add_argument(
            f"--{flag}",
            type=kind,
            dest=dest,
            default=getattr(sim, dest),
            help=f"{helptext} (default {getattr(sim, dest)})",
        )
    p.add_argument("--samples", type=int, help="Cycles samples per pixel (default: the preset's keyframes')")
    p.add_argument("--overwrite", action="store_true", help="re-render frames that already exist")
    p.add_argument("-v", "--verbose", action="store_true")


def run_capture(args: argparse.Namespace) -> dict:
    """``register`` and ``capture-sim``."""
    if args.stage == REGISTER_STAGE:
        from .register import RegistrationConfig, Up, register

        cfg = RegistrationConfig(
            up=Up(args.up), max_residual_m=args.max_residual_m, allow_scale=args.allow_scale
        )
        return register(args.capture, args.pairs, args.out, cfg, args.overwrite, args.spaces, args.compare_to)
    from . import capture
    from .ifcmodel import load_model

    keys = [f.name for f in dataclasses.fields(capture.CaptureConfig) if hasattr(args, f.name)]
    cfg = capture.CaptureConfig(**{k: getattr(args, k) for k in keys})
    t0 = time.perf_counter()
    summary = capture.run(
        load_model(args.model), args.poses, args.out, cfg, get_preset(args.preset), args.overwrite
    )
    summary["seconds"] = round(time.perf_counter() - t0, 1)
    return summary


def run_mesh(model_path: Path, out: Path, validate: bool = True) -> dict:
    """``mesh``: ``out/mesh.ply`` from the IFC file and, for an existing keyframe dataset, its
    ``manifest.mesh`` entry and validation (the mesh ray-cast against the depth maps). Refuses a
    dataset rendered from another file (``source.bim_sha256``) or a query set."""
    from . import dataset
    from .ifcmodel import load_model
    from .mesh import add_to_manifest, write_dataset_mesh

    model = load_model(model_path)
    manifest_path = out / "manifest.json"
    manifest = json.loads(manifest_path.read_text()) if manifest_path.is_file() else None
    if manifest is not None:
        if manifest.get("role") != "keyframes":
            raise dataset.DatasetError([f"{out}: role {manifest.get('role')!r}: mesh.ply is for keyframes"])
        rendered_from = str(manifest.get("source", {}).get("bim_sha256", "")).lower()
        if rendered_from and rendered_from != model.sha256:
            raise dataset.DatasetError(
                [
                    f"{out} was rendered from another file: its bim_sha256 is {rendered_from}, "
                    f"{model_path.name}'s {model.sha256}"
                ]
            )
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    entry = write_dataset_mesh(model, out)
    summary: dict[str, object] = {
        "out": str(out),
        "mesh": entry,
        "bytes": (out / entry["file"]).stat().st_size,
    }
    summary["seconds"] = round(time.perf_counter() - t0, 1)
    if manifest is not None:
        add_to_manifest(out, entry)
        if validate:
            summary["validation"] = dataset.validate(out).as_dict()
    return summary


def add_posenet_parsers(sub) -> None:
    # posenet_model.TRAIN_PRESETS and BACKBONES, named here so that parsing never imports torch
    train_names = ("tiny", "cpu", "paper")
    backbones = ("googlenet", "mobilenet_v3_small", "mobilenet_v3_large", "resnet18")
    p = sub.add_parser("train", help="train PoseNet on a keyframe dataset, export ONNX, evaluate")
    p.add_argument("dataset", type=Path, help="a keyframe dataset directory (format v1)")
    p.add_argument("--preset", default="cpu", choices=train_names, help="training preset")
    p.add_argument("--out", type=Path, help="output directory (default out/models/<dataset>-<preset>)")
    p.add_argument("--init-weights", type=Path, dest="init_weights", help="local backbone weights (.pth)")
    p.add_argument("--backbone", choices=backbones)
    p.add_argument("--size", type=int, dest="input_size", help="network input size (square)")
    p.add_argument("--epochs", type=int)
    p.add_argument("--max-steps", type=int, dest="max_steps")
    p.add_argument("--batch-size", type=int, dest="batch_size")
    p.add_argument("--lr", type=float)
    p.add_argument("--loss", choices=("beta", "learned"))
    p.add_argument("--beta", type=float, help="quaternion weight for positions in metres (default: scaled)")
    p.add_argument("--no-semantic", action="store_false", dest="semantic", default=None)
    p.add_argument("--no-augment", action="store_false", dest="augment", default=None)
    p.add_argument("--augment-strength", type=float, dest="augment_strength", help="0..1, photometric")
    p.add_argument("--split-seed", type=int, dest="split_seed")
    p.add_argument("--seed", type=int)
    p.add_argument("--threads", type=int, help="torch threads (default: 1 when the CPU is busy)")
    p.add_argument("--device", help="cpu or cuda (default: cuda when present)")
    p.add_argument("--restart", action="store_true", help="ignore checkpoint-last.pt in --out")
    p.add_argument("-v", "--verbose", action="store_true")
    p = sub.add_parser("evaluate", help="evaluate a PoseNet model on a test split or query set")
    p.add_argument("model", type=Path, help="an ONNX model (onnxruntime) or a .pt checkpoint")
    p.add_argument("dataset", type=Path, help="keyframe dataset (its test split) or query dataset")
    p.add_argument("--out", type=Path, required=True)
    p.add_argument("--split", choices=("train", "val", "test", "all"))
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("-v", "--verbose", action="store_true")
    p = sub.add_parser("export", help="export a training checkpoint to ONNX (posenet-v1)")
    p.add_argument("checkpoint", type=Path)
    p.add_argument("--out", type=Path, required=True, help="the .onnx file to write")
    p.add_argument(
        "--evaluate-on", type=Path, dest="evaluate_on", help="dataset whose test split to evaluate"
    )
    p.add_argument("-v", "--verbose", action="store_true")


def run_posenet(args: argparse.Namespace) -> dict:
    if args.stage == "train":
        from .posenet_model import get_train_preset
        from .train import train

        keys = ("backbone", "input_size", "epochs", "max_steps", "batch_size", "lr", "loss", "beta",
                "semantic", "augment", "augment_strength", "split_seed", "seed")  # fmt: skip
        preset = get_train_preset(args.preset, **{k: getattr(args, k) for k in keys})
        out = args.out or Path("out/models") / f"{args.dataset.name}-{preset.name}"
        rep = train(args.dataset, preset, out, args.init_weights, args.threads, args.restart, args.device)
        rep.pop("history")
        return rep
    if args.stage == "evaluate":
        from .evaluate import evaluate

        rep = evaluate(args.model, args.dataset, args.out, args.split, args.threads)
        rep.pop("frames")
        return rep
    from .export import export_checkpoint

    card = export_checkpoint(args.checkpoint, args.out, args.evaluate_on)
    card["training"].pop("history")
    return card


def run_stage(
    stage: str,
    model_path: Path,
    preset: Preset,
    out: Path,
    overwrite: bool,
    tar: bool,
    changed: dict,
    queries_dir: str = "queries",
) -> dict:
    """Run one stage (or all) and return a summary of what it did.

    The query set goes to ``out/queries_dir``; the ``queries`` stage alone also writes its
    manifest and validates it (``dataset`` and ``all`` write every set's manifest)."""
    from . import dataset, queries, render, rooms, viewpoints
    from .ifcmodel import load_model

    out.mkdir(parents=True, exist_ok=True)
    model = load_model(model_path)
    summary: dict[str, object] = {
        "preset": preset.name,
        "out": str(out),
        **({"overrides": changed} if changed else {}),
    }
    t0 = time.perf_counter()
    if stage in ("rooms", "all") or not (out / "spaces.json").exists():
        res = rooms.find_rooms(model, preset.rooms)
        rooms.write_spaces_json(res.rooms, out / "spaces.json")
        summary["storeys"] = len(res.storeys)
        summary["rooms"] = len(res.rooms)
        summary["not_rooms"] = [f"{label}: {why}" for label, why in res.rejected]
        log.info(
            "rooms: %d storeys, %d rooms (%d spaces filtered)",
            len(res.storeys),
            len(res.rooms),
            len(res.rejected),
        )
    if stage in ("viewpoints", "all") or (
        stage in ("render", "queries") and not (out / "poses.csv").exists()
    ):
        views = viewpoints.run(model, preset, out)
        summary["viewpoints"] = len(views)
        summary["positions"] = len({(v.path, v.position) for v in views})
        summary["paths"] = len({v.path for v in views})
        log.info("viewpoints: %d frames at %d positions", summary["viewpoints"], summary["positions"])
    if stage in ("render", "all"):
        stats = render.run(model, preset, out, overwrite)
        summary["render"] = stats.summary()
    if stage in ("queries", "all"):
        views, stats = queries.run(model, preset, out, overwrite, queries_dir)
        summary["queries"] = len(views)
        summary["queries_render"] = stats.summary()
        if stage == "queries":
            base = dataset.source_base(model, preset, changed)
            summary["validation"] = {
                queries_dir: dataset.write_set_manifest("queries", out / queries_dir, preset, base)
            }
    if stage in ("dataset", "all"):
        summary["validation"] = dataset.run(model, preset, out, tar, changed, queries_dir)
    summary["seconds"] = round(time.perf_counter() - t0, 1)
    return summary


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    logging.basicConfig(
        level=logging.DEBUG if args.verbose else logging.INFO,
        format="%(asctime)s %(name)s: %(message)s",
        stream=sys.stderr,
    )
    if args.stage in POSENET_STAGES:
        print(json.dumps(run_posenet(args), indent=1, ensure_ascii=False))
        return 0
    if args.stage == REGISTER_STAGE:
        from .dataset import DatasetError
        from .register import RegistrationError

        try:
            print(json.dumps(run_capture(args), indent=1, ensure_ascii=False))
        except (RegistrationError, DatasetError) as e:
            print(f"error: {e}", file=sys.stderr)
            return 1
        return 0
    if not args.model.is_file():
        print(f"error: {args.model} is not a file", file=sys.stderr)
        return 2
    from .dataset import DatasetError
    from .ifcmodel import IfcModelError

    try:
        if args.stage == MESH_STAGE:
            print(json.dumps(run_mesh(args.model, args.out, args.validate), indent=1, ensure_ascii=False))
            return 0
        if args.stage == CAPTURE_SIM_STAGE:
            try:
                print(json.dumps(run_capture(args), indent=1, ensure_ascii=False))
            except ValueError as e:
                if isinstance(e, IfcModelError):
                    raise
                print(f"error: {e}", file=sys.stderr)
                return 2
            return 0
        preset, changed = apply_overrides(get_preset(args.preset), args)
        if args.stage == COVERAGE_STAGE:
            from . import coverage
            from .dataset import DatasetError
            from .ifcmodel import load_model

            if args.keyframes is not None and args.photos is None:
                print("error: --keyframes needs --photos", file=sys.stderr)
                return 2
            if args.photos is not None:
                try:
                    summary = coverage.run_photos(load_model(args.model), preset, args.photos, args.keyframes)
                except DatasetError as e:
                    print(f"error: {e}", file=sys.stderr)
                    return 2
                print(
                    json.dumps(
                        {"preset": preset.name, **({"overrides": changed} if changed else {}), **summary},
                        indent=1,
                    )
                )
                return 0

            # photo poses depend on the keyframe positions of the loops only (not on orientations
            # or the added views), so every layout with the same loops is judged on the same photos
            loops = dataclasses.replace(preset.viewpoints, corner_distance=None, inner_fallback_share=None)
            photos_preset = dataclasses.replace(preset, viewpoints=loops)
            summary = coverage.run(load_model(args.model), preset, args.samples, photos_preset)
            print(
                json.dumps(
                    {"preset": preset.name, **({"overrides": changed} if changed else {}), **summary},
                    indent=1,
                )
            )
            return 0
        out = args.out or Path("out") / f"{args.model.stem}-{preset.name}"
        qdir = getattr(args, "queries_dir", "queries")
        summary = run_stage(args.stage, args.model, preset, out, args.overwrite, args.tar, changed, qdir)
    except DatasetError as e:
        print(f"error: dataset invalid: {e}", file=sys.stderr)
        return 1
    except IfcModelError as e:
        print(f"error: cannot use the IFC file: {e}", file=sys.stderr)
        return 1
    print(json.dumps(summary, indent=1, ensure_ascii=False))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
