"""Reads a bellows MCAP export with readers bellows did not write (the PyPI
packages mcap and mcap-protobuf-support), beside the CSV export of the same
run, and reports what it found as JSON for the Rust test to judge.

usage: python read_mcap.py RUN.mcap RUN.csv JOINT SCENE_HZ OUT.json SCENE.json

- counts per topic, and what the CSV says each should be: raw per sample,
  pose per sample with an estimate, control per sample with a setpoint, imu
  per sample with a quaternion, scene and tf by the decimation rule of
  docs/foxglove.md recomputed here from the CSV's times;
- whether log times ever decrease, in file order;
- decode errors (every message is decoded with its channel's schema);
- the summary: chunk indexes, statistics, message indexes, metadata;
- SCENE.json: one scene decoded to JSON (the one at the middle of the
  controlled stretch, else of the run), for the page that draws it.
"""

import csv
import datetime
import json
import math
import sys

from google.protobuf.json_format import MessageToDict
from mcap.reader import make_reader
from mcap_protobuf.decoder import DecoderFactory


def finite(row, *names):
    try:
        return all(math.isfinite(float(row[n])) for n in names)
    except (ValueError, KeyError):
        return False


def expected_counts(csv_path, joint, scene_hz):
    period = round(1e9 / scene_hz)
    due = None
    last = 0
    n = {k: 0 for k in ("raw", "pose", "scene", "tf", "control", "imu")}
    with open(csv_path, newline="") as f:
        for row in csv.DictReader(f):
            n["raw"] += 1
            t = datetime.datetime.fromisoformat(row["time"].replace("Z", "+00:00"))
            ns = int(t.timestamp()) * 1_000_000_000 + t.microsecond * 1000
            log = max(ns, last)
            last = log
            if finite(row, "u_proximal_rad", "v_proximal_rad", "u_distal_rad", "v_distal_rad"):
                n["pose"] += 1
                # The rule of bellows_viz::Decimator.
                if due is None:
                    due = log + period
                    passed = True
                elif log < due:
                    passed = False
                else:
                    nxt = due + period
                    due = log + period if nxt <= log else nxt
                    passed = True
                if passed:
                    n["scene"] += 1
                    n["tf"] += 1
            if finite(row, "u_setpoint_rad", "v_setpoint_rad"):
                n["control"] += 1
            if finite(row, "imu_qx", "imu_qy", "imu_qz", "imu_qw"):
                n["imu"] += 1
    return {f"/{joint}/{k}": v for k, v in n.items()}


def main():
    mcap_path, csv_path, joint, scene_hz, out, scene_out = sys.argv[1:7]
    report = {"counts": {}, "decode_errors": [], "decreasing_log_times": 0, "first": {}}
    scenes = []
    controlled = []
    with open(mcap_path, "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        summary = reader.get_summary()
        report["summary"] = {
            "present": summary is not None,
            "chunk_indexes": len(summary.chunk_indexes) if summary else 0,
            "compression": sorted({c.compression for c in summary.chunk_indexes}) if summary else [],
            "message_count": summary.statistics.message_count if summary and summary.statistics else None,
            "channels": sorted(c.topic for c in summary.channels.values()) if summary else [],
            "schemas": sorted(s.name for s in summary.schemas.values()) if summary else [],
        }
        report["metadata"] = {m.name: dict(m.metadata) for m in reader.iter_metadata()}
        last = 0
        factory = DecoderFactory()
        decoders = {}
        for schema, channel, message in reader.iter_messages(log_time_order=False):
            if message.log_time < last:
                report["decreasing_log_times"] += 1
            last = message.log_time
            topic = channel.topic
            report["counts"][topic] = report["counts"].get(topic, 0) + 1
            try:
                if channel.id not in decoders:
                    decoders[channel.id] = factory.decoder_for(channel.message_encoding, schema)
                decoded = decoders[channel.id](message.data)
            except Exception as e:  # noqa: BLE001 - every failure is reported
                report["decode_errors"].append(f"{topic}: {e}")
                continue
            if topic not in report["first"]:
                report["first"][topic] = MessageToDict(decoded, preserving_proto_field_name=True)
            if topic == f"/{joint}/scene":
                scenes.append((message.log_time, message.data, schema))
            if topic == f"/{joint}/control":
                controlled.append(message.log_time)
    report["expected"] = expected_counts(csv_path, joint, float(scene_hz))
    # The scene to draw: the middle of the controlled stretch (the ghost shows), else of the run.
    if scenes:
        if controlled:
            mid = controlled[len(controlled) // 2]
            pick = min(scenes, key=lambda s: abs(s[0] - mid))
        else:
            pick = scenes[len(scenes) // 2]
        decoded = factory.decoder_for("protobuf", pick[2])(pick[1])
        with open(scene_out, "w") as f:
            json.dump({"log_time_ns": pick[0], "scene": MessageToDict(decoded, preserving_proto_field_name=True)}, f)
        report["drawn_scene_log_time_ns"] = pick[0]
    with open(out, "w") as f:
        json.dump(report, f)


if __name__ == "__main__":
    main()
