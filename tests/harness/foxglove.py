"""An independent reader of a Foxglove MCAP file: what Foxglove itself would decode, and the checks on it.

The file is read by `read_mcap`, written here from the MCAP specification (https://mcap.dev/spec) and
sharing no code with the `mcap` package that writes it: the magic at both ends, the records (opcode,
uint64 length, content), Chunk records (zstd via `zstandard`, or none; the CRC of the uncompressed
records checked), and in them the Schema, Channel and Message records. Messages are decoded from the
schema embedded in the file alone — the FileDescriptorSet of each protobuf channel loaded into a fresh
descriptor pool — never from foxglove_schemas_protobuf, so a schema we wrote wrong, or a dependency we
left out of it, fails here as it would in Foxglove.
"""

import struct
import zlib
from collections import defaultdict
from dataclasses import dataclass

import numpy as np
from google.protobuf import descriptor_pb2, descriptor_pool, message_factory

MAGIC = b"\x89MCAP0\r\n"
SCHEMA, CHANNEL, MESSAGE, CHUNK, FOOTER, DATA_END = 0x03, 0x04, 0x05, 0x06, 0x02, 0x0F


@dataclass(frozen=True)
class Schema:
    id: int
    name: str
    encoding: str
    data: bytes


@dataclass(frozen=True)
class Channel:
    id: int
    schema_id: int
    topic: str
    message_encoding: str


@dataclass(frozen=True)
class Message:
    channel_id: int
    sequence: int
    log_time: int
    publish_time: int
    data: bytes


class _Buf:
    """Little-endian fields of one record, in order (the spec's uint16/32/64, string, bytes)."""

    def __init__(self, data: bytes):
        self.data, self.pos = data, 0

    def take(self, fmt: str):
        v = struct.unpack_from("<" + fmt, self.data, self.pos)
        self.pos += struct.calcsize("<" + fmt)
        return v[0] if len(v) == 1 else v

    def raw(self, n: int) -> bytes:
        assert self.pos + n <= len(self.data), "record field runs past its record"
        self.pos += n
        return self.data[self.pos - n:self.pos]

    def string(self) -> str:
        return self.raw(self.take("I")).decode("utf-8")


def _records(data: bytes):
    """(opcode, content) of each record of a record sequence."""
    pos = 0
    while pos < len(data):
        op, n = struct.unpack_from("<BQ", data, pos)
        assert pos + 9 + n <= len(data), f"record 0x{op:02x} at {pos} runs past the end"
        yield op, data[pos + 9:pos + 9 + n]
        pos += 9 + n


def _chunk_records(content: bytes) -> bytes:
    b = _Buf(content)
    _start, _end, size, crc = b.take("QQQI")
    compression = b.string()
    body = b.raw(b.take("Q"))
    if compression == "zstd":
        import zstandard

        body = zstandard.ZstdDecompressor().decompress(body, max_output_size=size)
    else:
        assert compression == "", f"chunk compression {compression!r} not supported here"
    assert len(body) == size and (crc == 0 or zlib.crc32(body) == crc), "chunk size or CRC mismatch"
    return body


def read_mcap(path) -> tuple[dict[int, Schema], dict[int, Channel], list[Message]]:
    """Schemas and channels by id and every message in file order, from the data section (chunked or not)."""
    data = open(path, "rb").read()
    assert data[:8] == MAGIC and data[-8:] == MAGIC, "not an MCAP file (magic)"
    schemas, channels, messages = {}, {}, []

    def take(op: int, content: bytes) -> None:
        b = _Buf(content)
        if op == SCHEMA:
            sid, name, enc = b.take("H"), b.string(), b.string()
            schemas[sid] = Schema(sid, name, enc, b.raw(b.take("I")))
        elif op == CHANNEL:
            cid, sid, topic, enc = b.take("H"), b.take("H"), b.string(), b.string()
            channels[cid] = Channel(cid, sid, topic, enc)
        elif op == MESSAGE:
            cid, seq, log_time, pub_time = b.take("HIQQ")
            messages.append(Message(cid, seq, log_time, pub_time, content[b.pos:]))
        elif op == CHUNK:
            for inner in _records(_chunk_records(content)):
                take(*inner)

    for op, content in _records(data[8:-8]):
        if op in (DATA_END, FOOTER):
            break
        take(op, content)
    return schemas, channels, messages


def cross_check(path) -> int:
    """The same (topic, schema, log time, bytes) of every message from `read_mcap` and from the `mcap`
    package's reader; returns the count."""
    from mcap.reader import make_reader

    schemas, channels, messages = read_mcap(path)
    ours = [(channels[m.channel_id].topic, schemas[channels[m.channel_id].schema_id].data, m.log_time, m.data)
            for m in messages]
    with open(path, "rb") as f:
        theirs = [(c.topic, s.data, m.log_time, m.data) for s, c, m in make_reader(f).iter_messages(log_time_order=False)]
    assert sorted(ours) == sorted(theirs), (len(ours), len(theirs))
    return len(ours)


