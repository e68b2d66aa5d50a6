"""PoseNet on the FZK-Haus ``tiny`` dataset: training lowers the loss, the export passes a
non-vacuous parity check and satisfies contract posenet-v1, evaluation writes its report."""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest

torch = pytest.importorskip("torch")
onnx = pytest.importorskip("onnx")
ort = pytest.importorskip("onnxruntime")

from bimloc_pipeline.export import ParityError, parity_check, parity_inputs, to_onnx  # noqa: E402
from bimloc_pipeline.posenet_model import ExportedPoseNet, PoseNet, get_train_preset  # noqa: E402
from bimloc_pipeline.train import train  # noqa: E402


@pytest.fixture(scope="module")
def tiny_run(fzk_tiny, tmp_path_factory):
    dataset, _ = fzk_tiny
    out = tmp_path_factory.mktemp("posenet") / "tiny"
    report = train(dataset, get_train_preset("tiny"), out, threads=1, progress=False)
    return dataset, out, report


def test_training_lowers_the_loss(tiny_run):
    _, out, report = tiny_run
    losses = [h["loss"] for h in report["history"]]
    assert len(losses) == get_train_preset("tiny").epochs
    assert np.mean(losses[-3:]) < 0.8 * np.mean(losses[:3]), losses
    assert (out / "checkpoint-last.pt").exists() and (out / "checkpoint-best.pt").exists()
    assert len(list((out / "checkpoints").glob("epoch-*.pt"))) == 3
    assert report["samples"]["train"] == 2 * report["samples"]["train_rgb"]  # rgb + semantic


def test_resume_continues_after_the_last_epoch(tiny_run, tmp_path):
    dataset, out, report = tiny_run
    copy = tmp_path / "resume"
    shutil.copytree(out, copy)
    again = train(dataset, get_train_preset("tiny"), copy, threads=1, progress=False, export=False)
    assert again["epochs_run"] == report["epochs_run"] and again["steps"] == report["steps"]
    longer = train(
        dataset, get_train_preset("tiny", epochs=22), copy, threads=1, progress=False, export=False
    )
    assert longer["epochs_run"] == 22  # another preset: starts over, whole


def test_export_satisfies_the_contract(tiny_run):
    _, out, report = tiny_run
    path = out / report["export"]["onnx"]
    m = onnx.load(str(path))
    assert m.ir_version == 8
    assert [o.version for o in m.opset_import if o.domain in ("", "ai.onnx")] == [17]
    meta = {p.key: p.value for p in m.metadata_props}
    assert meta["bimloc.contract"] == "posenet-v1"
    assert meta["bimloc.input_size"] == "64x64"
    assert json.loads(meta["bimloc.mean"]) == [0.485, 0.456, 0.406]
    assert json.loads(meta["bimloc.std"]) == [0.229, 0.224, 0.225]
    assert meta["bimloc.preset"] == report["tag"] == "posenet-tiny-mobilenet_v3_small-64-bauto"
    assert meta["bimloc.dataset_sha256"] == report["dataset_sha256"] and len(report["dataset_sha256"]) == 64
    (inp,) = m.graph.input
    assert inp.name == "image" and inp.type.tensor_type.elem_type == onnx.TensorProto.FLOAT
    dims = [d.dim_param or d.dim_value for d in inp.type.tensor_type.shape.dim]
    assert dims == ["N", 3, 64, 64]
    outs = {
        o.name: [d.dim_param or d.dim_value for d in o.type.tensor_type.shape.dim] for o in m.graph.output
    }
    assert outs == {"position": ["N", 3], "orientation": ["N", 4]}
    # onnxruntime loads it; world metres (near the building) and unit quaternions out, batch 1 and 5
    sess = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    centre = np.array(report["position_normalisation"]["centre"])
    for n in (1, 5):
        x = np.random.default_rng(n).normal(size=(n, 3, 64, 64)).astype(np.float32)
        pos, q = sess.run(["position", "orientation"], {"image": x})
        assert pos.shape == (n, 3) and q.shape == (n, 4)
        assert np.all(np.linalg.norm(pos - centre, axis=1) < 30.0)
        np.testing.assert_allclose(np.linalg.norm(q, axis=1), 1.0, atol=1e-5)
        assert np.all(q[:, 0] >= 0)
    parity = report["export"]["parity"]
    assert parity["input_source"].startswith("keyframes") and parity["inputs"] == 8
    assert parity["output_spread"] > 1e-3
    assert parity["max_abs_diff_position_m"] <= parity["tolerance_position_m"] < 1e-3
    assert parity["max_abs_diff_orientation"] <= parity["tolerance_orientation"] == 1e-4
    card = json.loads((out / (path.stem + ".model-card.json")).read_text())
    assert (
        card["model"]["contract"] == "posenet-v1" and card["metrics"]["test_split_onnxruntime"]["count"] > 0
    )


