"""`examples/setup_env.sh` survives a dropped download: pip resumes, a failed install is retried.

The script runs for real (Debian-package check, stamp logic, MUJOCO_GL choice) against a venv
whose `python` is a fake that records its calls and fails the first N `pip install`s.
"""

import os
import subprocess
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]

FAKE_PYTHON = """#!/usr/bin/env bash
# Records each call; fails the first $FAIL_INSTALLS `-m pip install -e ...` calls.
echo "$* PIP_RESUME_RETRIES=${PIP_RESUME_RETRIES:-unset}" >> "$(dirname "$0")/calls.log"
if [ "$1" = "--version" ]; then echo "Python 3.12.0 (fake)"; exit 0; fi
if [ "$1 $2 $3" = "-m pip install" ] && [[ " $* " == *" -e "* ]]; then
    n=$(grep -c -- " -e " "$(dirname "$0")/calls.log")
    [ "$n" -le "$FAIL_INSTALLS" ] && { echo "error: incomplete-download (fake)" >&2; exit 1; }
fi
exit 0
"""


def _run_setup(tmp_path: Path, fail_installs: int) -> tuple[subprocess.CompletedProcess, Path]:
    venv = tmp_path / "venv"
    (venv / "bin").mkdir(parents=True)
    python = venv / "bin" / "python"
    python.write_text(FAKE_PYTHON)
    python.chmod(0o755)
    env = {
        **os.environ,
        "CAAT_VENV": str(venv),
        "CAAT_PIP_RETRY_DELAY": "0",
        "FAIL_INSTALLS": str(fail_installs),
    }
    env.pop("PIP_RESUME_RETRIES", None)
    proc = subprocess.run(
        ["bash", "-c", f'source "{ROOT}/examples/setup_env.sh" test'],
        env=env,
        capture_output=True,
        text=True,
        timeout=120,
    )
    return proc, venv


def _installs(venv: Path) -> list[str]:
    return [line for line in (venv / "bin" / "calls.log").read_text().splitlines() if " -e " in line]


def test_one_failed_install_is_retried_and_pip_resumes_downloads(tmp_path):
    proc, venv = _run_setup(tmp_path, fail_installs=1)
    assert proc.returncode == 0, proc.stderr
    installs = _installs(venv)
    assert len(installs) == 2
    assert all("PIP_RESUME_RETRIES=20" in line for line in installs)
    assert "attempt 1 of 3" in proc.stderr
    assert (venv / ".caat-installed").read_text().strip().endswith(" test")
    assert "[setup] ready" in proc.stdout


def test_an_install_that_keeps_failing_stops_after_three_attempts_with_no_stamp(tmp_path):
    proc, venv = _run_setup(tmp_path, fail_installs=3)
    assert proc.returncode != 0
    assert len(_installs(venv)) == 3
    assert "failed 3 times" in proc.stderr
    # No stamp: the next run installs again instead of trusting a half-installed venv.
    assert not (venv / ".caat-installed").exists()
