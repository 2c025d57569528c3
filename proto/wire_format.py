"""The wire frame's fixed parts, beside the messages: shared/codec.py writes and reads them, and
proto/schema/index.json describes them to readers outside Python."""

MAGIC = b"PTP\x01"  # "PTP" and the frame layout's version
# The layout in one line.
FRAME_LAYOUT = (
    "Zenoh payload: the bytes of the message's largest array alone (empty without arrays); "
    f"Zenoh attachment: {MAGIC!r} | u32 LE body length | msgpack [type name, fields] | the other arrays' bytes; "
    "each array is {'__nd__': [dtype, shape, offset, size]}, offset -1 = the payload, else into the bytes after the body; "
    "other bytes fields are msgpack bin"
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
