"""Shared test helpers: repository paths and the real-data folder (skipped when absent)."""

from __future__ import annotations

import asyncio
import time
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
PROFILES = REPO / "dbc"
FIXTURES = REPO / "vcan_fixtures"
SHARED_DATA = REPO.parent / "shared" / "data"
RAV4 = SHARED_DATA / "real" / "comma2k19_rav4_highway"
FORD = SHARED_DATA / "real" / "openxc_ford_dearborn"


def require_shared_data() -> None:
    """Skip the calling test when ../shared/data is not beside the checkout (a user's clone)."""
    if not (RAV4 / "can0.log").exists():
        pytest.skip(f"real drives not found at {SHARED_DATA} (only in the development workspace)")


@pytest.fixture
def demo_profile():
    from canspoofd.model.profile import load_profile

    return load_profile(PROFILES / "demo.toml")


async def wait_for(predicate, timeout_s: float = 10.0, what: str = "condition") -> None:
    """Poll a condition from a coroutine: tests wait on state, never on fixed sleeps."""
    deadline = time.monotonic() + timeout_s
    while not predicate():
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out waiting for {what}")
        await asyncio.sleep(0.01)
