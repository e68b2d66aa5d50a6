#!/usr/bin/env bash
# Rebuilds demo/ (the project `make run` imports on first start) from the FZK-Haus IFC file:
# renders the pipeline's `demo` preset at 640x480, denser than the preset (a position every
# 1.25 m of the path, 4 orientations; with the attic's inner loop, 404 keyframes) with 12
# photoreal query renders, keeps it small enough to commit (RGB as JPEG quality 92, depth and
# semantic images as rendered), and trains the demo's PoseNet model. 97 min on the 2-core
# machine with other work beside it (load 5-15). The layout is the wall and inner loops only
# (`--corner-distance 0 --inner-fallback-share 0`), as the committed demo was built: the
# pipeline's corner views and narrow rooms' inner loops came after it (539 keyframes with
# them; docs/benchmarks.md 0f measured both layouts on the same photos).
#   bash scripts/build-demo.sh [IFC]   (default ../shared/data/bim/AC20-FZK-Haus.ifc)
set -euo pipefail
root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cd "$root"
ifc="${1:-../shared/data/bim/AC20-FZK-Haus.ifc}"
bash scripts/setup-python.sh
work="out/demo-build"
python/.venv/bin/bimloc-pipeline all "$ifc" --preset demo --out "$work" \
  --width 640 --height 480 --spacing 1.25 --orientations 4 --queries 12 \
  --corner-distance 0 --inner-fallback-share 0
rm -rf demo.new
python/.venv/bin/python - "$work" demo.new <<'PY'
import json, shutil, sys
from pathlib import Path
from PIL import Image

src, dst = Path(sys.argv[1]), Path(sys.argv[2])

def compact(src: Path, dst: Path) -> None:
    (dst / "rgb").mkdir(parents=True)
    for name in ("manifest.json", "poses.csv", "spaces.json", "mesh.ply"):
        if (src / name).exists():
            shutil.copy(src / name, dst / name)
    for folder in ("depth", "semantic"):
        if (src / folder).is_dir():
            shutil.copytree(src / folder, dst / folder)
    for png in sorted((src / "rgb").glob("*.png")):
        Image.open(png).convert("RGB").save(dst / "rgb" / (png.stem + ".jpg"), quality=92)
    manifest = json.loads((dst / "manifest.json").read_text())
    manifest.setdefault("source", {})["demo"] = "RGB re-encoded as JPEG q92 by scripts/build-demo.sh"
    (dst / "manifest.json").write_text(json.dumps(manifest, indent=1))

compact(src, dst / "keyframes")
compact(src / "queries", dst / "queries")
PY
rm -rf demo/keyframes demo/queries
mkdir -p demo
mv demo.new/keyframes demo/keyframes
mv demo.new/queries demo/queries
rmdir demo.new
# The coarse stage: PoseNet (preset cpu, MobileNetV3-small at 128 px, 12 epochs; minutes).
python/.venv/bin/bimloc-pipeline train demo/keyframes --preset cpu --epochs 12 --out out/models/demo-cpu
cp out/models/demo-cpu/posenet-cpu-*.onnx demo/model.onnx
cp out/models/demo-cpu/posenet-cpu-*.model-card.json demo/model-card.json
du -sh demo
