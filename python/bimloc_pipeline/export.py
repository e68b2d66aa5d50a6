"""``bimloc-pipeline export``: a training checkpoint -> an ONNX model (contract posenet-v1).

Entry: :func:`export_checkpoint`. The graph is :class:`~.posenet_model.ExportedPoseNet` (world
metres and a unit quaternion out), exported with the TorchScript exporter at opset 17 and saved
with IR version 8 (ONNX Runtime 1.31 reads up to 13; ``onnx`` 1.23 writes 14 by default). The
batch dimension is dynamic, ``H`` and ``W`` are fixed. Metadata: ``bimloc.contract``,
``bimloc.input_size`` / ``_width`` / ``_height``, ``bimloc.mean``, ``bimloc.std``,
``bimloc.preset``, ``bimloc.dataset_sha256`` (see ``docs/model-contract.md``), plus
``bimloc.split_seed``, ``bimloc.backbone`` and the position normalisation, for information.

The parity check compares PyTorch and onnxruntime on inputs that mean something: keyframes of
the dataset (its test split first) when one is given, random images only without one. It is
not vacuous: it first asserts that the network's outputs differ between the inputs (in its
normalised units, so whatever the building's coordinates). Then positions must agree within
``PARITY_RTOL`` of the output's scale (the model's position spread, or how far its outputs reach
from the centre, whichever is larger) plus ``PARITY_ULPS`` float32 steps at the largest
coordinate, and quaternions within ``PARITY_QTOL``. An absolute tolerance in metres cannot
serve every building: float32 has 8 mm steps at 10^5 m, where georeferenced IFCs put their
rooms, and an untrained net's outputs on noise spread over 150 m where a keyframe's do not.
"""

from __future__ import annotations

import json
import logging
import time
from pathlib import Path

import numpy as np
import torch

from .posenet_model import IMAGENET_MEAN, IMAGENET_STD, ExportedPoseNet, PoseNet, TrainPreset

log = logging.getLogger("bimloc_pipeline.export")

CONTRACT = "posenet-v1"
OPSET = 17
IR_VERSION = 8
#: Positions: this fraction of the output's scale (metres of disagreement per metre of spread).
PARITY_RTOL = 1e-4
#: Positions: plus this many float32 steps (ULPs) at the largest coordinate (rounding of metres).
PARITY_ULPS = 4
#: Orientations: unit quaternions, absolute.
PARITY_QTOL = 1e-4
#: Outputs (normalised positions, unit quaternions) that spread less than this over the inputs
#: do not depend on them, and parity on them would prove nothing.
VACUOUS_SPREAD = 1e-4


class ParityError(AssertionError):
    pass


def load_checkpoint(path: str | Path) -> tuple[ExportedPoseNet, dict]:
    """The exportable model (CPU, eval mode) and the checkpoint dict."""
    ck = torch.load(path, map_location="cpu", weights_only=False)
    p = TrainPreset(**{**ck["preset"], "crop_scale": tuple(ck["preset"]["crop_scale"])})
    net = PoseNet(p.backbone, p.fc_units, p.dropout, init_weights=ck.get("init_weights") is not None)
    net.load_state_dict(ck["model"])
    model = ExportedPoseNet(net, ck["centre"], ck["scale"]).eval()
    ck["preset_obj"] = p
    return model, ck


def onnx_metadata(ck: dict) -> dict[str, str]:
    p: TrainPreset = ck["preset_obj"]
    s = p.input_size
    return {
        "bimloc.contract": CONTRACT,
        "bimloc.input_size": f"{s}x{s}",
        "bimloc.input_width": str(s),
        "bimloc.input_height": str(s),
        "bimloc.mean": json.dumps(list(IMAGENET_MEAN)),
        "bimloc.std": json.dumps(list(IMAGENET_STD)),
        "bimloc.preset": p.tag(),
        "bimloc.dataset_sha256": ck["dataset_sha256"],
        "bimloc.split_seed": str(p.split_seed),
        "bimloc.backbone": p.backbone,
        "bimloc.position_centre": json.dumps([round(float(c), 6) for c in ck["centre"]]),
        "bimloc.position_scale": f"{ck['scale']:.6f}",
    }


def to_onnx(model: ExportedPoseNet, path: str | Path, size: int, metadata: dict[str, str]) -> Path:
    import onnx

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    dummy = torch.zeros(1, 3, size, size)
    tmp = path.with_suffix(".tmp.onnx")
    import warnings

    with warnings.catch_warnings():
        warnings.simplefilter("ignore", DeprecationWarning)
        torch.onnx.export(
            model,
            (dummy,),
            str(tmp),
            input_names=["image"],
            output_names=["position", "orientation"],
            opset_version=OPSET,
            dynamo=False,
            do_constant_folding=True,
            dynamic_axes={"image": {0: "N"}, "position": {0: "N"}, "orientation": {0: "N"}},
        )
    m = onnx.load(str(tmp))
    m.ir_version = IR_VERSION
    del m.metadata_props[:]
    for k, v in metadata.items():
        m.metadata_props.append(onnx.StringStringEntryProto(key=k, value=v))
    onnx.checker.check_model(m)
    onnx.save(m, str(path))
    tmp.unlink()
    return path


