#!/usr/bin/env python3
"""Reads a telemetry.mcap with the reference Python reader (PyPI `mcap`, the library Foxglove maintains) and
prints what a viewer would find, as one JSON document: per topic the message count, the schema's name and
encoding, the channel's message encoding, whether log times rise, and the first and last message decoded.

    python3 tools/mcap_check.py runs/<run>/telemetry.mcap

Exit status 1 with a message when the file cannot be read to its end (a bad record, a bad CRC, no summary).
"""

import json
import sys

from mcap.reader import make_reader


def main(path):
    topics = {}
    with open(path, "rb") as stream:
        reader = make_reader(stream, validate_crcs=True)
        summary = reader.get_summary()
        if summary is None:
            raise ValueError("no summary section")
        for schema, channel, message in reader.iter_messages(log_time_order=False):
            topic = topics.setdefault(
                channel.topic,
                {
                    "count": 0,
                    "schema": schema.name if schema else None,
                    "schema_encoding": schema.encoding if schema else None,
                    "message_encoding": channel.message_encoding,
                    "log_time_rises": True,
                    "first": None,
                    "last": None,
                    "_last_time": -1,
                },
            )
            if message.log_time <= topic["_last_time"]:
                topic["log_time_rises"] = False
            topic["_last_time"] = message.log_time
            decoded = json.loads(message.data)
            if topic["first"] is None:
                topic["first"] = decoded
            topic["last"] = decoded
            topic["count"] += 1
        if schema_check := [s.name for s in summary.schemas.values() if not json.loads(s.data).get("type")]:
            raise ValueError(f"schemas without a JSON-schema type: {schema_check}")
    for topic in topics.values():
        del topic["_last_time"]
    json.dump({"topics": topics, "message_count": summary.statistics.message_count}, sys.stdout)
    print()


if __name__ == "__main__":
    if len(sys.argv) != 2:
        sys.exit("usage: mcap_check.py FILE.mcap")
    try:
        main(sys.argv[1])
    except Exception as error:  # a reader's error, reported in one line
        sys.exit(f"mcap_check: {sys.argv[1]}: {type(error).__name__}: {error}")
