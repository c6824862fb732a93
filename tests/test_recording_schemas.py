"""Recordings other tools accept: every message valid against Foxglove's published schemas.

``tests/fixtures/foxglove_schemas`` holds the JSON schemas of ``@foxglove/schemas`` 2.1.0
(see its README); each message on a ``foxglove.*`` channel must satisfy that schema, and
every message its channel's embedded schema, checked with the ``jsonschema`` library. A
no-return range is a number (0.0) listed in ``ranges_nonfinite``, never ``null``; log times
are the run's wall-clock time; each schema is stored once. Format 1 files still read.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math
import time
from datetime import datetime
from pathlib import Path

import jsonschema
import numpy as np
import pytest
from mcap.reader import make_reader

from server.core.events import LaserScan
from server.core.params import Params
from server.core.pipeline import Pipeline
from server.io.recording import SCHEMAS, McapRecorder, read_events
from server.sim.synthetic import corridor_stream
from tests.test_recording import odd_events

ROOT = Path(__file__).resolve().parents[1]
FOXGLOVE = ROOT / "tests" / "fixtures" / "foxglove_schemas"
SAMPLE = ROOT / "recordings" / "sample_corridor.mcap"
FORMAT1 = ROOT / "tests" / "fixtures" / "recordings" / "format1_nulls.mcap"
#: sha256 of the vendored schemas (as exported by @foxglove/schemas 2.1.0) and of the
#: format-1 recording (written by this project's format-1 recorder: odd_events() and 1 s
#: of corridor_stream through a default pipeline).
PINNED = {
    FOXGLOVE / "FrameTransform.json": (
        "2e69a6dede05bd8f860ac8492cb482c01ced5038281b7e8909648dab2f203c7a"
    ),
    FOXGLOVE / "LaserScan.json": "99b227125281410ae16c2632268a2a1ba6a1fe242604a0137340a4ec79b2668d",
    FOXGLOVE / "PoseInFrame.json": (
        "608bb6dfe9fc59cd285b71756304b9ed27a412f9612031d88e81b9821d213d42"
    ),
    FORMAT1: "f82c1d9286775aab0489797761ff0b063b157611f6292befd904b39c1fcb24cd",
}


def test_the_fixtures_are_the_pinned_files():
    for path, digest in PINNED.items():
        assert hashlib.sha256(path.read_bytes()).hexdigest() == digest, path


NUMBER = {"type": "number"}


def _items(validator, items, instance, schema):
    """jsonschema's ``items``, with arrays of numbers checked in one loop: the same rule
    (each item of type number) for decoded JSON, far faster than a descent per item."""
    if items == NUMBER and validator.is_type(instance, "array"):
        for i, x in enumerate(instance):  # JSON numbers decode to int or float, never bool
            if type(x) is not float and type(x) is not int:
                yield jsonschema.ValidationError(f"{x!r} is not of type 'number'", path=[i])
                return
        return
    yield from jsonschema.Draft202012Validator.VALIDATORS["items"](
        validator, items, instance, schema
    )


#: Draft 2020-12 (the draft Foxglove's schemas and ours are read with), fast on number arrays
Validator = jsonschema.validators.extend(jsonschema.Draft202012Validator, {"items": _items})


def foxglove_validators() -> dict[str, jsonschema.protocols.Validator]:
    """Foxglove's schema name -> a validator of its published JSON schema."""
    out = {}
    for f in sorted(FOXGLOVE.glob("*.json")):
        schema = json.loads(f.read_text())
        assert jsonschema.validators.validator_for(schema) is jsonschema.Draft202012Validator
        Validator.check_schema(schema)
        out[schema["title"]] = Validator(schema)
    return out


def test_the_fast_items_rule_is_the_same_rule():
    schema = {"type": "array", "items": NUMBER}
    for doc in ([1, 2.5, -0.0], [], [1, None], [1, "inf"], [True], [[1.0]]):
        assert Validator(schema).is_valid(doc) == jsonschema.Draft202012Validator(schema).is_valid(
            doc
        ), doc


