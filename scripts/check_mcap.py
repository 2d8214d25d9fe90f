#!/usr/bin/env python3
"""Independent conformance check of an NF-SLAM recording with the Python `mcap` reader.

Checks: MCAP header/footer/summary, statistics against the data section, chunk indexes
(compression zstd or none, message indexes), the `nfslam.run` metadata, every NF-SLAM channel
(schema encoding `flatbuffer`, schema name, channel metadata, FNV-1a fingerprint of the binary
schema), every NF-SLAM message header decoded with independent code (the FlatBuffers Python
runtime, field ids looked up in the recorded binary schema by name), MCAP sequence/log/publish
times against the header, sequence gaps per (topic, producer), and the Foxglove channels
(schemas, RawImage sizes decoded from the protobuf wire format by hand). With --objects, every
`/objects` message is decoded as a foxglove.SceneUpdate by the field numbers of the published
Foxglove schema the recording carries (its FileDescriptorSet, read by hand), and at least one
object must come with a non-empty mesh (a triangle list with points and indices in range).

Usage: check_mcap.py RUN.mcap [--allow-gaps] [--objects] [--expect TOPIC=COUNT ...]
Prints a JSON summary on stdout; exit status 1 on any failure, 2 on bad usage.
"""

import argparse
import json
import sys

import flatbuffers
from flatbuffers import number_types as N
from flatbuffers.table import Table
from mcap.reader import make_reader

FOXGLOVE_FROM_STEREO = {
    "/camera/left/image": "foxglove.CompressedImage",
    "/camera/right/image": "foxglove.CompressedImage",
    "/camera/left/calibration": "foxglove.CameraCalibration",
    "/camera/right/calibration": "foxglove.CameraCalibration",
    "/tf": "foxglove.FrameTransforms",
}
FOXGLOVE_FROM_POSE = {"/trajectory": "foxglove.PosesInFrame", "/tf": "foxglove.FrameTransforms"}


def fnv1a64(data: bytes) -> int:
    h = 0xCBF29CE484222325
    for b in data:
        h ^= b
        h = (h * 0x100000001B3) & 0xFFFFFFFFFFFFFFFF
    return h


# --- reflection.fbs read by field id (Schema, Object, Field, Type) ----------------------------

def _root(buf: bytes) -> Table:
    return Table(bytearray(buf), flatbuffers.encode.Get(N.UOffsetTFlags.packer_type, buf, 0))


def _field(tab: Table, fid: int):
    return tab.Offset(4 + 2 * fid)


def _string(tab: Table, fid: int):
    o = _field(tab, fid)
    return tab.String(o + tab.Pos).decode() if o else None


def _scalar(tab: Table, fid: int, flags, default=0):
    o = _field(tab, fid)
    return tab.Get(flags, o + tab.Pos) if o else default


def _subtable(tab: Table, fid: int):
    o = _field(tab, fid)
    if not o:
        return None
    return Table(tab.Bytes, tab.Indirect(o + tab.Pos))


def _tables(tab: Table, fid: int):
    o = _field(tab, fid)
    if not o:
        return []
    start = tab.Vector(o)
    return [Table(tab.Bytes, tab.Indirect(start + 4 * i)) for i in range(tab.VectorLen(o))]


def schema_layout(bfbs: bytes):
    """Field ids of the root table's `header` and of Header's fields, from the binary schema."""
    schema = _root(bfbs)
    objects = _tables(schema, 0)  # Schema.objects
    names = [_string(o, 0) for o in objects]  # Object.name
    root = _subtable(schema, 4)  # Schema.root_table
    if root is None:
        raise ValueError("binary schema has no root table")

    def fields(obj):
        out = {}
        for f in _tables(obj, 1):  # Object.fields
            name = _string(f, 0)  # Field.name
            typ = _subtable(f, 1)  # Field.type
            fid = _scalar(f, 2, N.Uint16Flags)  # Field.id
            index = _scalar(typ, 2, N.Int32Flags, -1) if typ else -1  # Type.index
            out[name] = (fid, index)
        return out

    root_fields = fields(root)
    if "header" not in root_fields:
        raise ValueError(f"root table {_string(root, 0)} has no header field")
    hid, hindex = root_fields["header"]
    if hindex < 0 or names[hindex] != "nfslam.msgs.Header":
        raise ValueError("root.header is not a nfslam.msgs.Header")
    hf = fields(objects[hindex])
    return {
        "root": _string(root, 0),
        "header": hid,
        "frame_id": hf["frame_id"][0],
        "stamp_ns": hf["stamp_ns"][0],
        "seq": hf["seq"][0],
        "producer": hf["producer"][0],
    }


