"""The built wheel installs one name, ``greenhouse_vision``, and works beside other top-level ``datasets`` / ``export``
/ ``models`` packages, from a folder outside the repository."""

import json
import shutil
import site
import subprocess
import sys
import zipfile
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def wheel(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("wheel")
    # a copy of the sources: setuptools leaves build/ beside them, whose stale files would leak into later wheels
    source = out / "source"
    ignore = shutil.ignore_patterns(".git", ".venv", "build", "runs", "outputs", "data", "*.egg-info", "__pycache__")
    shutil.copytree(ROOT, source, ignore=ignore)
    subprocess.run(
        [
            sys.executable,
            "-m",
            "pip",
            "wheel",
            "--quiet",
            "--no-deps",
            "--no-build-isolation",
            "-w",
            str(out),
            str(source),
        ],
        check=True,
        capture_output=True,
        cwd=out,
    )
    (path,) = out.glob("greenhouse_vision-*.whl")
    return path


def test_wheel_holds_one_top_level_name_and_the_configs(wheel):
    names = zipfile.ZipFile(wheel).namelist()
    top = {name.split("/")[0] for name in names}
    assert {t for t in top if not t.endswith(".dist-info")} == {"greenhouse_vision"}
    for needed in (
        "greenhouse_vision/models/ops/quadric.py",
        "greenhouse_vision/datasets/synthetic/sets.py",
        "greenhouse_vision/export/runtime.py",
        "greenhouse_vision/configs/volume/pointnet2.yaml",
        "greenhouse_vision/configs/profiles/robot_laptop.yaml",
        *(f"greenhouse_vision/weights/{f}" for f in ("pointnet2.ckpt", "pointnet2.onnx", "calibration.json")),
        "greenhouse_vision/weights/MODEL_CARD.md",
        "greenhouse_vision/weights/card.json",
    ):
        assert needed in names, needed
    entry_points = next(n for n in names if n.endswith("entry_points.txt"))
    scripts = zipfile.ZipFile(wheel).read(entry_points).decode()
    assert all(f"{s} = " in scripts for s in ("gv-train", "gv-evaluate", "gv-export", "gv-predict"))


@pytest.mark.slow
def test_wheel_install_works_beside_foreign_top_level_packages(wheel, tmp_path):
    venv = tmp_path / "venv"
    subprocess.run([sys.executable, "-m", "venv", str(venv)], check=True, capture_output=True)
    python = venv / "bin" / "python"
    venv_site = subprocess.run(
        [python, "-c", "import sysconfig; print(sysconfig.get_paths()['purelib'])"],
        check=True,
        capture_output=True,
        text=True,
    ).stdout.strip()
    # the training stack from the project's venv, read as plain paths: its editable-install hook (a .pth there) is
    # not run, so greenhouse_vision can only come from the wheel
    (Path(venv_site) / "stack.pth").write_text("\n".join(site.getsitepackages()) + "\n")
    subprocess.run(
        [python, "-m", "pip", "install", "--quiet", "--no-deps", "--no-index", str(wheel)],
        check=True,
        capture_output=True,
    )
    # a YOLOv5-style checkout: top-level datasets/, models/ and export.py of its own
    other = tmp_path / "other_project"
    (other / "datasets").mkdir(parents=True)
    (other / "datasets" / "__init__.py").write_text("NAME = 'stand-in datasets'\n")
    (other / "models").mkdir()
    (other / "models" / "__init__.py").write_text("NAME = 'stand-in models'\n")
    (other / "export.py").write_text("raise SystemExit('the other project export.py ran')\n")
    env = {"PATH": f"{venv / 'bin'}:/usr/bin:/bin", "PYTHONPATH": str(other), "HOME": str(tmp_path)}
    run = lambda *command: subprocess.run(command, cwd=other, env=env, capture_output=True, text=True, timeout=300)

    result = run(str(venv / "bin" / "gv-train"), "--help")
    assert result.returncode == 0 and "--config" in result.stdout, result.stderr
    for command in ((str(venv / "bin" / "gv-export"),), (str(python), "-m", "greenhouse_vision.export_cli")):
        result = run(*command, "onnx", "--help")
        assert result.returncode == 0 and "gv-export onnx" in result.stdout, result.stderr
    probe = (
        "import json, datasets, models, greenhouse_vision.export.runtime as runtime\n"
        "from greenhouse_vision.resources import find_config\n"
        "import greenhouse_vision.models as gv_models\n"
        "import numpy as np\n"
        "from greenhouse_vision import load\n"
        "u = np.random.default_rng(0).normal(size=(300, 3))\n"
        "crop = 0.03 * u / np.linalg.norm(u, axis=1, keepdims=True) + [0, 0, 1.0]\n"
        "result = load('ransac').predict(crop)[0]\n"
        "shipped = load('pointnet2', threads=1)\n"
        "print(json.dumps({'datasets': datasets.NAME, 'models': models.NAME, 'runtime': runtime.__file__,\n"
        "    'volume_cm3': result.volume_cm3, 'shipped': shipped.name,\n"
        "    'shipped_cm3': shipped.predict(crop)[0].volume_cm3,\n"
        "    'config': str(find_config('volume/pointnet2')), 'gv_models': gv_models.__file__,\n"
        "    'fitters': gv_models.list_models('fitter')}))\n"
    )
    result = run(str(python), "-c", probe)
    assert result.returncode == 0, result.stderr
    found = json.loads(result.stdout)
    assert found["datasets"] == "stand-in datasets" and found["models"] == "stand-in models"
    for key in ("runtime", "config", "gv_models", "shipped"):
        assert found[key].startswith(venv_site), (key, found[key])
    assert "ransac" in found["fitters"]
    assert found["volume_cm3"] == pytest.approx(4 / 3 * 3.141592653589793 * 3.0**3, rel=1e-6)  # the three-line API
    assert found["shipped"].endswith("weights/pointnet2.onnx") and found["shipped_cm3"] > 0  # no path, no training
