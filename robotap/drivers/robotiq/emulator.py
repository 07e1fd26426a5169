"""Robotiq device emulators speaking Modbus RTU on a pseudo-terminal pair.

The driver opens `emulator.port` (the pty's slave side, e.g. /dev/pts/7) exactly as it would
open /dev/ttyUSB0; the emulator answers on the master side from a thread, with the device's
register map and a little physics. Tests drive the real driver code against it; developers
can run the runtime against it without hardware.

- `Gripper2F85Emulator`: activation (gSTA 0 -> 1 -> 3), motion towards rPR at a speed set
  by rSP, an optional object that stops the fingers (gOBJ = 2), fault injection (gFLT).
- `FT300Emulator`: wrench registers 180-185, identity registers, and the 100 Hz stream mode
  started by writing 0x0200 to register 410 and stopped by a burst of 0xFF bytes.

Fault modes of the link itself: `go_silent()` (the device stops answering: power lost,
cable cut on the RS-485 side) and `hang_up()` (the port itself disappears: USB unplugged).
"""

from __future__ import annotations

import contextlib
import errno
import os
import select
import struct
import threading
import time
import tty

from robotap.drivers.robotiq.modbus import crc16, with_crc

# Function codes handled by the emulated slaves.
FC_READ_HOLDING, FC_READ_INPUT, FC_WRITE_SINGLE, FC_WRITE_MULTIPLE = 3, 4, 6, 16


class RtuSlaveEmulator:
    """A Modbus RTU slave on a pty. Subclasses implement `read`/`write` of registers and may
    override `tick` (called about every 2 ms) for time-dependent behaviour."""

    def __init__(self, device_id: int) -> None:
        self.device_id = device_id
        self.master_fd, self.slave_fd = os.openpty()
        tty.setraw(self.slave_fd)
        self.port = os.ttyname(self.slave_fd)
        self.requests = 0
        self.silent = False
        self._hung_up = False
        self._stop = threading.Event()
        self._lock = threading.RLock()
        self._buffer = bytearray()
        self._thread = threading.Thread(target=self._serve, name=f"rtu-emulator-{self.port}",
                                        daemon=True)

    def __enter__(self) -> RtuSlaveEmulator:
        self.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()

    def start(self) -> None:
        self._thread.start()

    def stop(self) -> None:
        self._stop.set()
        if self._thread.is_alive():
            self._thread.join(timeout=2.0)
        for fd in (self.master_fd, self.slave_fd):
            with contextlib.suppress(OSError):
                os.close(fd)
        self._hung_up = True

    def go_silent(self) -> None:
        """Stop answering (and streaming); requests are swallowed."""
        self.silent = True

    def hang_up(self) -> None:
        """Close the pty master: the driver's port reports I/O errors from now on."""
        self._stop.set()
        if self._thread.is_alive() and threading.current_thread() is not self._thread:
            self._thread.join(timeout=2.0)
        with contextlib.suppress(OSError):
            os.close(self.master_fd)
        with contextlib.suppress(OSError):
            os.close(self.slave_fd)
        self._hung_up = True

    # -- to implement -----------------------------------------------------------------------
    def read(self, address: int, count: int) -> list[int] | None:
        """Register values, or None for an illegal address."""
        raise NotImplementedError

    def write(self, address: int, values: list[int]) -> bool:
        """Store values; False for an illegal address."""
        raise NotImplementedError

    def tick(self, now: float) -> None:
        pass

    def on_bytes(self, data: bytes) -> bool:
        """Raw bytes before framing; return True to consume them (FT 300 stream stop)."""
        return False

    def send_raw(self, data: bytes) -> None:
        if self.silent:
            return
        with contextlib.suppress(OSError):
            os.write(self.master_fd, data)

    # -- the loop -------------------------------------------------------------------------
    def _serve(self) -> None:
        while not self._stop.is_set():
            try:
                ready, _, _ = select.select([self.master_fd], [], [], 0.002)
            except (OSError, ValueError):
                return
            with self._lock:
                self.tick(time.monotonic())
            if not ready:
                continue
            try:
                data = os.read(self.master_fd, 4096)
            except OSError as e:
                if e.errno in (errno.EIO, errno.EBADF):
                    return
                raise
            if self.silent or not data:
                continue
            with self._lock:
                if self.on_bytes(data):
                    continue
                self._buffer += data
                self._parse()

    def _parse(self) -> None:
        buf = self._buffer
        while len(buf) >= 2:
            if buf[0] != self.device_id:
                del buf[0]  # another slave's traffic, line noise, or the 0xFF stop burst
                continue
            fc = buf[1]
            if fc in (FC_READ_HOLDING, FC_READ_INPUT, FC_WRITE_SINGLE):
                size = 8
            elif fc == FC_WRITE_MULTIPLE:
                if len(buf) < 7:
                    return
                size = 9 + buf[6]
            else:
                size = 4  # only the CRC can tell; answer "illegal function" if it checks
            if len(buf) < size:
                return
            frame = bytes(buf[:size])
            if crc16(frame[:-2]) != struct.unpack("<H", frame[-2:])[0]:
                del buf[0]
                continue
            del buf[:size]
            self.requests += 1
            self.send_raw(with_crc(self._answer(frame[:-2])))

    def _answer(self, pdu: bytes) -> bytes:
        unit, fc = pdu[0], pdu[1]
        if fc in (FC_READ_HOLDING, FC_READ_INPUT):
            address, count = struct.unpack(">HH", pdu[2:6])
            values = self.read(address, count) if 1 <= count <= 125 else None
            if values is None:
                return bytes((unit, fc | 0x80, 2))
            return bytes((unit, fc, 2 * count)) + struct.pack(f">{count}H", *values)
        if fc == FC_WRITE_SINGLE:
            address, value = struct.unpack(">HH", pdu[2:6])
            if not self.write(address, [value]):
                return bytes((unit, fc | 0x80, 2))
            return pdu[:6]
        if fc == FC_WRITE_MULTIPLE:
            address, count, nbytes = struct.unpack(">HHB", pdu[2:7])
            if nbytes != 2 * count:
                return bytes((unit, fc | 0x80, 3))
            values = list(struct.unpack(f">{count}H", pdu[7:7 + nbytes]))
            if not self.write(address, values):
                return bytes((unit, fc | 0x80, 2))
            return pdu[:6]
        return bytes((unit, fc | 0x80, 1))