GEOREFERENCED = [45_000.0, 92_000.0, 310.0]  # metres, as a georeferenced IFC puts its rooms


def test_parity_refuses_a_vacuous_model(tmp_path):
    """An untrained network in eval mode outputs its head biases whatever the input: refused
    near the origin and at georeferenced coordinates alike."""
    net = PoseNet("mobilenet_v3_small", 16, 0.0)
    for centre in ([0.0, 0.0, 0.0], GEOREFERENCED):
        model = ExportedPoseNet(net, centre, 1.0).eval()
        path = to_onnx(model, tmp_path / "m.onnx", 32, {"bimloc.contract": "posenet-v1"})
        inputs, source = parity_inputs(32, None)
        assert source == "random images"
        with pytest.raises(ParityError, match="vacuous"):
            parity_check(model, path, inputs)


def input_dependent_net(seed: int = 0) -> PoseNet:
    """An untrained net whose BatchNorm statistics come from a few batches of noise, so that its
    eval-mode outputs depend on the input (as a trained net's do)."""
    torch.manual_seed(seed)
    net = PoseNet("mobilenet_v3_small", 16, 0.0)
    bns = [m for m in net.modules() if isinstance(m, torch.nn.BatchNorm2d)]
    for m in bns:
        m.reset_running_stats()
        m.momentum = None
    net.train()
    with torch.no_grad():
        for _ in range(4):
            net(torch.randn(16, 3, 32, 32))
    return net.eval()


@pytest.mark.parametrize("scale_m", [25.0, 150.0])
def test_parity_at_georeferenced_coordinates(tmp_path, scale_m):
    """Positions near 10^5 m: float32 has 7.8 mm steps there, so an absolute 1e-4 m tolerance
    fails any export that rounds one coordinate differently. The tolerance is relative to the
    output's scale plus a few float32 steps: float32-level differences pass, and a real
    disagreement (the ONNX graph from another model: a shifted centre, a changed weight)
    still fails."""
    model = ExportedPoseNet(input_dependent_net(), GEOREFERENCED, scale_m).eval()
    path = to_onnx(model, tmp_path / "m.onnx", 32, {"bimloc.contract": "posenet-v1"})
    inputs, _ = parity_inputs(32, None, n_random=8)
    result = parity_check(model, path, inputs)
    assert 8e4 < result["position_magnitude_m"] < 1e5
    step = float(np.spacing(np.float32(92_000.0)))  # 7.8 mm
    # float32 level: a rounding step of the coordinates, and 1e-5 of the spread
    assert result["max_abs_diff_position_m"] <= 2 * step + 1e-5 * result["position_scale_m"]
    assert step <= result["tolerance_position_m"] <= 1e-4 * result["position_scale_m"] + 4 * step
    assert result["tolerance_position_m"] < 0.05

    shifted = ExportedPoseNet(model.net, [GEOREFERENCED[0] + 0.1, *GEOREFERENCED[1:]], scale_m).eval()
    with pytest.raises(ParityError, match="disagree"):
        parity_check(shifted, path, inputs)
    changed = ExportedPoseNet(input_dependent_net(), GEOREFERENCED, scale_m).eval()
    with torch.no_grad():
        changed.net.fc_xyz.bias += 0.2 / scale_m  # 20 cm
    with pytest.raises(ParityError, match="disagree"):
        parity_check(changed, path, inputs)


