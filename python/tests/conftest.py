"""Shared paths for the metafly Python package tests.

``METAFLY_ROOT`` is the repository (default: two levels up from here) and
``METAFLY_BIN`` the ``metafly`` binary (set by ``tests/python_pkg.rs``;
default ``target/release/metafly``).
"""

from __future__ import annotations

import os
from pathlib import Path

import pytest

ROOT = Path(os.environ.get("METAFLY_ROOT", Path(__file__).resolve().parents[2]))


@pytest.fixture(scope="session")
def root() -> Path:
    return ROOT


@pytest.fixture(scope="session")
def metafly_bin() -> Path:
    b = Path(os.environ.get("METAFLY_BIN", ROOT / "target" / "release" / "metafly"))
    if not b.exists():
        pytest.skip(f"no metafly binary at {b} (build it with cargo build --release, or set METAFLY_BIN)")
    return b
