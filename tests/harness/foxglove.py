"""An independent reader of a Foxglove MCAP file: what Foxglove itself would decode, and the checks on it.

Messages are decoded from the schema embedded in the file alone — the FileDescriptorSet of each protobuf
channel loaded into a fresh descriptor pool — never from foxglove_schemas_protobuf, so a schema we
wrote wrong, or a dependency we left out of it, fails here as it would in Foxglove.
"""

from collections import defaultdict

import numpy as np
from google.protobuf import descriptor_pb2, descriptor_pool, message_factory
from mcap.reader import make_reader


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
    with open(path, "rb") as f:
        for schema, channel, message in make_reader(f).iter_messages(topics=topics):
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
