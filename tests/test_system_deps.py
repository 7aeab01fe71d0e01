"""`scripts/system_deps.sh`, which every make target runs first, driven with stand-in ``ldconfig``, ``id`` and
``apt-get`` on PATH: libusb present → nothing; missing as root → installed; missing otherwise → the command, exit 1."""

import os
import shutil
import subprocess
from pathlib import Path

import pytest

SCRIPT = Path(__file__).resolve().parents[1] / "scripts" / "system_deps.sh"
LIBUSB = "\tlibusb-1.0.so.0 (libc6,x86-64) => /lib/x86_64-linux-gnu/libusb-1.0.so.0"


def _run(tmp_path, *, present: bool, uid: int, apt: bool = True, args=()):
    bin_dir = tmp_path / "bin"
    bin_dir.mkdir(exist_ok=True)
    log = tmp_path / "apt.log"
    stubs = {
        "ldconfig": f"echo '{LIBUSB if present else 'libc.so.6'}'",
        "id": f"echo {uid}",
    }
    if apt:
        stubs["apt-get"] = f'echo "$@" >> {log}'
    for name, body in stubs.items():
        path = bin_dir / name
        path.write_text(f"#!/bin/sh\n{body}\n")
        path.chmod(0o755)
    if not (bin_dir / "grep").exists():  # the one real tool the script needs; nothing else is on PATH
        (bin_dir / "grep").symlink_to(shutil.which("grep"))
    env = {**os.environ, "PATH": str(bin_dir)}
    bash = shutil.which("bash")
    run = subprocess.run([bash, str(SCRIPT), *args], capture_output=True, text=True, env=env, timeout=60)
    calls = log.read_text().splitlines() if log.exists() else []
    return run, calls


def test_present_does_nothing(tmp_path):
    for uid in (0, 1000):
        run, calls = _run(tmp_path, present=True, uid=uid)
        assert run.returncode == 0 and run.stdout == run.stderr == "" and calls == []


def test_missing_as_root_installs_it_and_says_so(tmp_path):
    run, calls = _run(tmp_path, present=False, uid=0)
    assert run.returncode == 0 and "installing it" in run.stdout and "installed" in run.stdout
    assert calls[0].startswith("update") and "install -y -qq libusb-1.0-0" in calls[1]


@pytest.mark.parametrize("args", [(), ("--install",)])
def test_missing_without_root_prints_the_command_and_fails(tmp_path, args):
    run, calls = _run(tmp_path, present=False, uid=1000, args=args)
    assert run.returncode == 1 and calls == []
    assert "sudo" in run.stderr and "libusb-1.0-0" in run.stderr


def test_missing_as_root_without_apt_get_prints_the_command(tmp_path):
    run, calls = _run(tmp_path, present=False, uid=0, apt=False)
    assert run.returncode == 1 and "apt-get install -y libusb-1.0-0" in run.stderr
