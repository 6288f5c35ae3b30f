"""UDCAP mocap glove (Udexreal): UDP JSON on port 5555, as its SDK streams it.

Packet: ``{Role: {"Parameter": [{"Name": "r0", "Value": 12.5}, ...]}}`` with names ``l0..l27`` and
``r0..r27`` (degrees; 24-27 the wrist IMU quaternion w, y, x, z) plus joystick and button fields.
A packet is used only if it carries all 28 values of the configured hand, each finite and in
range; anything else (not JSON, truncated, wrong shape, NaN, inf, huge) is counted and dropped.
"""

from __future__ import annotations

import json
import math

import numpy as np

from collect.devices.streams import PacketError, UdpFrameSource
from collect.messages import UDCAP_NUM_VALUES, GloveFrame

ANGLE_LIMIT_DEG = 360.0


def decode(data: bytes, side: str = "right") -> np.ndarray:
    """The 28 values of one hand from a UDCAP packet, or PacketError."""
    prefix = "r" if side == "right" else "l"
    try:
        msg = json.loads(data)
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise PacketError(f"not JSON: {exc}") from None
    if not isinstance(msg, dict):
        raise PacketError("not a JSON object")
    values: dict[int, float] = {}
    for role in msg.values():
        params = role.get("Parameter") if isinstance(role, dict) else None
        if not isinstance(params, list):
            continue
        for p in params:
            if not isinstance(p, dict):
                continue
            name, value = p.get("Name"), p.get("Value")
            if not isinstance(name, str) or not name.startswith(prefix) or not name[1:].isdigit():
                continue
            k = int(name[1:])
            if not 0 <= k < UDCAP_NUM_VALUES:
                continue
            if isinstance(value, bool) or not isinstance(value, (int, float)):
                raise PacketError(f"bad value: {name} = {value!r}")
            v = float(value)
            limit = 1.0 + 1e-6 if k >= 24 else ANGLE_LIMIT_DEG
            if not math.isfinite(v) or abs(v) > limit:
                raise PacketError(f"out of range: {name} = {v}")
            values[k] = v
    if len(values) != UDCAP_NUM_VALUES:
        missing = sorted(set(range(UDCAP_NUM_VALUES)) - set(values))
        raise PacketError(f"incomplete: {len(values)} of {UDCAP_NUM_VALUES} {side} values (missing {missing[:5]})")
    return np.array([values[k] for k in range(UDCAP_NUM_VALUES)])


def encode(values_deg, side: str = "right", role: str = "Glove") -> bytes:
    """A UDCAP packet (for the sim operator and tests)."""
    prefix = "r" if side == "right" else "l"
    params = [{"Name": f"{prefix}{k}", "Value": float(v)} for k, v in enumerate(values_deg)]
    params += [{"Name": f"{prefix}_aButton", "Value": 0}, {"Name": f"{prefix}_joyX", "Value": 0.0}]
    return json.dumps({role: {"Parameter": params}}).encode()


class UdcapSource(UdpFrameSource):
    """Listens for UDCAP packets; ``latest()`` is the newest valid frame of the configured hand."""

    name = "udcap"

    def __init__(self, clock, address: str = "127.0.0.1", port: int = 5555, side: str = "right"):
        self.side = side
        super().__init__(clock, address, port)
        self.description = f"UDCAP glove, UDP {self.address}:{self.port} ({side} hand)"

    def make_frame(self, data: bytes, t_ns: int, seq: int) -> GloveFrame:
        return GloveFrame(t_ns, decode(data, self.side), self.side, seq)
