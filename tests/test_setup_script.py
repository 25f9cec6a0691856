"""tools/setup.sh, the set-up both quick-start commands run: its early decisions, in a scratch copy
with stand-ins for apt and a foreign python3 on the PATH (nothing is installed)."""

import os
import shutil
import subprocess
import sys
from pathlib import Path

from vias.runtime.config import REPO_ROOT


def _scratch(tmp_path: Path) -> Path:
    """A copy of the script beside this checkout's pyproject/setup.py, with a finished .venv whose
    python is this interpreter's venv and whose stamp matches."""
    root = tmp_path / "repo with space"
    (root / "tools").mkdir(parents=True)
    shutil.copy(REPO_ROOT / "tools" / "setup.sh", root / "tools" / "setup.sh")
    for name in ("pyproject.toml", "setup.py"):
        shutil.copy(REPO_ROOT / name, root / name)
    (root / ".venv" / "bin").mkdir(parents=True)
    # this interpreter, except that a pip install (which would change this checkout's real .venv) is refused
    _fake(root / ".venv" / "bin", "python",
          f'case "$*" in *"-m pip install"*) echo "scratch .venv: pip install refused" >&2; exit 97;; esac\nexec "{sys.executable}" "$@"')
    want = subprocess.run(f"cat pyproject.toml setup.py | sha256sum | cut -d' ' -f1", shell=True, cwd=root,
                          capture_output=True, text=True, check=True).stdout.strip()
    (root / ".venv" / ".vias-setup-stamp").write_text(want + "\n")
    return root


def _fake(bin_dir: Path, name: str, body: str) -> None:
    bin_dir.mkdir(exist_ok=True)
    (bin_dir / name).write_text("#!/bin/sh\n" + body + "\n")
    (bin_dir / name).chmod(0o755)


def test_a_finished_venv_is_used_whatever_python3_is_now(tmp_path):
    """The version check used to run first: with python3 (or PYTHON) not 3.11, every quick-start
    command exited 2 even though the .venv was complete."""
    root = _scratch(tmp_path)
    fake = tmp_path / "bin"
    _fake(fake, "python3.12", 'echo "Python 3.12.0"; exit 1')
    _fake(fake, "dpkg-query", "echo 'install ok installed'")  # every package present: no real apt here
    env = {**os.environ, "PYTHON": str(fake / "python3.12"), "PATH": f"{fake}:{os.environ['PATH']}"}
    r = subprocess.run(["bash", "tools/setup.sh"], cwd=root, capture_output=True, text=True, timeout=60, env=env)
    assert r.returncode == 0, r.stderr
    # with no usable .venv to update the same python3 is refused, with the advice
    (root / ".venv" / "bin" / "python").unlink()
    r = subprocess.run(["bash", "tools/setup.sh"], cwd=root, capture_output=True, text=True, timeout=60, env=env)
    assert r.returncode == 2 and "needs Python 3.11" in r.stderr and "PYTHON=" in r.stderr


def test_a_finished_venv_needs_no_python3_venv_package(tmp_path):
    """python3-venv is needed only to make the .venv: a finished one (made another way) on a
    machine without that package, as a non-root user without sudo, is used as it is."""
    root = _scratch(tmp_path)
    fake = tmp_path / "bin"
    _fake(fake, "dpkg-query", '[ "$3" = python3-venv ] && exit 1; echo "install ok installed"')
    _fake(fake, "id", "echo 1000")
    env = {**os.environ, "PATH": f"{fake}:{os.environ['PATH']}"}
    r = subprocess.run(["bash", "tools/setup.sh"], cwd=root, capture_output=True, text=True, timeout=60, env=env)
    assert r.returncode == 0 and "installing system packages" not in r.stdout, (r.stdout, r.stderr)


