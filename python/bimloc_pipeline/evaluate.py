"""``bimloc-pipeline evaluate``: a PoseNet model (ONNX, run with onnxruntime, or a ``.pt``
checkpoint) over a dataset's test split or a query set.

Entry: :func:`evaluate`. A query set (``role: queries``) is used whole; a keyframe set by its
split (``test`` by default, the seeded rule of ``posenet_data.split_of`` with the model's
``bimloc.split_seed``). Images are resized as the service does (bilinear, aspect ignored) and
normalised with the model's mean/std. Writes into ``out``:

* ``evaluation.json``: median/mean translation (m) and rotation (deg) errors, recalls at
  (5 cm, 5°), (25 cm, 2°), (50 cm, 5°), (1 m, 10°), (5 m, 10°), and per-frame errors;
* ``errors-cdf.png``: cumulative translation and rotation error curves;
* ``plan.png``: predicted vs. true positions over the space footprints, one panel per storey.
"""

from __future__ import annotations

import json
import time
from pathlib import Path

import numpy as np

from . import metrics
from .posenet_data import load_frames, normalise, read_manifest, resize_for_model


class OnnxPredictor:
    def __init__(self, path: str | Path, threads: int = 1):
        import onnxruntime as ort

        so = ort.SessionOptions()
        so.intra_op_num_threads = threads
        self.session = ort.InferenceSession(str(path), so, providers=["CPUExecutionProvider"])
        meta = self.session.get_modelmeta().custom_metadata_map
        self.metadata = dict(meta)
        w, h = (int(v) for v in meta.get("bimloc.input_size", "224x224").split("x"))
        self.width, self.height = w, h
        self.mean = json.loads(meta.get("bimloc.mean", "[0.485, 0.456, 0.406]"))
        self.std = json.loads(meta.get("bimloc.std", "[0.229, 0.224, 0.225]"))
        self.split_seed = int(meta.get("bimloc.split_seed", "0"))

    def __call__(self, images: np.ndarray, batch: int = 32):
        pos, quat = [], []
        for i in range(0, len(images), batch):
            x = normalise(
                resize_for_model(images[i : i + batch], self.width, self.height), self.mean, self.std
            )
            p, q = self.session.run(["position", "orientation"], {"image": x})
            pos.append(p)
            quat.append(q)
        return np.concatenate(pos).astype(np.float64), np.concatenate(quat).astype(np.float64)


class TorchPredictor:
    def __init__(self, path: str | Path):
        from .export import load_checkpoint, onnx_metadata

        self.model, ck = load_checkpoint(path)
        self.size = ck["preset_obj"].input_size
        self.metadata = onnx_metadata(ck)
        self.split_seed = ck["preset_obj"].split_seed

    def __call__(self, images: np.ndarray):
        import torch

        from .train import predict_torch

        return predict_torch(self.model, images, self.size, torch.device("cpu"))


def _spaces(dataset: Path) -> list[dict]:
    for d in (dataset, dataset.parent):
        if (d / "spaces.json").exists():
            return json.loads((d / "spaces.json").read_text()).get("spaces", [])
    return []


def plot_cdf(t_err, r_err, path: Path, title: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(10, 4))
    for ax, err, unit in (
        (axes[0], t_err, "translation error (m)"),
        (axes[1], r_err, "rotation error (deg)"),
    ):
        e = np.sort(err)
        ax.plot(e, np.arange(1, len(e) + 1) / max(len(e), 1), lw=2)
        ax.axvline(np.median(e), ls="--", c="grey", label=f"median {np.median(e):.2f}")
        ax.set_xlabel(unit)
        ax.set_ylabel("fraction of images")
        ax.set_ylim(0, 1)
        ax.set_xlim(left=0)
        ax.grid(alpha=0.3)
        ax.legend(loc="lower right")
    fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def plot_plan(frames, pred_pos: np.ndarray, spaces: list[dict], path: Path, title: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    storeys = [r.get("storey") or f"z {float(r['z']):.0f}" for r in frames.rows]
    names = list(dict.fromkeys(storeys))
    order = {s.get("storey"): s.get("elevation", 0.0) for s in spaces}
    names.sort(key=lambda n: order.get(n, 0.0))
    cols = min(3, max(1, len(names)))
    rows = -(-len(names) // cols)
    fig, axes = plt.subplots(rows, cols, figsize=(6 * cols, 4.5 * rows), squeeze=False)
    for ax in axes.flat[len(names) :]:
        ax.axis("off")
    storeys = np.array(storeys)
    for ax, name in zip(axes.flat, names, strict=False):
        for s in spaces:
            if s.get("storey") == name:
                fp = np.array(s["footprint"] + s["footprint"][:1])
                ax.fill(fp[:, 0], fp[:, 1], fc="#eeeeee", ec="#888888", lw=0.6)
        m = storeys == name
        t, p = frames.positions[m], pred_pos[m]
        for a, b in zip(t, p, strict=True):
            ax.plot([a[0], b[0]], [a[1], b[1]], c="#cc4444", lw=0.5, alpha=0.6)
        ax.scatter(t[:, 0], t[:, 1], s=12, c="#2255cc", label="true", zorder=3)
        ax.scatter(p[:, 0], p[:, 1], s=14, c="#cc2222", marker="x", label="predicted", zorder=3)
        ax.set_title(f"{name} ({int(m.sum())})")
        ax.set_aspect("equal")
        ax.legend(loc="upper right", fontsize=7)
    fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def evaluate(
    model_path: str | Path,
    dataset: str | Path,
    out: str | Path,
    split: str | None = None,
    threads: int = 1,
    plots: bool = True,
) -> dict:
    """Errors of ``model_path`` on ``dataset`` (see the module docstring); returns the report."""
    model_path, dataset, out = Path(model_path), Path(dataset), Path(out)
    out.mkdir(parents=True, exist_ok=True)
    if model_path.suffix == ".onnx":
        predictor, runtime = OnnxPredictor(model_path, threads), "onnxruntime"
    else:
        predictor, runtime = TorchPredictor(model_path), "torch"
    role = read_manifest(dataset).get("role", "keyframes")
    if split is None:
        split = "all" if role == "queries" else "test"
    frames = load_frames(dataset, None if split == "all" else split, predictor.split_seed)
    if len(frames) == 0:
        raise ValueError(f"{dataset}: no frames in split {split!r}")
    t0 = time.perf_counter()
    pos, quat = predictor(frames.images)
    seconds = time.perf_counter() - t0
    t_err = metrics.translation_error(pos, frames.positions)
    r_err = metrics.rotation_error_deg(quat, frames.quats)
    report = {
        "model": str(model_path),
        "runtime": runtime,
        "model_preset": predictor.metadata.get("bimloc.preset"),
        "dataset": str(dataset),
        "role": role,
        "split": split,
        "metrics": metrics.summarize(t_err, r_err),
        "ms_per_image": round(1000 * seconds / len(frames), 2),
        "frames": [
            {
                "name": n,
                "translation_m": round(float(t), 4),
                "rotation_deg": round(float(r), 3),
                "predicted": [round(float(v), 4) for v in p],
                "true": [round(float(v), 4) for v in tp],
            }
            for n, t, r, p, tp in zip(frames.names, t_err, r_err, pos, frames.positions, strict=True)
        ],
    }
    (out / "evaluation.json").write_text(json.dumps(report, indent=1))
    if plots:
        title = f"{model_path.name} on {dataset.name} ({split}, {len(frames)} images)"
        plot_cdf(t_err, r_err, out / "errors-cdf.png", title)
        plot_plan(frames, pos, _spaces(dataset), out / "plan.png", title)
    return report
