"""``bimloc-pipeline train``: PoseNet on a keyframe dataset's renders, then export and evaluate.

Entry: :func:`train`. It writes into ``out``:

* ``checkpoints/epoch-NNN.pt`` (the last three are kept), ``checkpoint-last.pt`` and
  ``checkpoint-best.pt`` (lowest validation score, ``median_t / scale + median_r`` in radians).
  A run whose ``checkpoint-last.pt`` has the same preset and dataset resumes after its last epoch;
  ``restart=True`` starts over.
* ``<tag>.onnx`` (from the best checkpoint, contract posenet-v1), ``<tag>.model-card.json`` and
  ``train-report.json`` (per-epoch loss, validation errors, timings), and ``eval-test/`` (the
  ONNX model evaluated with onnxruntime on the test split).
"""

from __future__ import annotations

import dataclasses
import json
import logging
import math
import os
import time
from pathlib import Path

import numpy as np
import torch

from . import metrics
from .posenet_data import Augmenter, Frames, dataset_sha256, load_frames, normalise, resize_for_model
from .posenet_model import ExportedPoseNet, PoseNet, TrainPreset, load_init_weights

log = logging.getLogger("bimloc_pipeline.train")


def pick_threads(threads: int | None) -> int:
    """1 thread when the CPU is busy (PLATFORM.md: 2 threads were 2-4x slower under contention)."""
    if threads:
        return threads
    cores = os.cpu_count() or 1
    try:
        busy = os.getloadavg()[0] > 0.5 * cores
    except OSError:
        busy = False
    return 1 if busy else cores


def predict_torch(exported: ExportedPoseNet, images: np.ndarray, size: int, device, batch: int = 64):
    """World positions and unit quaternions for uint8 images [N,H,W,3] (service-style resize)."""
    exported.eval()
    pos, quat = [], []
    with torch.no_grad():
        for i in range(0, len(images), batch):
            x = normalise(resize_for_model(images[i : i + batch], size, size))
            p, q = exported(torch.from_numpy(x).to(device))
            pos.append(p.cpu().numpy())
            quat.append(q.cpu().numpy())
    if not pos:
        return np.zeros((0, 3)), np.zeros((0, 4))
    return np.concatenate(pos).astype(np.float64), np.concatenate(quat).astype(np.float64)


