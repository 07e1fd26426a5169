"""Modbus RTU over a serial port (USB-RS485 adapter), for the Robotiq devices.

`ModbusRtuLink` wraps pymodbus' synchronous serial client and runs every transaction on one
worker thread of its own, so the asyncio loop never blocks on the wire and transactions on
one bus never interleave. Every failure becomes a `robotap.drivers.errors` exception naming
the port: no answer -> `DeviceTimeout`, a closed/unplugged port -> `DeviceDisconnected`, a
Modbus exception response -> `DeviceFault` with the exception code. A transaction can never
hang: pymodbus' own timeout bounds it, and an asyncio deadline above that guards the thread.

`crc16` is the Modbus CRC (also used by the FT 300 stream frames and the emulators).
"""

from __future__ import annotations

import asyncio
import concurrent.futures
import logging
from collections.abc import Callable, Sequence
from typing import Any, TypeVar

from robotap.deadlines import within
from robotap.drivers.errors import DeviceDisconnected, DeviceFault, DeviceTimeout, DriverError

log = logging.getLogger(__name__)
T = TypeVar("T")

# Modbus exception codes (Modbus Application Protocol v1.1b3, section 7).
MODBUS_EXCEPTIONS = {
    1: "illegal function", 2: "illegal data address", 3: "illegal data value",
    4: "server device failure", 5: "acknowledge", 6: "server device busy",
    8: "memory parity error", 10: "gateway path unavailable",
    11: "gateway target device failed to respond",
}


def crc16(data: bytes) -> int:
    """Modbus CRC-16 (poly 0xA001 reflected, init 0xFFFF); sent low byte first."""
    crc = 0xFFFF
    for byte in data:
        crc ^= byte
        for _ in range(8):
            crc = (crc >> 1) ^ 0xA001 if crc & 1 else crc >> 1
    return crc


def with_crc(data: bytes) -> bytes:
    """`data` followed by its CRC (low byte first), i.e. a complete RTU frame."""
    crc = crc16(data)
    return data + bytes((crc & 0xFF, crc >> 8))


class ModbusRtuLink:
    """One RTU bus on `port`, talking to one device (`device_id`).

    `timeout_s` bounds one request/response; `retries` re-sends after a timeout (0 means a
    silent device is reported after `timeout_s`)."""

    def __init__(self, port: str, *, baudrate: int, device_id: int, timeout_s: float,
                 retries: int = 0, name: str = "modbus") -> None:
        self.port = port
        self.baudrate = baudrate
        self.device_id = device_id
        self.timeout_s = timeout_s
        self.retries = retries
        self.name = f"{name} at {port}"
        self._client: Any = None
        self._executor: concurrent.futures.ThreadPoolExecutor | None = None

    # -- life cycle -----------------------------------------------------------------------
    async def connect(self) -> None:
        try:
            from pymodbus.client import ModbusSerialClient
            from pymodbus.framer import FramerType
        except ImportError as e:  # the `robotiq` extra
            raise ImportError("the Robotiq drivers need pymodbus and pyserial: "
                              "python3 tasks.py setup --extras robotiq (from the robotap checkout)") from e
        self._executor = concurrent.futures.ThreadPoolExecutor(
            max_workers=1, thread_name_prefix=f"modbus-{self.port}")
        self._client = ModbusSerialClient(
            self.port, framer=FramerType.RTU, baudrate=self.baudrate, bytesize=8, parity="N",
            stopbits=1, timeout=self.timeout_s, retries=self.retries, reconnect_delay=0,
            name=self.name)
        ok = await self._run(self._client.connect, "open the port")
        if not ok:
            await self.close()
            raise DeviceDisconnected(self.name, "cannot open the serial port (does it exist? "
                                     "is the user in group dialout? see docs/hardware.md)")

    async def close(self) -> None:
        client, executor = self._client, self._executor
        self._client = None
        self._executor = None
        if client is not None and executor is not None:
            try:
                await asyncio.get_running_loop().run_in_executor(executor, client.close)
            except Exception as e:  # closing a dead port must not mask the original error
                log.debug("%s: close failed: %s", self.name, e)
        if executor is not None:
            executor.shutdown(wait=False)

    @property
    def connected(self) -> bool:
        return self._client is not None

    # -- transactions ---------------------------------------------------------------------
    async def read_registers(self, address: int, count: int) -> list[int]:
        """FC03 Read Holding Registers: `count` 16-bit words from `address`."""
        client = self._require()
        rr = await self._run(lambda: client.read_holding_registers(
            address, count=count, device_id=self.device_id), f"read {count} at {address}")
        regs = list(rr.registers)
        if len(regs) < count:
            raise DeviceTimeout(self.name, f"short answer to read {count} at {address}: "
                                f"{len(regs)} registers", self.timeout_s)
        return regs[:count]

    async def write_registers(self, address: int, values: Sequence[int]) -> None:
        """FC16 Preset Multiple Registers."""
        client = self._require()
        words = [int(v) & 0xFFFF for v in values]
        await self._run(lambda: client.write_registers(address, words, device_id=self.device_id),
                        f"write {len(words)} at {address}")

    def _require(self) -> Any:
        if self._client is None:
            raise DeviceDisconnected(self.name, "not connected (call connect() first)")
        return self._client

    async def _run(self, call: Callable[[], T], what: str) -> T:
        if self._executor is None:
            raise DeviceDisconnected(self.name, "not connected (call connect() first)")
        # pymodbus bounds each attempt by timeout_s; this deadline only guards a stuck thread.
        deadline = self.timeout_s * (self.retries + 1) + 1.0
        fut = asyncio.get_running_loop().run_in_executor(self._executor, _guarded(call))
        try:
            result = await within(fut, deadline)
        except TimeoutError:
            raise DeviceTimeout(self.name, f"{what}: transaction stuck", deadline) from None
        if isinstance(result, BaseException):
            raise _map_error(result, self.name, what, self.timeout_s) from result
        if hasattr(result, "isError") and result.isError():
            code = int(getattr(result, "exception_code", 0) or 0)
            text = MODBUS_EXCEPTIONS.get(code, "unknown exception")
            raise DeviceFault(self.name, f"{what}: Modbus exception {code} ({text})", code)
        return result


def _guarded(call: Callable[[], T]) -> Callable[[], T | BaseException]:
    def run() -> T | BaseException:
        try:
            return call()
        except Exception as e:  # handed back to the loop, mapped there
            return e
    return run


def _map_error(error: BaseException, device: str, what: str, timeout_s: float) -> DriverError:
    from pymodbus.exceptions import ConnectionException, ModbusIOException

    text = str(error)
    if isinstance(error, DriverError):
        return error
    if isinstance(error, ConnectionException | OSError):  # serial.SerialException is an OSError
        return DeviceDisconnected(device, f"{what}: link lost ({text})")
    if isinstance(error, ModbusIOException):
        return DeviceTimeout(device, f"{what}: no response", timeout_s)
    return DeviceDisconnected(device, f"{what}: {type(error).__name__}: {text}")
