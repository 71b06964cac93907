"""Property-based fuzzing of the flight-file loader (hypothesis, derandomized: reproducible).

Property: whatever the input — a valid file with any of its values replaced, an arbitrary YAML
document built from the schema's own keys, arbitrary text, a valid file with characters
inserted or deleted — ``load_config``/``parse_config`` either returns a config that the
station and the simulator can use (its law builds, its gains are finite) or raises
``ConfigError`` whose message is one line naming the file. Never another exception.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import yaml

hypothesis = pytest.importorskip("hypothesis")
from hypothesis import HealthCheck, given, settings  # noqa: E402
from hypothesis import strategies as st  # noqa: E402

from gcs_formation.config import (  # noqa: E402
    TOP_LEVEL_KEYS,
    FlightConfig,
    load_config,
    parse_config,
)
from gcs_formation.errors import ConfigError  # noqa: E402

ROOT = Path(__file__).resolve().parent.parent
TEMPLATES = [ROOT / "tests" / "data" / "station-three.yaml", ROOT / "vehicles" / "paper-five.yaml",
             ROOT / "vehicles" / "chevron.yaml"]
RAW = [yaml.safe_load(p.read_text()) for p in TEMPLATES]
TEXTS = [p.read_text() for p in TEMPLATES]
SOURCE = "/tmp/fuzz/flight.yaml"

FUZZ = settings(max_examples=300, deadline=None, derandomize=True,
                suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large])


def _keys(node: Any, out: set[str]) -> set[str]:
    if isinstance(node, dict):
        for k, v in node.items():
            out.add(str(k))
            _keys(v, out)
    elif isinstance(node, list):
        for v in node:
            _keys(v, out)
    return out


KEYS = sorted(_keys(RAW, set(TOP_LEVEL_KEYS)) | {
    "signing", "mode", "key_file", "signing_key_file", "kind", "edges", "leader_links",
    "min_m", "max_m", "radius_m", "min_alt_m", "max_alt_m", "action", "second_action"})

scalars = st.one_of(
    st.none(), st.booleans(),
    st.integers(min_value=-(2**70), max_value=2**70),
    st.floats(allow_nan=True, allow_infinity=True),
    st.sampled_from([0, 1, -1, 0.0, -0.0, 1e-320, 1e308, 255, 256, 254, 0.02, 50, "nan",
                     ".inf", "", " ", "px4", "ardupilot", "flight", "ring", "box",
                     "cylinder", "require", "off", "udpin://0.0.0.0:14540", "a", "b"]),
    st.text(max_size=12),
)
values = st.recursive(
    scalars,
    lambda inner: st.one_of(st.lists(inner, max_size=5),
                            st.dictionaries(st.one_of(st.sampled_from(KEYS), st.text(max_size=6),
                                                      st.integers(-3, 3)),
                                            inner, max_size=5)),
    max_leaves=20)


def _paths(node: Any, prefix: tuple[Any, ...] = ()) -> list[tuple[Any, ...]]:
    out = [prefix]
    if isinstance(node, dict):
        for k, v in node.items():
            out += _paths(v, (*prefix, k))
    elif isinstance(node, list):
        for i, v in enumerate(node):
            out += _paths(v, (*prefix, i))
    return out


def _replace(doc: Any, path: tuple[Any, ...], value: Any) -> Any:
    if not path:
        return value
    parent = doc
    for p in path[:-1]:
        parent = parent[p]
    parent[path[-1]] = value
    return doc


def _usable(cfg: FlightConfig) -> None:
    """What a valid config promises downstream: a law, finite gains and arrays."""
    gains = cfg.effective_gains()
    assert all(math.isfinite(v) for v in vars(gains).values() if isinstance(v, float))
    law = cfg.law()
    assert law.offsets_m.shape == (len(cfg.vehicles), 3)
    for arr in (cfg.leader_start_m, cfg.leader_target_m, cfg.offsets_m, cfg.starts_m,
                cfg.adjacency, cfg.pinning):
        assert np.isfinite(arr).all()


def _check(call: Any) -> None:
    try:
        cfg = call()
    except ConfigError as exc:
        text = str(exc)
        assert "\n" not in text and "\r" not in text, repr(text)
        assert text.strip(), "empty error"
        return
    _usable(cfg)


@FUZZ
@given(template=st.integers(0, len(RAW) - 1), data=st.data())
def test_any_value_replaced_is_a_config_or_one_config_error(template: int, data: Any) -> None:
    import copy

    doc = copy.deepcopy(RAW[template])
    for _ in range(data.draw(st.integers(1, 3))):
        path = data.draw(st.sampled_from(_paths(doc)))
        doc = _replace(doc, path, data.draw(values))
    _check(lambda: parse_config(doc, source=SOURCE))


@FUZZ
@given(doc=st.dictionaries(st.sampled_from([*TOP_LEVEL_KEYS, "zzz"]), values,
                           max_size=8))
def test_arbitrary_documents_are_a_config_or_one_config_error(doc: dict[str, Any]) -> None:
    _check(lambda: parse_config(doc, source=SOURCE))


@FUZZ
@given(text=st.one_of(st.text(max_size=300),
                      st.binary(max_size=300).map(lambda b: b.decode("latin-1"))))
def test_arbitrary_text_files_are_a_config_or_one_config_error(tmp_path_factory: Any,
                                                               text: str) -> None:
    path = tmp_path_factory.getbasetemp() / "fuzz-text.yaml"
    path.write_text(text, encoding="utf-8", errors="surrogateescape")
    _check(lambda: load_config(path))


@FUZZ
@given(template=st.integers(0, len(TEXTS) - 1),
       edits=st.lists(st.tuples(st.floats(0, 1), st.integers(0, 3),
                                st.sampled_from(list(":-[]{},#&*!|>'\"%@` \n\t0.5e-x"))),
                      min_size=1, max_size=6))
def test_edited_files_are_a_config_or_one_config_error(tmp_path_factory: Any, template: int,
                                                       edits: list[Any]) -> None:
    text = TEXTS[template]
    for where, cut, char in edits:
        i = int(where * len(text))
        text = text[:i] + char + text[i + cut:]
    path = tmp_path_factory.getbasetemp() / "fuzz-edit.yaml"
    path.write_text(text, encoding="utf-8")
    _check(lambda: load_config(path))


def test_the_templates_themselves_are_valid() -> None:
    for p in TEMPLATES:
        _usable(load_config(p))