def errors(frames: Frames, pos: np.ndarray, quat: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    return (
        metrics.translation_error(pos, frames.positions),
        metrics.rotation_error_deg(quat, frames.quats),
    )


def calibrate_batchnorm(net, images, aug_eval, device, n: int = 256, batch: int = 32, rng=None) -> None:
    """Re-estimate BatchNorm running statistics as plain averages over ``n`` un-augmented
    training images, so that eval mode (and the exported graph) matches what training saw."""
    bns = [m for m in net.modules() if isinstance(m, torch.nn.modules.batchnorm._BatchNorm)]
    if not bns:
        return
    rng = rng or np.random.default_rng(0)
    idx = rng.permutation(len(images))[:n]
    saved = [m.momentum for m in bns]
    for m in bns:
        m.reset_running_stats()
        m.momentum = None  # cumulative moving average
    net.train()
    with torch.no_grad():
        for i in range(0, len(idx), batch):
            part = idx[i : i + batch]
            if len(part) < 2:
                continue
            x, _ = aug_eval(
                images[torch.from_numpy(part).to(images.device)], np.zeros((len(part), 4)), device
            )
            net(x)
    for m, mom in zip(bns, saved, strict=True):
        m.momentum = mom
    net.eval()


def _score(t_err, r_err, scale) -> float:
    return float(np.median(t_err) / scale + math.radians(float(np.median(r_err))))


def train(
    dataset: str | Path,
    preset: TrainPreset,
    out: str | Path,
    init_weights: str | Path | None = None,
    threads: int | None = None,
    restart: bool = False,
    device: str | None = None,
    export: bool = True,
    progress: bool = True,
) -> dict:
    """Train ``preset`` on ``dataset``, write checkpoints, the ONNX model, its card and the report."""
    from tqdm import tqdm

    dataset, out = Path(dataset), Path(out)
    out.mkdir(parents=True, exist_ok=True)
    (out / "checkpoints").mkdir(exist_ok=True)
    nthreads = pick_threads(threads)
    torch.set_num_threads(nthreads)
    dev = torch.device(device or ("cuda" if torch.cuda.is_available() else "cpu"))
    torch.manual_seed(preset.seed)
    t_start = time.perf_counter()

    sha = dataset_sha256(dataset)
    train_fr = load_frames(dataset, "train", preset.split_seed, semantic=preset.semantic)
    val_fr = load_frames(dataset, "val", preset.split_seed)
    if len(train_fr) == 0:
        raise ValueError(f"{dataset}: no training frames")
    rgb_train = ~train_fr.semantic
    centre = train_fr.positions[rgb_train].mean(axis=0)
    scale = float(max(np.sqrt(np.mean(np.sum((train_fr.positions[rgb_train] - centre) ** 2, 1))), 1e-3))
    beta = preset.beta if preset.beta is not None else preset.beta_per_scale * scale
    beta_n = beta / scale  # the loss in metres divided by scale, for normalised positions
    log.info(
        "train: %d samples (%d rgb), val %d, centre %s, scale %.2f m, beta %.1f, %d thread(s) on %s",
        len(train_fr), int(rgb_train.sum()), len(val_fr), np.round(centre, 2), scale, beta, nthreads, dev,
    )  # fmt: skip

    net = PoseNet(preset.backbone, preset.fc_units, preset.dropout, init_weights=init_weights is not None)
    init_info = load_init_weights(net, init_weights) if init_weights else None
    net.to(dev)
    s_x = torch.nn.Parameter(torch.tensor(preset.s_x_init, device=dev))
    s_q = torch.nn.Parameter(torch.tensor(preset.s_q_init, device=dev))
    params = list(net.parameters()) + ([s_x, s_q] if preset.loss == "learned" else [])
    opt = torch.optim.AdamW(params, lr=preset.lr, weight_decay=preset.weight_decay)
    steps_per_epoch = math.ceil(len(train_fr) / preset.batch_size)
    total_steps = preset.max_steps or steps_per_epoch * preset.epochs
    sched = torch.optim.lr_scheduler.OneCycleLR(opt, max_lr=preset.lr, total_steps=total_steps, pct_start=0.1)

    images = torch.from_numpy(train_fr.images)
    if dev.type == "cuda":
        images = images.to(dev)
    pos_n = (train_fr.positions - centre) / scale
    aug = Augmenter(
        preset.input_size,
        train_fr.intrinsics,
        preset.crop_scale,
        preset.augment,
        preset.seed,
        preset.augment_strength,
    )
    aug_eval = Augmenter(preset.input_size, train_fr.intrinsics, augment=False)

    start_epoch, step, history, best = 0, 0, [], None
    last = out / "checkpoint-last.pt"
    preset_dict = dataclasses.asdict(preset)
    if last.exists() and not restart:
        ck = torch.load(last, map_location=dev, weights_only=False)
        if ck["preset"] == preset_dict and ck["dataset_sha256"] == sha:
            net.load_state_dict(ck["model"])
            opt.load_state_dict(ck["optimizer"])
            sched.load_state_dict(ck["scheduler"])
            s_x.data.fill_(ck["s_x"])
            s_q.data.fill_(ck["s_q"])
            start_epoch, step, history, best = ck["epoch"] + 1, ck["step"], ck["history"], ck.get("best")
            aug.rng = np.random.default_rng([preset.seed, start_epoch])
            log.info("resuming after epoch %d (step %d)", ck["epoch"], step)
        else:
            log.info("%s is from another preset or dataset: starting over", last)

    def checkpoint(epoch: int) -> dict:
        return {
            "model": net.state_dict(),
            "optimizer": opt.state_dict(),
            "scheduler": sched.state_dict(),
            "s_x": s_x.item(),
            "s_q": s_q.item(),
            "epoch": epoch,
            "step": step,
            "history": history,
            "best": best,
            "preset": preset_dict,
            "centre": centre.tolist(),
            "scale": scale,
            "beta": beta,
            "dataset": str(dataset),
            "dataset_sha256": sha,
            "intrinsics": train_fr.intrinsics,
            "init_weights": init_info,
        }

    exported = ExportedPoseNet(net, centre, scale).to(dev)
    epoch = start_epoch - 1
    for epoch in range(start_epoch, preset.epochs):
        if step >= total_steps:
            break
        net.train()
        t0 = time.perf_counter()
        order = np.random.default_rng([preset.seed, epoch]).permutation(len(train_fr))
        losses, t_terms, r_terms, seen = [], [], [], 0
        bar = tqdm(range(0, len(order), preset.batch_size), desc=f"epoch {epoch + 1}/{preset.epochs}",
                   disable=not progress, leave=False, unit="batch")  # fmt: skip
        for i in bar:
            if step >= total_steps:
                break
            idx = order[i : i + preset.batch_size]
            if len(idx) < 2:  # BatchNorm needs two samples
                continue
            x, q = aug(images[torch.from_numpy(idx).to(images.device)], train_fr.quats[idx], dev)
            tp = torch.tensor(pos_n[idx], dtype=torch.float32, device=dev)
            tq = torch.tensor(q, dtype=torch.float32, device=dev)
            pp, pq = net(x)
            if preset.loss == "learned":
                loss = metrics.learned_loss(pp, pq, tp, tq, s_x, s_q)
            else:
                loss = metrics.beta_loss(pp, pq, tp, tq, beta_n)
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
            sched.step()
            step += 1
            seen += len(idx)
            with torch.no_grad():
                tt, rr = metrics.pose_terms(pp, pq, tp, tq)
            losses.append(loss.item())
            t_terms.append(float(tt.mean()) * scale)
            r_terms.append(float(rr.mean()))
            bar.set_postfix(loss=f"{np.mean(losses):.3f}", t=f"{np.mean(t_terms):.2f}m")
        train_s = time.perf_counter() - t0
        calibrate_batchnorm(net, images, aug_eval, dev, rng=np.random.default_rng([preset.seed, epoch, 1]))
        vt, vr = errors(val_fr, *predict_torch(exported, val_fr.images, preset.input_size, dev))
        rec = {
            "epoch": epoch + 1,
            "step": step,
            "loss": float(np.mean(losses)) if losses else None,
            "train_translation_m": float(np.mean(t_terms)) if t_terms else None,
            "train_quat_term": float(np.mean(r_terms)) if r_terms else None,
            "val_median_translation_m": float(np.median(vt)) if len(vt) else None,
            "val_median_rotation_deg": float(np.median(vr)) if len(vr) else None,
            "seconds": round(train_s, 2),
            "images_per_s": round(seen / train_s, 1) if train_s > 0 else None,
            "s_x": s_x.item(),
            "s_q": s_q.item(),
        }
        history.append(rec)
        score = _score(vt, vr, scale) if len(vt) else -epoch
        if best is None or score < best["score"]:
            best = {"epoch": epoch + 1, "score": score}
        ck = checkpoint(epoch)
        torch.save(ck, out / "checkpoints" / f"epoch-{epoch + 1:03d}.pt")
        torch.save(ck, last)
        if best["epoch"] == epoch + 1:
            torch.save(ck, out / "checkpoint-best.pt")
        for old in sorted((out / "checkpoints").glob("epoch-*.pt"))[:-3]:
            old.unlink()
        msg = (
            f"epoch {epoch + 1}/{preset.epochs}: loss {rec['loss']:.4f}, "
            f"train t {rec['train_translation_m']:.2f} m, val median "
            f"{rec['val_median_translation_m'] or 0:.2f} m / {rec['val_median_rotation_deg'] or 0:.1f} deg, "
            f"{rec['images_per_s']} img/s"
        )
        if progress:
            tqdm.write(msg)
        log.info(msg)

    train_seconds = time.perf_counter() - t_start
    report = {
        "dataset": str(dataset),
        "dataset_sha256": sha,
        "preset": preset_dict,
        "tag": preset.tag(),
        "device": str(dev),
        "threads": nthreads,
        "samples": {"train": len(train_fr), "train_rgb": int(rgb_train.sum()), "val": len(val_fr)},
        "position_normalisation": {"centre": centre.tolist(), "scale_m": scale},
        "beta": beta if preset.loss == "beta" else None,
        "init_weights": init_info,
        "epochs_run": len(history),
        "steps": step,
        "best": best,
        "train_seconds": round(train_seconds, 1),
        "history": history,
    }
    if export:
        from .export import export_checkpoint

        card = export_checkpoint(
            out / "checkpoint-best.pt", out / f"{preset.tag()}.onnx", evaluate_on=dataset
        )
        report["export"] = {"onnx": card["model"]["file"], "parity": card["parity"], "test": card["metrics"]}
    report["total_seconds"] = round(time.perf_counter() - t_start, 1)
    (out / "train-report.json").write_text(json.dumps(report, indent=1))
    return report
