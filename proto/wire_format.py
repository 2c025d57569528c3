"""The wire frame's fixed parts, beside the messages: shared/codec.py writes and reads them, and
proto/schema/index.json describes them to readers outside Python."""

MAGIC = b"PTP\x01"  # "PTP" and the frame layout's version
# The layout in one line.
FRAME_LAYOUT = (
    "Zenoh payload: the bytes of the message's largest array alone (empty without arrays; which array that is "
    "depends on the sizes: a CameraFrame's float32 depth where it has one, not its uint8 image, so find it by offset -1); "
    f"Zenoh attachment: {MAGIC!r} | u32 LE body length | msgpack [type name, fields] | the other arrays' bytes; "
    "fields is a msgpack map of field name to value, nested models maps too, every field written (a writer may "
    "leave out those with a default in the schema); floats are msgpack float64, within float32's range; "
    "each array is {'__nd__': [dtype, shape, offset, size]}: dtype a numpy name (the schema's enum), the bytes "
    "little-endian and row-major, offset -1 = the payload, else into the bytes after the body, the arrays there "
    "one after another without padding; other bytes fields are msgpack bin"
)
# What the <Message>.schema.json files describe: the JSON form, not the msgpack body above.
SCHEMA_FORM = (
    "each <Message>.schema.json describes the message's JSON form (MCAP recordings: `ptp record`): arrays as "
    "{dtype, shape, data}, data and other bytes fields as standard base64 (RFC 4648 section 4, as Foxglove reads bytes); the same field names "
    "and types as the msgpack body's fields, where arrays are the frame's {'__nd__': ...} and bytes are bin"
)
QUERY_LAYOUT = (
    "a topic with a request is a Zenoh query on its key: the query's payload and attachment are the request "
    "message's frame, as a sample's are; each reply's payload and attachment are a frame of the topic's message"
)
JSON_SCHEMA_DRAFT = "https://json-schema.org/draft/2020-12/schema"  # the draft pydantic writes


def json_schema(message_type) -> dict:
    """A message's JSON Schema as proto/schema/ holds it and MCAP recordings embed it: named draft."""
    return {"$schema": JSON_SCHEMA_DRAFT, **message_type.model_json_schema()}
