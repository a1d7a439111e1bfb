"""A recording's frames column by column: an hour of one performer's 15 joints at 100 Hz (360,000
frames) in about 200 MB, where a Python object per frame took over a gigabyte.

:class:`FrameTable` keeps each field of every frame in one numpy array (the float32 values as the
datagram carried them), grows by doubling while a recording is read, and gives back a
:class:`~hanim_tools.mutup.datagrams.Frame` (its datagram re-encoded, byte for byte the one recorded)
for any row: ``table[k]``, ``for f in table``. ``table.where(mask)`` is a table of some rows.
"""

from __future__ import annotations

import struct

import numpy as np

from hanim_tools.mutup import datagrams as D

__all__ = ["FrameTable"]

_V1 = struct.Struct("<4sBBIIQH")
_COLUMNS = {  # name: (dtype, per-joint shape)
    "seq": (np.uint32, ()), "counter": (np.uint32, ()), "timestamp_us": (np.uint64, ()),
    "performer": (np.uint8, ()), "version": (np.uint8, ()), "flags": (np.uint8, ()),
    "received_ns": (np.int64, ()), "root": (np.float32, (3,)),
}
_JOINT_COLUMNS = {"status": (np.uint8, ()), "present": (bool, ()), "quats": (np.float32, (4,)),
                  "local": (np.float32, (4,))}


