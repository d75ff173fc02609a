"""The Protocol 2.0 instructions of the emulated servo bus: what each instruction packet does.

``Instructions`` holds one handler per instruction (PING, READ, WRITE, REG_WRITE, ACTION, FACTORY_RESET,
REBOOT, CLEAR, SYNC/BULK READ and WRITE, FAST SYNC/BULK READ); ``HANDLERS`` maps instruction bytes to them.
Each takes (packet, target servos, virtual now) and returns the replies as ``(servo, status bytes)`` or
None (a servo that stays silent). A mixin of ``lightdome.sim.servos.bus.ServoBus``, whose ``_status``
builds the status packets; the bus routes the packet and holds its lock around them.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

from lightdome.sim.servos import control_table as ct
from lightdome.sim.servos import packet as pk

if TYPE_CHECKING:
    from lightdome.sim.servos.servo import Servo


class Instructions:
    """The instruction handlers of ``ServoBus`` (see the module docstring)."""

    # -- instructions -------------------------------------------------------------------------------
    def _ping(self, p, targets, now):
        broadcast = p.id == pk.BROADCAST_ID
        order = sorted(targets, key=lambda s: s.id) if broadcast else targets
        data = ct.MODEL_NUMBER.to_bytes(2, "little") + bytes([ct.FIRMWARE_VERSION])
        return [self._status(s, 0, data, ping=True) for s in order]

    def _read(self, p, targets, now):
        if p.id == pk.BROADCAST_ID:
            return []  # broadcast READ gets no reply
        out = []
        for s in targets:
            if len(p.params) != 4:
                out.append(self._status(s, pk.ERR_DATA_LENGTH, read=True))
                continue
            address = int.from_bytes(p.params[0:2], "little")
            length = int.from_bytes(p.params[2:4], "little")
            err, data = s.read(address, length, now)
            out.append(self._status(s, err, data, read=True))
        return out

    def _write(self, p, targets, now, reg=False):
        out = []
        for s in targets:
            old_id, old_level = s.id, s.status_return_level
            if len(p.params) < 3:
                err = pk.ERR_DATA_LENGTH
            else:
                address = int.from_bytes(p.params[0:2], "little")
                fn = s.reg_write if reg else s.write
                err = fn(address, p.params[2:], now)
            out.append(self._status(s, err, reply_id=old_id, level=old_level))
        return [] if p.id == pk.BROADCAST_ID else out

    def _reg_write(self, p, targets, now):
        return self._write(p, targets, now, reg=True)

    def _action(self, p, targets, now):
        out = []
        for s in targets:
            old_id, old_level = s.id, s.status_return_level
            out.append(self._status(s, s.action(now), reply_id=old_id, level=old_level))
        return [] if p.id == pk.BROADCAST_ID else out

    def _factory_reset(self, p, targets, now):
        option = p.params[0] if len(p.params) == 1 else None
        if p.id == pk.BROADCAST_ID and option == 0xFF:
            return []  # the firmware refuses a broadcast reset-all (it would give every servo ID 1)
        out = []
        for s in targets:
            old_id, old_level = s.id, s.status_return_level
            err = pk.ERR_DATA_LENGTH if option is None else s.factory_reset(option, now)
            out.append(self._status(s, err, reply_id=old_id, level=old_level))
        return [] if p.id == pk.BROADCAST_ID else out

    def _reboot(self, p, targets, now):
        out = []
        for s in targets:
            out.append(self._status(s, 0))
            s.reboot(now)
        return [] if p.id == pk.BROADCAST_ID else out

    def _clear(self, p, targets, now):
        out = []
        for s in targets:
            if p.params[:5] != bytes([0x01, 0x44, 0x58, 0x4C, 0x22]):
                out.append(self._status(s, pk.ERR_DATA_RANGE))
            else:
                out.append(self._status(s, s.clear_multi_turn(now)))
        return [] if p.id == pk.BROADCAST_ID else out

    def _sync_header(self, p):
        if p.id != pk.BROADCAST_ID or len(p.params) < 4:
            return None
        return int.from_bytes(p.params[0:2], "little"), int.from_bytes(p.params[2:4], "little")

    def _by_id(self, targets) -> dict[int, Servo]:
        return {s.id: s for s in targets}

    # Reads addressed to several servos: SYNC (one address for all) and BULK (address per servo) name
    # their targets differently; plain replies come one status per servo, FAST ones as a single chain.
    def _sync_read_items(self, p, targets):
        head = self._sync_header(p)
        if head is None:
            return None
        address, length = head
        by_id = self._by_id(targets)
        return [(by_id.get(sid), address, length) for sid in p.params[4:]]

    def _bulk_read_items(self, p, targets):
        if p.id != pk.BROADCAST_ID or len(p.params) % 5:
            return None
        by_id = self._by_id(targets)
        return [(by_id.get(p.params[i]), int.from_bytes(p.params[i + 1:i + 3], "little"),
                 int.from_bytes(p.params[i + 3:i + 5], "little")) for i in range(0, len(p.params), 5)]

    def _read_each(self, items, now):
        out = []
        for s, address, length in items or ():
            if s is None:
                continue
            err, data = s.read(address, length, now)
            out.append(self._status(s, err, data, read=True))
        return out

    def _read_chained(self, items, now):
        if items is None:
            return []
        blocks = []
        last = None
        for s, address, length in items:
            if s is None or s.status_return_level == 0:
                return []  # the chain breaks: no complete packet reaches the controller
            err, data = s.read(address, length, now)
            if err:
                data = bytes(length)
            blocks.append((s, err | s.alert, data))
            last = s
        return [self._fast_status(blocks, last)]

    def _sync_read(self, p, targets, now):
        return self._read_each(self._sync_read_items(p, targets), now)

    def _fast_sync_read(self, p, targets, now):
        return self._read_chained(self._sync_read_items(p, targets), now)

    def _bulk_read(self, p, targets, now):
        return self._read_each(self._bulk_read_items(p, targets), now)

    def _fast_bulk_read(self, p, targets, now):
        return self._read_chained(self._bulk_read_items(p, targets), now)

    def _fast_status(self, blocks, last):
        """One status packet (ID 0xFE) with ERR, ID, DATA, CRC per servo; the last servo's CRC is the
        packet's. Each servo appends its block and the running CRC of the packet so far. Not stuffed:
        the first servo sends the length before the others' data exist (dynamixel-sdk's reader expects
        the raw layout too)."""
        if not blocks:
            return None
        body_len = 1 + sum(2 + len(d) + 2 for _, _, d in blocks)
        raw = bytearray(pk.HEADER + bytes([pk.BROADCAST_ID, body_len & 0xFF, body_len >> 8, pk.STATUS]))
        for s, err, data in blocks:
            raw += bytes([err, s.id]) + data
            crc = pk.crc16(raw)
            raw += bytes([crc & 0xFF, crc >> 8])
        return last, bytes(raw)

    def _sync_write(self, p, targets, now):
        head = self._sync_header(p)
        if head is None:
            return []
        address, length = head
        by_id = self._by_id(targets)
        params = p.params[4:]
        step = 1 + length
        for i in range(0, len(params) - step + 1, step):
            s = by_id.get(params[i])
            if s is not None:
                s.write(address, params[i + 1:i + step], now)
        return []

    def _bulk_write(self, p, targets, now):
        if p.id != pk.BROADCAST_ID:
            return []
        by_id = self._by_id(targets)
        params = p.params
        i = 0
        while i + 5 <= len(params):
            sid = params[i]
            address = int.from_bytes(params[i + 1:i + 3], "little")
            length = int.from_bytes(params[i + 3:i + 5], "little")
            data = params[i + 5:i + 5 + length]
            if len(data) < length:
                break
            s = by_id.get(sid)
            if s is not None:
                s.write(address, data, now)
            i += 5 + length
        return []


HANDLERS = {
    pk.PING: Instructions._ping,
    pk.READ: Instructions._read,
    pk.WRITE: Instructions._write,
    pk.REG_WRITE: Instructions._reg_write,
    pk.ACTION: Instructions._action,
    pk.FACTORY_RESET: Instructions._factory_reset,
    pk.REBOOT: Instructions._reboot,
    pk.CLEAR: Instructions._clear,
    pk.SYNC_READ: Instructions._sync_read,
    pk.SYNC_WRITE: Instructions._sync_write,
    pk.FAST_SYNC_READ: Instructions._fast_sync_read,
    pk.BULK_READ: Instructions._bulk_read,
    pk.BULK_WRITE: Instructions._bulk_write,
    pk.FAST_BULK_READ: Instructions._fast_bulk_read,
}