def test_a_failed_apt_update_stops_the_set_up(tmp_path):
    """`apt-get update && apt-get install` under set -e: a failed update skipped the install and the
    set-up went on (to "done") without the GL libraries."""
    root = _scratch(tmp_path)
    fake = tmp_path / "bin"
    _fake(fake, "dpkg-query", "exit 1")  # every package missing
    _fake(fake, "id", "echo 0")  # root: no sudo needed
    _fake(fake, "apt-get", f'[ "$1" = update ] && exit 100; touch "{tmp_path}/installed"')
    r = subprocess.run(["bash", "tools/setup.sh"], cwd=root, capture_output=True, text=True, timeout=60,
                       env={**os.environ, "PATH": f"{fake}:{os.environ['PATH']}"})
    assert r.returncode == 100 and not (tmp_path / "installed").exists(), (r.returncode, r.stderr)
    _fake(fake, "apt-get", f'touch "{tmp_path}/installed"')  # an update that works: the install runs
    r = subprocess.run(["bash", "tools/setup.sh"], cwd=root, capture_output=True, text=True, timeout=60,
                       env={**os.environ, "PATH": f"{fake}:{os.environ['PATH']}"})
    assert r.returncode == 0 and (tmp_path / "installed").exists(), r.stderr


def test_python_is_checked_before_any_package_is_installed(tmp_path):
    """A machine the set-up will refuse (python3 not 3.11, no finished .venv) used to get the
    system packages installed through apt first, then the refusal."""
    root = _scratch(tmp_path)
    (root / ".venv" / "bin" / "python").unlink()  # a .venv to make
    fake = tmp_path / "bin"
    _fake(fake, "python3.12", 'echo "Python 3.12.0"; exit 1')
    _fake(fake, "dpkg-query", "exit 1")  # every package missing
    _fake(fake, "id", "echo 0")
    _fake(fake, "apt-get", f'touch "{tmp_path}/apt-ran"')
    env = {**os.environ, "PYTHON": str(fake / "python3.12"), "PATH": f"{fake}:{os.environ['PATH']}"}
    r = subprocess.run(["bash", "tools/setup.sh"], cwd=root, capture_output=True, text=True, timeout=60, env=env)
    assert r.returncode == 2 and "needs Python 3.11" in r.stderr and not (tmp_path / "apt-ran").exists(), r.stderr


def test_a_machine_without_dpkg_is_told_what_to_install_and_goes_on(tmp_path):
    """Not Debian or Ubuntu: there is no apt to ask. With a finished .venv the set-up used to fail
    on the missing dpkg-query/apt-get; it now says what the packages are for and goes on."""
    root = _scratch(tmp_path)
    only = tmp_path / "only"  # a PATH with the tools the script uses, and no dpkg-query or apt-get
    only.mkdir()
    for tool in ("cat", "sha256sum", "cut", "dirname", "grep", "id", "head", "rm", "tail", "bash"):
        os.symlink(shutil.which(tool), only / tool)
    r = subprocess.run([shutil.which("bash"), "tools/setup.sh"], cwd=root, capture_output=True, text=True, timeout=60,
                       env={**os.environ, "PATH": str(only)})
    assert r.returncode == 0, r.stderr
    assert "no dpkg here (not Debian or Ubuntu)" in r.stdout and "EGL or OSMesa" in r.stdout


def test_a_usable_venv_with_a_stale_stamp_is_updated_whatever_python3_is(tmp_path):
    """pyproject changed (stale stamp) but the .venv is a working 3.11 one: only the pip step is
    needed, so a python3 of another version must not refuse it (a review found it refused)."""
    root = _scratch(tmp_path)
    (root / ".venv" / ".vias-setup-stamp").write_text("stale\n")
    log = tmp_path / "pip.log"
    (root / ".venv" / "bin" / "python").unlink()
    _fake(root / ".venv" / "bin", "python", f'case "$*" in *"-m pip install"*) echo "$*" >> "{log}";; esac; exit 0')
    fake = tmp_path / "bin"
    _fake(fake, "python3.12", 'echo "Python 3.12.0"; exit 1')
    _fake(fake, "dpkg-query", "echo 'install ok installed'")
    env = {**os.environ, "PYTHON": str(fake / "python3.12"), "PATH": f"{fake}:{os.environ['PATH']}"}
    r = subprocess.run(["bash", "tools/setup.sh"], cwd=root, capture_output=True, text=True, timeout=60, env=env)
    assert r.returncode == 0 and "[setup] done" in r.stdout, (r.stdout, r.stderr)
    assert "install -e .[dev]" in log.read_text() and "creating .venv" not in r.stdout