class Gripper2F85Emulator(RtuSlaveEmulator):
    """A Robotiq 2F-85 (register map: manual, section 4 "Control", Modbus RTU).

    Output registers 0x03E8.. (robot -> gripper): ACTION REQUEST (rACT, rGTO, rATR, rADR),
    reserved, reserved, rPR, rSP, rFR. Input registers 0x07D0.. (gripper -> robot): GRIPPER
    STATUS (gACT, gGTO, gSTA, gOBJ), reserved, FAULT STATUS (gFLT, kFLT), gPR, gPO, gCU.

    `object_at`: finger position (0-255) at which an object stops a closing motion (None:
    nothing between the fingers). Speeds are in position counts per second: the real
    gripper crosses its 85 mm stroke in about 0.7 s at full speed."""

    OUTPUT, INPUT = 0x03E8, 0x07D0

    def __init__(self, device_id: int = 9, *, activation_s: float = 0.05,
                 min_speed: float = 400.0, max_speed: float = 4000.0,
                 object_at: int | None = None) -> None:
        super().__init__(device_id)
        self.activation_s = activation_s
        self.min_speed = min_speed
        self.max_speed = max_speed
        self.object_at = object_at
        self.output = [0, 0, 0]
        self.g_act = self.g_gto = self.g_sta = self.g_obj = self.g_flt = 0
        self.position = 0.0  # gPO, 0 = open, 255 = closed
        self._activation_started: float | None = None
        self._last_tick = time.monotonic()
        self.activations = 0

    # request fields
    @property
    def r_act(self) -> int:
        return (self.output[0] >> 8) & 1

    @property
    def r_gto(self) -> int:
        return (self.output[0] >> 11) & 1

    @property
    def r_pr(self) -> int:
        return self.output[1] & 0xFF

    @property
    def r_sp(self) -> int:
        return self.output[2] >> 8

    @property
    def r_fr(self) -> int:
        return self.output[2] & 0xFF

    def inject_fault(self, code: int) -> None:
        """Raise fault `code` (gFLT). Major faults (>= 0x0A) stop the fingers and need a
        reset (rACT 0 then 1); others stay until `clear_fault()`."""
        with self._lock:
            self.g_flt = code
            if code >= 0x0A:
                self.g_sta = 0
                self.g_act = 0

    def clear_fault(self) -> None:
        with self._lock:
            self.g_flt = 0

    def _status_registers(self) -> list[int]:
        status = self.g_act | (self.g_gto << 3) | (self.g_sta << 4) | (self.g_obj << 6)
        current = int(self.r_fr * 0.6) if self.g_obj in (1, 2) else (10 if self.g_obj == 0 and
                                                                    self.g_gto else 0)
        return [status << 8, (self.g_flt << 8) | self.r_pr,
                (int(round(self.position)) << 8) | min(current, 255)]

    def read(self, address: int, count: int) -> list[int] | None:
        if self.INPUT <= address and address + count <= self.INPUT + 3:
            regs = self._status_registers()
            return regs[address - self.INPUT:address - self.INPUT + count]
        if self.OUTPUT <= address and address + count <= self.OUTPUT + 3:
            return self.output[address - self.OUTPUT:address - self.OUTPUT + count]
        return None

    def write(self, address: int, values: list[int]) -> bool:
        if not (self.OUTPUT <= address and address + len(values) <= self.OUTPUT + 3):
            return False
        was_act, was_gto, was_pr = self.r_act, self.r_gto, self.r_pr
        self.output[address - self.OUTPUT:address - self.OUTPUT + len(values)] = values
        if was_act and not self.r_act:  # reset: clears faults, the gripper goes limp
            self.g_act = self.g_sta = self.g_gto = self.g_obj = 0
            self.g_flt = 0
            self._activation_started = None
        elif self.r_act and (not was_act or self.g_sta == 0) and self.g_flt < 0x0A:
            if self._activation_started is None and self.g_sta != 3:
                self._activation_started = time.monotonic()
                self.g_sta = 1
                self.activations += 1
        if self.r_gto and not self.r_act:
            self.g_flt = 0x07
        elif self.r_gto and self.g_sta == 1:
            self.g_flt = 0x05
        elif self.r_gto and self.g_sta == 3 and self.g_flt in (0x05, 0x07):
            self.g_flt = 0
        if self.r_gto and (not was_gto or self.r_pr != was_pr) and self.g_sta == 3:
            self.g_obj = 0  # a new request: fingers in motion
        self.g_gto = self.r_gto if self.g_sta == 3 else 0
        return True

    def tick(self, now: float) -> None:
        dt, self._last_tick = now - self._last_tick, now
        if self._activation_started is not None and now - self._activation_started >= \
                self.activation_s:
            self._activation_started = None
            self.g_sta, self.g_act = 3, 1
            if self.g_flt == 0x05:
                self.g_flt = 0
            self.g_gto = self.r_gto
        if self.g_sta != 3 or not self.g_gto or self.g_flt >= 0x0A or self.g_obj != 0:
            return
        speed = self.min_speed + (self.max_speed - self.min_speed) * self.r_sp / 255.0
        target = float(self.r_pr)
        step = speed * dt
        if target > self.position:  # closing
            stop_at = target
            if self.object_at is not None and self.position <= self.object_at < target:
                stop_at = float(self.object_at)
            self.position = min(self.position + step, stop_at)
            if self.position >= stop_at:
                self.g_obj = 2 if stop_at < target else 3
        elif target < self.position:
            self.position = max(self.position - step, target)
            if self.position <= target:
                self.g_obj = 3
        else:
            self.g_obj = 3