def decode_header(data: bytes, layout) -> dict:
    if len(data) < 8:
        raise ValueError(f"{len(data)} bytes is too short for a FlatBuffer")
    root = _root(data)
    h = _subtable(root, layout["header"])
    if h is None:
        raise ValueError("message has no header")
    return {
        "frame_id": _scalar(h, layout["frame_id"], N.Uint64Flags),
        "stamp_ns": _scalar(h, layout["stamp_ns"], N.Uint64Flags),
        "seq": _scalar(h, layout["seq"], N.Uint64Flags),
        "producer": _string(h, layout["producer"]) or "",
    }


def check_png(data: bytes) -> str:
    """An error text for anything but a valid 8-bit grey PNG ("" when fine): signature, IHDR,
    and the zlib stream of its IDAT chunks inflating to height rows of 1 + width bytes with
    valid filter types (an independent check of what the Rust encoder wrote)."""
    import struct
    import zlib
    if data[:8] != b"\x89PNG\r\n\x1a\n":
        return "not a PNG"
    i, idat, ihdr = 8, b"", None
    while i + 8 <= len(data):
        n, kind = struct.unpack(">I4s", data[i:i + 8])
        body = data[i + 8:i + 8 + n]
        if zlib.crc32(kind + body) != struct.unpack(">I", data[i + 8 + n:i + 12 + n])[0]:
            return f"bad CRC in chunk {kind!r}"
        if kind == b"IHDR":
            ihdr = struct.unpack(">IIBBBBB", body)
        elif kind == b"IDAT":
            idat += body
        i += 12 + n
    if ihdr is None:
        return "no IHDR"
    w, h, depth, colour = ihdr[:4]
    if depth != 8 or colour != 0:
        return f"PNG is depth {depth} colour type {colour}, expected 8-bit grey"
    raw = zlib.decompress(idat)
    if len(raw) != h * (w + 1):
        return f"PNG {w}x{h} inflates to {len(raw)} bytes, expected {h * (w + 1)}"
    if any(raw[r * (w + 1)] > 4 for r in range(h)):
        return "PNG has an invalid filter type"
    return ""


# --- minimal protobuf wire decoding (foxglove.RawImage) ---------------------------------------

def _varint(buf, i):
    shift = result = 0
    while True:
        b = buf[i]
        i += 1
        result |= (b & 0x7F) << shift
        if not b & 0x80:
            return result, i
        shift += 7


def protobuf_fields(buf: bytes) -> dict:
    out, i = {}, 0
    while i < len(buf):
        key, i = _varint(buf, i)
        num, wire = key >> 3, key & 7
        if wire == 0:
            v, i = _varint(buf, i)
        elif wire == 1:
            v, i = int.from_bytes(buf[i:i + 8], "little"), i + 8
        elif wire == 2:
            n, i = _varint(buf, i)
            v, i = bytes(buf[i:i + n]), i + n
        elif wire == 5:
            v, i = int.from_bytes(buf[i:i + 4], "little"), i + 4
        else:
            raise ValueError(f"unsupported wire type {wire}")
        out.setdefault(num, []).append(v)
    return out


# --- protobuf schemas from a FileDescriptorSet (descriptor.proto field numbers) ------------------

