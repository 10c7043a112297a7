"""Readers of the tracker files a run writes, for tests: TensorBoard event files and W&B's
offline ``run-<id>.wandb`` files.

Both are record logs: TensorBoard's is TFRecord (length, CRC, data, CRC), W&B's the LevelDB
log format (a 7-byte header, then 32 KiB blocks of checksum / length / type records whose
payloads are ``wandb_internal_pb2.Record`` protobufs).
"""

from __future__ import annotations

import struct
from pathlib import Path
from typing import Any


def tensorboard_events(tb_dir: Path) -> list[Any]:
    """Every ``Event`` of the event files under ``tb_dir``, oldest file first."""
    from tensorboardX.proto.event_pb2 import Event

    events = []
    for path in sorted(Path(tb_dir).glob("events.out.tfevents*")):
        data = path.read_bytes()
        pos = 0
        while pos + 12 <= len(data):
            (length,) = struct.unpack("<Q", data[pos:pos + 8])
            payload = data[pos + 12:pos + 12 + length]
            pos += 12 + length + 4
            event = Event()
            event.ParseFromString(payload)
            events.append(event)
    return events


def tensorboard_values(tb_dir: Path) -> dict[str, list[tuple[int, Any]]]:
    """``{tag: [(step, value)]}``: scalars as floats, images as ``(height, width, bytes)``,
    text as str."""
    out: dict[str, list[tuple[int, Any]]] = {}
    for event in tensorboard_events(tb_dir):
        for v in event.summary.value:
            kind = v.WhichOneof("value")
            if kind == "simple_value":
                value = v.simple_value
            elif kind == "image":
                value = (v.image.height, v.image.width, v.image.encoded_image_string)
            elif kind == "tensor":
                value = b"".join(v.tensor.string_val).decode()
            else:
                continue
            out.setdefault(v.tag, []).append((event.step, value))
    return out


def wandb_records(path: Path) -> list[Any]:
    """The ``Record`` protobufs of a W&B ``.wandb`` file, in order."""
    from wandb.proto import wandb_internal_pb2 as pb

    data = Path(path).read_bytes()
    assert data[:4] == b":W&B", f"{path} is not a W&B log"
    block, pos, payloads, pending = 32768, 7, [], b""
    while pos + 7 <= len(data):
        left = block - pos % block
        if left < 7:  # a block's tail too short for a record header is padding
            pos += left
            continue
        _crc, length, kind = struct.unpack("<IHB", data[pos:pos + 7])
        if kind == 0 and length == 0:
            pos += left
            continue
        chunk = data[pos + 7:pos + 7 + length]
        pos += 7 + length
        if kind == 1:  # a whole record
            payloads.append(chunk)
        elif kind == 2:  # first / middle / last parts of one split over blocks
            pending = chunk
        elif kind == 3:
            pending += chunk
        elif kind == 4:
            payloads.append(pending + chunk)
            pending = b""
    records = []
    for payload in payloads:
        record = pb.Record()
        record.ParseFromString(payload)
        records.append(record)
    return records


def wandb_run(run_dir: Path) -> dict[str, Any]:
    """What the offline W&B runs under ``run_dir/wandb`` hold, all files in time order:
    ``{"ids", "project", "config": {key: json}, "history": [{key: json}], "summary": {key: json}}``."""
    import json

    files = sorted(Path(run_dir).glob("wandb/offline-run-*/run-*.wandb"))
    assert files, f"no offline W&B run under {run_dir}/wandb"
    out: dict[str, Any] = {"ids": [], "project": None, "config": {}, "history": [], "summary": {}}
    for path in files:
        for r in wandb_records(path):
            kind = r.WhichOneof("record_type")
            if kind == "run":
                out["ids"].append(r.run.run_id)
                out["project"] = r.run.project
                out["config"].update({i.key: json.loads(i.value_json) for i in r.run.config.update})
            elif kind == "config":
                out["config"].update({i.key: json.loads(i.value_json) for i in r.config.update})
            elif kind == "history":
                out["history"].append({(i.key or "/".join(i.nested_key)): json.loads(i.value_json)
                                       for i in r.history.item})
            elif kind == "summary":
                out["summary"].update({(i.key or "/".join(i.nested_key)): json.loads(i.value_json)
                                       for i in r.summary.update})
    return out