class FT300Emulator(RtuSlaveEmulator):
    """A Robotiq FT 300 (register map: FT 300 manual, "Modbus RTU" and "Data stream").

    Holding registers 180-185: Fx, Fy, Fz (int16, N x 100), Mx, My, Mz (int16, N m x 1000),
    in the sensor's own frame; 500-502 firmware, 510-513 serial number, 514 production year.
    Writing 0x0200 to register 410 starts the stream: 16-byte frames
    0x20 0x4E, six little-endian int16 (same scaling), CRC16 (low byte first), at `stream_hz`.
    A burst of 0xFF bytes stops the stream and the sensor answers Modbus again.

    `wrench`: [6] the value the sensor measures (N, N m), settable at any time."""

    STREAM_REGISTER, STREAM_START = 410, 0x0200

    def __init__(self, device_id: int = 9, *, stream_hz: float = 100.0,
                 serial_number: str = "EMU00001") -> None:
        super().__init__(device_id)
        self.wrench = [0.0] * 6
        self.stream_hz = stream_hz
        self.streaming = False
        self.frames_sent = 0
        self.serial_number = serial_number
        self._next_frame = 0.0
        self._ff_run = 0

    def registers(self) -> dict[int, int]:
        regs: dict[int, int] = {}
        for i, value in enumerate(self.wrench):
            scaled = int(round(value * (100.0 if i < 3 else 1000.0)))
            regs[180 + i] = max(-32768, min(32767, scaled)) & 0xFFFF
        regs.update({500: 0x0301, 501: 0x0002, 502: 0x0000, 514: 2026})
        sn = self.serial_number.encode("ascii")[:8].ljust(8, b"\0")
        for i in range(4):
            regs[510 + i] = (sn[2 * i] << 8) | sn[2 * i + 1]
        regs[410] = self.STREAM_START if self.streaming else 0
        return regs

    def read(self, address: int, count: int) -> list[int] | None:
        regs = self.registers()
        try:
            return [regs[a] for a in range(address, address + count)]
        except KeyError:
            return None

    def write(self, address: int, values: list[int]) -> bool:
        if address == self.STREAM_REGISTER and len(values) == 1:
            if values[0] == self.STREAM_START:
                self.streaming = True
                self._next_frame = time.monotonic()
            return True
        return False

    def stream_frame(self) -> bytes:
        scaled = [int(round(v * (100.0 if i < 3 else 1000.0))) for i, v in enumerate(self.wrench)]
        scaled = [max(-32768, min(32767, s)) for s in scaled]
        return with_crc(bytes((0x20, 0x4E)) + struct.pack("<6h", *scaled))

    def on_bytes(self, data: bytes) -> bool:
        if not self.streaming:
            return False
        # In stream mode the sensor ignores Modbus; enough 0xFF bytes end the stream.
        for byte in data:
            self._ff_run = self._ff_run + 1 if byte == 0xFF else 0
            if self._ff_run >= 10:
                self.streaming = False
                self._ff_run = 0
                self._buffer.clear()
        return True

    def tick(self, now: float) -> None:
        if self.streaming and not self.silent and now >= self._next_frame:
            self.send_raw(self.stream_frame())
            self.frames_sent += 1
            self._next_frame = max(self._next_frame + 1.0 / self.stream_hz, now - 0.05)
