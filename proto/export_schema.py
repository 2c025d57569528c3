"""Export JSON Schema for every message and an index of every key to proto/schema/ (`make proto`).

A tool outside Python decodes a ptp sample with these: the index carries the frame layout
(proto/wire_format.py's FRAME_LAYOUT; shared/codec.py is the implementation).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from proto import keys
from proto.messages import ALL_MESSAGES, SCHEMA_VERSION
from proto.topics import ALL_TOPICS, status_topic
from proto.wire_format import FRAME_LAYOUT, QUERY_LAYOUT, SCHEMA_FORM, json_schema

SCHEMA_DIR = Path(__file__).resolve().parent / "schema"


def rendered() -> dict[str, str]:
    """File name -> content, exactly as written."""
    files = {
        f"{t.__name__}.schema.json": json.dumps(json_schema(t), indent=2, sort_keys=True) + "\n" for t in ALL_MESSAGES
    }
    status = status_topic("*")
    index = {
        "schema_version": SCHEMA_VERSION,
        "frame": FRAME_LAYOUT,
        "schemas": SCHEMA_FORM,
        "queries": QUERY_LAYOUT,
        "topics": [
            {
                "key": keys.pattern(t),
                "message": t.message.__name__,
                "qos": t.qos.value,
                "ground_truth": t.ground_truth,
                "request": t.request.__name__ if t.request else None,
                "data_time": t.data_time,
            }
            for t in ALL_TOPICS
        ],
        "status": {"key": keys.status_pattern(), "message": status.message.__name__, "qos": status.qos.value},
        "liveliness": keys.liveliness_pattern(),
    }
    files["index.json"] = json.dumps(index, indent=2, sort_keys=True) + "\n"
    return files


def main(argv: list[str] | None = None) -> None:
    # No options: a parser all the same, so that --help (or a typo) does not rewrite the schemas.
    argparse.ArgumentParser(prog="python -m proto.export_schema", description=__doc__).parse_args(argv)
    SCHEMA_DIR.mkdir(exist_ok=True)
    files = rendered()
    for stale in SCHEMA_DIR.glob("*.json"):
        if stale.name not in files:
            stale.unlink()
    for name, content in files.items():
        (SCHEMA_DIR / name).write_text(content)
    print(f"wrote {len(files)} files to {SCHEMA_DIR}", file=sys.stderr)


if __name__ == "__main__":
    main()