def test_evaluate_onnx_on_test_split_and_queries(tiny_run, tmp_path):
    from bimloc_pipeline.cli import main

    dataset, out, report = tiny_run
    model = out / report["export"]["onnx"]
    assert main(["evaluate", str(model), str(dataset / "queries"), "--out", str(tmp_path / "q")]) == 0
    rep = json.loads((tmp_path / "q" / "evaluation.json").read_text())
    assert rep["split"] == "all" and rep["metrics"]["count"] == 2 and rep["runtime"] == "onnxruntime"
    for key in ("median_translation_m", "mean_translation_m", "median_rotation_deg", "mean_rotation_deg"):
        assert np.isfinite(rep["metrics"][key])
    assert (tmp_path / "q" / "errors-cdf.png").stat().st_size > 1000
    assert (tmp_path / "q" / "plan.png").stat().st_size > 1000
    # the checkpoint through torch gives the ONNX model's numbers on the test split
    assert (
        main(["evaluate", str(out / "checkpoint-best.pt"), str(dataset), "--out", str(tmp_path / "t")]) == 0
    )
    t = json.loads((tmp_path / "t" / "evaluation.json").read_text())
    o = json.loads((out / "eval-test" / "evaluation.json").read_text())
    assert t["split"] == "test" and t["metrics"]["count"] == o["metrics"]["count"]
    assert t["metrics"]["median_translation_m"] == pytest.approx(
        o["metrics"]["median_translation_m"], abs=1e-3
    )


def _service_binary():
    import os
    from pathlib import Path

    repo = Path(__file__).resolve().parents[2]
    for p in (os.environ.get("BIMLOC_BIN"), repo / "target/release/bimloc", repo / "target/debug/bimloc"):
        if p and Path(p).is_file():
            lib = os.environ.get("ORT_DYLIB_PATH") or str(repo / ".ort/lib/libonnxruntime.so")
            if Path(lib).exists():
                return Path(p), lib
    return None


def test_the_service_accepts_the_model(tiny_run, tmp_path):
    """``PUT /v1/projects/{p}/model`` on a real ``bimloc serve``, when the Rust build is there."""
    import os
    import socket
    import subprocess
    import time
    import urllib.request
    import uuid

    found = _service_binary()
    if found is None:
        pytest.skip("no bimloc binary (cargo build) or ONNX Runtime library (.ort/lib) here")
    binary, lib = found
    _, out, report = tiny_run
    model = (out / report["export"]["onnx"]).read_bytes()
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    env = {**os.environ, "ORT_DYLIB_PATH": lib}
    cmd = [str(binary), "serve", "--db", str(tmp_path / "t.db"), "--bind", f"127.0.0.1:{port}"]
    proc = subprocess.Popen(cmd, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    base = f"http://127.0.0.1:{port}/v1/projects"
    try:
        for _ in range(100):
            try:
                urllib.request.urlopen(base, timeout=1)
                break
            except OSError:
                if proc.poll() is not None:
                    pytest.fail(f"bimloc serve exited: {proc.stderr.read().decode()[-2000:]}")
                time.sleep(0.1)
        req = urllib.request.Request(
            base, data=b'{"name":"tiny"}', headers={"content-type": "application/json"}
        )
        urllib.request.urlopen(req, timeout=10)
        boundary = uuid.uuid4().hex
        body = (
            (
                f'--{boundary}\r\nContent-Disposition: form-data; name="model"; filename="m.onnx"\r\n'
                "Content-Type: application/octet-stream\r\n\r\n"
            ).encode()
            + model
            + f"\r\n--{boundary}--\r\n".encode()
        )
        req = urllib.request.Request(
            f"{base}/tiny/model",
            data=body,
            method="PUT",
            headers={"content-type": f"multipart/form-data; boundary={boundary}"},
        )
        answer = json.loads(urllib.request.urlopen(req, timeout=30).read())
        assert answer["contract"] == "posenet-v1"
        assert (answer["input_width"], answer["input_height"]) == (64, 64)
        assert answer["metadata"]["bimloc.preset"] == report["tag"]
    finally:
        proc.terminate()
        proc.wait(timeout=10)


def test_init_weights_from_a_local_torchvision_file(tmp_path):
    """A torchvision state dict (ImageNet layout, classifier included) loads into the backbone."""
    import torchvision.models as tvm

    src = tvm.mobilenet_v3_small(weights=None)
    torch.save(src.state_dict(), tmp_path / "mnv3.pth")
    from bimloc_pipeline.posenet_model import load_init_weights

    net = PoseNet("mobilenet_v3_small", 32, 0.0)
    info = load_init_weights(net, tmp_path / "mnv3.pth")
    assert info["tensors_loaded"] == info["tensors_in_backbone"] > 100
    w = net.backbone.features[0][0].weight
    assert torch.equal(w, src.features[0][0].weight)