def validate_file(path: Path) -> dict:
    """Validate every message of ``path``; return what was checked."""
    foxglove = foxglove_validators()
    assert set(foxglove) == {
        "foxglove.LaserScan",
        "foxglove.PoseInFrame",
        "foxglove.FrameTransform",
    }
    checked: dict[str, int] = {}
    log_times = []
    with open(path, "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        names = [s.name for s in summary.schemas.values()]
        embedded = {}
        for sid, s in summary.schemas.items():
            assert s.encoding == "jsonschema"
            schema = json.loads(s.data)
            Validator.check_schema(schema)
            embedded[sid] = Validator(schema)
        for schema, channel, msg in reader.iter_messages(log_time_order=False):
            doc = json.loads(msg.data)
            embedded[schema.id].validate(doc)
            if schema.name.startswith("foxglove."):
                foxglove[schema.name].validate(doc)
                ts = doc["timestamp"]
                assert ts["sec"] * 1_000_000_000 + ts["nsec"] == msg.log_time
            checked[channel.topic] = checked.get(channel.topic, 0) + 1
            log_times.append(msg.log_time)
        metadata = next(reader.iter_metadata())
    return {
        "schema_names": names,
        "checked": checked,
        "log_times": np.array(log_times, dtype=np.int64),
        "started_ns": datetime.fromisoformat(metadata.metadata["started_utc"]).timestamp() * 1e9,
        "format_version": metadata.metadata["format_version"],
    }


def every_object_requires_its_properties(schema: object) -> bool:
    """True when every object schema with properties in ``schema`` has a required list."""
    if isinstance(schema, dict):
        if "properties" in schema and not schema.get("required"):
            return schema.get("description", "").startswith("indices")  # *_nonfinite: optional
        return all(every_object_requires_its_properties(v) for v in schema.values())
    if isinstance(schema, list):
        return all(every_object_requires_its_properties(v) for v in schema)
    return True


def test_the_embedded_schemas_list_what_is_required_and_allow_only_numbers_in_arrays():
    for name, schema in SCHEMAS.items():
        assert every_object_requires_its_properties(schema), name
    scan = SCHEMAS["foxglove.LaserScan"]
    assert scan["properties"]["ranges"]["items"] == {"type": "number"}
    published = json.loads((FOXGLOVE / "LaserScan.json").read_text())
    assert set(published["required"]) <= set(scan["required"])


def test_a_fresh_recording_passes_foxglove_schemas_with_wall_clock_log_times(tmp_path):
    drive = list(corridor_stream(3.0))
    odd = [dataclasses.replace(e, t=e.t + 10.0) for e in odd_events()]
    events = drive + odd
    path = tmp_path / "fresh.mcap"
    p = Pipeline()
    before = time.time_ns()
    with McapRecorder(path, Params(), pipeline=p, fsync=False) as rec:
        for ev in drive:
            p.step(ev)
            rec(ev)
        for ev in odd:
            rec(ev)
        rec.write_truth(0.5, 1.0, 2.0, 0.25)
        rec.write_truth(0.6, math.nan, 2.0, 0.25)  # not a Foxglove pose: counted, not written
    after = time.time_ns()
    found = validate_file(path)
    assert found["format_version"] == "2"
    assert sorted(found["schema_names"]) == sorted(set(found["schema_names"]))  # each once
    assert found["checked"]["/scan"] == sum(isinstance(e, LaserScan) for e in events)
    assert found["checked"]["/pose"] == found["checked"]["/tf"] == found["checked"]["/odometry"]
    assert found["checked"]["/truth/pose"] == 1 and rec.counts.nonfinite_poses == 1
    # log time = wall-clock start + (t - first t): the first event at the start
    lt = found["log_times"]
    assert before <= lt.min() == lt[0] <= after
    assert lt[0] == pytest.approx(found["started_ns"], abs=2e6)
    assert lt.max() - lt.min() == round((max(e.t for e in events) - events[0].t) * 1e9)
    # no-return ranges are numbers, listed by index, and come back as NaN exactly
    with open(path, "rb") as f:
        docs = [json.loads(m.data) for _, _, m in make_reader(f).iter_messages(topics=["/scan"])]
    urg = docs[len(docs) - 4]  # the first of odd_events' four scans
    assert urg["ranges"][0] == 0.0 and urg["ranges_nonfinite"] == {
        "nan": [0, 5, 681],
        "inf": [7],
        "-inf": [8],
    }
    assert list(read_events(path)) == events


def test_the_shipped_sample_passes_foxglove_schemas():
    found = validate_file(SAMPLE)
    assert found["format_version"] == "2"
    assert len(found["schema_names"]) == len(set(found["schema_names"]))
    assert found["schema_names"].count("foxglove.PoseInFrame") == 1
    assert found["checked"]["/scan"] > 1000 and found["checked"]["/truth/pose"] > 100
    assert sum(found["checked"].values()) == len(found["log_times"])
    # a 2026-or-later date, not 1970
    assert found["log_times"].min() >= found["started_ns"] - 1e6 > 1.7e18


def test_format_1_recordings_with_nulls_and_log_times_from_zero_still_read():
    with open(FORMAT1, "rb") as f:
        reader = make_reader(f)
        first = next(reader.iter_messages(topics=["/scan"]))[2]
        assert first.log_time < 10**9  # format 1: seconds from 0
        assert b"null" in first.data or any(
            b"null" in m.data for _, _, m in reader.iter_messages(topics=["/scan"])
        )
    events = list(read_events(FORMAT1))
    assert events == odd_events() + list(corridor_stream(1.0))
    assert np.isnan(events[5].ranges_m[[0, 5, 681]]).all() and events[5].ranges_m[7] == np.inf
