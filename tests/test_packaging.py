"""Every import package in the tree is listed in pyproject.toml (a wheel would lack it)."""

import tomllib
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def test_every_package_directory_is_installed():
    config = tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["setuptools"]
    listed = {config["package-dir"][p] for p in config["packages"]}
    for top in ("protocol", "server", "client"):
        for init in (ROOT / top).rglob("__init__.py"):
            folder = init.parent.relative_to(ROOT).as_posix()
            assert folder in listed, f"{folder} is not in pyproject.toml's packages"
