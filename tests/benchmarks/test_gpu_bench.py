"""benchmarks/gpu.sh runs end to end (--smoke: the tiny preset on the CPU) and writes its JSON and table."""

from __future__ import annotations

import json
import os
import subprocess
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[2]


@pytest.mark.slow  # a subprocess importing torch and timing a few steps: ~20 s on 2 loaded cores
def test_gpu_benchmark_smoke_writes_every_figure(tmp_path: Path) -> None:
    env = {**os.environ, "OMP_NUM_THREADS": "1", "PYTHON": str(REPO / ".venv" / "bin" / "python")}
    proc = subprocess.run(["bash", str(REPO / "benchmarks" / "gpu.sh"), "--smoke", "--out", str(tmp_path),
                           "--tokens", "32", "48"], cwd=REPO, env=env, capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr[-2000:]
    result = json.loads((tmp_path / "gpu_bench.json").read_text())
    assert result["preset"] == "tiny" and result["environment"]["device"] == "cpu"
    runs = {(r["point_tokens"], r["precision"]) for r in result["runs"]}
    assert runs == {(32, "fp32"), (32, "bf16"), (48, "fp32"), (48, "bf16")}
    for r in result["runs"]:
        ts = r["train_step"]
        assert 0 < ts["min_s"] <= ts["median_s"] <= ts["max_s"] and ts["n"] == 2
        for key in ("infer_image_b1", "infer_point_b1", "infer_image_b2", "infer_point_b2"):
            assert r[key]["fps"] > 0
        assert 0 < r["infer_pair_b1_fps"] < min(r["infer_image_b1"]["fps"], r["infer_point_b1"]["fps"])
    table = (tmp_path / "gpu_bench.md").read_text()
    assert table.count("\n| 32 |") == 2 and table.count("\n| 48 |") == 2

