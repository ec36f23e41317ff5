"""What ships: the wheel holds every package and its data (scenarios, migrations); the
Dockerfile copies every package the wheel is built from; compose.yaml and .env.example
name the same settings."""

import re
import subprocess
import sys
import tomllib
import zipfile
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("planner", "sim", "db", "ledger", "registry", "wire", "app", "sim_client", "migrations")


def test_the_dockerfile_copies_every_package() -> None:
    include = tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["setuptools"][
        "packages"
    ]["find"]["include"]
    tops = {pattern.split(".")[0].rstrip("*") for pattern in include}
    assert tops == set(PACKAGES)
    copied = set(re.findall(r"^COPY (\w+) \1$", (ROOT / "Dockerfile").read_text(), re.M))
    assert copied == tops


def test_compose_and_the_env_example_name_the_same_secrets() -> None:
    compose = (ROOT / "compose.yaml").read_text()
    example = (ROOT / ".env.example").read_text()
    needed = set(re.findall(r"\$\{(\w+):\?", compose))
    given = set(re.findall(r"^(\w+)=$", example, re.M))
    assert needed == given == {"POSTGRES_PASSWORD", "CCC_OPERATOR_TOKEN", "CCC_AUDITOR_TOKEN"}


@pytest.mark.slow
def test_the_wheel_ships_the_packages_and_their_data(tmp_path: Path) -> None:
    build = [sys.executable, "-m", "pip", "wheel", "--no-deps", "--quiet", "-w", str(tmp_path)]
    subprocess.run([*build, str(ROOT)], check=True, capture_output=True, timeout=300)
    (wheel,) = tmp_path.glob("social_planner-*.whl")
    names = set(zipfile.ZipFile(wheel).namelist())
    for package in PACKAGES:
        assert f"{package}/__init__.py" in names, package
    assert "sim/scenarios/paper.toml" in names
    for asset in ("index.html", "style.css", "live.js", "model.js", "road.js", "replay.js"):
        assert f"wire/live_page/{asset}" in names, asset  # /live and `ccc view`
    assert "migrations/script.py.mako" in names and "migrations/env.py" in names
    assert any(n.startswith("migrations/versions/0001_") for n in names)
    assert not any(n.startswith(("tests/", "bench/")) for n in names)
