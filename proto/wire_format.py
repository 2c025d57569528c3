"""The wire frame's fixed parts, beside the messages: shared/codec.py writes and reads them, and
proto/schema/index.json describes them to readers outside Python."""

MAGIC = b"PTP\x01"  # "PTP" and the frame layout's version
# The layout in one line.
FRAME_LAYOUT = (
    "Zenoh payload: the bytes of the message's largest array alone (empty without arrays); "
    f"Zenoh attachment: {MAGIC!r} | u32 LE body length | msgpack [type name, fields] | the other arrays' bytes; "
    "each array is {'__nd__': [dtype, shape, offset, size]}, offset -1 = the payload, else into the bytes after the body"
)