def descriptor_fields(fds: bytes) -> dict:
    """{full message name: {field name: (number, type name or "")}} of a FileDescriptorSet."""
    out = {}

    def message(buf, scope):
        m = protobuf_fields(buf)
        name = f"{scope}.{m[1][0].decode()}" if scope else m[1][0].decode()
        fields = {}
        for f in m.get(2, []):
            fm = protobuf_fields(f)
            fields[fm[1][0].decode()] = (fm[3][0], fm.get(6, [b""])[0].decode().lstrip("."))
        out[name] = fields
        for nested in m.get(3, []):
            message(nested, name)

    for file in protobuf_fields(fds).get(1, []):
        fm = protobuf_fields(file)
        package = fm.get(2, [b""])[0].decode()
        for msg in fm.get(4, []):
            message(msg, package)
    return out


def packed_fixed32(chunks) -> list:
    out = []
    for c in chunks:
        if isinstance(c, int):
            out.append(c)
        else:
            out.extend(int.from_bytes(c[i:i + 4], "little") for i in range(0, len(c), 4))
    return out


def check_scene_update(data: bytes, fields: dict, objects: dict, errors: list):
    """Decodes one foxglove.SceneUpdate; records per entity id its cubes and mesh sizes."""
    su, ent, tri = (fields.get(n, {}) for n in (
        "foxglove.SceneUpdate", "foxglove.SceneEntity", "foxglove.TriangleListPrimitive"))
    try:
        n_entities, n_id = su["entities"][0], ent["id"][0]
        n_cubes, n_tris = ent["cubes"][0], ent["triangles"][0]
        n_points, n_indices = tri["points"][0], tri["indices"][0]
    except KeyError as e:
        errors.append(f"/objects: the recorded schema lacks field {e}")
        return
    for e in protobuf_fields(data).get(n_entities, []):
        em = protobuf_fields(e)
        eid = em.get(n_id, [b""])[0].decode()
        if not eid.startswith("object/"):
            errors.append(f"/objects: entity id {eid!r} is not object/<id>")
        o = objects.setdefault(eid, {"updates": 0, "cubes": 0, "mesh_points": 0, "mesh_indices": 0})
        o["updates"] += 1
        o["cubes"] = len(em.get(n_cubes, []))
        for t in em.get(n_tris, []):
            tm = protobuf_fields(t)
            points = len(tm.get(n_points, []))
            indices = packed_fixed32(tm.get(n_indices, []))
            if indices and (len(indices) % 3 or max(indices) >= points):
                errors.append(f"/objects: {eid}: {len(indices)} indices over {points} points")
            o["mesh_points"], o["mesh_indices"] = points, len(indices)