def _message_class(schema):
    fds = descriptor_pb2.FileDescriptorSet.FromString(schema.data)
    pool = descriptor_pool.DescriptorPool()
    for file in fds.file:
        pool.Add(file)
    return message_factory.GetMessageClass(pool.FindMessageTypeByName(schema.name))


def read_decoded(path, topics=None) -> dict[str, list]:
    """topic → [(schema name, decoded message)] of every message of the file (or of `topics`), all of
    which must be protobuf."""
    out, classes = defaultdict(list), {}
    schemas, channels, messages = read_mcap(path)
    for message in messages:
        channel = channels[message.channel_id]
        if topics is not None and channel.topic not in topics:
            continue
        schema = schemas.get(channel.schema_id)
        assert schema is not None and schema.encoding == "protobuf", channel.topic
        assert channel.message_encoding == "protobuf", channel.topic
        if schema.id not in classes:
            classes[schema.id] = _message_class(schema)
        out[channel.topic].append((schema.name, classes[schema.id].FromString(message.data)))
    return dict(out)


def quaternion_matrix(q) -> np.ndarray:
    """Rotation matrix of a foxglove Quaternion message (x, y, z, w fields)."""
    x, y, z, w = q.x, q.y, q.z, q.w
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                     [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                     [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])


def parents(decoded: dict[str, list]) -> dict[str, tuple[str, np.ndarray, np.ndarray]]:
    """child frame → (parent, R, t) over every FrameTransform(s) message."""
    out = {}
    for _topic, messages in decoded.items():
        for name, m in messages:
            tfs = m.transforms if name == "foxglove.FrameTransforms" else [m] if name == "foxglove.FrameTransform" else []
            for tf in tfs:
                t = np.array([tf.translation.x, tf.translation.y, tf.translation.z])
                out[tf.child_frame_id] = (tf.parent_frame_id, quaternion_matrix(tf.rotation), t)
    return out


def pose_in(frame: str, tree: dict, root: str = "world") -> tuple[np.ndarray, np.ndarray] | None:
    """(R, t) of `frame` in `root` through `tree` (`parents`); None when no path leads there."""
    R, t, seen = np.eye(3), np.zeros(3), set()
    while frame != root:
        if frame in seen or frame not in tree:
            return None
        seen.add(frame)
        parent, Rp, tp = tree[frame]
        R, t = Rp @ R, Rp @ t + tp
        frame = parent
    return R, t


def grid_values(grid) -> np.ndarray:
    """A one-float32-field foxglove.Grid's values as (rows, cols), row i along the pose's +y."""
    assert len(grid.fields) == 1 and grid.cell_stride == 4
    rows = len(grid.data) // grid.row_stride
    return np.frombuffer(grid.data, "<f4").reshape(rows, grid.column_count).astype(float)


def grid_cell_centres(grid) -> np.ndarray:
    """(rows, cols, 3) centre of every cell in the grid's frame (its pose applied)."""
    v = grid_values(grid)
    j, i = np.meshgrid(np.arange(v.shape[1]), np.arange(v.shape[0]))
    local = np.stack([(j + 0.5) * grid.cell_size.x, (i + 0.5) * grid.cell_size.y, np.zeros(v.shape)], axis=-1)
    p = grid.pose.position
    return local @ quaternion_matrix(grid.pose.orientation).T + np.array([p.x, p.y, p.z])


def point_cloud_xyz(cloud) -> np.ndarray:
    """(N, 3) positions of a foxglove.PointCloud with float32 x, y, z fields."""
    offsets = {f.name: f.offset for f in cloud.fields}
    raw = np.frombuffer(cloud.data, np.uint8).reshape(-1, cloud.point_stride)
    return np.column_stack([raw[:, offsets[k]:offsets[k] + 4].copy().view("<f4")[:, 0] for k in "xyz"]).astype(float)


def grid_against_points(grid, tree: dict, xyz_world: np.ndarray, min_points: int = 5) -> tuple[float, list]:
    """(fraction of the points over the grid, [median height of a cell's points − the cell's value] for
    each finite cell holding at least `min_points`): where the grid's frame and pose put its cells."""
    R_g, t_g = pose_in(grid.frame_id, tree)
    corner = np.array([grid.pose.position.x, grid.pose.position.y, grid.pose.position.z])
    local = ((xyz_world - t_g) @ R_g - corner) @ quaternion_matrix(grid.pose.orientation)
    values = grid_values(grid)
    i, j = np.floor(local[:, 1] / grid.cell_size.y).astype(int), np.floor(local[:, 0] / grid.cell_size.x).astype(int)
    inside = (i >= 0) & (i < values.shape[0]) & (j >= 0) & (j < values.shape[1])
    cells = defaultdict(list)
    for a, b, z in zip(i[inside], j[inside], xyz_world[inside, 2]):
        cells[(a, b)].append(z)
    diffs = [float(np.median(zs) - values[a, b]) for (a, b), zs in cells.items()
             if len(zs) >= min_points and np.isfinite(values[a, b])]
    return float(inside.mean()), diffs
