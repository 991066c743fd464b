"""The out/ and truth channels carry JSON Schemas that are well-formed and that their messages
satisfy (checked by a small structural validator: no jsonschema dependency)."""

import json

import numpy as np
import pytest
from mcap.reader import make_reader

from gateway.capture import CaptureWriter, infer_json_schema, read_capture

T0 = 1_765_640_000_000_000_000

JSON_TYPES = {"object", "array", "string", "number", "integer", "boolean", "null"}
KNOWN_KEYWORDS = {"$schema", "title", "type", "properties", "items", "required",
                  "minItems", "maxItems"}


def check_schema_document(schema, root=True):
    """Raise AssertionError unless `schema` is a well-formed JSON Schema (the subset we emit)."""
    assert isinstance(schema, dict)
    if root:
        assert schema["$schema"].startswith("https://json-schema.org/")
        assert isinstance(schema["title"], str) and schema["title"]
    assert set(schema) <= KNOWN_KEYWORDS, set(schema) - KNOWN_KEYWORDS
    if "type" in schema:
        types = schema["type"] if isinstance(schema["type"], list) else [schema["type"]]
        assert set(types) <= JSON_TYPES
    for sub in schema.get("properties", {}).values():
        check_schema_document(sub, root=False)
    if "items" in schema:
        check_schema_document(schema["items"], root=False)
    for key in schema.get("required", []):
        assert key in schema.get("properties", {})


def validate(instance, schema, where="$"):
    """Raise AssertionError where `instance` breaks `schema` (type, properties, items, required,
    minItems, maxItems)."""
    kind = schema.get("type")
    checks = {
        "object": lambda v: isinstance(v, dict),
        "array": lambda v: isinstance(v, list),
        "string": lambda v: isinstance(v, str),
        "number": lambda v: isinstance(v, (int, float)) and not isinstance(v, bool),
        "integer": lambda v: isinstance(v, int) and not isinstance(v, bool),
        "boolean": lambda v: isinstance(v, bool),
        "null": lambda v: v is None,
    }
    if kind is not None:
        assert checks[kind](instance), f"{where}: {instance!r} is not {kind}"
    if isinstance(instance, dict):
        for key in schema.get("required", []):
            assert key in instance, f"{where}: missing {key}"
        for key, sub in schema.get("properties", {}).items():
            if key in instance:
                validate(instance[key], sub, f"{where}.{key}")
    if isinstance(instance, list):
        assert len(instance) >= schema.get("minItems", 0), f"{where}: too short"
        assert len(instance) <= schema.get("maxItems", len(instance)), f"{where}: too long"
        for i, item in enumerate(instance):
            validate(item, schema.get("items", {}), f"{where}[{i}]")


def align_state(i):
    """Shaped like polar.align.state/1 (interfaces.md), with numpy values as the engine has."""
    return {
        "phase": "fine", "method": "polar", "imu_time_ns": T0 + i, "elapsed_s": 0.1 * i,
        "lat_deg": 85.0, "lon_deg": 10.0, "grid_angle_deg": 9.96,
        "q_b_to_G": np.array([1.0, 0.0, 0.0, 0.0]), "q_b_to_e": [0.5, 0.5, 0.5, 0.5],
        "roll_deg": np.float64(0.1 * i), "pitch_deg": -0.2, "heading_grid_deg": 12.0,
        "heading_true_deg": 22.0, "sigma_deg": {"roll": 0.01, "pitch": 0.01, "heading": 0.3},
        "gyro_bias_dph": None if i == 0 else [0.01, 0.02, 0.03],
        "accel_bias_ug": None, "converged": i > 3,
    }


def test_the_validator_can_fail():
    schema = {"type": "object", "properties": {"a": {"type": "number"}}, "required": ["a"]}
    validate({"a": 1.5}, schema)
    for bad in ({"a": "x"}, {}, [1], {"a": True}):
        with pytest.raises(AssertionError):
            validate(bad, schema)
    with pytest.raises(AssertionError):
        check_schema_document({"type": "float", "$schema": "https://json-schema.org/x",
                               "title": "t"})


def test_out_and_truth_schemas_are_valid_and_messages_satisfy_them(tmp_path):
    path = tmp_path / "run.mcap"
    with CaptureWriter(path, "") as writer:
        for i in range(6):
            writer.add_out("align/state", align_state(i), T0 + i)
            writer.add_out("health", {"imu": {"frames": i, "state": "ok"}}, T0 + i)
            writer.add_truth(T0 + i, np.array([1.0, 0.0, 0.0, 0.0]), 85.0, 10.0)

    with open(path, "rb") as f:
        summary = make_reader(f).get_summary()
    json_channels = [c for c in summary.channels.values() if c.message_encoding == "json"]
    assert {c.topic for c in json_channels} == {"out/align/state", "out/health", "truth"}
    for channel in json_channels:
        schema_record = summary.schemas[channel.schema_id]
        assert schema_record.encoding == "jsonschema"
        check_schema_document(json.loads(schema_record.data))

    capture = read_capture(path)
    messages = list(capture.json_messages())
    assert len(messages) == 18
    for message in messages:
        validate(message.payload, capture.schemas[message.topic])
    state_props = capture.schemas["out/align/state"]["properties"]
    assert state_props["q_b_to_G"] == {"type": "array", "items": {"type": "number"}}
    assert state_props["sigma_deg"]["properties"]["heading"] == {"type": "number"}
    assert state_props["converged"] == {"type": "boolean"}


def test_inferred_schema_rejects_a_payload_of_another_shape():
    schema = infer_json_schema({"phase": "fine", "roll_deg": 1.0, "q": [1.0, 0.0]}, "t")
    check_schema_document(schema)
    with pytest.raises(AssertionError):
        validate({"phase": 3, "roll_deg": 1.0, "q": [1.0]}, schema)
    with pytest.raises(AssertionError):
        validate({"phase": "fine", "roll_deg": 1.0, "q": ["x"]}, schema)