def check(path: str, allow_gaps: bool, expect: dict, objects_expected: bool = False) -> dict:
    errors = []
    report = {"file": path, "ok": False, "errors": errors}
    with open(path, "rb") as f:
        reader = make_reader(f)
        header = reader.get_header()
        report["profile"] = header.profile
        report["library"] = header.library
        summary = reader.get_summary()
        if summary is None:
            errors.append("no summary section")
            return report
        stats = summary.statistics
        if stats is None:
            errors.append("no statistics record")
            return report
        if not summary.chunk_indexes and stats.message_count > 0:
            errors.append("no chunk indexes")
        compressions = sorted({c.compression for c in summary.chunk_indexes})
        report["chunks"] = len(summary.chunk_indexes)
        report["compression"] = compressions
        for c in compressions:
            if c not in ("zstd", ""):
                errors.append(f"unexpected chunk compression {c!r}")
        for ci in summary.chunk_indexes:
            if stats.message_count and not ci.message_index_offsets:
                errors.append(f"chunk at {ci.chunk_start_offset} has no message index")

        run = [m for m in reader.iter_metadata() if m.name == "nfslam.run"]
        if len(run) != 1:
            errors.append(f"{len(run)} nfslam.run metadata records, expected 1")
        else:
            report["run"] = dict(run[0].metadata)

        layouts, topics, foxglove = {}, {}, {}
        scene_fields = None
        for cid in sorted(summary.channels):
            ch = summary.channels[cid]
            schema = summary.schemas.get(ch.schema_id)
            if ch.message_encoding == "flatbuffer":
                name = ch.topic.lstrip("/")
                if schema is None or schema.encoding != "flatbuffer":
                    errors.append(f"{ch.topic}: schema encoding is not flatbuffer")
                    continue
                for key in ("nfslam.schema_version", "nfslam.topic_id", "nfslam.fingerprint"):
                    if key not in ch.metadata:
                        errors.append(f"{ch.topic}: channel metadata lacks {key}")
                fp = f"{fnv1a64(schema.data):016x}"
                if ch.metadata.get("nfslam.fingerprint") != fp:
                    errors.append(f"{ch.topic}: fingerprint {ch.metadata.get('nfslam.fingerprint')} "
                                  f"!= FNV-1a of the schema data {fp}")
                try:
                    layout = schema_layout(schema.data)
                except Exception as e:  # noqa: BLE001 - report any decoding failure
                    errors.append(f"{ch.topic}: cannot read the binary schema: {e}")
                    continue
                if layout["root"] != schema.name:
                    errors.append(f"{ch.topic}: schema name {schema.name} but root table {layout['root']}")
                layouts[cid] = layout
                topics[cid] = {"topic": name, "schema": schema.name,
                               "version": ch.metadata.get("nfslam.schema_version"),
                               "messages": 0, "bytes": 0, "producers": {}}
            else:
                foxglove[cid] = {"channel": ch.topic, "schema": schema.name if schema else "",
                                 "encoding": ch.message_encoding, "messages": 0, "bytes": 0}
                if ch.topic == "/objects" and schema is not None:
                    try:
                        scene_fields = descriptor_fields(schema.data)
                    except Exception as e:  # noqa: BLE001
                        errors.append(f"/objects: cannot read the schema's FileDescriptorSet: {e}")

        counts, total, gaps, restarts = {}, 0, [], []
        scene_objects = {}
        for _schema, channel, message in reader.iter_messages(log_time_order=False):
            total += 1
            cid = channel.id
            counts[cid] = counts.get(cid, 0) + 1
            if cid in topics:
                t = topics[cid]
                try:
                    h = decode_header(message.data, layouts[cid])
                except Exception as e:  # noqa: BLE001
                    errors.append(f"{channel.topic}: message {total - 1}: cannot decode header: {e}")
                    continue
                t["messages"] += 1
                t["bytes"] += len(message.data)
                if message.sequence != h["seq"] % (1 << 32):
                    errors.append(f"{channel.topic}: MCAP sequence {message.sequence} != header seq {h['seq']}")
                if message.log_time != h["stamp_ns"] or message.publish_time != h["stamp_ns"]:
                    errors.append(f"{channel.topic}: seq {h['seq']}: log/publish time "
                                  f"{message.log_time}/{message.publish_time} != stamp {h['stamp_ns']}")
                # A producer numbers its messages from its lane (bits 32-39: shape worker k in
                # lane k + 1, others 0); a restarted one (incarnation k) from k << 40 in it.
                lane = (h["seq"] >> 32) & 0xFF
                nxt = t["producers"].get(h["producer"], lane << 32)
                restart = ((h["seq"] >> 40) > (nxt >> 40) and h["seq"] % (1 << 32) == 0
                           and lane == (nxt >> 32) & 0xFF)
                if restart:
                    restarts.append({"topic": t["topic"], "producer": h["producer"],
                                     "incarnation": h["seq"] >> 40})
                elif h["seq"] != nxt:
                    gaps.append({"topic": t["topic"], "producer": h["producer"],
                                 "expected_seq": nxt, "got_seq": h["seq"]})
                t["producers"][h["producer"]] = h["seq"] + 1
                t.setdefault("first_frame_id", h["frame_id"])
                t["last_frame_id"] = h["frame_id"]
            elif cid in foxglove:
                fx = foxglove[cid]
                fx["messages"] += 1
                fx["bytes"] += len(message.data)
                if objects_expected and channel.topic == "/objects" and scene_fields is not None:
                    check_scene_update(message.data, scene_fields, scene_objects, errors)
                if fx["schema"] == "foxglove.CompressedImage" and fx["messages"] == 1:
                    pb = protobuf_fields(message.data)
                    fmt = pb.get(3, [b""])[0].decode()
                    err = check_png(pb.get(2, [b""])[0]) if fmt == "png" else f"format {fmt!r}"
                    if err:
                        errors.append(f"{channel.topic}: CompressedImage: {err}")
                if fx["schema"] == "foxglove.RawImage" and fx["messages"] == 1:
                    pb = protobuf_fields(message.data)
                    w, hgt, step = pb.get(2, [0])[0], pb.get(3, [0])[0], pb.get(5, [0])[0]
                    enc = pb.get(4, [b""])[0].decode()
                    n = len(pb.get(6, [b""])[0])
                    if enc != "mono8" or step < w or n != step * hgt or w == 0:
                        errors.append(f"{channel.topic}: RawImage {w}x{hgt} step {step} {enc} "
                                      f"holds {n} bytes")

        if stats.message_count != total:
            errors.append(f"statistics count {stats.message_count} messages, data section holds {total}")
        if dict(stats.channel_message_counts) != counts:
            errors.append("statistics per-channel counts differ from the data section")

        by_name = {t["topic"]: t for t in topics.values()}
        fox_names = {f["channel"]: f for f in foxglove.values()}
        needed = {}
        if by_name.get("stereo_frame", {}).get("messages", 0):
            needed.update(FOXGLOVE_FROM_STEREO)
        if by_name.get("camera_pose", {}).get("messages", 0):
            needed.update(FOXGLOVE_FROM_POSE)
        for ch, schema in sorted(needed.items()):
            f = fox_names.get(ch)
            if f is None or f["messages"] == 0:
                errors.append(f"Foxglove channel {ch} missing or empty")
            elif f["schema"] != schema or f["encoding"] != "protobuf":
                errors.append(f"Foxglove channel {ch}: {f['schema']} ({f['encoding']}), expected {schema} (protobuf)")
        if gaps and not allow_gaps:
            errors.append(f"{len(gaps)} sequence gap(s)")
        for name, n in expect.items():
            got = by_name.get(name, {}).get("messages", 0)
            if got != n:
                errors.append(f"topic {name}: {got} messages, expected {n}")

        if objects_expected:
            meshed = sorted(k for k, o in scene_objects.items() if o["mesh_indices"] > 0)
            report["objects"] = scene_objects
            if "/objects" not in fox_names:
                errors.append("no /objects channel")
            elif fox_names["/objects"]["schema"] != "foxglove.SceneUpdate":
                errors.append(f"/objects: schema {fox_names['/objects']['schema']}, expected foxglove.SceneUpdate")
            if not meshed:
                errors.append(f"/objects: no object with a non-empty mesh ({len(scene_objects)} entities)")
            if any(o["cubes"] == 0 for o in scene_objects.values()):
                errors.append("/objects: an object without its box (cube)")
        report["messages"] = total
        report["topics"] = [
            dict(t, producers=sorted(t["producers"])) for t in topics.values()
        ]
        report["foxglove"] = list(foxglove.values())
        report["gaps"] = gaps
        report["restarts"] = restarts
        report["ok"] = not errors
        return report


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("recording")
    ap.add_argument("--allow-gaps", action="store_true", help="sequence gaps are not a failure")
    ap.add_argument("--objects", action="store_true",
                    help="decode /objects (foxglove.SceneUpdate): at least one non-empty mesh")
    ap.add_argument("--expect", action="append", default=[], metavar="TOPIC=COUNT",
                    help="require exactly COUNT messages on TOPIC (repeatable)")
    args = ap.parse_args()
    expect = {}
    for e in args.expect:
        name, _, n = e.partition("=")
        if not n.isdigit():
            ap.error(f"--expect {e}: want TOPIC=COUNT")
        expect[name] = int(n)
    try:
        report = check(args.recording, args.allow_gaps, expect, args.objects)
    except Exception as e:  # noqa: BLE001 - a broken file is a failure with a message
        report = {"file": args.recording, "ok": False, "errors": [f"{type(e).__name__}: {e}"]}
    print(json.dumps(report, indent=2, sort_keys=True))
    return 0 if report["ok"] else 1


if __name__ == "__main__":
    sys.exit(main())
