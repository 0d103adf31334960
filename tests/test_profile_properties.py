"""Property-based tests for the profile loader: any document is a profile of finite figures, or one
ProfileError that names what is wrong; nothing else escapes."""

from __future__ import annotations

import contextlib
import copy
import dataclasses
import math
import tomllib
from pathlib import Path
from typing import Any

from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from canspoofd.errors import ProfileError
from canspoofd.model.profile import PROFILE_KEYS, load_profile, parse_profile

ROOT = Path(__file__).resolve().parents[1]
PROFILES = [
    ROOT / "dbc" / name for name in ("demo.toml", "toyota_rav4_2018.toml", "ford_openxc.toml")
]
BASES = [tomllib.loads(path.read_text()) for path in PROFILES]

HOSTILE = st.one_of(
    st.sampled_from(
        [
            math.nan,
            math.inf,
            -math.inf,
            1e308,
            -1e308,
            0.0,
            -1.0,
            0,
            -5,
            10**400,
            True,
            "",
            "left",
            "right",
            "km/h",
            "nan",
            [],
            [math.nan],
            {},
            {"x": 1},
        ]
    ),
    st.floats(allow_nan=True, allow_infinity=True),
    st.integers(),
    st.text(max_size=8),
    st.lists(st.floats(), max_size=3),
)


def _leaves(doc: dict[str, Any], prefix: tuple[str, ...] = ()) -> list[tuple[str, ...]]:
    out: list[tuple[str, ...]] = [prefix] if prefix else []
    for key, value in doc.items():
        out += _leaves(value, (*prefix, key)) if isinstance(value, dict) else [(*prefix, key)]
    return out


@st.composite
def mutated(draw: st.DrawFn) -> tuple[int, dict[str, Any]]:
    which = draw(st.integers(0, len(BASES) - 1))
    doc = copy.deepcopy(BASES[which])
    for _ in range(draw(st.integers(1, 4))):
        path = draw(st.sampled_from(_leaves(doc) or [("vehicle",)]))
        parent = doc
        for key in path[:-1]:
            parent = parent.setdefault(key, {}) if isinstance(parent.get(key, {}), dict) else {}
        action = draw(st.sampled_from(["set", "delete", "add"]))
        if action == "delete":
            parent.pop(path[-1], None)
        elif action == "add":
            parent[
                draw(
                    st.sampled_from(["reconstruction", "estimator", "detector", "regression", "x"])
                )
            ] = draw(
                st.one_of(
                    HOSTILE,
                    st.dictionaries(
                        st.sampled_from(
                            [
                                "max_can_gap_s",
                                "gps_timeout_s",
                                "paper",
                                "curvature_coeffs",
                                "gps_white_sigma_m",
                            ]
                        ),
                        HOSTILE,
                        max_size=2,
                    ),
                )
            )
        else:
            parent[path[-1]] = draw(HOSTILE)
    return which, doc


def _finite(value: Any) -> bool:
    if isinstance(value, float):
        return math.isfinite(value)
    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        return all(_finite(getattr(value, f.name)) for f in dataclasses.fields(value))
    if isinstance(value, tuple):
        return all(_finite(v) for v in value)
    return True


@settings(max_examples=400, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(mutated())
def test_any_profile_document_is_finite_or_one_profile_error(case):
    which, doc = case
    try:
        profile = parse_profile(doc, base_dir=PROFILES[which].parent, source=PROFILES[which])
    except ProfileError as exc:
        assert str(exc)
        return
    assert _finite(profile)
    assert profile.wheelbase_m > 0 and profile.steering_ratio > 0 and profile.speed_scale > 0


@settings(max_examples=200, deadline=None)
@given(st.binary(max_size=400))
def test_any_file_is_a_profile_or_one_profile_error(tmp_path_factory, data):
    path = tmp_path_factory.mktemp("profile") / "p.toml"
    path.write_bytes(data)
    with contextlib.suppress(ProfileError):
        load_profile(path)


def test_nan_and_inf_in_toml_are_refused_by_name(tmp_path):
    text = (ROOT / "dbc" / "demo.toml").read_text()
    for key, value in (
        ("steering_offset_deg = 0.0", "steering_offset_deg = nan"),
        ("wheelbase_m = 2.7", "wheelbase_m = inf"),
        ("speed_scale = 1.0", "speed_scale = inf"),
    ):
        path = tmp_path / "p.toml"
        path.write_text(text.replace(key, value))
        (tmp_path / "canspoofd_demo.dbc").write_text(
            (ROOT / "dbc" / "canspoofd_demo.dbc").read_text()
        )
        try:
            load_profile(path)
        except ProfileError as exc:
            assert value.split(" = ")[0] in str(exc)
        else:
            raise AssertionError(f"{value} was accepted")


@st.composite
def with_unknown_key(draw: st.DrawFn) -> tuple[str, str, dict[str, Any]]:
    table = draw(st.sampled_from(sorted(PROFILE_KEYS)))
    key = draw(st.text(min_size=1, max_size=12).filter(lambda k: k not in PROFILE_KEYS[table]))
    doc = copy.deepcopy(BASES[0])
    parent = doc
    for name in table.split(".") if table else ():
        parent = parent.setdefault(name, {})
    parent[key] = draw(HOSTILE)
    return table, key, doc


@settings(max_examples=200, deadline=None)
@given(with_unknown_key())
def test_any_key_not_in_the_schema_is_a_profile_error_naming_it(case):
    table, key, doc = case
    try:
        parse_profile(doc, base_dir=PROFILES[0].parent, source=PROFILES[0])
    except ProfileError as exc:
        where = f"[{table}]" if table else "the top level"
        assert f"unknown key '{key}' in {where}" in str(exc)
    else:
        raise AssertionError(f"unknown key {key!r} in [{table}] was accepted")