class FrameTable:
    """Frames of ``joints`` joints, in the order they were added; ``sensors=False`` keeps no sensor
    orientations of frames that carry the body's pose (an export needs the pose alone)."""

    BLOCK = 32768  # rows per block while reading: the table grows without copying what it holds

    def __init__(self, joints: int, *, sensors: bool = True) -> None:
        self.joints = joints
        self.sensors = sensors
        self.n = 0
        self._blocks: list[dict[str, np.ndarray]] = []
        self._cols: dict[str, np.ndarray] = {}
        self._fill = 0  # rows used in the last block

    def _new_block(self) -> None:
        size = self.BLOCK
        block = {name: np.zeros((size, *shape), dtype=dtype) for name, (dtype, shape) in _COLUMNS.items()}
        for name in ("status", "present"):
            dtype, shape = _JOINT_COLUMNS[name]
            block[name] = np.zeros((size, self.joints, *shape), dtype=dtype)
        self._blocks.append(block)  # the quaternion columns come when a row has them (_column)
        self._fill = 0

    def _column(self, block: dict, name: str) -> np.ndarray:
        if name not in block:
            dtype, shape = _JOINT_COLUMNS[name]
            block[name] = np.zeros((len(block["seq"]), self.joints, *shape), dtype=dtype)
        return block[name]

    def _consolidate(self) -> None:
        """The blocks into one array per column, a column at a time (each block freed as it is taken); a
        quaternion column no row had stays away (it reads as zeros)."""
        if not self._blocks:
            return
        blocks, self._blocks = self._blocks, []
        used = [len(b["seq"]) for b in blocks[:-1]] + [self._fill]
        for name in (*_COLUMNS, *_JOINT_COLUMNS):
            if not any(name in b for b in blocks) and name not in self._cols:
                continue
            parts = []
            for b, u in zip(blocks, used):
                col = b.pop(name, None)
                parts.append(col[:u] if col is not None else np.zeros((u, self.joints, *_JOINT_COLUMNS[name][1]),
                                                                       dtype=_JOINT_COLUMNS[name][0]))
            old = self._cols.get(name)
            self._cols[name] = np.concatenate(([old] if old is not None else []) + parts)
            del parts
        self._fill = 0

    def append(self, data: bytes, received_ns: int) -> None:
        """One datagram, decoded (raises RemoteProtocolError, as ``decode_frame`` does)."""
        f = D.decode_frame(data, self.joints)
        if f.timestamp_us >= 1 << 62:
            raise D.RemoteProtocolError("frame timestamp beyond any clock")
        if not self._blocks or self._fill == len(self._blocks[-1]["seq"]):
            self._new_block()
        c = self._blocks[-1]
        i = self._fill
        c["seq"][i], c["counter"][i], c["timestamp_us"][i] = f.seq, f.counter, f.timestamp_us
        c["performer"][i], c["version"][i], c["received_ns"][i] = f.performer, f.version, received_ns
        flags = D.FLAG_SENSORS if f.version < 2 else data[24]
        c["status"][i], c["present"][i] = f.status, f.present
        recs = D.records(data)
        idx = np.flatnonzero(f.present)
        if f.local is not None:
            self._column(c, "local")[i, idx] = recs["l"]
            c["root"][i] = f.root
            if not self.sensors:
                flags &= ~D.FLAG_SENSORS
        if flags & D.FLAG_SENSORS:
            self._column(c, "quats")[i, idx] = recs["q"]
        c["flags"][i] = flags
        self._fill += 1
        self.n += 1

    # -- columns ------------------------------------------------------------------------------------
    def __getattr__(self, name: str) -> np.ndarray:
        if name in _COLUMNS or name in _JOINT_COLUMNS:
            if self.__dict__.get("_blocks"):
                self._consolidate()
            col = self._cols.get(name)
            if col is None:  # an empty table, or a column no row had: zeros (not in memory until written)
                dtype, shape = {**_COLUMNS, **_JOINT_COLUMNS}[name]
                per = (self.joints,) if name in _JOINT_COLUMNS else ()
                col = self._cols[name] = np.zeros((self.n, *per, *shape), dtype=dtype)
            return col
        raise AttributeError(name)

    @property
    def calibrated(self) -> np.ndarray:
        return (self.flags & D.FLAG_CALIBRATED) > 0

    @property
    def posed(self) -> np.ndarray:
        """Rows whose frame carries the body's pose (format 2 with the pose flag)."""
        return (self.flags & D.FLAG_POSE) > 0

    def __len__(self) -> int:
        return self.n

    def __bool__(self) -> bool:
        return self.n > 0

    def where(self, mask) -> FrameTable:
        """The rows where ``mask`` (a boolean array or an index array) holds, as a table of their own."""
        rows = np.flatnonzero(mask) if np.asarray(mask).dtype == bool else np.asarray(mask)
        out = FrameTable(self.joints, sensors=self.sensors)
        for name in (*_COLUMNS, *_JOINT_COLUMNS):
            out._cols[name] = getattr(self, name)[rows]
        out.n = len(rows)
        out._fill = 0
        return out

    # -- rows as frames -----------------------------------------------------------------------------
    def datagram(self, i: int) -> bytes:
        """Row ``i``'s datagram as it was recorded (without the sensors' orientations where the table
        keeps none)."""
        c = {name: getattr(self, name) for name in ("present", "version", "quats", "status", "performer", "seq",
                                                     "counter", "timestamp_us", "flags", "local", "root")}
        present = c["present"][i]
        mask = int(np.sum(present.astype(np.int64) << np.arange(self.joints)))
        if c["version"][i] < 2:
            rec = np.zeros(int(present.sum()), dtype=[("q", "<f4", 4), ("s", "u1")])
            rec["q"], rec["s"] = c["quats"][i][present], c["status"][i][present]
            return _V1.pack(D.FRAME_MAGIC, 1, int(c["performer"][i]), int(c["seq"][i]), int(c["counter"][i]),
                            int(c["timestamp_us"][i]), mask) + rec.tobytes()
        flags = int(c["flags"][i])
        return D.encode_frame(int(c["seq"][i]), int(c["counter"][i]), int(c["timestamp_us"][i]),
                              c["quats"][i] if flags & D.FLAG_SENSORS else None, c["status"][i], mask,
                              int(c["performer"][i]), local=c["local"][i] if flags & D.FLAG_POSE else None,
                              root=c["root"][i], calibrated=bool(flags & D.FLAG_CALIBRATED))

    def __getitem__(self, i: int) -> D.Frame:
        if isinstance(i, slice):
            return self.where(np.arange(self.n)[i])
        if i < 0:
            i += self.n
        if not 0 <= i < self.n:
            raise IndexError(i)
        return D.decode_frame(self.datagram(i), self.joints)

    def __iter__(self):
        for i in range(self.n):
            yield self[i]
