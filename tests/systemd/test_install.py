"""``systemd/install.sh`` into a temporary root (``--root DIR``, as for an image): install, install
again (the owner's config kept, the code upgraded), uninstall (config and state kept), purge.

The package goes into the service's environment with ``pip install --no-deps`` (PIP_NO_DEPS):
the script's own steps all run as on a vehicle (venv, build of this tree, user, config, unit);
only the dependency download is left out to keep this test fast. The full install with its
dependencies is what ``.ci/vehicle-install`` checks.
"""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]

pytestmark = pytest.mark.skipif(os.geteuid() != 0, reason="install.sh runs as root (it creates a system user)")


def _install(src: Path, root: Path, *args: str) -> str:
    env = {**os.environ, "PYTHON": sys.executable, "PIP_NO_DEPS": "1", "PIP_DISABLE_PIP_VERSION_CHECK": "1"}
    r = subprocess.run(["bash", str(src / "systemd" / "install.sh"), "--root", str(root), *args],
                       capture_output=True, text=True, env=env, timeout=240)
    assert r.returncode == 0, r.stdout + r.stderr
    return r.stdout + r.stderr


def _installed(root: Path, rel: str) -> Path:
    found = list((root / "opt/companion/.venv/lib").glob(f"python3*/site-packages/{rel}"))
    assert len(found) == 1, found
    return found[0]


@pytest.mark.timeout(400)
def test_install_twice_then_uninstall_then_purge(tmp_path):
    src = tmp_path / "src"
    src.mkdir()
    for name in ("companion", "mission", "sitl", "systemd", "pyproject.toml", "README.md"):
        (shutil.copytree if (ROOT / name).is_dir() else shutil.copy2)(ROOT / name, src / name)
    root = tmp_path / "root"
    (root / "etc").mkdir(parents=True)
    for db in ("passwd", "group", "shadow", "gshadow"):  # the image's user database
        if Path("/etc", db).exists():
            shutil.copy2(Path("/etc", db), root / "etc" / db)

    out = _install(src, root)
    assert "systemctl skipped" in out
    config = root / "etc/companion/config.yaml"
    assert config.read_text() == (ROOT / "systemd/config.vehicle.example.yaml").read_text()
    assert (root / "etc/systemd/system/companion.service").read_text() == (ROOT / "systemd/companion.service").read_text()
    assert (root / "opt/companion/README.md").is_file()
    assert _installed(root, "companion/__init__.py").read_text() == (ROOT / "companion/__init__.py").read_text()
    assert len(list((root / "opt/companion/.venv/lib").glob("python3*/site-packages/companion_nav-*.dist-info"))) == 1
    user = [line for line in (root / "etc/passwd").read_text().splitlines() if line.startswith("companion:")]
    assert len(user) == 1 and user[0].split(":")[5:] == ["/var/lib/companion", "/usr/sbin/nologin"], user
    assert any(line.startswith("companion:") for line in (root / "etc/group").read_text().splitlines())

    # the owner edits the config; a new version of the code comes
    config.write_text(config.read_text() + "# edited by the owner\n")
    edited = config.read_text()
    (src / "companion/__init__.py").write_text((src / "companion/__init__.py").read_text() + "UPGRADED = True\n")
    (root / "var/lib/companion").mkdir(parents=True)
    (root / "var/lib/companion/flight.tlog").write_bytes(b"\xfd")
    out = _install(src, root)
    assert "kept" in out and config.read_text() == edited
    assert _installed(root, "companion/__init__.py").read_text().endswith("UPGRADED = True\n")
    assert len(list((root / "opt/companion/.venv/lib").glob("python3*/site-packages/companion_nav-*.dist-info"))) == 1
    assert sum(line.startswith("companion:") for line in (root / "etc/passwd").read_text().splitlines()) == 1

    out = _install(src, root, "--uninstall")
    assert not (root / "opt/companion").exists() and not (root / "etc/systemd/system/companion.service").exists()
    assert not any(line.startswith("companion:") for line in (root / "etc/passwd").read_text().splitlines())
    assert not any(line.startswith("companion:") for line in (root / "etc/group").read_text().splitlines())
    assert config.read_text() == edited and (root / "var/lib/companion/flight.tlog").exists()

    _install(src, root, "--uninstall", "--purge")
    assert not (root / "etc/companion").exists() and not (root / "var/lib/companion").exists()


def test_install_refuses_bad_options():
    for args, why in ((["--bogus"], "unknown option"), (["--purge"], "--purge goes with --uninstall"), (["--root"], "needs")):
        r = subprocess.run(["bash", str(ROOT / "systemd/install.sh"), *args], capture_output=True, text=True, timeout=30)
        assert r.returncode == 2 and why in r.stderr, (args, r.stderr)
