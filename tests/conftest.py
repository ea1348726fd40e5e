"""Shared fixtures: the real nuScenes scene in ../shared and a prepared workspace of it."""

from __future__ import annotations

from pathlib import Path

import pytest

REAL_ROOT = Path(__file__).resolve().parents[2] / "shared" / "nuscenes-real"
REAL_VERSION = "v1.0-mini"


def _require_real() -> Path:
    if not (REAL_ROOT / REAL_VERSION / "scene.json").exists():
        pytest.skip(f"real nuScenes scene not found at {REAL_ROOT} (../shared is absent)")
    return REAL_ROOT


@pytest.fixture(scope="session")
def real_root() -> Path:
    return _require_real()


@pytest.fixture(scope="session")
def real_nusc(real_root):
    from nuscenes.nuscenes import NuScenes

    return NuScenes(version=REAL_VERSION, dataroot=str(real_root), verbose=False)


@pytest.fixture(scope="session")
def real_workspace(real_root, tmp_path_factory) -> Path:
    """The real scene prepared with keyframes only (it ships no sweep files)."""
    from pipeline.prepare import prepare_workspace

    out = tmp_path_factory.mktemp("real_ws")
    prepare_workspace(real_root, REAL_VERSION, out, nsweeps=1, progress=False)
    return out
