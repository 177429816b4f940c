"""The board's main-loop side of a gain table: receiving it, its get_table reply, its record.

Imported by firmware/service.py on first use (a ``table`` frame, a stored table at boot), so a
board that never runs a table pays nothing for this code or for firmware/schedule.py.  Main
loop only: it allocates.

The store's version-2 record (firmware/store.py `seal`): n u8, then n points of rpm_q4 int16
and kp_q23, ki_q23, kd_q23 int32, little-endian.
"""

import struct

from firmware.schedule import Schedule, check
from firmware.store import seal

_V_TABLE = 2


class Tables:
    """The table being received (``table`` frames, in order from point 0) and the one held
    for a trial (``held``, under the connection id ``conn_id``), at this rate and filter."""

    def __init__(self, rate_hz, d_filter_hz):
        self.rate_hz = rate_hz
        self.d_filter_hz = d_filter_hz
        self.points = []
        self.n = 0
        self.held = None

    def point(self, values, conn_id):
        """One ``table`` frame (run, index, count, rpm_q4, kp, ki, kd): (the bad field or -1,
        the complete table to run now or None).  A bad point voids the table; the last point
        makes the grid, and holds the table for a trial (``held``) when run is 0, under the
        board's connection id ``conn_id``: a trial frame after the motor rested is not its."""
        i = values[1]
        n = values[2]
        if i == 0:
            self.points = []
            self.n = n
        elif i != len(self.points) or n != self.n:
            self.points = []
            return 1, None  # not the next point of this table: send it again from point 0
        pt = (values[3], values[4], values[5], values[6])
        bad = check(self.points + [pt], self.rate_hz, self.d_filter_hz)
        if bad is not None:
            self.points = []
            return 3 + bad[1], None  # rpm not above the point before, or a gain refused
        self.points.append(pt)
        if i + 1 < n:
            return -1, None
        table = self.build(self.points)
        self.points = []
        if values[0]:
            return -1, table
        self.held = table
        self.conn_id = conn_id
        return -1, None

    def build(self, points):
        """A table ready to run (ValueError if this board refuses it)."""
        return Schedule(points, self.rate_hz, self.d_filter_hz)


def reply(table, i, in_force):
    """get_table's reply fields for point ``i`` of ``table``: its points, the entry in force
    (0xFF while it is only staged), the point (zeros past the last)."""
    pts = table.points
    pt = pts[i] if i < len(pts) else (0, 0, 0, 0)
    return len(pts), table.at if in_force else 0xFF, pt[0], pt[1], pt[2], pt[3]


def pack(points):
    """The store's record of a table."""
    body = bytearray((len(points),))
    for pt in points:
        body += struct.pack(b"<hiii", pt[0], pt[1], pt[2], pt[3])
    return seal(_V_TABLE, bytes(body))


def unpack(record):
    """The points of a table's record (ValueError if its length does not fit its count)."""
    n = record[5]
    if len(record) != 8 + 14 * n:
        raise ValueError("table")
    return tuple(struct.unpack_from(b"<hiii", record, 6 + 14 * i) for i in range(n))
