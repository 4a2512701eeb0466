"""``savla envs`` end to end in a subprocess: listing, a preview image, errors as one line + exit 2."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np


def _savla(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "savla.cli.main", *args], capture_output=True, text=True, timeout=120)


def test_envs_list():
    out = _savla("envs", "list", "--json")
    assert out.returncode == 0, out.stderr
    data = json.loads(out.stdout)
    assert len(data["suites"]["tabletop"]) >= 10
    assert set(data["perturbations"]) == {"camera", "robot_init", "layout"}
    assert all(len(v) == 5 for v in data["perturbations"].values())
    text = _savla("envs", "list")
    assert "pick up the left red cube" in text.stdout


def test_envs_render_writes_both_views(tmp_path):
    import imageio.v3 as iio

    path = tmp_path / "preview.png"
    out = _savla("envs", "render", "--task", "left-cube-plate", "--perturb", "camera:3", "--image-size", "32", "--out", str(path))
    assert out.returncode == 0, out.stderr
    image = iio.imread(path)
    assert image.shape == (32, 64, 3) and np.std(image) > 5


def test_envs_bench_prints_json_last():
    out = _savla("envs", "bench", "--num-envs", "1", "--steps", "5", "--image-size", "16")
    assert out.returncode == 0, out.stderr
    result = json.loads(out.stdout.strip().splitlines()[-1])
    for key in ("steps_per_s", "steps_per_s_per_core", "render_ms", "physics_ms", "num_envs", "image_size", "cores"):
        assert key in result
    assert result["steps_per_s"] > 0 and result["image_size"] == 16


def test_envs_errors_are_one_line_exit_2():
    for args in (
        ["envs", "render", "--task", "nope", "--out", "x.png"],
        ["envs", "render", "--task", "left-cube-plate", "--perturb", "camera:9", "--out", "x.png"],
        ["envs", "bench", "--image-size", "0", "--steps", "1"],
    ):
        out = _savla(*args)
        assert out.returncode == 2, (args, out.stderr)
        assert len(out.stderr.strip().splitlines()) == 1 and out.stderr.startswith("savla: error:")