def parity_check(
    model: ExportedPoseNet,
    onnx_path: str | Path,
    inputs: np.ndarray,
    rtol: float = PARITY_RTOL,
    qtol: float = PARITY_QTOL,
) -> dict:
    """Assert the outputs vary with the input, then torch == onnxruntime within the tolerances
    (positions relative to the output's scale, quaternions absolute). Returns the figures."""
    import onnxruntime as ort

    x = torch.from_numpy(inputs)
    with torch.no_grad():
        model = model.eval()
        raw_position, _ = model.net(x)  # normalised: the spread is the same in any coordinates
        tp, tq = (t.numpy() for t in model(x))
    spread = float(max(raw_position.numpy().std(axis=0).max(), tq.std(axis=0).max()))
    if not spread > VACUOUS_SPREAD:
        raise ParityError(
            f"outputs do not depend on the input (spread {spread:.2e}): parity would be vacuous"
        )
    so = ort.SessionOptions()
    so.intra_op_num_threads = 1
    sess = ort.InferenceSession(str(onnx_path), so, providers=["CPUExecutionProvider"])
    op, oq = sess.run(["position", "orientation"], {"image": inputs})
    dp, dq = float(np.abs(op - tp).max()), float(np.abs(oq - tq).max())
    centre = model.centre.numpy().reshape(3)
    scale_m = max(float(model.scale), float(np.abs(tp - centre).max()))
    magnitude = float(np.abs(tp).max())
    tol_p = rtol * scale_m + PARITY_ULPS * float(np.spacing(np.float32(magnitude)))
    result = {
        "inputs": len(inputs),
        "output_spread": spread,
        "position_scale_m": scale_m,
        "position_magnitude_m": magnitude,
        "max_abs_diff_position_m": dp,
        "max_rel_diff_position": dp / scale_m,
        "max_abs_diff_orientation": dq,
        "tolerance_position_m": tol_p,
        "tolerance_orientation": qtol,
        "relative_tolerance": rtol,
    }
    if not (dp <= tol_p and dq <= qtol):
        raise ParityError(f"torch and onnxruntime disagree: {result}")
    return result


def parity_inputs(
    size: int, dataset: Path | None, n_real: int = 8, n_random: int = 4
) -> tuple[np.ndarray, str]:
    """Model inputs for the parity check and what they are: ``n_real`` keyframes spread over the
    dataset's test split (topped up from its other frames), or ``n_random`` noise images when
    there is no dataset or it has no frames."""
    from .posenet_data import load_frames, normalise, resize_for_model

    if dataset is not None:
        frames = load_frames(dataset, "test")
        source = "keyframes (test split)"
        if len(frames) < n_real:
            frames, source = load_frames(dataset), "keyframes"
        if len(frames):
            pick = np.unique(np.linspace(0, len(frames) - 1, min(n_real, len(frames))).round().astype(int))
            images = resize_for_model(frames.images[pick], size, size)
            return normalise(images).astype(np.float32), source
    rng = np.random.default_rng(0)
    rand = rng.integers(0, 256, (n_random, size, size, 3), dtype=np.uint8)
    return normalise(rand).astype(np.float32), "random images"


def export_checkpoint(
    checkpoint: str | Path, out_file: str | Path, evaluate_on: str | Path | None = None
) -> dict:
    """Export, check parity, and write ``<stem>.model-card.json`` beside the model. With
    ``evaluate_on`` (the training dataset), the ONNX model is also evaluated with onnxruntime on
    its test split (into ``<dir>/eval-test``) and the card carries those metrics."""
    import onnx
    import onnxruntime

    t0 = time.perf_counter()
    model, ck = load_checkpoint(checkpoint)
    p: TrainPreset = ck["preset_obj"]
    out_file = Path(out_file)
    to_onnx(model, out_file, p.input_size, onnx_metadata(ck))
    dataset = (
        Path(evaluate_on) if evaluate_on else (Path(ck["dataset"]) if Path(ck["dataset"]).is_dir() else None)
    )
    inputs, source = parity_inputs(p.input_size, dataset)
    parity = {**parity_check(model, out_file, inputs), "input_source": source}
    log.info("exported %s (%.1f MB), parity %s", out_file, out_file.stat().st_size / 1e6, parity)
    card = {
        "model": {
            "file": out_file.name,
            "bytes": out_file.stat().st_size,
            "contract": CONTRACT,
            "opset": OPSET,
            "ir_version": IR_VERSION,
            "input": {
                "name": "image",
                "shape": ["N", 3, p.input_size, p.input_size],
                "mean": list(IMAGENET_MEAN),
                "std": list(IMAGENET_STD),
                "resize": "bilinear to the input size, aspect ratio ignored",
            },
            "outputs": {
                "position": "[N,3] camera centre, world metres",
                "orientation": "[N,4] qw,qx,qy,qz world_from_camera (OpenCV camera axes), unit, qw>=0",
            },
            "metadata": onnx_metadata(ck),
        },
        "training": {
            "preset": ck["preset"],
            "tag": p.tag(),
            "dataset": ck["dataset"],
            "dataset_sha256": ck["dataset_sha256"],
            "checkpoint": str(checkpoint),
            "epoch": ck["epoch"] + 1,
            "steps": ck["step"],
            "beta": ck["beta"] if p.loss == "beta" else None,
            "learned_s_x_s_q": [ck["s_x"], ck["s_q"]] if p.loss == "learned" else None,
            "position_normalisation": {"centre": ck["centre"], "scale_m": ck["scale"]},
            "init_weights": ck.get("init_weights"),
            "train_seconds": round(sum(h["seconds"] for h in ck["history"]), 1),
            "history": ck["history"],
        },
        "parity": parity,
        "versions": {
            "torch": torch.__version__,
            "onnx": onnx.__version__,
            "onnxruntime": onnxruntime.__version__,
        },
        "metrics": None,
    }
    if dataset is not None:
        from .evaluate import evaluate

        rep = evaluate(out_file, dataset, out_file.parent / "eval-test", split="test")
        card["metrics"] = {"test_split_onnxruntime": rep["metrics"]}
    card["export_seconds"] = round(time.perf_counter() - t0, 1)
    card_path = out_file.with_name(out_file.stem + ".model-card.json")
    card_path.write_text(json.dumps(card, indent=1))
    return card
