"""A Dynamixel protocol 2.0 bus on a pseudo-terminal, for the LEAP driver's tests.

Written from the protocol 2.0 specification (not from dynamixel-sdk, which is what it tests):
packet = FF FF FD 00 | id | length (2, LE) | instruction | params | CRC-16 (2, LE), with byte
stuffing (FF FF FD -> FF FF FD FD inside the instruction+params) and CRC-16 polynomial 0x8005
over everything before it. Instructions: PING, READ, WRITE, SYNC READ, SYNC WRITE. Each motor
keeps a 256-byte control table; goal position (116) moves the present position (132) at once.
Faults to inject: corrupt the CRC of the next N replies, drop the next N replies (timeout), set an
error byte in replies.
"""

from __future__ import annotations

import os
import select
import threading

HEADER = b"\xff\xff\xfd\x00"
PING, READ, WRITE, SYNC_READ, SYNC_WRITE, STATUS = 0x01, 0x02, 0x03, 0x82, 0x83, 0x55


def crc16(data: bytes) -> int:
    crc = 0
    for byte in data:
        crc ^= byte << 8
        for _ in range(8):
            crc = ((crc << 1) ^ 0x8005) if crc & 0x8000 else (crc << 1)
            crc &= 0xFFFF
    return crc


def stuff(body: bytes) -> bytes:
    return body.replace(b"\xff\xff\xfd", b"\xff\xff\xfd\xfd")


def unstuff(body: bytes) -> bytes:
    return body.replace(b"\xff\xff\xfd\xfd", b"\xff\xff\xfd")


def packet(dxl_id: int, instruction: int, params: bytes, error: int | None = None) -> bytes:
    payload = bytes([instruction]) + (bytes([error]) if error is not None else b"") + params
    payload = stuff(payload)
    n = len(payload) + 2
    head = HEADER + bytes([dxl_id, n & 0xFF, n >> 8])
    c = crc16(head + payload)
    return head + payload + bytes([c & 0xFF, c >> 8])


class DxlBus:
    def __init__(self, ids=range(16), model_number: int = 1200):
        self.master, self.slave = os.openpty()
        import tty

        tty.setraw(self.slave)
        self.port = os.ttyname(self.slave)
        self.tables = {i: bytearray(256) for i in ids}
        for t in self.tables.values():
            t[0:2] = model_number.to_bytes(2, "little")
            t[132:136] = (2048).to_bytes(4, "little")
        self.corrupt_next = 0
        self.drop_next = 0
        self.error_byte = 0
        self.received: list[tuple[int, int, bytes]] = []  # (id, instruction, params)
        self.bad_packets = 0
        self._buf = b""
        self._stop = threading.Event()
        self._lock = threading.Lock()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def value(self, dxl_id: int, addr: int, size: int, signed: bool = False) -> int:
        return int.from_bytes(self.tables[dxl_id][addr : addr + size], "little", signed=signed)

    def set_value(self, dxl_id: int, addr: int, size: int, value: int) -> None:
        self.tables[dxl_id][addr : addr + size] = int(value).to_bytes(size, "little", signed=value < 0)

    def _reply(self, dxl_id: int, params: bytes = b"") -> None:
        if self.drop_next:
            self.drop_next -= 1
            return
        pkt = bytearray(packet(dxl_id, STATUS, params, self.error_byte))
        if self.corrupt_next:
            self.corrupt_next -= 1
            pkt[-1] ^= 0x5A
        os.write(self.master, bytes(pkt))

    def _handle(self, dxl_id: int, inst: int, params: bytes) -> None:
        self.received.append((dxl_id, inst, params))
        if inst == SYNC_WRITE:
            addr, size = int.from_bytes(params[0:2], "little"), int.from_bytes(params[2:4], "little")
            data = params[4:]
            for k in range(0, len(data), size + 1):
                i = data[k]
                if i in self.tables:
                    self.tables[i][addr : addr + size] = data[k + 1 : k + 1 + size]
                    if addr == 116 and size == 4:
                        self.tables[i][132:136] = data[k + 1 : k + 1 + size]
            return  # no status for sync write
        if inst == SYNC_READ:
            addr, size = int.from_bytes(params[0:2], "little"), int.from_bytes(params[2:4], "little")
            for i in params[4:]:
                if i in self.tables:
                    self._reply(i, bytes(self.tables[i][addr : addr + size]))
            return
        if dxl_id not in self.tables:
            return  # nobody with that id: no reply (the SDK times out)
        t = self.tables[dxl_id]
        if inst == PING:
            self._reply(dxl_id, bytes(t[0:2]) + b"\x2d")
        elif inst == READ:
            addr, size = int.from_bytes(params[0:2], "little"), int.from_bytes(params[2:4], "little")
            self._reply(dxl_id, bytes(t[addr : addr + size]))
        elif inst == WRITE:
            addr = int.from_bytes(params[0:2], "little")
            data = params[2:]
            t[addr : addr + len(data)] = data
            if addr == 116 and len(data) == 4:
                t[132:136] = data
            self._reply(dxl_id)

    def _parse(self) -> None:
        while True:
            k = self._buf.find(HEADER)
            if k < 0:
                self._buf = self._buf[-3:]
                return
            self._buf = self._buf[k:]
            if len(self._buf) < 7:
                return
            n = int.from_bytes(self._buf[5:7], "little")
            if len(self._buf) < 7 + n:
                return
            raw, self._buf = self._buf[: 7 + n], self._buf[7 + n :]
            if crc16(raw[:-2]) != int.from_bytes(raw[-2:], "little"):
                self.bad_packets += 1
                continue
            body = unstuff(raw[7:-2])
            self._handle(raw[4], body[0], body[1:])

    def _run(self) -> None:
        while not self._stop.is_set():
            r, _, _ = select.select([self.master], [], [], 0.05)
            if not r:
                continue
            try:
                chunk = os.read(self.master, 4096)
            except OSError:
                return
            with self._lock:
                self._buf += chunk
                self._parse()

    def close(self) -> None:
        self._stop.set()
        self._thread.join(timeout=1)
        for fd in (self.master, self.slave):
            try:
                os.close(fd)
            except OSError:
                pass
