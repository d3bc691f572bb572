"""An MCAP recording as PyPI's mcap and mcap-ros2-support read it (the decoder Foxglove's
tools use), with no ROS install.

    mcap_read.py FILE

Prints one JSON object: the header's profile, every channel's topic, schema name and
encodings, and every message decoded from the schema text inside the file."""

import json
import sys

from mcap.reader import make_reader
from mcap_ros2.decoder import DecoderFactory


def main():
    out = {"channels": [], "images": [], "infos": [], "telemetry": []}
    with open(sys.argv[1], "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        out["profile"] = reader.get_header().profile
        summary = reader.get_summary()
        out["message_count"] = summary.statistics.message_count
        for ch in summary.channels.values():
            schema = summary.schemas[ch.schema_id]
            out["channels"].append(
                {"topic": ch.topic, "message_encoding": ch.message_encoding, "schema": schema.name,
                 "schema_encoding": schema.encoding, "qos": ch.metadata.get("offered_qos_profiles", "")}
            )
        for schema, channel, message, m in reader.iter_decoded_messages():
            stamp = m.header.stamp.sec * 1_000_000_000 + m.header.stamp.nanosec
            if schema.name == "sensor_msgs/msg/Image":
                data = bytes(m.data)
                out["images"].append({"topic": channel.topic, "log_time": message.log_time, "stamp_ns": stamp,
                                      "width": m.width, "height": m.height, "encoding": m.encoding, "step": m.step,
                                      "len": len(data), "sum": sum(data), "head": data[:32].hex()})
            elif schema.name == "sensor_msgs/msg/CameraInfo":
                out["infos"].append({"stamp_ns": stamp, "width": m.width, "k": [float(x) for x in m.k]})
            elif schema.name == "expo_msgs/msg/FrameTelemetry":
                out["telemetry"].append({"stamp_ns": stamp, "frame": m.frame, "exposure_us": m.exposure_us,
                                         "gain_db": m.gain_db, "from_chunk_data": m.from_chunk_data,
                                         "mean_intensity": m.mean_intensity,
                                         "policy_version": m.policy_version if m.has_policy else None,
                                         "collecting": m.collecting})
    print(json.dumps(out))


if __name__ == "__main__":
    main()
